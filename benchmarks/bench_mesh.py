"""Mesh extraction (time, peak memory) and the classical baseline's quality on exact maps.

Part 1 marches an analytic density (a sphere of radius 0.5 in [-1, 1]^3, sigma linear in
the distance) at 256^3 and 512^3, each case in a fresh subprocess so that its peak
memory (VmHWM after resetting it, minus the RSS before) is its own. Part 2 renders the
built-in scene, copies its exact depth/normal maps into stereo/ and runs COLMAP fusion
+ Poisson (``mvgnerf baseline``) with COLMAP's defaults and with ours, then scores the
meshes against gt/points.ply inside the scene box.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table  # noqa: E402


def _rss_mib(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def child_extract(resolution: int, slab_samples: int) -> None:
    """Run one extraction and print its numbers as JSON (in a subprocess)."""
    import numpy as np
    import torch

    from mvgnerf.mesh import extract_mesh

    def density(x: torch.Tensor) -> torch.Tensor:
        return (50.0 + 1000.0 * (0.5 - x.norm(dim=-1))).clamp_min(0.0)

    extract_mesh(density, -np.ones(3), np.ones(3), resolution=16)  # warm up imports and kernels
    try:
        Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
    except OSError:
        pass
    before = _rss_mib("VmRSS")
    t0 = time.perf_counter()
    v, f = extract_mesh(density, -np.ones(3), np.ones(3), resolution=resolution, slab_samples=slab_samples)
    seconds = time.perf_counter() - t0
    peak = _rss_mib("VmHWM")
    err = float(np.abs(np.linalg.norm(v, axis=1) - 0.5).max())
    print(json.dumps({"seconds": seconds, "peak_mib": peak - before, "vertices": len(v), "faces": len(f),
                      "radius_error": err, "threads": torch.get_num_threads()}))


def bench_extraction(resolutions: list[int]) -> str:
    from mvgnerf.mesh.extract import DEFAULT_SLAB_SAMPLES

    rows = []
    cases = [(r, DEFAULT_SLAB_SAMPLES, "slabs (default)") for r in resolutions]
    cases.append((max(resolutions), 10**12, "one slab (whole volume)"))
    for res, slab, label in cases:
        out = subprocess.run([sys.executable, __file__, "--child", str(res), str(slab)], capture_output=True, text=True)
        if out.returncode != 0:
            raise RuntimeError(out.stderr)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append([f"{res}^3", label, round(r["seconds"], 2), round(res**3 / r["seconds"] / 1e6, 2),
                     round(r["peak_mib"]), r["vertices"], r["faces"], f"{r['radius_error']:.2e}"])
    body = table(["grid", "marching", "seconds", "M samples/s", "peak MiB above start", "vertices", "faces",
                  "max |r - 0.5|"], rows)
    grid = 2.0 / (max(resolutions) - 1)
    return body + (
        f"\n\nAnalytic density sigma = 50 + 1000 (0.5 - |x|) on [-1, 1]^3, CPU, chunk 2^18 points; slabs hold "
        f"2^24 samples (64 MiB of float32). Radius errors are in NeRF units (voxel at {max(resolutions)}^3: "
        f"{grid:.2e}). Peak = VmHWM after the extraction minus VmRSS before it (VmHWM reset first)."
    )


def bench_baseline(num_views: int, width: int, height: int) -> str:
    import numpy as np
    import trimesh

    from mvgnerf.data.arrays import read_array, write_array
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.eval.geometry import evaluate_geometry, load_ground_truth, load_mesh
    from mvgnerf.eval.region import BoxRegion
    from mvgnerf.mesh import BaselineConfig, run_baseline
    from mvgnerf.scenes.synthetic import SceneConfig, generate_scene

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        ws = generate_scene(SceneConfig(output=Path(tmp) / "ws", num_views=num_views, width=width, height=height))
        names = [v.name for v in ws.views()]
        for n in names:
            for kind in ("depth_maps", "normal_maps"):
                write_array(ws.stereo_dir / kind / f"{n}.geometric.bin", read_array(ws.gt_dir / kind / f"{n}.bin"))
        (ws.stereo_dir / "patch-match.cfg").write_text("".join(f"{n}\n__auto__, 20\n" for n in names))
        (ws.stereo_dir / "fusion.cfg").write_text("".join(f"{n}\n" for n in names))
        norm = ws.normalization()
        region = BoxRegion(norm.box_min, norm.box_max)
        scan, _ = load_ground_truth(ws.gt_dir / "points.ply")
        gt_mesh = trimesh.load(ws.gt_dir / "mesh.ply", force="mesh", process=False)
        tau = 0.01 * region.size
        settings = [
            ("COLMAP defaults", dict(min_num_pixels=5, poisson_depth=13, poisson_trim=10.0)),
            ("COLMAP fusion default only", dict(min_num_pixels=5)),
            ("COLMAP Poisson defaults only", dict(poisson_depth=13, poisson_trim=10.0)),
            ("COLMAP pixel centres", dict(pixel_centers="colmap")),
            ("mvgnerf defaults", {}),
            ("mvgnerf, trim 0", dict(poisson_trim=0.0)),
        ]
        num_train = len(ws.split().train)
        for label, kw in settings:
            out = Path(tmp) / label.replace(" ", "_").replace(",", "")
            t0 = time.perf_counter()
            try:
                run_baseline(BaselineConfig(ws.root, num_threads=1, output=out, **kw))
            except Exception as exc:  # noqa: BLE001 - an empty mesh is a result here
                rows.append([label, str(kw), round(time.perf_counter() - t0, 1), "-", "-", 0, "-", "-", "-", "-", "-", "-",
                             f"failed: {exc}"])
                continue
            seconds = time.perf_counter() - t0
            entry = Workspace(ws.root).stage("baseline")
            fused = trimesh.load(out / "fused.ply").vertices
            d_fused = trimesh.proximity.closest_point(gt_mesh, fused[:: max(1, len(fused) // 3000)])[1]
            mesh = load_mesh(out / "mesh.ply")
            r = evaluate_geometry(mesh, scan, region, tau=tau)
            rows.append([label, str(kw) if kw else "-", round(seconds, 1), entry["counts"]["fused_points"],
                         f"{np.median(d_fused):.1e}", entry["counts"]["faces"], f"{r['chamfer']:.2e}",
                         f"{r['accuracy']:.4f}", f"{r['completeness']:.4f}", f"{r['precision']:.3f}",
                         f"{r['recall']:.3f}", f"{r['fscore']:.3f}", f"{r['normal_consistency']:.3f}"])
        gt_points = len(scan.points)
    body = table(["setting", "overrides", "seconds", "fused points", "fused median err", "mesh faces", "Chamfer",
                  "accuracy", "completeness", "precision", "recall", "F-score", "normal cons."], rows)
    return body + (
        f"\n\nBuilt-in 'object' scene, {num_views} views of {width}x{height}, exact GT depth/normal maps as "
        f"stereo/*.geometric.bin, the {num_train} training views fused. Metrics against "
        f"gt/points.ply ({gt_points} visible surface samples) inside the scene box; tau = {tau:.3g} (1% of the "
        f"box), outlier cap 5 tau. 'fused median err' = median exact distance of fused points to gt/mesh.ply. "
        f"One thread for fusion and Poisson. 'COLMAP defaults' = min_num_pixels 5, Poisson depth 13, trim 10; "
        f"'COLMAP pixel centres' = our settings without moving the principal point by -0.5 px."
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--child", nargs=2, type=int, help=argparse.SUPPRESS)
    parser.add_argument("--resolutions", nargs="+", type=int, default=[256, 512])
    parser.add_argument("--num-views", type=int, default=24)
    parser.add_argument("--width", type=int, default=240)
    parser.add_argument("--height", type=int, default=180)
    parser.add_argument("--skip-extraction", action="store_true")
    parser.add_argument("--skip-baseline", action="store_true")
    args = parser.parse_args()
    if args.child:
        child_extract(*args.child)
        return
    if not args.skip_extraction:
        record("Mesh extraction (marching cubes in slabs)", bench_extraction(args.resolutions), id="mesh-extraction")
    if not args.skip_baseline:
        record("Classical baseline on exact maps (COLMAP fusion + Poisson)",
               bench_baseline(args.num_views, args.width, args.height), id="mesh-baseline-exact-maps")


if __name__ == "__main__":
    main()
