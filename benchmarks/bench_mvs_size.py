"""The MVS size budget: completeness and accuracy against time at several ``--max-image-size``.

    .venv/bin/python benchmarks/bench_mvs_size.py --data ../shared/data            # DTU scan 24 and temple_ring
    .venv/bin/python benchmarks/bench_mvs_size.py --data ../shared/data --views 4 --sets temple_ring

Each set is imported with its calibrated cameras (``mvgnerf sfm --poses known``, full
size), then ``--views`` neighbouring training images (every one a reference, the
others its sources) get ``mvgnerf mvs`` at each size, one fresh process per size, the
sizes interleaved so that load drifts hit all of them. Per size:

* time: wall and CPU seconds per image (both passes), from the stage's own record;
* against the full-size maps (the largest size): *kept*, the share of the pixels with a
  full-size depth that also get one here, and *agree 1 %*, the share of those whose
  depths differ by under 1 % (full-size maps sampled at this size's pixel centres);
* against independent truth: DTU, the share of the object mask with a depth and the
  share of fused points inside the masks of every view that sees them (the calibrated
  masks of all 49 views); temple_ring, the share of fused points inside the data set's
  tight bounding box.

The photos stay in the work folder (their licences forbid copying them into the repo).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table  # noqa: E402

SIZES = {"dtu_scan24": [800, 640, 480, 320], "temple_ring": [640, 480, 320, 240]}
TEMPLE_BOX = ((-0.023121, -0.038009, -0.091940), (0.078626, 0.121636, -0.017395))  # temple_ring/README.txt


def base_workspace(data: Path, name: str, work: Path) -> Path:
    from mvgnerf.sfm import SfmConfig, run_sfm

    root = work / name / "base"
    if not (root / "manifest.json").exists():
        run_sfm(SfmConfig(images=data / name, output=root, poses="known", max_image_size=0, overwrite=True))
    return root


def subset_workspace(base: Path, dst: Path, views: int) -> list[str]:
    """A workspace on ``base``'s images and model whose training split is ``views`` neighbouring images."""
    from mvgnerf.data.workspace import Workspace

    train = sorted(Workspace(base).split().train)
    mid = len(train) // 2 - views // 2
    names = train[mid: mid + views]
    shutil.rmtree(dst, ignore_errors=True)
    dst.mkdir(parents=True)
    for sub in ("images", "sparse"):
        os.symlink((base / sub).resolve(), dst / sub)
    manifest = json.loads((base / "manifest.json").read_text())
    manifest["split"]["train"] = names
    manifest["split"]["test"] = [n for n in manifest["split"]["test"] + train if n not in names]
    manifest["stages"] = {k: v for k, v in manifest["stages"].items() if k == "sfm"}
    (dst / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return names


def mvs_worker(root: str, size: str) -> dict:
    """``mvgnerf mvs`` at one size in this (fresh) process; its own per-image timings."""
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.mvs import MvsConfig, run_mvs

    run_mvs(MvsConfig(workspace=Path(root), max_image_size=int(size), fuse=True))
    entry = Workspace(root).stage("mvs")
    per = entry["per_image"].values()
    passes = ("photometric", "geometric")
    return {"wall_s": sum(p[k]["seconds"] for p in per for k in passes) / len(per),
            "cpu_s": sum(p[k]["cpu_seconds"] for p in per for k in passes) / len(per),
            "map_size": entry["image_size"]["map_sizes"][0], "load": os.getloadavg()[0]}


def scores(set_name: str, data: Path, root: Path, ref_root: Path, names: list[str]) -> dict:
    import numpy as np

    from bench_mvs import dtu_mask, mask_agreement
    from mvgnerf.data.arrays import read_array, resample_nearest
    from mvgnerf.data.ply import read_point_ply
    from mvgnerf.data.workspace import Workspace

    ws, ref = Workspace(root), Workspace(ref_root)
    kept = agree = ref_px = both = mask_px = mask_depth = 0
    for n in names:
        d = read_array(ws.depth_map_path(n, "geometric"))
        r = resample_nearest(read_array(ref.depth_map_path(n, "geometric")), *d.shape)
        has, rhas = d > 0, r > 0
        ref_px, kept = ref_px + int(rhas.sum()), kept + int((has & rhas).sum())
        sel = has & rhas
        both, agree = both + int(sel.sum()), agree + int((np.abs(d[sel] / r[sel] - 1) < 0.01).sum())
        if set_name == "dtu_scan24":
            m = dtu_mask(str(data / set_name), n, d.shape)
            mask_px, mask_depth = mask_px + int(m.sum()), mask_depth + int((m & has).sum())
    pts = read_point_ply(ws.stereo_dir / "fused.ply")
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], 1)
    out = {"kept": kept / max(ref_px, 1), "agree_1pct": agree / max(both, 1), "fused_points": len(xyz)}
    if set_name == "dtu_scan24":
        views = ws.views()
        masks = {v.name: dtu_mask(str(data / set_name), v.name) for v in views}
        out["object_with_depth"] = mask_depth / max(mask_px, 1)
        out["fused_in_all_masks"] = mask_agreement(xyz, views, masks)["in_all_masks"]
    else:
        lo, hi = np.array(TEMPLE_BOX[0]), np.array(TEMPLE_BOX[1])
        out["fused_in_box"] = float(np.mean(np.all((xyz >= lo) & (xyz <= hi), axis=1))) if len(xyz) else float("nan")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    ap.add_argument("--work", type=Path, default=Path("/tmp/mvgnerf-bench-mvs-size"))
    ap.add_argument("--sets", nargs="+", default=list(SIZES), choices=list(SIZES))
    ap.add_argument("--views", type=int, default=6, help="neighbouring training images per set")
    args = ap.parse_args()
    sections = []
    for set_name in args.sets:
        base = base_workspace(args.data, set_name, args.work)
        sizes = SIZES[set_name]
        roots = {s: args.work / set_name / f"size{s}" for s in sizes}
        names = [subset_workspace(base, roots[s], args.views) for s in sizes][0]
        timing = {}
        for s in sizes:
            t0 = time.perf_counter()
            out = subprocess.run([sys.executable, __file__, "--worker", str(roots[s]), str(s)], capture_output=True,
                                 text=True)
            if out.returncode != 0:
                raise SystemExit(out.stderr[-3000:])
            timing[s] = json.loads(out.stdout.strip().splitlines()[-1])
            print(f"{set_name} {s}: {timing[s]} ({time.perf_counter() - t0:.0f} s)", flush=True)
        rows = []
        for s in sizes:
            sc = scores(set_name, args.data, roots[s], roots[sizes[0]], names)
            t = timing[s]
            truth = ([sc["object_with_depth"], sc["fused_in_all_masks"]] if set_name == "dtu_scan24"
                     else [sc["fused_in_box"]])
            rows.append([s, "x".join(map(str, t["map_size"])), t["wall_s"], t["cpu_s"],
                         t["wall_s"] / timing[sizes[0]]["wall_s"], sc["kept"], sc["agree_1pct"], *truth,
                         sc["fused_points"]])
        truth_cols = (["object mask with depth", "fused points in all masks"] if set_name == "dtu_scan24"
                      else ["fused points in the tight box"])
        sections.append(f"### {set_name}: {len(names)} neighbouring views ({names[0]} to {names[-1]}), calibrated "
                        "cameras\n\n" + table(["max size", "maps", "s/image", "CPU s/image", "time vs full",
                                                "kept (vs full)", "agree 1 % (vs full)", *truth_cols,
                                                "fused points"], rows))
    record("MVS size budget: --max-image-size against time on real photos", "\n\n".join(sections),
           id="mvs-size-budget")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        print(json.dumps(mvs_worker(*sys.argv[2:4])))
    else:
        main()
