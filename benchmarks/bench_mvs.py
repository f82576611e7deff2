"""Benchmark of the MVS stage on the built-in scene: accuracy, speed and memory.

    .venv/bin/python benchmarks/bench_mvs.py                 # 320x240 scene, 4/6/8 sources, 800x600 memory
    .venv/bin/python benchmarks/bench_mvs.py --quick         # 8 views, no 800x600 run (a smoke test)

Accuracy (see :mod:`mvgnerf.mvs.metrics`) is over every training image of the 30-view
``object`` scene at 320x240: textured pixels (objects not tagged textureless/shiny, the
background excluded) with an estimate; completeness over the foreground mask. Speed is
the wall time of ``mvgnerf mvs`` per image (photometric + geometric pass) and its CPU
time, with the machine load before and after (the machine may be shared). Memory is
the peak resident set (``ru_maxrss``) of a fresh process that runs both passes for one
800x600 reference image. Each measurement runs in its own subprocess. Results are
printed as tables and appended to ``benchmarks/RESULTS.md`` (via ``benchmarks/common.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

TARGETS = {
    "within_1pct": ">= 0.90",
    "median_normal_deg": "< 10",
    "completeness": ">= 0.70",
    "s_per_image_4src": "<= 15",
    "peak_rss_800x600": "< 4 GiB",
}


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def scene(out: Path, width: int, height: int, views: int) -> Path:
    if not (out / "manifest.json").exists():
        from mvgnerf.scenes.synthetic import SceneConfig, generate_scene

        generate_scene(SceneConfig(output=out, width=width, height=height, num_views=views))
    return out


def worker(args: list[str]) -> dict:
    out = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- workers (subprocesses)


def run_worker(src: str, dst: str, options: str) -> dict:
    """``mvgnerf mvs`` on a fresh copy of ``src``, then accuracy and fusion against the GT."""
    import numpy as np
    import trimesh

    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.ply import read_point_ply
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.mvs import MvsConfig, fuse, run_mvs
    from mvgnerf.mvs.inputs import depth_path, normal_path
    from mvgnerf.mvs.metrics import depth_metrics, load_ground_truth, summarize

    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("stereo"))
    opts = json.loads(options)
    load_before = load()
    t0, c0 = time.perf_counter(), time.process_time()
    run_mvs(MvsConfig(workspace=Path(dst), **opts))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ws = Workspace(dst)
    entry = ws.stage("mvs")
    names = sorted(entry["per_image"])
    result = {"options": opts, "images": len(names), "load_before": load_before, "load_after": load(),
              "s_per_image": wall / len(names), "cpu_s_per_image": cpu / len(names),
              "per_pass_s": {k: v / len(names) for k, v in entry["timings"].items()},
              "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
              "cost_implementation": entry["cost_implementation"]}
    for kind in ("photometric", "geometric") if opts.get("geometric", True) else ("photometric",):
        per = [depth_metrics(read_array(depth_path(ws, n, kind)), read_array(normal_path(ws, n, kind)),
                             *load_ground_truth(ws, n)) for n in names]
        result[kind] = summarize(per)
    t0 = time.perf_counter()
    ply = fuse(ws)
    pts = read_point_ply(ply)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], 1)
    mesh = trimesh.load(ws.gt_dir / "mesh.ply", force="mesh")
    _, dist, _ = trimesh.proximity.closest_point(mesh, xyz)
    result["fusion"] = {"points": len(xyz), "median_dist": float(np.median(dist)),
                        "within_0.01": float(np.mean(dist < 0.01)), "within_0.05": float(np.mean(dist < 0.05)),
                        "seconds": time.perf_counter() - t0}
    return result


def memory_worker(src: str, num_src: int) -> dict:
    """Both passes for one reference image of ``src``; peak RSS of this process."""
    import torch

    from mvgnerf.mvs.inputs import load_viewset
    from mvgnerf.mvs.patchmatch import PatchMatchOptions, patch_match
    from mvgnerf.mvs.pipeline import depth_ranges, open_workspace
    from mvgnerf.mvs.views import select_sources

    ws, views, points, train = open_workspace(Path(src))
    # min_score_fraction 0: as many sources as asked even on this 12-view ring (30 degrees apart)
    choice = select_sources(views, points, train, num_src, min_score_fraction=0.0)
    name = sorted(choice)[0]
    by = {v.name: v for v in views}
    rng = depth_ranges(views, points, ws, [name], None, None)[name][:2]
    srcs = [by[s] for s in choice[name].sources]
    opts = PatchMatchOptions()
    t0 = time.perf_counter()
    vs = load_viewset(ws, by[name], srcs, rng, torch.device("cpu"))
    photo = patch_match(vs, opts, torch.Generator().manual_seed(0))
    t1 = time.perf_counter()
    # the geometric pass with the reference's own map standing in for the sources' (same sizes)
    vs.src_depth = photo.raw_depth[None].expand(len(srcs), *photo.raw_depth.shape).contiguous()
    patch_match(vs, opts, torch.Generator().manual_seed(0), init=(photo.raw_depth, photo.raw_normal), geometric=True)
    t2 = time.perf_counter()
    return {"num_src": len(srcs), "size": f"{by[name].camera.width}x{by[name].camera.height}",
            "photometric_s": t1 - t0, "geometric_s": t2 - t1, "load": load(),
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def dtu_worker(data: str, dst: str, max_image_size: int, options: str) -> dict:
    """Real photos: DTU scan 24 with its calibrated poses (``mvgnerf sfm --poses known``, which
    triangulates sparse points), then ``mvgnerf mvs``. DTU's laser scan is not in the data,
    so the check is the share of the object (its masks) that gets a depth, and fusion."""
    import numpy as np
    from PIL import Image

    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.ply import read_point_ply
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.mvs import MvsConfig, fuse, run_mvs
    from mvgnerf.mvs.inputs import depth_path
    from mvgnerf.sfm import SfmConfig, run_sfm

    root = Path(dst)
    if not (root / "manifest.json").exists():
        run_sfm(SfmConfig(images=Path(data), output=root, poses="known", max_image_size=max_image_size,
                          overwrite=True))
    shutil.rmtree(root / "stereo", ignore_errors=True)
    opts = json.loads(options)
    load_before = load()
    t0, c0 = time.perf_counter(), time.process_time()
    run_mvs(MvsConfig(workspace=root, **opts))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ws = Workspace(root)
    names = sorted(ws.stage("mvs")["per_image"])
    inside, outside = [], []
    for n in names:
        d = read_array(depth_path(ws, n, "geometric"))
        with Image.open(Path(data) / "mask" / f"{int(Path(n).stem):03d}.png") as im:  # 000010.png -> 010.png
            mask = np.asarray(im.convert("L").resize((d.shape[1], d.shape[0]), Image.NEAREST)) > 127
        inside.append((d[mask] > 0).mean())
        outside.append((d[~mask] > 0).mean())
    ply = fuse(ws)
    n_fused = len(read_point_ply(ply)["x"])
    size = ws.views()[0].camera
    return {"images": len(names), "size": f"{size.width}x{size.height}", "s_per_image": wall / len(names),
            "cpu_s_per_image": cpu / len(names), "load_before": load_before, "load_after": load(),
            "object_with_depth": float(np.mean(inside)), "outside_mask_with_depth": float(np.mean(outside)),
            "fused_points": n_fused, "options": opts}


def kernel_worker() -> dict:
    """One cost evaluation of half a 320x240 image (4 sources, 36 samples): C++ kernel vs torch."""
    import numpy as np
    import torch

    from mvgnerf.mvs.cost import pad_sources, plane_costs_torch, reference_window
    from mvgnerf.mvs.geometry import homography_terms
    from mvgnerf.mvs.kernel import load_kernel, plane_costs_cpp

    g = torch.Generator().manual_seed(0)
    H, W, V = 240, 320, 4
    K = torch.tensor([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    T = []
    for a in np.linspace(-0.2, 0.2, V):
        T.append([[np.cos(a), 0, np.sin(a), -a], [0, 1, 0, 0], [-np.sin(a), 0, np.cos(a), 0]])
    A, b = homography_terms(K, K.expand(V, 3, 3), torch.tensor(T, dtype=torch.float32))
    src, sizes = pad_sources([torch.rand(H, W, generator=g) for _ in range(V)])
    win = reference_window(torch.rand(H, W, generator=g), 5, 2, 5.0, 0.2)
    pix = torch.arange(0, H * W, 2)
    depth = 2 + 2 * torch.rand(len(pix), generator=g)
    n = torch.nn.functional.normalize(torch.randn(len(pix), 3, generator=g) * 0.2 + torch.tensor([0, 0, -1.0]), dim=-1)
    out = {"load": load(), "threads": torch.get_num_threads()}
    kernel = load_kernel()
    for name in ("torch", "cpp"):
        if name == "cpp" and kernel is None:
            continue
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            if name == "torch":
                plane_costs_torch(src, sizes, A, b, torch.linalg.inv(K), win, pix, depth, n, 1e-5)
            else:
                plane_costs_cpp(kernel, src, sizes, A, b, torch.linalg.inv(K), win, pix, depth, n, 1e-5)
            times.append(time.perf_counter() - t0)
        out[f"{name}_s"] = min(times)
    return out


# --------------------------------------------------------------------------- report


def fmt(x, nd=3):
    return f"{x:.{nd}f}" if isinstance(x, float) else str(x)


def _accuracy_lines(runs: list[dict]) -> list[str]:
    lines = ["| sources | maps | within 1 % | within 5 % | median normal (deg) | completeness (fg) | "
             "completeness (textured) | background with depth | s / image (wall) | CPU s / image | load before / after |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        for kind in ("photometric", "geometric"):
            if kind not in r:
                continue
            m = r[kind]
            timing = (f"{r['s_per_image']:.1f} | {r['cpu_s_per_image']:.1f} | {r['load_before']} / {r['load_after']}"
                      if kind == "geometric" or "geometric" not in r else "| |")
            lines.append(f"| {r['options']['max_src']} | {kind} "
                         f"| {m['within_1pct']:.3f} | {m['within_5pct']:.3f} | {m['median_normal_deg']:.2f} "
                         f"| {m['completeness']:.3f} | {m['completeness_textured']:.3f} | {m['background_valid']:.3f} "
                         f"| {timing} |")
    lines += ["", "Per pass (s / image): " + "; ".join(
        f"{r['options']['max_src']} sources: " + ", ".join(f"{k} {v:.1f}" for k, v in r["per_pass_s"].items())
        for r in runs)]
    lines += ["", "Fusion (pycolmap.stereo_fusion of the geometric maps) against gt/mesh.ply (scene ~2 units across):",
              "", "| sources | fused points | median distance | within 0.01 | within 0.05 |", "|---|---|---|---|---|"]
    for r in runs:
        f = r["fusion"]
        lines.append(f"| {r['options']['max_src']} | {f['points']} | {f['median_dist']:.4f} | {f['within_0.01']:.3f} "
                     f"| {f['within_0.05']:.3f} |")
    return lines


def report(runs: list[dict], memory: list[dict], kernel: dict, dtu: dict | None = None) -> str:
    lines = [f"Cost kernel, half a 320x240 image x 4 sources x 36 samples ({kernel['threads']} threads, load "
             f"{kernel['load']}): torch {fmt(kernel['torch_s'])} s"
             + (f", C++ {fmt(kernel['cpp_s'])} s ({kernel['torch_s'] / kernel['cpp_s']:.1f}x)" if "cpp_s" in kernel
                else ", C++ kernel unavailable"), ""]
    if runs:
        lines += _accuracy_lines(runs)
    if memory:
        lines += ["", "Peak memory, one reference image, photometric + geometric pass, fresh process:", ""]
        lines += ["| size | sources | peak RSS (MiB) | photometric s | geometric s | load |", "|---|---|---|---|---|---|"]
        for m in memory:
            lines.append(f"| {m['size']} | {m['num_src']} | {m['peak_rss_mib']:.0f} | {m['photometric_s']:.1f} "
                         f"| {m['geometric_s']:.1f} | {m['load']} |")
    if dtu is not None:
        lines += ["", "Real photos, DTU scan 24 (calibrated poses; no laser scan in the data, so no depth error):", ""]
        lines += ["| images | size | object pixels with depth | outside the mask with depth | fused points "
                  "| s / image (wall) | CPU s / image | load before / after |", "|---|---|---|---|---|---|---|---|"]
        lines.append(f"| {dtu['images']} | {dtu['size']} | {dtu['object_with_depth']:.3f} "
                     f"| {dtu['outside_mask_with_depth']:.3f} | {dtu['fused_points']} | {dtu['s_per_image']:.1f} "
                     f"| {dtu['cpu_s_per_image']:.1f} | {dtu['load_before']} / {dtu['load_after']} |")
    if runs:
        lines += ["", "Targets: " + ", ".join(f"{k} {v}" for k, v in TARGETS.items()), ""]
    return "\n".join(lines)


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        print(json.dumps(run_worker(*sys.argv[2:5])))
        return
    if len(sys.argv) > 1 and sys.argv[1] == "--memory-worker":
        print(json.dumps(memory_worker(sys.argv[2], int(sys.argv[3]))))
        return
    if len(sys.argv) > 1 and sys.argv[1] == "--dtu-worker":
        print(json.dumps(dtu_worker(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5])))
        return
    if len(sys.argv) > 1 and sys.argv[1] == "--kernel-worker":
        print(json.dumps(kernel_worker()))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "mvgnerf-bench-mvs",
                    help="scenes and MVS copies go here (scenes are reused)")
    ap.add_argument("--max-src", type=int, nargs="+", default=[4, 6, 8])
    ap.add_argument("--options", default="{}", help="extra MvsConfig fields as JSON")
    ap.add_argument("--quick", action="store_true", help="8 views and no 800x600 memory run")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--no-append", action="store_true", help="do not append to benchmarks/RESULTS.md")
    ap.add_argument("--dtu", type=Path, default=None,
                    help="also run real photos: DTU scan 24 (e.g. ../shared/data/dtu_scan24), downscaled")
    ap.add_argument("--dtu-size", type=int, default=400, help="longest image side for --dtu")
    ap.add_argument("--only-dtu", action="store_true", help="run --dtu only")
    args = ap.parse_args()
    sys.path.insert(0, str(REPO / "src"))
    args.workdir.mkdir(parents=True, exist_ok=True)
    views = 8 if args.quick else 30
    ws = scene(args.workdir / f"scene_320x240_{views}", 320, 240, views)
    if args.only_dtu:
        args.max_src, args.no_memory = [], True
    kernel = worker(["--kernel-worker"])
    runs = []
    for k in args.max_src:
        opts = {"max_src": k, **json.loads(args.options)}
        print(f"mvs with {k} sources ...", flush=True)
        runs.append(worker(["--worker", str(ws), str(args.workdir / f"mvs_{k}"), json.dumps(opts)]))
    memory = []
    if not (args.quick or args.no_memory):
        big = scene(args.workdir / "scene_800x600_12", 800, 600, 12)
        for k in (4, 8):
            print(f"800x600 memory with {k} sources ...", flush=True)
            memory.append(worker(["--memory-worker", str(big), str(k)]))
    dtu = None
    if args.dtu is not None:
        print("DTU scan 24 ...", flush=True)
        dtu = worker(["--dtu-worker", str(args.dtu), str(args.workdir / f"dtu_{args.dtu_size}"), str(args.dtu_size),
                      args.options])
    body = (f"{platform.platform()}, {os.cpu_count()} CPUs (os.cpu_count()); the machine is shared, so the "
            "load averages (1, 5, 15 min) are given per measurement.\n\n" + report(runs, memory, kernel, dtu))
    if args.no_append:
        print(body)
    else:
        sys.path.insert(0, str(REPO / "benchmarks"))
        from common import record

        record("MVS stage (builtin PatchMatch)", body)


if __name__ == "__main__":
    main()
