"""The occupancy grid's ops: the point test, and the EMA update around the density.

The grid has ``r^3`` cells of the box ``aabb [2, 3]``, cell ``(i, j, k)`` at index
``(i r + j) r + k``; ``occs [r^3]`` holds each cell's moving maximum of the density
(``-1``: seen by no camera, never occupied) and ``binary [r^3]`` whether it is occupied.
An update (:meth:`~mvgnerf.nerf.occupancy.OccupancyGrid.update`) is
:func:`occupancy_select` (decay the visited cells, a random point in each one to
evaluate), the density at those points, then :func:`occupancy_finish`. The draws are
:mod:`~mvgnerf.nerf.draws` of the cell index, so the kernel and torch pick the same cells.
"""

from __future__ import annotations

import torch

from mvgnerf.nerf.draws import hash32, uniform
from mvgnerf.nerf.ops import load_kernel, use_kernel


def resolution_of(binary: torch.Tensor) -> int:
    r = round(binary.numel() ** (1.0 / 3.0))
    if r**3 != binary.numel():
        raise ValueError(f"an occupancy grid holds resolution^3 cells, not {binary.numel()}")
    return r


def cell_index(x: torch.Tensor, resolution: int, aabb: torch.Tensor) -> torch.Tensor:  # [..., 3] -> [...]
    r = resolution
    ijk = ((x - aabb[0]) / (aabb[1] - aabb[0]) * r).long().clamp(0, r - 1)
    return (ijk[..., 0] * r + ijk[..., 1]) * r + ijk[..., 2]


def cell_points(
    idx: torch.Tensor,  # [N] cell indices
    resolution: int,
    aabb: torch.Tensor,  # [2, 3]
    jitter: torch.Tensor | None = None,  # [N, 3] in [0, 1); None: the centres
) -> torch.Tensor:  # [N, 3]
    r = resolution
    ijk = torch.stack([idx // (r * r), (idx // r) % r, idx % r], dim=-1).to(aabb.dtype)  # [N, 3]
    off = 0.5 if jitter is None else jitter
    return aabb[0] + (ijk + off) / r * (aabb[1] - aabb[0])


def occupancy_query_torch(
    x: torch.Tensor,  # [..., 3]
    binary: torch.Tensor,  # [r^3] bool
    aabb: torch.Tensor,  # [2, 3]
) -> torch.Tensor:  # [...] bool
    """In the box and in an occupied cell."""
    inside = ((x >= aabb[0]) & (x <= aabb[1])).all(dim=-1)
    return binary[cell_index(x, resolution_of(binary), aabb)] & inside


def occupancy_mask_torch(
    origins: torch.Tensor,  # [R, 3]
    directions: torch.Tensor,  # [R, 3]
    t: torch.Tensor,  # [R, S]
    binary: torch.Tensor,  # [r^3] bool
    aabb: torch.Tensor,  # [2, 3]
) -> torch.Tensor:  # [R, S] bool
    return occupancy_query_torch(origins[:, None, :] + t[..., None] * directions[:, None, :], binary, aabb)


def occupancy_mask(origins, directions, t, binary, aabb) -> torch.Tensor:  # [R, S] bool
    """:func:`occupancy_mask_torch` without the ``[R, S, 3]`` points, by the kernel where it runs."""
    if not use_kernel(origins, directions, t, aabb):
        return occupancy_mask_torch(origins, directions, t, binary, aabb)
    return load_kernel().occupancy_mask(origins.contiguous(), directions.contiguous(), t.contiguous(),
                                        binary.contiguous(), aabb.contiguous())


def occupancy_select_torch(
    occs: torch.Tensor,  # [r^3] float, decayed in place
    binary: torch.Tensor,  # [r^3] bool
    aabb: torch.Tensor,  # [2, 3]
    p_uniform: int,
    p_occupied: int,
    seed: int,
    decay: float,
    skip_level: float,
) -> tuple[torch.Tensor, torch.Tensor]:  # idx [E] ascending, x [E, 3]
    """Visits cell ``c`` when draw 0 < ``p_uniform`` or (``c`` occupied and draw 1 <
    ``p_occupied``) (24-bit thresholds); a visited seen cell decays in place (``occs *=
    decay``); returns those whose decayed value is ``<= skip_level`` and a random point
    in each (draws 2..4 as the jitter)."""
    r = resolution_of(occs)
    cells = torch.arange(r**3, device=occs.device)
    visit = (hash32(cells, seed, 0) >> 8 < p_uniform) | (binary & (hash32(cells, seed, 1) >> 8 < p_occupied))
    idx = torch.nonzero(visit & (occs >= 0)).flatten()
    decayed = occs[idx] * decay
    occs[idx] = decayed
    idx = idx[decayed <= skip_level]
    jitter = torch.stack([uniform(idx, seed, k, occs.dtype) for k in (2, 3, 4)], dim=-1)
    return idx, cell_points(idx, r, aabb, jitter)


def occupancy_select(occs, binary, aabb, p_uniform: int, p_occupied: int, seed: int, decay: float,
                     skip_level: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`occupancy_select_torch` by the kernel where it runs."""
    if not use_kernel(occs, aabb):
        return occupancy_select_torch(occs, binary, aabb, p_uniform, p_occupied, seed, decay, skip_level)
    return tuple(load_kernel().occupancy_select(occs, binary, aabb.contiguous(), p_uniform, p_occupied, seed,
                                                decay, skip_level))


def occupancy_finish_torch(
    occs: torch.Tensor,  # [r^3], updated in place
    idx: torch.Tensor,  # [E] duplicate-free
    sigma: torch.Tensor,  # [E]
    threshold: float,
) -> torch.Tensor:  # [r^3] bool
    """``occs[idx] = max(occs[idx], σ)``; occupied: ``occs > min(mean of the seen cells, threshold)``."""
    occs[idx] = torch.maximum(occs[idx], sigma)
    valid = occs >= 0
    mean = occs[valid].double().mean().item() if valid.any() else 0.0
    return (occs > torch.tensor(min(mean, threshold), dtype=occs.dtype)) & valid


def occupancy_finish(occs, idx, sigma, threshold: float) -> torch.Tensor:
    """:func:`occupancy_finish_torch` by the kernel where it runs (the mean summed in double, in blocks)."""
    if not use_kernel(occs, sigma):
        return occupancy_finish_torch(occs, idx, sigma, threshold)
    return load_kernel().occupancy_finish(occs, idx.contiguous(), sigma.contiguous(), threshold)
