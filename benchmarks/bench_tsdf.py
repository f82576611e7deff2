"""TSDF fusion: the package's kernel against Open3D's UniformTSDFVolume, side by side.

On each built-in preset (``--presets``), the exact ground-truth depth maps of the training
views, and on ``--renders WS:RUN`` a trained field's median-depth renders of them (what
``mvgnerf mesh --from renders`` fuses), are fused by both at ``--resolution`` voxels along
the scene box's longest side (truncation 4 voxels), cropped to the box and scored against
``gt/points.ply`` inside it (F-score at 1 % of the box, CD: the sum of the two mean squared
distances). Open3D's volume is a cube of that side (it has no box-shaped one), so it
holds more voxels: the table gives both counts and the time per voxel and view. Open3D is
imported through ``libusb-package``'s libusb (its wheel links the system's)::

    python benchmarks/bench_tsdf.py --renders /tmp/mvgnerf-bench-plan/demo/scene:mvg-nerf
"""

from __future__ import annotations

import argparse
import ctypes
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table  # noqa: E402


def open3d():
    import libusb_package

    ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)
    import open3d as o3d

    return o3d


def gt_views(ws):
    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.images import read_image
    from mvgnerf.mesh.tsdf import DepthView

    views = {v.name: v for v in ws.views()}
    out = []
    for name in ws.split().train:
        v = views[name]
        out.append(DepthView(v.camera.K, v.cam_from_world, read_array(ws.gt_depth_map_path(name)).astype(np.float32),
                             read_image(ws.images_dir / name)[..., :3]))
    return out


def fuse_open3d(o3d, views, box_min, box_max, resolution):
    integration = o3d.pipelines.integration
    length = float((box_max - box_min).max())
    voxel = length / resolution
    vol = integration.UniformTSDFVolume(length=length, resolution=resolution, sdf_trunc=4 * voxel, origin=box_min,
                                        color_type=integration.TSDFVolumeColorType.RGB8)
    for v in views:
        h, w = v.depth.shape
        K = v.K
        intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5)
        extrinsic = np.eye(4)
        extrinsic[:3] = v.cam_from_world
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image((np.clip(v.rgb, 0, 1) * 255).round().astype(np.uint8)),
            o3d.geometry.Image(np.ascontiguousarray(v.depth, dtype=np.float32)),
            depth_scale=1.0, depth_trunc=float(np.inf), convert_rgb_to_intensity=False)
        vol.integrate(rgbd, intr, extrinsic)
    mesh = vol.extract_triangle_mesh()
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles), resolution**3


def score(vertices, faces, ws, gt):
    import trimesh

    from mvgnerf.eval.geometry import evaluate_geometry
    from mvgnerf.eval.region import BoxRegion
    from mvgnerf.mesh.extract import crop_to_box

    norm = ws.normalization()
    vertices, faces = crop_to_box(vertices, faces, norm.box_min, norm.box_max)[:2]
    r = evaluate_geometry(trimesh.Trimesh(vertices, faces, process=False), gt, BoxRegion(norm.box_min, norm.box_max))
    return r["fscore"], r["chamfer"], len(faces)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", nargs="+", default=["object", "truck"])
    p.add_argument("--renders", nargs="*", default=[], metavar="WS:RUN")
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--scratch", type=Path, default=Path("/tmp/mvgnerf-bench-tsdf"))
    p.add_argument("--record", action="store_true")
    args = p.parse_args()
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.eval.geometry import load_ground_truth
    from mvgnerf.mesh.command import render_depth_views
    from mvgnerf.mesh.tsdf import fuse_depth_maps, load_kernel

    o3d = open3d()
    load_kernel()
    cases = []
    for preset in args.presets:
        root = args.scratch / preset
        if not (root / "manifest.json").is_file():
            subprocess.run([sys.executable, "-m", "mvgnerf", "scene", "--preset", preset, "-o", root], check=True)
        ws = Workspace(root)
        cases.append((f"{preset}, exact depth", ws, gt_views(ws)))
    for spec in args.renders:
        root, run = spec.rsplit(":", 1)
        ws = Workspace(root)
        cases.append((f"{Path(root).name} ({ws.read_manifest().get('scene', {}).get('preset', '')}), {run} renders",
                      ws, render_depth_views(ws, ws.run_dir(run))))
    rows = []
    for label, ws, views in cases:
        norm = ws.normalization()
        gt, _ = load_ground_truth(ws.gt_dir / "points.ply")
        t = time.perf_counter()
        v, f, _ = fuse_depth_maps(views, norm.box_min, norm.box_max, args.resolution)
        ours_s = time.perf_counter() - t
        size = norm.box_max - norm.box_min
        voxel = float(size.max()) / args.resolution
        ours_voxels = int(np.prod(np.clip(np.ceil(size / voxel - 1e-9), 2, None)))
        t = time.perf_counter()
        ov, of, o_voxels = fuse_open3d(o3d, views, norm.box_min, norm.box_max, args.resolution)
        o3d_s = time.perf_counter() - t
        (fa, ca, na), (fb, cb, nb) = score(v, f, ws, gt), score(ov, of, ws, gt)
        n = len(views)
        rows.append([label, n, f"{fa:.4f} / {fb:.4f}", f"{ca:.3e} / {cb:.3e}", f"{na:,} / {nb:,}",
                     f"{ours_s:.2f} / {o3d_s:.2f}", f"{ours_s / o3d_s:.2f}",
                     f"{ours_s / (ours_voxels * n) * 1e9:.1f} / {o3d_s / (o_voxels * n) * 1e9:.1f}"])
        print(rows[-1], flush=True)
    body = table(["depth maps", "views", "F (ours / Open3D)", "CD (ours / Open3D)", "faces in the box",
                  "seconds (ours / Open3D)", "time ratio", "ns per voxel and view"], rows)
    body += (f"\n\nBoth at {args.resolution} voxels along the box's longest side, truncation 4 voxels, meshes cropped "
             "to the box; ours fuses the box, Open3D the cube of its longest side. Times: integration of every view "
             "and marching cubes, 2 threads each, one after the other in one process.")
    print(body)
    if args.record:
        record("TSDF fusion: the package's kernel against Open3D, side by side", body, id="mesh-tsdf-kernel")


if __name__ == "__main__":
    main()
