"""The sampler's candidates: stratified samples with counter-based draws.

``t[r, i] = near_r + (i + u_{r,i}) (far_r - near_r) / S`` with ``u_{r,i}`` the uniform of
counter ``r S + i`` under ``seed`` (:mod:`~mvgnerf.nerf.draws`): the same numbers in the
kernel (no ``[R, S]`` random tensor: 4x faster than torch's generator) and in torch.
"""

from __future__ import annotations

import torch

from mvgnerf.nerf.draws import uniform
from mvgnerf.nerf.ops import load_kernel, use_kernel
from mvgnerf.nerf.rendering import stratified_samples


def stratified_torch(
    near: torch.Tensor,  # [R]
    far: torch.Tensor,  # [R]
    num: int,
    seed: int,
) -> torch.Tensor:  # [R, num]
    R = near.shape[0]
    u = uniform(torch.arange(R * num, device=near.device), seed, 0, near.dtype).view(R, num)
    return stratified_samples(near, far, num, u)


def stratified(near, far, num: int, seed: int) -> torch.Tensor:  # [R, num]
    """:func:`stratified_torch` by the kernel where it runs."""
    if not use_kernel(near, far):
        return stratified_torch(near, far, num, seed)
    return load_kernel().stratified(near.contiguous(), far.contiguous(), num, seed)
