"""Mesh from depth maps by TSDF fusion: the project's own dense volume, no system library.

What nerfstudio's ``ns-export tsdf`` does: each view's z-depth map (world units, ``0`` =
nothing there) is back-projected with its camera and integrated into a truncated signed
distance volume; the mesh is its zero level set. ``mvgnerf mesh --from renders`` fuses the
trained field's renders of the training views (``mvgnerf render --views train --depth median``), so
the surface comes from where the field's *rendered* depth puts it, which volume rendering
trains, rather than from a density level ``tau`` it never sees.

The maths, per voxel centre ``p`` and view (Open3D's ``UniformTSDFVolume``, which the tests
use as the independent reference where it imports):

* ``p_c = R p + t``; skipped unless ``z_c > 0`` and ``p_c`` projects into pixel ``(i, j)`` of
  the map (``u = f_x x_c / z_c + c_x`` in COLMAP's convention, pixel ``i`` covers ``[i, i + 1)``);
* ``sdf = (d_ij - z_c) |r_ij|``, the z-depth difference along the pixel centre's ray
  ``r_ij = K^-1 (i + 0.5, j + 0.5, 1)``; skipped where there is no depth or ``sdf <= -trunc``;
* ``tsdf <- (tsdf w + min(1, sdf / trunc)) / (w + 1)``, the colour likewise, ``w <- w + 1``.

The mesh is marching cubes at ``tsdf = 0`` over the cubes whose eight corners were all
observed (``w > 0``); a vertex's colour is the colour grid interpolated along its edge.

Conventions: cameras are COLMAP's (``cam_from_world [3, 4]``, ``K`` with pixel ``(i, j)``'s
centre at ``(i + 0.5, j + 0.5)``); the grid ``[X, Y, Z]`` is indexed ``(x, y, z)``, voxel
``(a, b, c)`` centred at ``origin + (a + 0.5, b + 0.5, c + 0.5) voxel``.

:func:`integrate` runs the C++ kernel (``csrc/tsdf.cpp``, built by :mod:`mvgnerf.ext`) and
falls back to :func:`integrate_torch`, its pure-torch reference, where the kernel is
unavailable.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mvgnerf import ext
from mvgnerf.errors import MvgnerfError

NAME = "tsdf"
NAMESPACE = "mvgnerf_mesh"
SOURCE = Path(__file__).resolve().parent / "csrc" / f"{NAME}.cpp"
EXTRA_FLAGS = ("-fopenmp", "-fno-math-errno", "-ffp-contract=off")  # the torch path's rounding


@dataclass(frozen=True)
class DepthView:
    K: np.ndarray  # [3, 3]
    cam_from_world: np.ndarray  # [3, 4]
    depth: np.ndarray  # [H, W] world z-depth, 0 = none
    rgb: np.ndarray | None = None  # [H, W, 3] in [0, 1]


@dataclass
class Volume:
    """A dense TSDF grid: ``tsdf``, ``weight [X, Y, Z]``, ``color [X, Y, Z, 3]`` or None."""

    origin: np.ndarray  # [3] world, corner of voxel (0, 0, 0)
    voxel: float
    trunc: float
    tsdf: torch.Tensor  # [X, Y, Z] float32, 1 where unobserved
    weight: torch.Tensor  # [X, Y, Z] float32
    color: torch.Tensor | None  # [X, Y, Z, 3] float32

    @classmethod
    def empty(cls, origin, voxel: float, shape: tuple[int, int, int], trunc: float, color: bool) -> Volume:
        return cls(np.asarray(origin, dtype=np.float64), float(voxel), float(trunc),
                   torch.ones(shape, dtype=torch.float32), torch.zeros(shape, dtype=torch.float32),
                   torch.zeros((*shape, 3), dtype=torch.float32) if color else None)


def load_kernel():
    """``torch.ops.mvgnerf_mesh`` (``tsdf_integrate``), or ``None`` (pure-torch fallback)."""
    return ext.load(NAME, SOURCE, NAMESPACE, EXTRA_FLAGS)


def _view_tensors(view: DepthView, color: bool):
    depth = torch.from_numpy(np.ascontiguousarray(view.depth, dtype=np.float32))
    if depth.dim() != 2:
        raise MvgnerfError(f"a depth map must be [H, W], got {tuple(depth.shape)}")
    rgb = (torch.from_numpy(np.ascontiguousarray(np.clip(view.rgb, 0, 1), dtype=np.float32)) if color
           else torch.zeros(0, dtype=torch.float32))
    K = torch.as_tensor(np.asarray(view.K, dtype=np.float64))
    P = torch.as_tensor(np.asarray(view.cam_from_world, dtype=np.float64)[:3, :4].copy())
    return depth, rgb, K, P


def integrate(volume: Volume, view: DepthView, use_kernel: bool | None = None) -> None:
    """Integrate one view into ``volume`` in place (the kernel where available)."""
    color = volume.color is not None
    kernel = load_kernel() if use_kernel is not False else None
    if use_kernel and kernel is None:
        raise MvgnerfError("the TSDF kernel is unavailable here (see the message above)")
    if kernel is None:
        integrate_torch(volume, view)
        return
    depth, rgb, K, P = _view_tensors(view, color)
    kernel.tsdf_integrate(volume.tsdf, volume.weight, volume.color if color else torch.zeros(0), depth, rgb, K, P,
                          torch.as_tensor(volume.origin), volume.voxel, volume.trunc, torch.get_num_threads())


def integrate_torch(volume: Volume, view: DepthView, slab: int = 16) -> None:
    """The reference of :func:`integrate`: the same maths vectorised over ``slab`` x-planes at a time."""
    color = volume.color is not None
    depth, rgb, K, P = _view_tensors(view, color)
    H, W = depth.shape
    X, Y, Z = volume.tsdf.shape
    o, v = torch.as_tensor(volume.origin), volume.voxel
    fx, cx, fy, cy = float(K[0, 0]), float(K[0, 2]), float(K[1, 1]), float(K[1, 2])
    py = (o[1] + (torch.arange(Y, dtype=torch.float64) + 0.5) * v)[:, None]  # [Y, 1]
    pz = (o[2] + (torch.arange(Z, dtype=torch.float64) + 0.5) * v)[None, :]  # [1, Z]
    flat_depth = depth.reshape(-1)
    for x0 in range(0, X, slab):
        x1 = min(X, x0 + slab)
        px = (o[0] + (torch.arange(x0, x1, dtype=torch.float64) + 0.5) * v)[:, None, None]  # [S, 1, 1]
        zc = (P[2, 0] * px + P[2, 1] * py + P[2, 3]) + P[2, 2] * pz  # [S, Y, Z]
        inv = 1.0 / zc
        u = fx * (((P[0, 0] * px + P[0, 1] * py + P[0, 3]) + P[0, 2] * pz) * inv) + cx
        vv = fy * (((P[1, 0] * px + P[1, 1] * py + P[1, 3]) + P[1, 2] * pz) * inv) + cy
        ok = (zc > 0) & (u >= 0) & (u < W) & (vv >= 0) & (vv < H)
        idx = ok.nonzero(as_tuple=True)
        iu, iv = u[idx].floor().long(), vv[idx].floor().long()
        d = flat_depth[iv * W + iu].double()
        ru, rv = (iu.double() + 0.5 - cx) / fx, (iv.double() + 0.5 - cy) / fy
        sdf = (d - zc[idx]) * torch.sqrt(1.0 + ru * ru + rv * rv)
        keep = (d > 0) & torch.isfinite(d) & (sdf > -volume.trunc)
        cell = tuple(i[keep] for i in idx)
        cell = (cell[0] + x0, cell[1], cell[2])
        f = torch.clamp(sdf[keep] / volume.trunc, max=1.0).float()
        w = volume.weight[cell]
        volume.tsdf[cell] = (volume.tsdf[cell] * w + f) / (w + 1.0)
        if color:
            pix = (iv * W + iu)[keep]
            c = rgb.reshape(-1, 3)[pix]
            volume.color[cell] = (volume.color[cell] * w[:, None] + c) / (w[:, None] + 1.0)
        volume.weight[cell] = w + 1.0


def extract_mesh(volume: Volume) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``vertices [V, 3]`` (world), ``faces [F, 3]``, ``colors [V, 3]`` or None: the zero level of
    the cubes whose eight corners were all observed."""
    import mcubes

    tsdf = volume.tsdf.numpy()
    seen = volume.weight.numpy() > 0
    if min(tsdf.shape) < 2 or not seen.any():
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), None if volume.color is None else np.zeros((0, 3))
    # mcubes takes values above the level as inside: negate so the faces face the free space
    v, f = mcubes.marching_cubes(-tsdf, 0.0)
    v, f = np.asarray(v, dtype=np.float64).reshape(-1, 3), np.asarray(f, dtype=np.int64).reshape(-1, 3)
    if len(f):
        cube = np.floor(v[f].mean(axis=1)).astype(np.int64)  # [F, 3] the cube holding the face
        cube = np.clip(cube, 0, np.array(seen.shape) - 2)
        ok = np.ones(len(f), dtype=bool)
        for corner in np.ndindex(2, 2, 2):
            c = cube + corner
            ok &= seen[c[:, 0], c[:, 1], c[:, 2]]
        f = f[ok]
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    v, f = v[used], remap[f]
    colors = None if volume.color is None else _interpolate(volume.color.numpy(), v)
    return volume.origin + (v + 0.5) * volume.voxel, f, colors


