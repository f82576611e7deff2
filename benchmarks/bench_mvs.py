"""Benchmark of the MVS stage on the built-in scene: accuracy, speed and memory.

    .venv/bin/python benchmarks/bench_mvs.py                 # 320x240 scene, 4/6/8 sources, 800x600 memory
    .venv/bin/python benchmarks/bench_mvs.py --quick         # 8 views, no 800x600 run (a smoke test)
    .venv/bin/python benchmarks/bench_mvs.py --only-dtu --dtu ../shared/data/dtu_scan24   # real photos
    .venv/bin/python benchmarks/bench_mvs.py --settings default='{}' geom1='{"geom_iterations": 1}' \\
        --presets object truck           # settings side by side on both presets (6 sources unless set)
    .venv/bin/python benchmarks/bench_mvs.py --settings before@/tmp/old/src='{}' after='{}'   # code versions

Accuracy (see :mod:`mvgnerf.mvs.metrics`) is over every training image of the 30-view
``object`` scene at 320x240: textured pixels (objects not tagged textureless/shiny, the
background excluded) with an estimate; completeness over the foreground mask. Speed is
the wall time of ``mvgnerf mvs`` per image (photometric + geometric pass) and its CPU
time, with the machine load before and after (the machine may be shared). Memory is
the peak resident set (``ru_maxrss``) of a fresh process that runs both passes for one
800x600 reference image. Each measurement runs in its own subprocess. Results are
printed as tables and appended to ``benchmarks/RESULTS.md`` (via ``benchmarks/common.py``).

``--dtu`` adds real photos, DTU scan 24 from ``../shared/data`` with its calibrated
cameras, checked against its foreground masks (see :func:`dtu_worker`). The confidence
previews it writes stay in the work folder: they are derived from DTU's photos.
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


def scene(out: Path, width: int, height: int, views: int, preset: str = "object") -> Path:
    if not (out / "manifest.json").exists():
        from mvgnerf.scenes.synthetic import SceneConfig, generate_scene

        generate_scene(SceneConfig(output=out, preset=preset, width=width, height=height, num_views=views))
    return out


def worker(args: list[str], src: str | None = None) -> dict:
    """``args`` in a fresh process; ``src``: import mvgnerf from that source tree (a code version)."""
    env = {**os.environ, "PYTHONPATH": src} if src else None
    out = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, env=env)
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
    from mvgnerf.mvs.metrics import depth_metrics, load_ground_truth, summarize

    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("stereo"))
    opts = json.loads(options)
    load_before = load()
    t0, c0 = time.perf_counter(), time.process_time()
    run_mvs(MvsConfig.from_flat(Path(dst), **opts))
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
        per = [depth_metrics(read_array(ws.depth_map_path(n, kind)), read_array(ws.normal_map_path(n, kind)),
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


def dtu_mask(data: str, name: str, shape: tuple[int, int] | None = None):
    """DTU's foreground mask of image ``name`` (000010.png -> mask/010.png) as bool; ``shape``
    (H, W) box-averages it down first (each 400x300 pixel is a 2x2 block of the 800x600 mask)."""
    import numpy as np
    from PIL import Image

    with Image.open(Path(data) / "mask" / f"{int(Path(name).stem):03d}.png") as im:
        im = im.convert("L")
        if shape is not None and im.size != (shape[1], shape[0]):
            im = im.resize((shape[1], shape[0]), Image.BOX)
        return np.asarray(im) > 127


def mask_agreement(xyz, views, masks) -> dict:
    """For each point, the views whose image it projects into, and how many of those have
    it inside their mask. Each view is projected at its mask's size (``K`` scaled,
    corner-origin pixels: the pixel holding ``(u, v)`` is ``(floor v, floor u)``)."""
    import numpy as np
    import torch

    from mvgnerf.data.camera import project_points

    seen = np.zeros(len(xyz), np.int64)
    inside = np.zeros(len(xyz), np.int64)
    pts = torch.from_numpy(np.asarray(xyz, np.float64))
    for v in views:
        m = masks[v.name]
        H, W = m.shape
        K = np.diag([W / v.camera.width, H / v.camera.height, 1.0]) @ v.camera.K
        uv, z = project_points(pts, torch.from_numpy(K), torch.from_numpy(v.cam_from_world))
        uv, z = uv.numpy(), z.numpy()
        ok = (z > 0) & np.all(np.isfinite(uv), axis=1)
        col = np.floor(np.where(ok, uv[:, 0], -1)).astype(np.int64)
        row = np.floor(np.where(ok, uv[:, 1], -1)).astype(np.int64)
        ok &= (col >= 0) & (col < W) & (row >= 0) & (row < H)
        seen += ok
        inside[ok] += m[row[ok], col[ok]]
    vis = seen > 0
    return {"points_seen": int(vis.sum()), "mean_fraction_in_masks": float(np.mean(inside[vis] / seen[vis])),
            "in_all_masks": float(np.mean(inside[vis] == seen[vis])), "mean_views": float(seen[vis].mean())}


def dtu_worker(data: str, dst: str, max_image_size: int, options: str, reuse: str = "0") -> dict:
    """Real photos: DTU scan 24 with its calibrated poses (``mvgnerf sfm --poses known``, which
    triangulates sparse points), then ``mvgnerf mvs``, fusion and ``mvgnerf confidence
    --previews``. DTU's laser scan is not in the data, so the checks are against its
    foreground masks: the share of the object that gets a depth, the share of the
    background that does, and whether fused points fall inside the masks of the views
    that see them (all views, and the held-out test views alone)."""
    import numpy as np

    from mvgnerf.confidence import ConfidenceConfig, compute_confidence, read_confidence
    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.ply import read_point_ply
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.mvs import MvsConfig, fuse, run_mvs
    from mvgnerf.sfm import SfmConfig, run_sfm

    root = Path(dst)
    if not (root / "manifest.json").exists():
        run_sfm(SfmConfig(images=Path(data), output=root, poses="known", max_image_size=max_image_size,
                          overwrite=True))
    opts = json.loads(options)
    ws = Workspace(root)
    train = ws.split().train
    entry = ws.stage("mvs")

    def settings(config: dict) -> dict:  # what changes the maps
        return {k: v for k, v in config.items() if k not in ("workspace", "overwrite", "previews", "fuse")}

    reused = (reuse == "1" and entry is not None
              and settings(entry["config"]) == settings(MvsConfig.from_flat(root, **opts).to_dict())
              and all(ws.depth_map_path(n, "geometric").exists() for n in train))
    if reused:  # timings are those of the run that wrote the maps
        per = entry["per_image"]
        wall = entry["seconds"]
        cpu = sum(p[k]["cpu_seconds"] for p in per.values() for k in ("photometric", "geometric") if k in p)
        load_before = load_after = f"maps reused from the run of {entry['finished'][:16]}"
    else:
        shutil.rmtree(root / "stereo", ignore_errors=True)
        load_before = load()
        t0, c0 = time.perf_counter(), time.process_time()
        run_mvs(MvsConfig.from_flat(root, **opts))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        load_after = load()
        entry = ws.stage("mvs")
    names = sorted(entry["per_image"])

    # completeness inside the masks, and depth on the background
    per_image = {}
    for n in names:
        has = read_array(ws.depth_map_path(n, "geometric")) > 0
        m = dtu_mask(data, n, has.shape)
        per_image[n] = {"mask_px": int(m.sum()), "mask_with_depth": int(has[m].sum()),
                        "bg_px": int((~m).sum()), "bg_with_depth": int(has[~m].sum())}
    inside = np.array([p["mask_with_depth"] / p["mask_px"] for p in per_image.values()])
    outside = np.array([p["bg_with_depth"] / p["bg_px"] for p in per_image.values()])
    tot = {k: sum(p[k] for p in per_image.values()) for k in ("mask_px", "mask_with_depth", "bg_px", "bg_with_depth")}
    worst = sorted(per_image, key=lambda n: per_image[n]["mask_with_depth"] / per_image[n]["mask_px"])[:3]

    # fused points against the masks of the views that see them
    t0 = time.perf_counter()
    ply = fuse(ws)
    fusion_s = time.perf_counter() - t0
    pts = read_point_ply(ply)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], 1)
    views = ws.views()
    masks = {v.name: dtu_mask(data, v.name) for v in views}  # full size: no resampling of the masks
    test = set(ws.split().test)
    agree_all = mask_agreement(xyz, views, masks)
    agree_test = mask_agreement(xyz, [v for v in views if v.name in test], masks)

    # confidence maps and the four-panel previews; mean confidence on and off the object
    t0 = time.perf_counter()
    conf = compute_confidence(ConfidenceConfig(workspace=root, previews=True, overwrite=True, device="cpu"))
    conf_s = time.perf_counter() - t0
    c_in, c_out, n_in, n_out = 0.0, 0.0, 0, 0
    for n in names:
        c = read_confidence(ws, n)
        has = read_array(ws.depth_map_path(n, "geometric")) > 0
        m = dtu_mask(data, n, has.shape)
        c_in, n_in = c_in + float(c[m & has].sum()), n_in + int((m & has).sum())
        c_out, n_out = c_out + float(c[~m & has].sum()), n_out + int((~m & has).sum())
    previews = sorted((ws.stereo_dir / "previews").glob("*.png"))

    size = views[0].camera
    return {"images": len(names), "size": f"{size.width}x{size.height}", "s_per_image": wall / len(names),
            "cpu_s_per_image": cpu / len(names), "load_before": load_before, "load_after": load_after,
            "reused_maps": reused,
            "object_with_depth": tot["mask_with_depth"] / tot["mask_px"],
            "object_with_depth_per_image": {"mean": float(inside.mean()), "min": float(inside.min()),
                                            "median": float(np.median(inside)), "max": float(inside.max()),
                                            "worst": {n: per_image[n]["mask_with_depth"] / per_image[n]["mask_px"]
                                                      for n in worst}},
            "outside_mask_with_depth": tot["bg_with_depth"] / tot["bg_px"],
            "outside_mask_with_depth_per_image": {"mean": float(outside.mean()), "min": float(outside.min()),
                                                  "max": float(outside.max())},
            "fused_points": len(xyz), "fusion_s": fusion_s, "views": len(views), "test_views": len(test),
            "fused_in_masks": agree_all, "fused_in_test_masks": agree_test,
            "confidence": {"e_bar": conf["e_bar"], "mean": conf["stats"]["mean_confidence"],
                           "mean_on_object": c_in / max(n_in, 1), "mean_on_background": c_out / max(n_out, 1),
                           "seconds": conf_s},
            "previews": {"count": len(previews), "folder": str(ws.stereo_dir / "previews")},
            "options": opts}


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


def _dtu_lines(d: dict) -> str:
    pi, fa, ft, c = d["object_with_depth_per_image"], d["fused_in_masks"], d["fused_in_test_masks"], d["confidence"]
    timing = (f"| {d['s_per_image']:.1f} | {d['cpu_s_per_image']:.1f} | {d['load_before']} |" if d["reused_maps"] else
              f"| {d['s_per_image']:.1f} | {d['cpu_s_per_image']:.1f} | {d['load_before']} / {d['load_after']} |")
    lines = [
        "Real photos, DTU scan 24 (calibrated poses; no laser scan in the data, so no depth error; "
        "checks against DTU's foreground masks):", "",
        "| images | size | mask pixels with depth | background pixels with depth | fused points "
        "| s / image (wall) | CPU s / image | load before / after |", "|---|---|---|---|---|---|---|---|",
        f"| {d['images']} | {d['size']} | {d['object_with_depth']:.3f} | {d['outside_mask_with_depth']:.3f} "
        f"| {d['fused_points']} {timing}", "",
        f"Completeness inside the masks per image: mean {pi['mean']:.3f}, median {pi['median']:.3f}, "
        f"min {pi['min']:.3f}, max {pi['max']:.3f}; lowest: "
        + ", ".join(f"{n} {v:.3f}" for n, v in pi["worst"].items())
        + f". Background with depth per image: mean {d['outside_mask_with_depth_per_image']['mean']:.3f}, "
        f"max {d['outside_mask_with_depth_per_image']['max']:.3f}.", "",
        "Fused points (pycolmap.stereo_fusion of the geometric maps, "
        f"{d['fusion_s']:.0f} s) projected into the views whose image they fall in:", "",
        "| views | points seen | mean views per point | mean fraction inside those masks | inside all of them |",
        "|---|---|---|---|---|",
        f"| all {d['views']} | {fa['points_seen']} | {fa['mean_views']:.1f} | {fa['mean_fraction_in_masks']:.3f} "
        f"| {fa['in_all_masks']:.3f} |",
        f"| the {d['test_views']} held-out test views (never used by MVS) | {ft['points_seen']} "
        f"| {ft['mean_views']:.1f} "
        f"| {ft['mean_fraction_in_masks']:.3f} | {ft['in_all_masks']:.3f} |", "",
        f"Confidence (`mvgnerf confidence --previews`, {c['seconds']:.0f} s): ē = {c['e_bar']:.3g} px², mean c "
        f"{c['mean']:.3f} over pixels with depth, {c['mean_on_object']:.3f} inside the masks and "
        f"{c['mean_on_background']:.3f} on the background. {d['previews']['count']} previews (image | depth | "
        "normal | confidence) in the workspace's stereo/previews/ (derived from DTU photos, so not in the repository).",
    ]
    return "\n".join(lines)


def settings_report(runs: list[tuple[str, str, dict]], kernel: dict) -> str:
    """One row per (preset, setting): accuracy of the geometric maps, completeness, time per image."""
    rows = ["| preset | setting | options | within 1 % | within 5 % | median normal (deg) | completeness (fg) "
            "| textureless: completeness / within 5 % | planar fill s | s / image (wall) | photometric s | geometric s "
            "| CPU s / image | fused within 0.01 | load before / after |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for preset, name, r in runs:
        m, t, f = r["geometric"], r["per_pass_s"], r["fusion"]
        rows.append(f"| {preset} | {name} | `{json.dumps(r['options'])}` | {m['within_1pct']:.3f} | {m['within_5pct']:.3f} "
                    f"| {m['median_normal_deg']:.2f} | {m['completeness']:.3f} "
                    f"| {m.get('completeness_textureless', float('nan')):.3f} / {m.get('within_5pct_textureless', float('nan')):.3f} "
                    f"| {t.get('planar', 0):.2f} | {r['s_per_image']:.2f} "
                    f"| {t.get('photometric', 0):.2f} | {t.get('geometric', 0):.2f} | {r['cpu_s_per_image']:.2f} "
                    f"| {f['within_0.01']:.3f} | {r['load_before']} / {r['load_after']} |")
    return "\n".join(rows + ["", f"Cost kernel: {kernel.get('threads')} threads; the settings ran one after another, "
                              "each in a fresh process on a fresh copy of the scene (the first run of a process "
                              "includes loading, not the kernel's build)."])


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
        lines += ([] if lines[-1] == "" else [""]) + [_dtu_lines(dtu)]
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
        print(json.dumps(dtu_worker(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5], sys.argv[6])))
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
    ap.add_argument("--dtu-reuse", action="store_true",
                    help="keep the DTU workspace's MVS maps when they were made with the same options "
                         "(timings are then those of that run)")
    ap.add_argument("--settings", nargs="+", default=None, metavar="NAME[@SRC]=JSON",
                    help="compare MvsConfig settings side by side (max_src 6 unless set) on --presets; "
                         "NAME@SRC runs the code under SRC (e.g. an older checkout's src/)")
    ap.add_argument("--presets", nargs="+", default=["object"], help="--settings: built-in scenes (320x240, 30 views)")
    args = ap.parse_args()
    sys.path.insert(0, str(REPO / "src"))
    if args.settings:
        kernel = worker(["--kernel-worker"])
        runs = []
        for preset in args.presets:
            ws = scene(args.workdir / f"scene_{preset}_320x240_30", 320, 240, 30, preset)
            for spec in args.settings:
                name, opts = spec.split("=", 1)
                name, _, src = name.partition("@")
                opts = {"max_src": 6, **json.loads(opts)}
                print(f"mvs on {preset}: {name} {opts} {src or ''}...", flush=True)
                runs.append((preset, name, worker(["--worker", str(ws), str(args.workdir / f"mvs_{preset}_{name}"),
                                                   json.dumps(opts)], src or None)))
                print(settings_report(runs[-1:], kernel).splitlines()[2], flush=True)
        body = (f"{platform.platform()}, {os.cpu_count()} CPUs; load averages (1, 5, 15 min) per run.\n\n"
                + settings_report(runs, kernel) + "\n\nAccuracy and completeness as in `mvs-stage` (textured "
                "pixels with an estimate; completeness over the foreground mask), geometric maps.")
        if args.no_append:
            print(body)
        else:
            sys.path.insert(0, str(REPO / "benchmarks"))
            from common import record

            record("MVS settings side by side: accuracy against time", body, id="mvs-speed-accuracy")
        return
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
                      args.options, "1" if args.dtu_reuse else "0"])
    body = (f"{platform.platform()}, {os.cpu_count()} CPUs (os.cpu_count()); the machine is shared, so the "
            "load averages (1, 5, 15 min) are given per measurement.\n\n" + report(runs, memory, kernel, dtu))
    if args.no_append:
        print(body)
    else:
        sys.path.insert(0, str(REPO / "benchmarks"))
        from common import record

        record("MVS on real photos (DTU scan 24)" if args.only_dtu else "MVS stage (builtin PatchMatch)", body,
               id="mvs-real-dtu" if args.only_dtu else "mvs-stage")


if __name__ == "__main__":
    main()
