"""The GPU check's measurements (run by ``benchmarks/gpu_check.sh``; any torch device).

On the built-in ``object`` scene:

1. **MVS backends side by side**: COLMAP's PatchMatch at its own defaults (``--backend
   colmap --colmap-defaults``, the paper's) and with mvgnerf's settings (``--backend
   colmap``), where pycolmap has CUDA (otherwise the rows say why not), and the builtin PatchMatch on
   ``--device``, each scored against the exact depth and normals (within 1 %, median
   normal error, completeness of the textured objects) with its time per image.
2. **Field throughput** on ``--device``: the fast and the vanilla field training
   ``mvg-nerf`` (rays/s and samples/s over the timed steps, after a warm-up).
3. **A short ``--preset paper`` comparison**: nerf / nerf-depth / mvg-nerf with the
   paper's model and batch for ``--paper-steps`` steps, meshes at tau = 50 on 256^3.

Each part is appended to ``--results`` (default ``benchmarks/RESULTS.md``) as its own
section. ``--quick`` shrinks everything to seconds on a CPU (the suite runs it so, to
test this script everywhere but the CUDA calls).

    python benchmarks/gpu_check.py --device cuda
    python benchmarks/gpu_check.py --device cpu --quick --results /tmp/r.md
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from common import record, table  # noqa: E402


def _sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def make_scene(root: Path, quick: bool) -> Path:
    from mvgnerf.scenes.synthetic import SceneConfig, generate_scene

    size = dict(num_views=8, width=96, height=72, num_gt_points=20_000, num_sparse_points=800) if quick else {}
    return generate_scene(SceneConfig(output=root / "scene", preset="object", overwrite=True, **size)).root


def mvs_backends(scene: Path, root: Path, device: str, quick: bool) -> tuple[list[list], Path | None]:
    """One row per backend; returns the rows and a workspace with builtin priors + confidence."""
    import pycolmap

    from mvgnerf.confidence import ConfidenceConfig, run_confidence
    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.mvs import MvsConfig, run_mvs
    from mvgnerf.mvs.metrics import depth_metrics, load_ground_truth, summarize

    quick_opts = dict(max_src=4, num_iterations=1, num_scales=1, geom_iterations=1, window_radius=4) if quick else {}
    rows, builtin_ws = [], None
    # COLMAP at its own defaults (the paper's, `compare --preset paper`), COLMAP with our
    # settings mapped onto it, and the builtin PatchMatch
    runs = [("colmap-defaults", "cuda (COLMAP)"), ("colmap", "cuda (COLMAP)"), ("builtin", device)]
    for name, where in runs:
        backend = name.split("-")[0]
        if backend == "colmap" and not getattr(pycolmap, "has_cuda", False):
            rows.append([name, where, "skipped: this pycolmap has no CUDA", "-", "-", "-", "-", "-"])
            continue
        dst = root / f"mvs-{name}"
        shutil.rmtree(dst, ignore_errors=True)
        shutil.copytree(scene, dst, ignore=shutil.ignore_patterns("stereo"))
        opts = {"backend": backend, **({"device": device, **quick_opts} if backend == "builtin" else {}),
                **({"colmap_defaults": True} if name == "colmap-defaults" else {})}
        _sync(device)
        t0 = time.perf_counter()
        run_mvs(MvsConfig.from_flat(dst, **opts))
        _sync(device)
        seconds = time.perf_counter() - t0
        ws = Workspace(dst)
        entry = ws.stage("mvs")
        names = sorted(ws.split().train)
        kind = entry.get("kind", "geometric")
        per = [depth_metrics(read_array(ws.depth_map_path(n, kind)), read_array(ws.normal_map_path(n, kind)),
                             *load_ground_truth(ws, n)) for n in names]
        s = summarize(per)
        rows.append([name, where, kind, len(names), round(seconds / len(names), 2), round(s["within_1pct"], 3),
                     round(s["median_normal_deg"], 2), round(s["completeness_textured"], 3)])
        if backend == "builtin":
            run_confidence(ConfidenceConfig(workspace=dst, device=device))
            builtin_ws = dst
    return rows, builtin_ws


def throughput(ws: Path, device: str, quick: bool) -> list[list]:
    """Rays/s and samples/s of both fields over the steps after a warm-up."""
    from mvgnerf.nerf import TrainConfig, run_train

    warm, timed = (2, 3) if quick else (100, 300)
    rows = []
    for field in ("fast", "vanilla"):
        kw = {"batch_rays": 64 if quick else 1024} if field == "vanilla" else {}
        cfg = TrainConfig(workspace=ws, method="mvg-nerf", field=field, run_name=f"throughput-{field}",
                          steps=warm + timed, eval_every=0, eval_views=0, checkpoint_every=0, log_every=1,
                          overwrite=True, progress=False, device=device, **kw)
        run_train(cfg)
        log = [json.loads(line) for line in (ws / "nerf" / cfg.run_name / "log.jsonl").read_text().splitlines()]
        steps = {e["step"]: e for e in log if "rays" in e}
        t = steps[warm + timed]["time"] - steps[warm]["time"]
        rays = sum(steps[k]["rays"] for k in range(warm + 1, warm + timed + 1))
        samples = sum(steps[k]["samples"] for k in range(warm + 1, warm + timed + 1))
        rows.append([field, device, timed, round(rays / t), round(samples / t), round(1000 * t / timed, 1),
                     round(samples / rays, 1)])
    return rows


# --quick: the fast field instead of the vanilla one (whose renders with normals take
# minutes on a CPU; the throughput part and the device tests cover it)
QUICK_PAPER = {"mesh_resolution": 48, "figure_views": 1}
QUICK_PAPER_TRAIN = {"batch_rays": 64, "field": "fast"}


def paper_compare(ws: Path, device: str, steps: int, quick: bool) -> str:
    from mvgnerf.compare import CompareConfig, run_compare

    # train: merged into the preset's training options (`--train.steps ...` on the command line)
    cfg = CompareConfig.from_preset("paper", workspace=ws, device=device, lpips=False, overwrite=True,
                                    train={"steps": steps, "progress": False, **(QUICK_PAPER_TRAIN if quick else {})},
                                    **(QUICK_PAPER if quick else {}))
    t0 = time.perf_counter()
    run_compare(cfg)
    md = (ws / "compare" / "table.md").read_text()
    return md + f"\nWall time of the comparison: {time.perf_counter() - t0:.0f} s ({steps} steps per NeRF)."


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda", help="torch device (cuda, cuda:1, cpu)")
    p.add_argument("--quick", action="store_true", help="tiny sizes: seconds on a CPU (tests this script)")
    p.add_argument("--root", type=Path, default=Path("/tmp/mvgnerf-gpu-check"))
    p.add_argument("--results", type=Path, default=None, help="file whose sections are written or replaced (default RESULTS.md)")
    p.add_argument("--paper-steps", type=int, default=None, help="steps per NeRF of the --preset paper comparison")
    args = p.parse_args()
    if args.results is not None:  # sections it replaces there are logged beside it, not in the repository
        common.RESULTS, common.LOG_DIR = args.results, args.results.parent / "log"
    import torch

    gpu = torch.cuda.get_device_name(args.device) if args.device.startswith("cuda") else "no GPU"
    where = f"device {args.device} ({gpu})" + (", --quick sizes" if args.quick else "")
    args.root.mkdir(parents=True, exist_ok=True)
    scene = make_scene(args.root, args.quick)

    rows, ws = mvs_backends(scene, args.root, args.device, args.quick)
    record("GPU check: MVS backends", f"On {where}; the built-in object scene, against its exact depth and normals.\n\n"
           + table(["backend", "device", "maps", "images", "s/image", "within 1 %", "median normal (deg)",
                    "completeness (textured)"], rows))
    if ws is None:
        raise SystemExit("the builtin MVS did not run: nothing to train on")
    rows = throughput(ws, args.device, args.quick)
    record("GPU check: field throughput", f"On {where}; mvg-nerf on the object scene with its builtin MVS priors.\n\n"
           + table(["field", "device", "timed steps", "rays/s", "samples/s", "ms/step", "samples/ray"], rows))
    steps = args.paper_steps or (3 if args.quick else 1000)
    record("GPU check: --preset paper comparison", f"On {where}.\n\n" + paper_compare(ws, args.device, steps, args.quick))


if __name__ == "__main__":
    main()
