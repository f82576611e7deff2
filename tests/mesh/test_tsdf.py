"""TSDF fusion of depth maps: the analytic depth maps of a sphere fuse into the sphere; the
kernel agrees with its torch reference, and both with Open3D's ``UniformTSDFVolume``."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from mvgnerf.errors import MvgnerfError
from mvgnerf.mesh import tsdf


def _look_at(center: np.ndarray) -> np.ndarray:
    """cam_from_world [3, 4] of a camera at ``center`` looking at the origin (OpenCV axes)."""
    z = -center / np.linalg.norm(center)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return np.concatenate([R, -R @ center[:, None]], axis=1)


def _sphere_depth(K, cam_from_world, radius, w, h):
    """z-depth of the sphere |x| = radius at every pixel centre (0 where the ray misses)."""
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    c = -R.T @ t  # camera centre
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)  # z = 1
    d = rays_cam @ R  # world directions, camera z = 1
    a, b, cc = (d * d).sum(-1), 2 * (d @ c), c @ c - radius**2
    disc = b * b - 4 * a * cc
    s = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)  # the ray parameter is the z-depth
    return np.where(disc > 0, s, 0.0)


RADIUS, W, H = 0.5, 160, 120
K = np.array([[150.0, 0, 80.0], [0, 150.0, 60.0], [0, 0, 1]])
BOX = np.array([-0.6, -0.6, -0.6]), np.array([0.6, 0.6, 0.6])


def _sphere_views(n: int = 16, rgb: float | None = 0.25) -> list[tsdf.DepthView]:
    views = []
    for k in range(n):
        a, el = 2 * np.pi * k / n, (0.5 if k % 2 else -0.4)
        center = 2.0 * np.array([np.cos(a) * np.cos(el), np.sin(a) * np.cos(el), np.sin(el)])
        cw = _look_at(center)
        views.append(tsdf.DepthView(K, cw, _sphere_depth(K, cw, RADIUS, W, H),
                                    None if rgb is None else np.full((H, W, 3), rgb)))
    return views


def _kernel_or_skip():
    if tsdf.load_kernel() is None:
        pytest.skip("the TSDF C++ kernel is unavailable here (no compiler, or MVGNERF_NO_EXT)")


@pytest.mark.parametrize("use_kernel", [False, None], ids=["torch", "default"])
def test_sphere_depth_maps_fuse_into_the_sphere(use_kernel):
    vertices, faces, colors = tsdf.fuse_depth_maps(_sphere_views(), *BOX, resolution=96, use_kernel=use_kernel)
    voxel = 1.2 / 96
    r = np.linalg.norm(vertices, axis=1)
    assert len(faces) > 1000
    assert np.abs(r - RADIUS).max() < voxel, np.abs(r - RADIUS).max()  # within a voxel everywhere
    assert np.abs(np.median(r) - RADIUS) < 0.1 * voxel  # and unbiased
    # the whole sphere: a vertex within two voxels of every point of it
    from scipy.spatial import cKDTree

    dirs = np.random.default_rng(0).normal(size=(2000, 3))
    gap, _ = cKDTree(vertices).query(RADIUS * dirs / np.linalg.norm(dirs, axis=1, keepdims=True))
    assert gap.max() < 2 * voxel, gap.max()
    assert colors is not None and np.allclose(colors, 0.25, atol=0.01)
    # faces face the free space: outward on a sphere seen from outside
    v = vertices[faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert ((n * v.mean(axis=1)).sum(axis=1) > 0).mean() > 0.999


def test_the_kernel_updates_the_same_voxels_as_the_torch_reference():
    """Random depth (some missing, some non-finite) and colours, an off-centre non-square
    camera, a box-shaped grid: the same grids after three views."""
    _kernel_or_skip()
    rng = np.random.default_rng(1)
    shape = (40, 33, 27)
    grids = []
    for use_kernel in (True, False):
        vol = tsdf.Volume.empty(np.array([-0.6, -0.5, -0.45]), 0.03, shape, 0.1, True)
        for k in range(3):
            Kk = np.array([[130.0 + 7 * k, 0, 70.3], [0, 118.0, 55.9], [0, 0, 1]])
            cw = _look_at(np.array([2.0 * np.cos(k), 2.0 * np.sin(k), 0.3 * k]))
            r = np.random.default_rng(10 + k)
            depth = (r.uniform(1.2, 2.6, (H, W))).astype(np.float32)
            depth[r.random((H, W)) < 0.1] = 0
            depth[r.random((H, W)) < 0.02] = np.nan
            tsdf.integrate(vol, tsdf.DepthView(Kk, cw, depth, r.random((H, W, 3))), use_kernel=use_kernel)
        grids.append(vol)
    a, b = grids
    assert (a.weight > 0).sum() > 0.2 * a.weight.numel()  # most of the grid was seen
    assert torch.equal(a.weight, b.weight)
    torch.testing.assert_close(a.tsdf, b.tsdf, rtol=0, atol=1e-6)
    torch.testing.assert_close(a.color, b.color, rtol=0, atol=1e-6)
    del rng


def test_unobserved_cubes_make_no_faces():
    """One view of a wall: only the wall's front is seen; the unobserved space behind the
    truncation band (weight 0, tsdf 1) must not close the surface into a box."""
    h, w = 60, 80
    Kw = np.array([[60.0, 0, 40.0], [0, 60.0, 30.0], [0, 0, 1]])
    cw = np.concatenate([np.eye(3), np.array([[0.0], [0.0], [2.0]])], axis=1)  # looks along +z at the origin
    depth = np.full((h, w), 2.0, dtype=np.float32)  # the plane z = 0 in the world
    vertices, faces, _ = tsdf.fuse_depth_maps([tsdf.DepthView(Kw, cw, depth)], *BOX, resolution=48)
    assert len(faces) > 100
    assert np.abs(vertices[:, 2]).max() < 1.2 / 48  # every vertex on the wall, no box sides


def test_empty_or_bad_input():
    v, f, c = tsdf.fuse_depth_maps([tsdf.DepthView(K, _look_at(np.array([2.0, 0, 0])), np.zeros((H, W)))],
                                   *BOX, resolution=16)
    assert len(v) == 0 and len(f) == 0
    with pytest.raises(MvgnerfError, match="box"):
        tsdf.fuse_depth_maps([], BOX[1], BOX[0], resolution=16)


def _open3d_or_skip():
    """Open3D as the independent reference: its wheel links the system's libusb, which the
    ``libusb-package`` wheel (the test extra) brings; skipped where it still does not import."""
    try:
        import ctypes

        import libusb_package

        ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)
    except (ImportError, OSError, TypeError):
        pass
    try:
        import open3d as o3d
    except ImportError as exc:
        pytest.skip(f"Open3D (the test's reference) does not import here: {exc}")
    return o3d


def test_the_mesh_is_open3ds():
    """The same views through Open3D's UniformTSDFVolume (whose pinhole puts pixel (i, j)'s
    centre at (i, j)): the same surface to a small fraction of a voxel, the same colours."""
    o3d = _open3d_or_skip()
    res, views = 96, _sphere_views()
    ours_v, ours_f, ours_c = tsdf.fuse_depth_maps(views, *BOX, resolution=res)
    integration = o3d.pipelines.integration
    voxel = 1.2 / res
    vol = integration.UniformTSDFVolume(length=1.2, resolution=res, sdf_trunc=4 * voxel, origin=BOX[0],
                                        color_type=integration.TSDFVolumeColorType.RGB8)
    for v in views:
        intr = o3d.camera.PinholeCameraIntrinsic(W, H, K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5)
        extrinsic = np.eye(4)
        extrinsic[:3] = v.cam_from_world
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image((v.rgb * 255).round().astype(np.uint8)), o3d.geometry.Image(v.depth.astype(np.float32)),
            depth_scale=1.0, depth_trunc=float(np.inf), convert_rgb_to_intensity=False)
        vol.integrate(rgbd, intr, extrinsic)
    mesh = vol.extract_triangle_mesh()
    ref_v, ref_f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    from scipy.spatial import cKDTree

    a, _ = cKDTree(ref_v).query(ours_v)
    b, _ = cKDTree(ours_v).query(ref_v)
    assert abs(len(ours_f) - len(ref_f)) < 0.002 * len(ref_f)
    assert a.mean() < 0.01 * voxel and b.mean() < 0.01 * voxel
    assert np.quantile(a, 0.999) < 0.2 * voxel and np.quantile(b, 0.999) < 0.2 * voxel
    assert np.allclose(ours_c, np.asarray(mesh.vertex_colors).mean(axis=0), atol=0.01)


def test_fusion_needs_no_open3d():
    """The default path imports no Open3D (whose wheel needs system libraries): fuse in a
    process where importing it fails."""
    code = (
        "import sys; sys.modules['open3d'] = None\n"
        "import numpy as np\n"
        "from mvgnerf.mesh.tsdf import DepthView, fuse_depth_maps\n"
        "K = np.array([[60.0, 0, 40.0], [0, 60.0, 30.0], [0, 0, 1]])\n"
        "cw = np.concatenate([np.eye(3), [[0.0], [0.0], [2.0]]], axis=1)\n"
        "v, f, _ = fuse_depth_maps([DepthView(K, cw, np.full((60, 80), 2.0, np.float32))], -np.ones(3), np.ones(3), 32)\n"
        "assert len(f) > 100, len(f)\n"
        "assert 'open3d' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
