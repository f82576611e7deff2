"""The normals' ops: which packed samples get a normal, and their central differences.

``N̂ = Σ w n`` with ``n = -∇σ/|∇σ|`` (:mod:`mvgnerf.nerf.model`). :func:`top_weights`
picks each ray's ``k`` heaviest samples above ``w_min``; :func:`fd_points` makes the six
points ``x ± h e_k`` of each (point-major: row ``6 p + j``, ``j = 0..2``: ``+h e_j``,
``3..5``: ``-h e_j``) as ``x01`` and ``inside``, so the field evaluates them in one call;
:func:`~mvgnerf.nerf.rendering.density_gradient_fd` is the generic function.
"""

from __future__ import annotations

import torch

from mvgnerf.nerf.ops import load_kernel, use_kernel
from mvgnerf.nerf.rendering import packed_ray_starts


def top_weights_torch(
    weights: torch.Tensor,  # [N] packed, by ray
    ray_indices: torch.Tensor,  # [N] non-decreasing
    num_rays: int,
    k: int,
    w_min: float,
    use: torch.Tensor | None = None,  # [R] bool: rays to select on (None: all)
) -> torch.Tensor:  # [M] by ray, heaviest first
    """A sort by ``(ray, -w)`` (ties: the earlier sample, as the sort is stable)."""
    cand = weights > w_min
    if use is not None:
        cand &= use[ray_indices]
    idx = torch.nonzero(cand).flatten()
    r = ray_indices[idx]
    # sort by (ray, -w): w in (0, 1], so r * 2 - w orders both (float64 keeps the rays apart)
    order = torch.argsort(r.double() * 2.0 - weights[idx].double(), stable=True)
    idx, r = idx[order], r[order]
    rank = torch.arange(len(r), device=weights.device) - packed_ray_starts(r, num_rays)
    return idx[rank < k]


def top_weights(weights, ray_indices, num_rays: int, k: int, w_min: float,
                use: torch.Tensor | None = None) -> torch.Tensor:
    """Indices ``[M]`` of each ray's ``k`` largest weights above ``w_min`` (on the rays
    with ``use``), by ray, heaviest first: the points whose normals enter ``N̂``."""
    if not use_kernel(weights):
        return top_weights_torch(weights, ray_indices, num_rays, k, w_min, use)
    no_use = torch.empty(0, dtype=torch.bool)
    return load_kernel().top_weights(weights.contiguous(), ray_indices.contiguous(), num_rays,
                                     no_use if use is None else use.contiguous(), float(w_min), int(k))


def fd_points_torch(
    x: torch.Tensor,  # [P, 3]
    h: float,
    aabb: torch.Tensor,  # [2, 3]
) -> tuple[torch.Tensor, torch.Tensor]:  # x01 [6P, 3], inside [6P]
    eye = torch.eye(3, device=x.device, dtype=x.dtype) * h
    v = (x[:, None, :] + torch.cat([eye, -eye])[None]).reshape(-1, 3)  # [6P, 3]
    inside = ((v >= aabb[0]) & (v <= aabb[1])).all(dim=-1)
    return ((v - aabb[0]) / (aabb[1] - aabb[0])).clamp(0.0, 1.0), inside


def fd_points(x, h: float, aabb) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`fd_points_torch` by the kernel where it runs."""
    if not use_kernel(x, aabb):
        return fd_points_torch(x, h, aabb)
    return tuple(load_kernel().fd_points(x.contiguous(), float(h), aabb.contiguous()))
