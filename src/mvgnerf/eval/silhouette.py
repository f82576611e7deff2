"""Silhouette IoU of a mesh against foreground masks, for real photos without a scan.

For each view, a ray is cast through every ``stride``-th pixel centre ``(col + 0.5,
row + 0.5)`` (:mod:`mvgnerf.data.camera`); the pixel is *covered* when the ray hits the
mesh (trimesh, with Embree when ``embreex`` is installed). Against the mask sampled at
the same pixels:

    IoU_view = |covered AND mask| / |covered OR mask|,   IoU = mean over views

(a view where both are empty counts as 1). ``pooled_iou`` is the ratio of the sums over
all views instead. The two kinds of error, pooled over the views as fractions of the
masks' area, tell a mesh that covers too much from one with holes:

    extra = |covered AND NOT mask| / |mask|,   missing = |mask AND NOT covered| / |mask|

Excluding the ground (and other background)
-------------------------------------------
Masks mark the object only, but a reconstruction also holds the table or the ground it
stands on, which would cover most pixels. The mesh is therefore *clipped* before the
rays are cast: :func:`clip_mesh` cuts it with planes and keeps the half-spaces their
normals point into, cutting triangles exactly (no face is dropped whole, so the sides of
an object standing on the ground are kept down to the cut). Use
:func:`ground_clip_planes` for a ground plane raised by a margin (the synthetic scenes:
``z = 0``, z up) and :func:`box_clip_planes` for a region of interest (e.g. DTU's
object sphere as a box). A band of height ``margin`` above the ground is lost to the
clip, which costs a little IoU at the object's foot: keep it small.
"""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from mvgnerf.data.camera import View, pixel_centers, rays_from_pixels
from mvgnerf.errors import MvgnerfError

Plane = tuple[np.ndarray, np.ndarray]  # (point on the plane [3], normal into the kept side [3])


def ground_clip_planes(height: float = 0.0, up: tuple[float, float, float] = (0.0, 0.0, 1.0), margin: float = 0.0) -> list[Plane]:
    """Keep what lies more than ``margin`` above the plane ``up . x = height``."""
    n = np.asarray(up, dtype=np.float64)
    n = n / np.linalg.norm(n)
    return [(n * (height + margin), n)]


def box_clip_planes(box_min: np.ndarray, box_max: np.ndarray) -> list[Plane]:
    """Keep what lies inside the axis-aligned box."""
    planes = []
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = 1.0
        planes.append((np.asarray(box_min, dtype=np.float64), e))
        planes.append((np.asarray(box_max, dtype=np.float64), -e))
    return planes


