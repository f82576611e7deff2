"""Mesh from depth maps by TSDF fusion (Open3D's ``UniformTSDFVolume``).

What nerfstudio's ``ns-export tsdf`` does: each view's z-depth map (world units, ``0`` =
nothing there) is back-projected with its camera and integrated into a truncated signed
distance volume; the mesh is its zero level set. ``mvgnerf mesh --from renders`` fuses the
trained field's renders of the training views (``mvgnerf render --views train --depth median``), so
the surface comes from where the field's *rendered* depth puts it, which volume rendering
trains, rather than from a density level ``tau`` it never sees.

Conventions: cameras are COLMAP's (``cam_from_world [3, 4]``, ``K`` with pixel ``(i, j)``'s
centre at ``(i + 0.5, j + 0.5)``); Open3D's pinhole has the same axes but back-projects
pixel ``(i, j)`` at ``(i, j)``, so its principal point is ours minus half a pixel. Open3D is an optional
dependency (``pip install 'mvgnerf[tsdf]'``; its wheel needs the system's libusb).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from mvgnerf.errors import MvgnerfError


@dataclass(frozen=True)
class DepthView:
    K: np.ndarray  # [3, 3]
    cam_from_world: np.ndarray  # [3, 4]
    depth: np.ndarray  # [H, W] world z-depth, 0 = none
    rgb: np.ndarray | None = None  # [H, W, 3] in [0, 1]


def open3d():
    try:
        import open3d as o3d
    except ImportError as exc:  # also a wheel without its system libraries
        raise MvgnerfError(
            f"TSDF fusion needs Open3D, which does not import here ({exc})",
            hint="pip install 'mvgnerf[tsdf]' (on Debian/Ubuntu also: apt-get install libusb-1.0-0)",
        ) from exc
    return o3d


def fuse_depth_maps(
    views: Iterable[DepthView],
    box_min: np.ndarray,  # [3] world
    box_max: np.ndarray,  # [3] world
    resolution: int = 256,
    trunc_voxels: float = 4.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``vertices [V, 3]``, ``faces [F, 3]``, vertex ``colors [V, 3]`` (None without rgb) of the
    fused surface, in world units. The volume is the cube on ``box_min`` with the box's
    longest side, ``resolution`` voxels along it; the TSDF is truncated at
    ``trunc_voxels`` voxels. (Open3D's ``ScalableTSDFVolume`` integrated nothing from
    float depth maps here, the uniform volume does.)"""
    o3d = open3d()
    integration = o3d.pipelines.integration
    views = list(views)
    color = all(v.rgb is not None for v in views)
    box_min, box_max = np.asarray(box_min, dtype=np.float64), np.asarray(box_max, dtype=np.float64)
    side = float((box_max - box_min).max())
    voxel = side / resolution
    volume = integration.UniformTSDFVolume(
        length=side, resolution=int(resolution), sdf_trunc=float(trunc_voxels * voxel), origin=box_min,
        color_type=integration.TSDFVolumeColorType.RGB8 if color else integration.TSDFVolumeColorType.NoColor)
    for v in views:
        h, w = v.depth.shape
        K = np.asarray(v.K, dtype=np.float64)
        intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5)
        extrinsic = np.eye(4)
        extrinsic[:3] = np.asarray(v.cam_from_world, dtype=np.float64)
        depth = o3d.geometry.Image(np.ascontiguousarray(v.depth, dtype=np.float32))
        rgb = (np.clip(v.rgb, 0, 1) * 255).round().astype(np.uint8) if color else np.zeros((h, w, 3), np.uint8)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)), depth, depth_scale=1.0, depth_trunc=float(np.inf),
            convert_rgb_to_intensity=False)
        volume.integrate(rgbd, intrinsic, extrinsic)
    mesh = volume.extract_triangle_mesh()
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.triangles, dtype=np.int64)
    colors = np.asarray(mesh.vertex_colors, dtype=np.float64) if color and mesh.has_vertex_colors() else None
    return vertices, faces, colors
