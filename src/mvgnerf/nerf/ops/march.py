"""The fast sampler's march: occupancy, intervals and early stop in one pass.

Given the candidates ``t [R, S]`` of each ray's ``[near, far]``:

* a candidate is *occupied* when ``far > near`` and its point lies in an occupied cell
  of the grid (:func:`~mvgnerf.nerf.ops.occupancy.occupancy_query_torch`);
* intervals as :func:`~mvgnerf.nerf.rendering.sample_intervals`, ``δ_i = (end_i - start_i) |d|``;
* the density runs front to back in rounds of ``width`` occupied samples per ray, over
  the rays whose transmittance is still above ``eps``; a sample is *kept* when it was
  evaluated and ``T_i = exp(-Σ_{j<i} σ_j δ_j) > eps`` (nerfacc's ``early_stop_eps``).
  ``T_i`` is a prefix sum, so the samples kept are exactly those of one pass over every
  occupied sample, which evaluates many more densities behind surfaces.

The density comes from a :class:`~mvgnerf.nerf.ops.hash_mlp.DensityEvaluator` (the
field's), so the march does not know the field's layers. With ``save`` the kernel keeps
the evaluator's activations of every evaluated sample for
:func:`~mvgnerf.nerf.ops.hash_mlp.head_forward` (the kept samples point at their rows
instead of being copied out).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from mvgnerf.nerf.ops.hash_mlp import DensityEvaluator, MarchState
from mvgnerf.nerf.ops.occupancy import occupancy_query_torch
from mvgnerf.nerf.rendering import render_weights, sample_intervals


SAVE_NONE, SAVE_LAST, SAVE_ALL = 0, 1, 2  # what the march keeps of the density pass


class Marched(NamedTuple):
    idx: torch.Tensor  # [N] flat indices into [R, S], ascending
    delta: torch.Tensor  # [N] the kept samples' intervals
    state: MarchState | None  # from the kernel: the kept points, and with save its activations


@torch.no_grad()
def march_torch(
    origins: torch.Tensor,  # [R, 3]
    directions: torch.Tensor,  # [R, 3]
    t: torch.Tensor,  # [R, S]
    near: torch.Tensor,  # [R]
    far: torch.Tensor,  # [R]
    binary: torch.Tensor,  # [r^3] bool
    aabb: torch.Tensor,  # [2, 3]
    density: Callable[[torch.Tensor], torch.Tensor],  # x01 [M, 3] -> sigma [M]
    eps: float,
    width: int,
) -> Marched:
    """The reference of :func:`march` (no state)."""
    R, S = t.shape
    x = origins[:, None, :] + t[..., None] * directions[:, None, :]  # [R, S, 3]
    inside = ((x >= aabb[0]) & (x <= aabb[1])).all(dim=-1)
    x01 = ((x - aabb[0]) / (aabb[1] - aabb[0])).clamp(0.0, 1.0)
    mask = occupancy_query_torch(x, binary, aabb) & (far > near)[:, None]  # [R, S]
    starts, ends = sample_intervals(t, near, far)
    deltas = (ends - starts) * directions.norm(dim=-1, keepdim=True)  # [R, S]
    if eps > 0:
        rank = torch.cumsum(mask, dim=-1, dtype=torch.int32) - 1  # among the ray's occupied samples
        sigma = torch.zeros(R * S, device=t.device, dtype=t.dtype)
        evaluated = torch.zeros_like(mask)
        active = torch.ones(R, dtype=torch.bool, device=t.device)
        for lo in range(0, S, width):
            sel = mask & (rank >= lo) & (rank < lo + width) & active[:, None]
            idx = torch.nonzero(sel.reshape(-1)).flatten()
            if idx.numel() == 0:
                break
            sigma[idx] = density(x01.reshape(-1, 3)[idx]) * inside.reshape(-1)[idx]
            evaluated |= sel
            optical = (sigma.view(R, S) * deltas).sum(dim=-1)
            active &= torch.exp(-optical) > eps
        _, trans = render_weights(sigma.view(R, S), deltas)
        mask = evaluated & (trans > eps)
    idx = torch.nonzero(mask.reshape(-1)).flatten()
    return Marched(idx, deltas.reshape(-1)[idx], None)


@torch.no_grad()
def march(
    origins: torch.Tensor,  # [R, 3]
    directions: torch.Tensor,  # [R, 3]
    t: torch.Tensor,  # [R, S]
    near: torch.Tensor,  # [R]
    far: torch.Tensor,  # [R]
    binary: torch.Tensor,  # [r^3] bool
    aabb: torch.Tensor,  # [2, 3]
    density: DensityEvaluator,
    eps: float,
    width: int,
    save: bool | int = False,
) -> Marched:
    """The kept samples of ``t``, by the kernel where the evaluator's tensors allow it
    (with its :class:`MarchState`: the kept points, and with ``save`` the activations),
    else :func:`march_torch` (no state). ``save``: False / :data:`SAVE_NONE`; True /
    :data:`SAVE_ALL`, every density layer's input (the fused backward needs them);
    :data:`SAVE_LAST`, the last layer's only, all that :func:`head_forward` reads
    (rendering: 64 of the 96 floats per sample with the default layers)."""
    if not density.use_kernel(origins, directions, t, near, far):
        return march_torch(origins, directions, t, near, far, binary, aabb, density, eps, width)
    from mvgnerf.nerf.ops import load_kernel

    level = SAVE_ALL if save is True else SAVE_NONE if save is False else int(save)
    dnorm = directions.norm(dim=-1)
    idx, delta, x01, inside, rows, *stores = load_kernel().march(
        origins.contiguous(), directions.contiguous(), t.contiguous(), near.contiguous(), far.contiguous(),
        dnorm.contiguous(), binary.contiguous(), aabb.contiguous(), density.kernel_object(), float(eps), int(width),
        level)
    return Marched(idx, delta, MarchState(x01, inside, rows, stores if level else []))
