"""NeRF-synthetic lego: view synthesis against training time, as a user runs it.

The capture (``transforms_train.json`` + ``transforms_test.json``, RGBA at 400x400) is
imported with ``mvgnerf sfm --poses known`` (the official split, composited over white);
each method trains for each of ``--budgets`` wall-clock minutes, its own run (the
learning rate follows the budget), then ``mvgnerf render`` draws the 25 test views and
``mvgnerf eval images`` scores them (PSNR, SSIM; LPIPS where its weights load). Methods
with priors get MVS + confidence first (timed apart). Every command is the CLI's, at its
defaults except the budget, ``--steps`` (unbounded, so the budget ends the run) and no
evaluation during training (the scores are the render's)::

    python benchmarks/bench_lego.py --data ../shared/data/lego --budgets 1 2.5 5 10 30
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table  # noqa: E402

MVGNERF = [sys.executable, "-m", "mvgnerf"]
PUBLISHED = [  # method, PSNR on lego, resolution, hardware and training time, paper
    ("NeRF", 32.54, "800x800", "1 V100, 1-2 days", "Mildenhall et al., ECCV 2020"),
    ("Plenoxels", 34.10, "800x800", "1 Titan RTX, about 11 min", "Fridovich-Keil et al., CVPR 2022"),
    ("DVGO", 34.64, "800x800", "1 RTX 2080 Ti, about 15 min", "Sun et al., CVPR 2022"),
    ("TensoRF (VM-192)", 36.46, "800x800", "1 Tesla V100, about 17 min", "Chen et al., ECCV 2022"),
    ("instant-ngp", 36.39, "800x800", "1 RTX 3090, 5 min", "Mueller et al., SIGGRAPH 2022"),
]


def sh(args: list, log: Path) -> float:
    """Run a CLI command, its output appended to ``log``; returns its wall seconds."""
    t = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"\n$ {' '.join(map(str, args))}\n")
        f.flush()
        done = subprocess.run([str(a) for a in args], stdout=f, stderr=subprocess.STDOUT)
    if done.returncode:
        raise SystemExit(f"failed ({done.returncode}): {' '.join(map(str, args))}; see {log}")
    return time.perf_counter() - t


def mvs_on_background(ws: Path) -> dict:
    """What MVS made of the training views' empty (white) background: the share of
    background and of foreground pixels (the alpha mask) with a depth, and their mean
    confidence there."""
    from mvgnerf.data.arrays import read_array, resample_nearest
    from mvgnerf.data.images import read_mask
    from mvgnerf.data.workspace import Workspace

    w = Workspace(ws)
    acc = {"bg_px": 0, "bg_depth": 0, "bg_conf": 0.0, "fg_px": 0, "fg_depth": 0, "fg_conf": 0.0}
    for name in w.split().train:
        path = w.depth_map_path(name, "geometric")
        if not path.is_file() or not w.mask_path(name).is_file():
            continue
        depth = read_array(path)
        conf = read_array(w.confidence_map_path(name)) if w.confidence_map_path(name).is_file() else np.zeros_like(depth)
        mask = read_mask(w.mask_path(name))
        if mask.shape != depth.shape:
            mask = resample_nearest(mask.astype(np.float32), *depth.shape) > 0.5
        for key, sel in (("bg", ~mask), ("fg", mask)):
            acc[f"{key}_px"] += int(sel.sum())
            acc[f"{key}_depth"] += int((depth[sel] > 0).sum())
            acc[f"{key}_conf"] += float(conf[sel].sum())
    return {"background_with_depth": acc["bg_depth"] / max(acc["bg_px"], 1),
            "foreground_with_depth": acc["fg_depth"] / max(acc["fg_px"], 1),
            "background_mean_confidence": acc["bg_conf"] / max(acc["bg_px"], 1),
            "foreground_mean_confidence": acc["fg_conf"] / max(acc["fg_px"], 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path("../shared/data/lego"))
    p.add_argument("--workspace", type=Path, default=Path("/tmp/mvgnerf-bench-lego"))
    p.add_argument("--methods", nargs="+", default=["nerf", "mvg-nerf"])
    p.add_argument("--budgets", nargs="+", type=float, default=[1, 2.5, 5, 10, 30])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--record", action="store_true", help="write the table into RESULTS.md")
    args = p.parse_args()
    ws = args.workspace
    log = ws.parent / (ws.name + ".log")
    results_path = ws.parent / (ws.name + ".json")
    results = json.loads(results_path.read_text()) if results_path.is_file() else {"runs": {}}
    if not (ws / "manifest.json").is_file():
        results["import_s"] = sh(MVGNERF + ["sfm", args.data, "-o", ws, "--poses", "known"], log)
    if any(m != "nerf" for m in args.methods) and "mvs_s" not in results:
        results["mvs_s"] = sh(MVGNERF + ["mvs", ws], log)
        results["confidence_s"] = sh(MVGNERF + ["confidence", ws], log)
        results["mvs_background"] = mvs_on_background(ws)
        results_path.write_text(json.dumps(results, indent=1))
    for method in args.methods:
        for minutes in args.budgets:
            key = f"{method}@{minutes:g}"
            if key in results["runs"]:
                continue
            run = f"{method}-{minutes:g}min"
            train_s = sh(MVGNERF + ["train", ws, "--method", method, "--run-name", run, "--overwrite",
                                    "--max-minutes", minutes, "--steps", 100_000_000, "--eval-every", 0,
                                    "--threads", args.threads, "--no-progress"], log)
            render_s = sh(MVGNERF + ["render", ws, "--run", run, "--views", "test", "--no-normals"], log)
            rgb = ws / "nerf" / run / "renders" / "test"
            report = ws / "nerf" / run / "test.eval.json"
            sh(MVGNERF + ["eval", "images", rgb, ws / "images", "--output", report], log)
            r = json.loads(report.read_text())
            meta = json.loads((ws / "manifest.json").read_text())["stages"]["train"]["runs"][run]
            results["runs"][key] = {"method": method, "minutes": minutes, "train_s": train_s,
                                    "render_s": render_s, "report": r, "steps": meta.get("steps")}
            results_path.write_text(json.dumps(results, indent=1))
            print(key, {k: r.get(k) for k in ("psnr", "ssim")}, flush=True)
    rows = []
    for r in sorted(results["runs"].values(), key=lambda r: (r["method"], r["minutes"])):
        rep = r["report"]
        lp = rep.get("lpips")
        run_dir = ws / "nerf" / f"{r['method']}-{r['minutes']:g}min"
        steps = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines() if '"rays"' in line]
        train_psnr = np.mean([e["psnr"] for e in steps[-20:]])
        spr = steps[-1]["samples"] / steps[-1]["rays"]
        rows.append([r["method"], r["minutes"], round(r["train_s"] / 60, 2), r.get("steps") or "",
                     round(rep["psnr"], 2), round(rep["ssim"], 4), lp if isinstance(lp, float) else "unavailable",
                     round(float(train_psnr), 2), round(spr, 1), round(r["render_s"], 1)])
    body = table(["method", "budget (min)", "train wall (min)", "steps", "test PSNR", "SSIM", "LPIPS",
                  "train-batch PSNR (last 20 logs)", "samples/ray (last step)", "render 25 views (s)"], rows)
    body += "\n\nPublished, for reference (not measured here):\n\n" + table(
        ["method", "PSNR", "resolution", "hardware, time", "source"], [list(x) for x in PUBLISHED])
    if "mvs_s" in results:
        b = results.get("mvs_background", {})
        body += (f"\n\nMVS priors (mvg-nerf): `mvgnerf mvs` {results['mvs_s'] / 60:.1f} min and `mvgnerf confidence` "
                 f"{results['confidence_s'] / 60:.1f} min on the 100 training views, not counted in the budgets. On the "
                 f"white background (alpha mask 0) {b.get('background_with_depth', 0):.1%} of the pixels have a depth "
                 f"(mean confidence {b.get('background_mean_confidence', 0):.2f}); on the object "
                 f"{b.get('foreground_with_depth', 0):.1%} (mean confidence {b.get('foreground_mean_confidence', 0):.2f}).")
    print(body)
    if args.record:
        record("Lego (NeRF-synthetic) view synthesis against training time on 2 CPU cores", body, id="lego-time-to-quality")


if __name__ == "__main__":
    main()
