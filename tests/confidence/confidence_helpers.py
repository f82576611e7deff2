"""Helpers for the confidence tests: analytic planar scenes and workspaces we control."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mvgnerf.data.arrays import write_array
from mvgnerf.data.camera import Camera, View, look_at
from mvgnerf.data.colmap import write_model
from mvgnerf.data.split import Split
from mvgnerf.data.workspace import Workspace


def mvs_depth_path(ws: Workspace, name: str, kind: str = "geometric") -> Path:
    return ws.stereo_dir / "depth_maps" / f"{name}.{kind}.bin"


def plane_depth(view: View, normal, offset: float, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Exact z-depth of the plane ``normal . X = offset`` at the pixel centres (0 = behind/parallel).

    ``shape`` (H, W) other than the image size samples a resized camera (corner-origin scaling).
    """
    cam = view.camera
    H, W = shape or (cam.height, cam.width)
    K = np.diag([W / cam.width, H / cam.height, 1.0]) @ cam.K
    v, u = np.mgrid[0:H, 0:W] + 0.5
    d_cam = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T  # z = 1
    d_world = d_cam @ view.R  # R^T d
    n = np.asarray(normal, dtype=np.float64)
    t = (offset - n @ view.center) / (d_world @ n)
    return np.where(t > 0, t, 0.0).astype(np.float32)


def ground_rig(num: int = 5, width: int = 64, height: int = 48, f: float = 60.0) -> list[View]:
    """Cameras above the plane z = 0, all looking at (and seeing only) the plane."""
    cam = Camera.pinhole(width, height, f, f, width / 2, height / 2)
    views = []
    for k in range(num):
        a = 2 * np.pi * k / num
        eye = np.array([0.8 * np.cos(a), 0.8 * np.sin(a), 3.0])
        target = np.array([0.1 * np.sin(a), 0.1 * np.cos(a), 0.0])
        views.append(View(f"cam_{k}.jpg", cam, look_at(eye, target, np.array([0.0, 1.0, 0.0]))))
    return views


def make_workspace(root: Path, views: list[View], depth: dict[str, np.ndarray], test: tuple[str, ...] = ()) -> Workspace:
    """A workspace with these poses, a split, and ``depth`` as geometric MVS depth maps."""
    ws = Workspace(root)
    write_model(ws.sparse_dir, views)
    train = tuple(v.name for v in views if v.name not in test)
    ws.update(split=Split(train, tuple(test), 0, 0.0).to_dict())
    for name, d in depth.items():
        write_array(mvs_depth_path(ws, name), d)
    return ws