def clip_triangles(tri: np.ndarray, origin: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Triangles ``[F, 3, 3]`` cut by a plane; the parts where ``(x - origin) . normal >= 0``.

    Each triangle with vertices on both sides is rotated (cyclically: orientation kept) so
    that its odd vertex ``A`` comes first; with ``P``, ``Q`` the crossings of ``AB`` and
    ``CA``, one vertex cut off leaves the quad ``P B C Q`` = triangles ``PBC``, ``PCQ``, and
    two cut off leave the triangle ``A P Q``.
    """
    s = (tri - origin) @ normal  # [F, 3] signed distances
    neg = s < 0
    count = neg.sum(axis=1)
    out = [tri[count == 0]]
    for k in (1, 2):
        sel = np.nonzero(count == k)[0]
        if not len(sel):
            continue
        odd = np.argmax(neg[sel] if k == 1 else ~neg[sel], axis=1)  # [n] the vertex alone on its side
        order = (odd[:, None] + np.arange(3)[None, :]) % 3  # [n, 3]
        t = np.take_along_axis(tri[sel], order[..., None], axis=1)  # [n, 3, 3] rotated: A, B, C
        d = np.take_along_axis(s[sel], order, axis=1)  # [n, 3]
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        p = a + (b - a) * (d[:, 0] / (d[:, 0] - d[:, 1]))[:, None]
        q = a + (c - a) * (d[:, 0] / (d[:, 0] - d[:, 2]))[:, None]
        if k == 1:
            out += [np.stack([p, b, c], axis=1), np.stack([p, c, q], axis=1)]
        else:
            out.append(np.stack([a, p, q], axis=1))
    return np.concatenate(out).reshape(-1, 3, 3)


def clip_mesh(mesh: trimesh.Trimesh, planes: list[Plane]) -> trimesh.Trimesh:
    """The part of ``mesh`` on the kept side of every plane (triangles cut exactly).

    The result is a triangle soup (cut triangles do not share vertices), which is all
    ray casting needs.
    """
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    for origin, normal in planes:
        tri = clip_triangles(tri, np.asarray(origin, dtype=np.float64), np.asarray(normal, dtype=np.float64))
    faces = np.arange(3 * len(tri)).reshape(-1, 3)
    return trimesh.Trimesh(tri.reshape(-1, 3), faces, process=False)


def view_rays(view: View, stride: int = 1) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Origins and directions ``[h * w, 3]`` through every ``stride``-th pixel centre.

    Returns the subsampled grid shape ``(h, w)`` too; row ``i`` of it is image row
    ``i * stride``.
    """
    cam = view.camera
    if np.any(cam.dist):  # skew is fine (rays_from_pixels handles it), distortion is not
        raise MvgnerfError(f"view {view.name} has lens distortion", hint="undistort the images to pinhole first")
    uv = pixel_centers(cam.height, cam.width, dtype=torch.float64)[::stride, ::stride]  # [h, w, 2]
    o, d = rays_from_pixels(uv, torch.as_tensor(cam.K), torch.as_tensor(view.cam_from_world))
    shape = (uv.shape[0], uv.shape[1])
    return o.reshape(-1, 3).numpy(), d.reshape(-1, 3).numpy(), shape


def coverage(mesh: trimesh.Trimesh, view: View, stride: int = 1) -> np.ndarray:
    """bool ``[h, w]``: which (subsampled) pixels of ``view`` see the mesh."""
    origins, directions, shape = view_rays(view, stride)
    if len(mesh.faces) == 0:
        return np.zeros(shape, dtype=bool)
    directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    hit = mesh.ray.intersects_any(origins, directions)
    return np.asarray(hit, dtype=bool).reshape(shape)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union


def silhouette_iou(
    mesh: trimesh.Trimesh,
    views: list[View],
    masks: dict[str, np.ndarray],  # view name -> bool [H, W]
    stride: int = 1,
    clip: list[Plane] | None = None,
) -> dict:
    """Per-view and mean silhouette IoU of ``mesh`` (clipped by ``clip``) against ``masks``.

    Views without a mask are skipped. Returns ``{"iou", "pooled_iou", "extra", "missing",
    "views", "per_view": {name: iou}, "stride", "faces_after_clip"}`` (module doc).
    """
    if clip:
        mesh = clip_mesh(mesh, clip)
    per_view, inter, union, extra, missing, area = {}, 0, 0, 0, 0, 0
    for view in views:
        mask = masks.get(view.name)
        if mask is None:
            continue
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (view.camera.height, view.camera.width):
            raise MvgnerfError(
                f"mask of {view.name} is {mask.shape[1]}x{mask.shape[0]}, the camera is "
                f"{view.camera.width}x{view.camera.height}"
            )
        ref = mask[::stride, ::stride]
        cov = coverage(mesh, view, stride)
        per_view[view.name] = iou(cov, ref)
        inter += np.count_nonzero(cov & ref)
        union += np.count_nonzero(cov | ref)
        extra += np.count_nonzero(cov & ~ref)
        missing += np.count_nonzero(ref & ~cov)
        area += np.count_nonzero(ref)
    if not per_view:
        raise MvgnerfError("no view has a mask: silhouette IoU is undefined")
    return {
        "iou": float(np.mean(list(per_view.values()))),
        "pooled_iou": 1.0 if union == 0 else inter / union,
        "extra": extra / area if area else None,
        "missing": missing / area if area else None,
        "views": len(per_view),
        "per_view": per_view,
        "stride": stride,
        "faces_after_clip": int(len(mesh.faces)),
    }
