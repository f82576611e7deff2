"""Planar fill of textureless holes in depth maps (after ACMP's planar prior).

PatchMatch has no photometric signal inside a textureless patch: its NCC is undefined
there and the filter drops the pixel, so a plain wall or a plain box keeps its outline
and loses its inside. ACMP (Xu & Tao, AAAI 2020) triangulates the reliable pixels in
the image and takes each triangle's plane as a prior for the pixels it covers. Here
that plane is used directly, only where the image carries no texture, and only where
other views agree:

1. **Anchors**: in every ``cell x cell`` block of the map, the estimated pixel nearest
   the block's centre; lifted to 3D, ``X = z K^-1 [u, v, 1]``.
2. **Planes**: a Delaunay triangulation of the anchors in the image. A triangle's plane
   ``n · X = d`` (``n`` facing the camera) is kept when its longest side is at most
   ``max_edge`` of the image's longest side. The anchors' own normals are not checked:
   at the outline of a textureless face, where the anchors lie, they are often far off
   (on the built-in truck's wall, half of them by more than 20 degrees).
3. **Candidates**: an empty pixel whose reference window (``(2 window_radius + 1)^2``
   pixels) has grey variance under ``max_var``, inside a kept triangle, gets the plane's
   depth ``z = d / (n · r)`` (``r = K^-1 [u, v, 1]``, z-depth) and its normal, if ``z``
   lies in the view's depth range.
4. **Multi-view check**: a candidate is kept when at least ``min_consistent`` of its
   source views, their own maps and candidates together, reproject it forward-backward
   within ``max_error`` pixels (COLMAP's geometric consistency). A wrong plane, such as
   one spanning an object and the ground behind it, is a different plane in each view
   and fails this.

Depth is z-depth in the camera frame and normals are camera-frame unit vectors facing
the camera, as in :mod:`mvgnerf.mvs.patchmatch`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from mvgnerf.mvs.cost import pad_sources
from mvgnerf.mvs.geometry import reprojection_error


@dataclass(frozen=True)
class PlanarOptions:
    """Settings of the planar fill of textureless holes (``mvgnerf mvs --planar.*``)."""

    enable: bool = True
    """Fill empty textureless pixels of the geometric maps from planes through their estimated neighbours, where other views agree (ACMP's planar prior); the filled pixels are listed in stereo/planar_masks/NAME.png."""
    cell: int = 6
    """Anchor spacing in map pixels: one estimated pixel per cell x cell block spans the triangulation."""
    window_radius: int = 3
    """Half size of the window whose grey variance decides whether a pixel is textureless."""
    max_var: float = 1e-4
    """A pixel is textureless (and may be filled) when its window's grey variance (grey in [0, 1]) is under this."""
    max_edge: float = 0.5
    """Longest triangle side, as a fraction of the map's longest side."""
    max_error: float = 1.0
    """A source view agrees with a filled pixel when it reprojects it forward-backward within this many pixels."""
    min_consistent: int = 2
    """Keep a filled pixel only when at least this many source views agree with it."""


def window_variance(gray: torch.Tensor, radius: int) -> torch.Tensor:  # [H, W] -> [H, W]
    """Grey variance over the ``(2 radius + 1)^2`` window of every pixel (border windows cut at the image)."""
    k = 2 * radius + 1
    x = gray[None, None].to(torch.float64)
    mean = F.avg_pool2d(x, k, stride=1, padding=radius, count_include_pad=False)
    sq = F.avg_pool2d(x * x, k, stride=1, padding=radius, count_include_pad=False)
    return (sq - mean * mean).clamp(min=0)[0, 0].to(gray.dtype)


def select_anchors(valid: np.ndarray, cell: int) -> tuple[np.ndarray, np.ndarray]:  # [H, W] bool
    """``rows [A], cols [A]``: per ``cell x cell`` block, the valid pixel nearest its centre
    (ties: the first in raster order)."""
    rows, cols = np.nonzero(valid)
    if rows.size == 0:
        return rows, cols
    W_cells = -(-valid.shape[1] // cell)
    block = (rows // cell) * W_cells + cols // cell
    centre = (cell - 1) / 2.0
    dist = (rows % cell - centre) ** 2 + (cols % cell - centre) ** 2
    order = np.lexsort((dist, block))
    _, first = np.unique(block[order], return_index=True)
    pick = order[first]
    return rows[pick], cols[pick]


def triangle_planes(
    X: np.ndarray,  # [A, 3] anchors in the camera frame
    uv: np.ndarray,  # [A, 2] their pixel centres
    simplices: np.ndarray,  # [T, 3] anchor indices
    max_edge_px: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n [T, 3], d [T], ok [T]``: each triangle's plane ``n · X = d`` with ``n`` facing the
    camera (``n · X < 0``, so ``d < 0``) and whether it passes the checks of the module docstring."""
    P = X[simplices]  # [T, 3, 3]
    n = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    norm = np.linalg.norm(n, axis=-1)
    ok = norm > 1e-12
    n = n / np.where(ok, norm, 1.0)[:, None]
    d = (n * P[:, 0]).sum(-1)
    flip = d > 0
    n[flip], d[flip] = -n[flip], -d[flip]
    ok &= d < 0
    Q = uv[simplices]
    edges = np.linalg.norm(Q - np.roll(Q, 1, axis=1), axis=-1).max(-1)
    ok &= edges <= max_edge_px
    return n, d, ok


def planar_candidates(
    depth: np.ndarray,  # [H, W] estimate, 0 = none
    variance: np.ndarray,  # [H, W] window grey variance
    K: np.ndarray,  # [3, 3]
    depth_range: tuple[float, float],
    options: PlanarOptions,
) -> tuple[np.ndarray, np.ndarray]:
    """``depth [H, W], normal [H, W, 3]`` of the candidates (steps 1-3 of the module
    docstring); 0 where a pixel is no candidate. Estimated pixels are never candidates."""
    from scipy.spatial import Delaunay, QhullError

    H, W = depth.shape
    out_d = np.zeros((H, W), np.float32)
    out_n = np.zeros((H, W, 3), np.float32)
    rows, cols = select_anchors(depth > 0, options.cell)
    holes = (depth <= 0) & (variance < options.max_var)
    if rows.size < 3 or not holes.any():
        return out_d, out_n
    uv = np.stack([cols + 0.5, rows + 0.5], -1).astype(np.float64)
    K_inv = np.linalg.inv(K.astype(np.float64))
    rays = np.concatenate([uv, np.ones((uv.shape[0], 1))], -1) @ K_inv.T  # [A, 3], z = 1
    X = rays * depth[rows, cols, None].astype(np.float64)
    try:
        tri = Delaunay(uv)
    except QhullError:  # all anchors on a line
        return out_d, out_n
    n, d, ok = triangle_planes(X, uv, tri.simplices, options.max_edge * max(H, W))
    hr, hc = np.nonzero(holes)
    huv = np.stack([hc + 0.5, hr + 0.5], -1).astype(np.float64)
    t = tri.find_simplex(huv)
    inside = t >= 0
    inside[inside] = ok[t[inside]]
    hr, hc, huv, t = hr[inside], hc[inside], huv[inside], t[inside]
    r = np.concatenate([huv, np.ones((huv.shape[0], 1))], -1) @ K_inv.T
    denom = (n[t] * r).sum(-1)
    z = np.where(denom < -1e-9, d[t] / np.where(denom < -1e-9, denom, -1.0), 0.0)
    good = (z >= depth_range[0]) & (z <= depth_range[1])
    out_d[hr[good], hc[good]] = z[good]
    out_n[hr[good], hc[good]] = n[t[good]]
    return out_d, out_n


def consistent_candidates(
    candidate: np.ndarray,  # [H, W] candidate depth, 0 = none
    K: np.ndarray,  # [3, 3]
    K_src: np.ndarray,  # [V, 3, 3]
    src_from_ref: np.ndarray,  # [V, 3, 4]
    src_depths: list[np.ndarray],  # V x [Hs, Ws]: each source's maps and candidates together
    options: PlanarOptions,
) -> np.ndarray:  # [H, W] bool
    """Which candidates at least ``min_consistent`` sources reproject within ``max_error`` px."""
    H, W = candidate.shape
    keep = np.zeros((H, W), bool)
    rows, cols = np.nonzero(candidate > 0)
    if rows.size == 0 or not src_depths:
        return keep
    f32 = torch.float32
    srcs, sizes = pad_sources([torch.from_numpy(np.ascontiguousarray(s, dtype=np.float32)) for s in src_depths])
    uv = torch.from_numpy(np.stack([cols + 0.5, rows + 0.5], -1)).to(f32)
    Kt = torch.from_numpy(K).to(f32)
    rays = torch.cat([uv, torch.ones(uv.shape[0], 1)], -1) @ torch.linalg.inv(Kt).T
    err = reprojection_error(torch.from_numpy(candidate[rows, cols]).to(f32), rays, uv, Kt,
                             torch.from_numpy(K_src).to(f32), torch.from_numpy(src_from_ref).to(f32),
                             srcs, sizes, options.max_error + 1.0)  # [V, N]
    support = (err <= options.max_error).sum(0).numpy()
    keep[rows, cols] = support >= options.min_consistent
    return keep
