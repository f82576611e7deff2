"""The two training defaults that differ from the paper, decided over seeds: λ_geom and the normal samples.

    .venv/bin/python benchmarks/bench_defaults.py --data ../shared/data            # object, truck, dtu_scan24; 3 seeds
    .venv/bin/python benchmarks/bench_defaults.py --minutes 10 --seeds 0 1 2        # the 10-minute budget

The paper writes λ_geom = 0.1 and the normal term over every sample of a ray; the
defaults are λ_geom = 0.3 and the normals of each ray's 8 heaviest samples. Four
configurations (the 2 × 2 of both choices) train ``mvg-nerf`` as ``mvgnerf compare``
does (its defaults: fast field, 2.5 min per NeRF unless ``--minutes``; the demo gives 2),
on one copy per run of one workspace per scene (same MVS priors and confidence),
with seeds 0, 1, 2 (the field's initialisation and its rays). Each run is a process
with 1 torch thread on the process clock, two at once on 2 cores, so the budget is
CPU time and the load of the machine does not change the steps much.

Scores: ``object`` and ``truck`` (built-in scenes, exact ground truth): F-score at 1 %
of the box and CD (the paper's sum) of the density mesh at τ = 50 on 256³, and the
held-out views' PSNR. ``dtu_scan24`` (calibrated cameras, ``--poses known``, photos at
400 × 300): the silhouette IoU of that mesh on the held-out views against DTU's masks
(``bench_photos.dtu_iou``), and the held-out PSNR.

The decision rule, fixed before the runs: the paper's configuration (λ 0.1, every
sample) is the reference. Another configuration replaces it only if, on at least two
of the three scenes, its geometry score (F or IoU) beats the reference's by more than
the spread, i.e. the mean of the per-seed paired differences exceeds their standard
deviation, and on no scene it loses by more than the spread, in geometry or in PSNR.
If several qualify, the one with the largest mean geometry gain wins.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table  # noqa: E402

CONFIGS = {  # name -> (lambda_geom, normal_points)
    "paper": (0.1, "all"),
    "lambda-0.3": (0.3, "all"),
    "heaviest": (0.1, "heaviest"),
    "default": (0.3, "heaviest"),
}
REFERENCE = "paper"
SCENES = ("object", "truck", "dtu_scan24")
DTU_SIZE = 400  # longest side of DTU's photos in the workspace (1600 x 1200 -> 400 x 300)
DTU_MAPS = 320  # longest side of its MVS maps

_CHILD = """
import json, sys
from dataclasses import replace
from pathlib import Path
try:
    from mvgnerf.compare import CompareConfig, run_compare
except ImportError:  # an older src/, before the commands had their own modules
    from mvgnerf.pipeline import CompareConfig, run_compare
ws, minutes, seed, lam, normals = sys.argv[1:]
cfg = CompareConfig(workspace=Path(ws), methods=("mvg-nerf",), baseline=False, from_renders=(), lpips=False)
cfg = cfg.with_train(max_minutes=float(minutes), clock="process", threads=1, progress=False, seed=int(seed),
                     lambda_geom=float(lam), normal_points=normals)
