"""COLMAP sparse models (binary or text, via pycolmap) to and from :class:`View` lists.

This module is the one place where COLMAP's poses and cameras become mvgnerf's
(:mod:`mvgnerf.data.camera`); both use the same axes and pixel convention, so the
conversion is a change of container only.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mvgnerf.data.atomic import atomic_directory
from mvgnerf.data.camera import Camera, View
from mvgnerf.errors import MvgnerfError


@dataclass
class SparsePoints:
    """Sparse 3-D points with their tracks.

    ``tracks[k]`` lists ``(view_index, u, v)`` observations of point ``k``, with
    ``view_index`` into the accompanying view list.
    """

    xyz: np.ndarray  # [N, 3]
    rgb: np.ndarray  # [N, 3] uint8
    tracks: list[list[tuple[int, float, float]]] = field(default_factory=list)


def _model_files_present(path: Path) -> bool:
    return any((path / f"{n}.{ext}").exists() for n in ("cameras", "images") for ext in ("bin", "txt"))


def read_reconstruction(path: str | os.PathLike):
    """Open a COLMAP model folder (binary or text) as a ``pycolmap.Reconstruction``."""
    import pycolmap

    path = Path(path)
    if not path.is_dir() or not _model_files_present(path):
        raise MvgnerfError(
            f"{path} holds no COLMAP model (cameras/images .bin or .txt)",
            hint="run `mvgnerf sfm` first, or point at a folder such as sparse/0",
        )
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as exc:  # pycolmap raises plain RuntimeError/ValueError
        raise MvgnerfError(f"cannot read the COLMAP model in {path}: {exc}") from exc


def views_from_reconstruction(rec) -> list[View]:
    """Registered images of a reconstruction, sorted by name."""
    cameras = {cid: Camera.from_pycolmap(cam) for cid, cam in rec.cameras.items()}
    views = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        views.append(View(image.name, cameras[image.camera_id], image.cam_from_world().matrix()))
    return sorted(views, key=lambda v: v.name)


def points_from_reconstruction(rec, views: list[View]) -> SparsePoints:
    index_of = {v.name: i for i, v in enumerate(views)}
    image_index = {iid: index_of.get(im.name) for iid, im in rec.images.items()}
    xyz, rgb, tracks = [], [], []
    for p in rec.points3D.values():
        obs = []
        for el in p.track.elements:
            vi = image_index.get(el.image_id)
            if vi is None:
                continue
            u, v = rec.images[el.image_id].points2D[el.point2D_idx].xy
            obs.append((vi, float(u), float(v)))
        xyz.append(p.xyz)
        rgb.append(p.color)
        tracks.append(obs)
    return SparsePoints(
        np.asarray(xyz, dtype=np.float64).reshape(-1, 3), np.asarray(rgb, dtype=np.uint8).reshape(-1, 3), tracks
    )


def read_model(path: str | os.PathLike) -> tuple[list[View], SparsePoints]:
    """Views and sparse points of a COLMAP model folder."""
    rec = read_reconstruction(path)
    views = views_from_reconstruction(rec)
    return views, points_from_reconstruction(rec, views)


def reconstruction_from_views(views: list[View], points: SparsePoints | None = None):
    """Build a ``pycolmap.Reconstruction``; views with equal cameras share one camera id."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    camera_ids: dict[tuple, int] = {}
    per_view_obs: list[list[tuple[float, float, int]]] = [[] for _ in views]
    if points is not None:
        for k, track in enumerate(points.tracks):
            for vi, u, v in track:
                per_view_obs[vi].append((u, v, k))
    for i, view in enumerate(views):
        key = (view.camera.width, view.camera.height, view.camera.K.tobytes(), view.camera.dist.tobytes())
        if key not in camera_ids:
            camera_ids[key] = len(camera_ids) + 1
            rec.add_camera_with_trivial_rig(view.camera.to_pycolmap(camera_ids[key]))
        keypoints = np.array([(u, v) for u, v, _ in per_view_obs[i]], dtype=np.float64).reshape(-1, 2)
        image = pycolmap.Image(name=view.name, keypoints=keypoints, camera_id=camera_ids[key], image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(view.cam_from_world))
    if points is not None:
        obs_index: dict[tuple[int, int], int] = {}
        for i, obs in enumerate(per_view_obs):
            for j, (_, _, k) in enumerate(obs):
                obs_index[(k, i)] = j
        for k, track in enumerate(points.tracks):
            t = pycolmap.Track()
            for vi, _, _ in track:
                t.add_element(vi + 1, obs_index[(k, vi)])
            rec.add_point3D(points.xyz[k], t, points.rgb[k].astype(np.uint8))
    return rec


def write_model(
    path: str | os.PathLike, views: list[View], points: SparsePoints | None = None, text: bool = False
) -> None:
    """Write a COLMAP model folder atomically (binary by default)."""
    rec = reconstruction_from_views(views, points)
    with atomic_directory(path) as tmp:
        if text:
            rec.write_text(str(tmp))
        else:
            rec.write_binary(str(tmp))


def to_colmap_dense_pixels(
    views: list[View], points: SparsePoints | None = None, map_sizes: dict[str, tuple[int, int]] | None = None
) -> tuple[list[View], SparsePoints | None]:
    """Views (and tracks) moved to the pixel convention of COLMAP's dense code.

    COLMAP's PatchMatch and fusion put map pixel ``(row, col)`` at image point
    ``(col, row)``; mvgnerf puts it at ``(col + 0.5, row + 0.5)``. Moving the principal
    point by -0.5 px, ``K' = [[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]] K``, makes COLMAP's
    ``K' [col, row, 1]`` equal our ``K [col + 0.5, row + 0.5, 1]``; track observations
    move the same way. A map smaller than its image (``map_sizes[name] = (w, h)``, by
    ``s = w / W``) is a half *map* pixel off, ``0.5 / s`` image pixels, because COLMAP
    scales ``K'`` to the map's size. This is the one place that converts between the two.
    """
    map_sizes = map_sizes or {}

    def offsets(v: View) -> tuple[float, float]:
        w, h = map_sizes.get(v.name, (v.camera.width, v.camera.height))
        return 0.5 * v.camera.width / w, 0.5 * v.camera.height / h

    moved, shifts = [], []
    for v in views:
        dx, dy = offsets(v)
        shifts.append((dx, dy))
        shift = np.array([[1.0, 0.0, -dx], [0.0, 1.0, -dy], [0.0, 0.0, 1.0]])
        moved.append(View(v.name, Camera(v.camera.width, v.camera.height, shift @ v.camera.K, v.camera.dist),
                          v.cam_from_world))
    if points is None:
        return moved, None
    tracks = [[(i, u - shifts[i][0], w - shifts[i][1]) for i, u, w in track] for track in points.tracks]
    return moved, SparsePoints(points.xyz, points.rgb, tracks)
