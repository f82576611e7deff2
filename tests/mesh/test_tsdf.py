"""TSDF fusion of depth maps: the analytic depth maps of a sphere fuse into the sphere."""

from __future__ import annotations

import numpy as np
import pytest

from mvgnerf.errors import MvgnerfError
from mvgnerf.mesh import tsdf


def _open3d_or_skip():
    try:
        tsdf.open3d()
    except MvgnerfError as exc:
        pytest.skip(str(exc))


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


def test_sphere_depth_maps_fuse_into_the_sphere():
    _open3d_or_skip()
    radius, w, h = 0.5, 160, 120
    K = np.array([[150.0, 0, 80.0], [0, 150.0, 60.0], [0, 0, 1]])
    views = []
    for k in range(16):
        a, el = 2 * np.pi * k / 16, (0.5 if k % 2 else -0.4)
        center = 2.0 * np.array([np.cos(a) * np.cos(el), np.sin(a) * np.cos(el), np.sin(el)])
        cw = _look_at(center)
        views.append(tsdf.DepthView(K, cw, _sphere_depth(K, cw, radius, w, h), np.full((h, w, 3), 0.25)))
    box = np.array([-0.6, -0.6, -0.6]), np.array([0.6, 0.6, 0.6])
    vertices, faces, colors = tsdf.fuse_depth_maps(views, *box, resolution=96)
    voxel = 1.2 / 96
    r = np.linalg.norm(vertices, axis=1)
    assert len(faces) > 1000
    assert np.abs(r - radius).max() < voxel, np.abs(r - radius).max()  # within a voxel everywhere
    assert np.abs(np.median(r) - radius) < 0.1 * voxel  # and unbiased
    # the whole sphere: a vertex within two voxels of every point of it
    from scipy.spatial import cKDTree

    dirs = np.random.default_rng(0).normal(size=(2000, 3))
    gap, _ = cKDTree(vertices).query(radius * dirs / np.linalg.norm(dirs, axis=1, keepdims=True))
    assert gap.max() < 2 * voxel, gap.max()
    assert colors is not None and np.allclose(colors, 0.25, atol=0.01)


def test_a_missing_open3d_is_a_clear_error(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_open3d(name, *args, **kwargs):
        if name == "open3d":
            raise ImportError("libusb-1.0.so.0: cannot open shared object file")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_open3d)
    with pytest.raises(MvgnerfError, match="needs Open3D.*libusb"):
        tsdf.open3d()