raise SystemExit(run_compare(cfg))
"""


def scene_workspace(scene: str, root: Path, data: Path) -> Path:
    """One workspace per scene with its MVS priors and confidence, made once."""
    from mvgnerf.confidence import ConfidenceConfig, run_confidence
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.mvs import MvsConfig, run_mvs

    base = root / scene / "scene"
    if not (base / "manifest.json").exists():
        if scene == "dtu_scan24":
            from mvgnerf.sfm import SfmConfig, run_sfm

            run_sfm(SfmConfig(images=data / scene, output=base, poses="known", max_image_size=DTU_SIZE, overwrite=True))
        else:
            from mvgnerf.demo import DemoConfig
            from mvgnerf.scenes.synthetic import generate_scene
            from dataclasses import replace

            generate_scene(replace(DemoConfig(preset=scene).scene_config(), output=base))
    ws = Workspace(base)
    if ws.stage("mvs") is None:
        run_mvs(MvsConfig(workspace=base, **({"max_image_size": DTU_MAPS} if scene == "dtu_scan24" else {})))
    if ws.stage("confidence") is None:
        run_confidence(ConfidenceConfig(workspace=base))
    return base


def score(scene: str, run_ws: Path, data: Path, root: Path) -> dict:
    results = json.loads((run_ws / "compare" / "results.json").read_text())
    m = next(m for m in results["methods"] if m["name"] == "mvg-nerf")
    out = {"psnr": m.get("psnr"), "ssim": m.get("ssim"), "steps": m.get("steps")}
    if scene == "dtu_scan24":
        from bench_photos import dtu_iou, reference_workspace

        calibrated = reference_workspace(data, scene, root)
        out["geometry"] = dtu_iou(data, run_ws, calibrated, mesh_path=run_ws / "compare" / m["mesh"])["iou"]
    else:
        out["geometry"] = m["fscore"]
        out["cd"] = m["chamfer_gt_to_mesh"] + m["chamfer_mesh_to_gt"]
    return out


def run_all(args) -> dict:
    done_path = args.root / "results.json"
    done = json.loads(done_path.read_text()) if done_path.exists() else {}
    bases = {s: scene_workspace(s, args.root, args.data) for s in args.scenes}
    jobs = [(seed, s, c) for seed in args.seeds for s in args.scenes for c in args.configs
            if f"{s}/{c}/{seed}" not in done]
    running: list = []
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def finish(job, proc, t0):
        seed, s, c = job
        dst = args.root / s / f"{c}-s{seed}"
        if proc.wait() != 0:
            print(f"{s}/{c}/{seed} failed: see {dst}.log", flush=True)
            return
        r = score(s, dst, args.data, args.root)
        r["wall_s"] = round(time.perf_counter() - t0, 1)
        done[f"{s}/{c}/{seed}"] = r
        done_path.write_text(json.dumps(done, indent=1))
        print(f"{s}/{c}/{seed}: {r}", flush=True)
        shutil.rmtree(dst / "images", ignore_errors=True)
        shutil.rmtree(dst / "stereo", ignore_errors=True)

    for job in jobs:
        while len(running) >= args.parallel:
            for item in list(running):
                if item[1].poll() is not None:
                    running.remove(item)
                    finish(*item)
            time.sleep(2)
        seed, s, c = job
        dst = args.root / s / f"{c}-s{seed}"
        shutil.rmtree(dst, ignore_errors=True)
        shutil.copytree(bases[s], dst, ignore=shutil.ignore_patterns("nerf", "compare"))
        lam, normals = CONFIGS[c]
        cmd = [sys.executable, "-c", _CHILD, str(dst), str(args.minutes), str(seed), str(lam), normals]
        log = open(f"{dst}.log", "w")
        running.append((job, subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT), time.perf_counter()))
    for item in running:
        finish(*item)
    return done


def paired(done: dict, scene: str, config: str, key: str, seeds) -> list[float]:
    out = []
    for seed in seeds:
        a, b = done.get(f"{scene}/{config}/{seed}"), done.get(f"{scene}/{REFERENCE}/{seed}")
        if a and b and a.get(key) is not None and b.get(key) is not None:
            out.append(a[key] - b[key])
    return out


def mean_sd(xs: list[float]) -> tuple[float, float]:
    return statistics.fmean(xs), (statistics.stdev(xs) if len(xs) > 1 else float("nan"))


def decide(done: dict, scenes, seeds) -> tuple[str, dict]:
    """The rule of the module doc: which configuration the defaults should be."""
    verdicts = {}
    for c in CONFIGS:
        if c == REFERENCE or not any(k.split("/")[1] == c for k in done):
            continue
        wins = losses = 0
        gain = []
        for s in scenes:
            for key in ("geometry", "psnr"):
                d = paired(done, s, c, key, seeds)
                if len(d) < 2:
                    continue
                m, sd = mean_sd(d)
                if key == "geometry":
                    gain.append(m)
                    wins += m > sd
                losses += -m > sd
        verdicts[c] = {"wins": wins, "losses": losses, "gain": statistics.fmean(gain) if gain else float("nan"),
                       "qualifies": wins >= 2 and losses == 0}
    good = [c for c, v in verdicts.items() if v["qualifies"]]
    return (max(good, key=lambda c: verdicts[c]["gain"]) if good else REFERENCE), verdicts


def report(args, done: dict) -> None:
    summary = []
    for s in args.scenes:
        for c, (lam, normals) in CONFIGS.items():
            if c not in args.configs:
                continue
            rs = [done[k] for k in (f"{s}/{c}/{seed}" for seed in args.seeds) if k in done]
            if not rs:
                continue
            geo = [r["geometry"] for r in rs]
            psnr = [r["psnr"] for r in rs]
            g_m, g_sd = mean_sd(geo)
            p_m, p_sd = mean_sd(psnr)
            dg = paired(done, s, c, "geometry", args.seeds)
            dp = paired(done, s, c, "psnr", args.seeds)
            diff = "-" if c == REFERENCE or len(dg) < 2 else f"{mean_sd(dg)[0]:+.3f} ± {mean_sd(dg)[1]:.3f}"
            pdiff = "-" if c == REFERENCE or len(dp) < 2 else f"{mean_sd(dp)[0]:+.2f} ± {mean_sd(dp)[1]:.2f}"
            cds = [r["cd"] for r in rs if r.get("cd") is not None]
            summary.append([s, c, lam, normals, f"{g_m:.3f} ± {g_sd:.3f}", f"{min(geo):.3f}", diff,
                            " / ".join(f"{g:.3f}" for g in geo), f"{statistics.fmean(cds):.2e}" if cds else "-",
                            f"{p_m:.2f} ± {p_sd:.2f}", f"{min(psnr):.2f}", pdiff, " / ".join(f"{x:.2f}" for x in psnr),
                            round(statistics.fmean(r["steps"] for r in rs))])
    choice, verdicts = decide(done, args.scenes, args.seeds)
    verdict_rows = [[c, v["wins"], v["losses"], f"{v['gain']:+.4f}", "yes" if v["qualifies"] else "no"]
                    for c, v in verdicts.items()]
    body = (
        table(["scene", "config", "λ_geom", "normals", "geometry mean ± sd", "worst", "Δ vs paper (paired)",
               "per seed", "CD (mean)", "PSNR mean ± sd", "worst", "Δ PSNR vs paper", "per seed", "steps"], summary)
        + "\n\nGeometry: F-score at 1 % of the box (object, truck) or silhouette IoU on DTU's held-out masks "
        "(dtu_scan24). Δ: the mean ± sd over seeds of the paired difference to the paper's configuration "
        "(same seed, same priors). Worst: the lowest of the seeds; per seed: seeds in order; CD: the paper's sum, "
        "mean over seeds; steps: mean over seeds.\n\n"
        + table(["config", "scenes won beyond the spread (geometry)", "losses beyond the spread (geometry or PSNR)",
                 "mean geometry gain", "qualifies"], verdict_rows)
        + f"\n\n**Decision by the rule of `bench_defaults.py` (fixed before the runs): {choice}** "
        f"(λ_geom {CONFIGS[choice][0]}, normals: {CONFIGS[choice][1]}).\n\n"
        f"`mvgnerf compare --methods mvg-nerf` at its defaults ({args.minutes:g} min of process time per NeRF, "
        "1 torch thread, two runs at once on 2 cores), `--train.lambda-geom` and `--train.normal-points` as listed; "
        f"seeds {' '.join(map(str, args.seeds))}. DTU scan 24: `--poses known`, photos at {DTU_SIZE} px, MVS maps at "
        f"{DTU_MAPS} px." + (f" The runs: `python benchmarks/bench_defaults.py --minutes {args.minutes:g} --seeds "
                             f"{' '.join(map(str, args.seeds))} --configs {' '.join(args.configs)}`; recorded here with "
                             "--report-only." if args.report_only else ""))
    record(f"Loss defaults over seeds: λ_geom and the normal samples at {args.minutes:g} min per NeRF", body,
           id=f"loss-defaults-{args.minutes:g}min".replace(".", "-"))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path(os.environ.get("MVGNERF_DATA", "../shared/data")))
    p.add_argument("--root", type=Path, default=Path("/tmp/mvgnerf-bench-defaults"))
    p.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--minutes", type=float, default=2.5, help="process-clock minutes per NeRF (compare's default: 2.5; the demo's: 2)")
    p.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS),
                   help="the configurations to run (the reference, paper, is needed for the paired differences)")
    p.add_argument("--parallel", type=int, default=2, help="runs at once (one torch thread each)")
    p.add_argument("--report-only", action="store_true", help="record the finished runs under --root")
    args = p.parse_args()
    args.root = args.root / f"{args.minutes:g}min"
    args.root.mkdir(parents=True, exist_ok=True)
    done = json.loads((args.root / "results.json").read_text()) if args.report_only else run_all(args)
    report(args, done)


if __name__ == "__main__":
    main()
