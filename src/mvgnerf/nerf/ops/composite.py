"""Packed volume rendering: colour, depth, opacity and weights of packed samples.

Per ray, samples in order: ``τ_i = σ_i δ_i``, ``T_i = exp(-Σ_{j<i} τ_j)``, ``w_i = T_i
(1 - exp(-τ_i))``; ``C = Σ w c``, ``D = Σ w t``, ``A = Σ w``. The kernel's backward, with
``a_i = ∂L/∂w_i = g_C·c_i + g_D t_i + g_A + g_w_i``: ``∂L/∂τ_i = a_i T_{i+1} - Σ_{k>i} a_k
w_k`` (``T_{i+1} = T_i - w_i``) and ``∂L/∂c_i = w_i g_C``. The reference is
:func:`~mvgnerf.nerf.rendering.render_weights_packed` then
:func:`~mvgnerf.nerf.rendering.accumulate_packed`, differentiated by autograd.
"""

from __future__ import annotations

import torch

from mvgnerf.nerf.ops import load_kernel, use_kernel
from mvgnerf.nerf.rendering import accumulate_packed, render_weights_packed

Composited = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]  # C [R, 3], D [R], A [R], w [N]


def composite_packed_torch(
    sigma: torch.Tensor,  # [N] >= 0
    rgb: torch.Tensor,  # [N, 3]
    deltas: torch.Tensor,  # [N]
    t: torch.Tensor,  # [N]
    ray_indices: torch.Tensor,  # [N] int64, non-decreasing
    num_rays: int,
) -> Composited:
    w, _ = render_weights_packed(sigma, deltas, ray_indices, num_rays)
    return (accumulate_packed(w, rgb, ray_indices, num_rays), accumulate_packed(w, t, ray_indices, num_rays),
            accumulate_packed(w, None, ray_indices, num_rays), w)


class _CompositePacked(torch.autograd.Function):
    """The kernel's packed compositing (forward and backward in one pass each)."""

    @staticmethod
    def forward(ctx, sigma, rgb, deltas, t, ray_indices, num_rays):
        C, D, A, w, T = load_kernel().composite_forward(sigma, rgb, deltas, t, ray_indices, num_rays)
        ctx.save_for_backward(sigma, rgb, deltas, t, ray_indices, w, T)
        ctx.num_rays = num_rays
        return C, D, A, w

    @staticmethod
    def backward(ctx, g_C, g_D, g_A, g_w):
        sigma, rgb, deltas, t, ray_indices, w, T = ctx.saved_tensors
        R = ctx.num_rays

        def grad(g, shape):
            return torch.zeros(shape, dtype=sigma.dtype) if g is None else g.contiguous()

        g_w = torch.empty(0) if g_w is None else g_w.contiguous()
        g_sigma, g_rgb = load_kernel().composite_backward(
            grad(g_C, (R, 3)), grad(g_D, (R,)), grad(g_A, (R,)), g_w, sigma, rgb, deltas, t, ray_indices, w, T, R)
        return g_sigma, g_rgb, None, None, None, None


def composite_packed(sigma, rgb, deltas, t, ray_indices, num_rays: int) -> Composited:
    """:func:`composite_packed_torch`, by the kernel's fused forward and backward where it runs."""
    if not use_kernel(sigma, rgb, deltas, t):
        return composite_packed_torch(sigma, rgb, deltas, t, ray_indices, num_rays)
    return _CompositePacked.apply(*(x.contiguous() for x in (sigma, rgb, deltas, t)), ray_indices.contiguous(),
                                  num_rays)