def _interpolate(grid: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Trilinear ``grid [X, Y, Z, C]`` at index coordinates ``points [V, 3]`` -> ``[V, C]``."""
    hi = np.array(grid.shape[:3]) - 1
    p0 = np.clip(np.floor(points).astype(np.int64), 0, np.maximum(hi - 1, 0))
    r = np.clip(points - p0, 0.0, 1.0)
    out = np.zeros((len(points), grid.shape[3]))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = ((r[:, 0] if dx else 1 - r[:, 0]) * (r[:, 1] if dy else 1 - r[:, 1])
                     * (r[:, 2] if dz else 1 - r[:, 2]))
                i = np.minimum(p0 + [dx, dy, dz], hi)
                out += w[:, None] * grid[i[:, 0], i[:, 1], i[:, 2]]
    return out


def fuse_depth_maps(
    views: Iterable[DepthView],
    box_min: np.ndarray,  # [3] world
    box_max: np.ndarray,  # [3] world
    resolution: int = 256,
    trunc_voxels: float = 4.0,
    use_kernel: bool | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``vertices [V, 3]``, ``faces [F, 3]``, vertex ``colors [V, 3]`` (None without rgb) of the
    fused surface, in world units. Voxels are cubes of the box's longest side over
    ``resolution``, covering the box; the TSDF is truncated at ``trunc_voxels`` voxels."""
    views = list(views)
    color = bool(views) and all(v.rgb is not None for v in views)
    box_min, box_max = np.asarray(box_min, dtype=np.float64), np.asarray(box_max, dtype=np.float64)
    if not (resolution >= 2 and np.all(box_max > box_min)):
        raise MvgnerfError(f"TSDF fusion needs a box with max > min and a resolution >= 2, got "
                           f"{box_min} .. {box_max} at {resolution}")
    voxel = float((box_max - box_min).max()) / resolution
    shape = tuple(int(n) for n in np.clip(np.ceil((box_max - box_min) / voxel - 1e-9), 2, None))
    volume = Volume.empty(box_min, voxel, shape, trunc_voxels * voxel, color)
    for view in views:
        integrate(volume, view, use_kernel)
    return extract_mesh(volume)
