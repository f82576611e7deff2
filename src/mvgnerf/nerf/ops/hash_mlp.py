"""The hash-grid MLP: multiresolution hash encoding, density MLP and colour MLP.

The function it computes (``csrc/hash_mlp.cpp`` and the references here)::

    enc   = hash_encode(x01)                 [N, L F]
    g     = density(enc)                     [N, G]    ReLU between layers, raw outputs
    sigma = clamped_exp(g[:, 0])             [N]       exp(min(g_0, 15)), 0 gradient on the clamp
    rgb   = sigmoid(color([g, sh]))          [N, 3]    sh [N, 16]: the direction's harmonics

Ops: :func:`hash_encode`, :func:`field_forward` (values, and the fused backward as its
autograd), :func:`head_forward` (the field after the density MLP's hidden layers, from
the activations the march saved) and :class:`DensityEvaluator` (the density half, what
the march evaluates). References: :func:`hash_encode_torch`, :func:`field_forward_torch`
(for both field ops: ``head_forward`` computes the same function of the parameters).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mvgnerf.nerf.ops import load_kernel, use_kernel

HASH_PRIMES = (1, 2654435761, 805459861)
MAX_LOG_SIGMA = 15.0


@dataclass(frozen=True)
class HashGrid:
    """The encoding's parameters: ``table [L T, F]`` (level ``l``'s rows ``[l T, (l + 1) T)``),
    ``res [L]`` int64 (``resolutions``, the same as a list) and ``T`` rows per level (a power of two)."""

    table: torch.Tensor
    res: torch.Tensor
    resolutions: Sequence[int]
    T: int


@dataclass(frozen=True)
class Mlp:
    """A ReLU MLP's ``weights [out, in]`` and ``biases [out]``, layer by layer (no activation after the last)."""

    weights: Sequence[torch.Tensor]
    biases: Sequence[torch.Tensor]

    def params(self) -> list[torch.Tensor]:
        return [p for wb in zip(self.weights, self.biases) for p in wb]

    def __len__(self) -> int:
        return len(self.weights)


def clamped_exp(x: torch.Tensor) -> torch.Tensor:
    """``exp(min(x, MAX_LOG_SIGMA))``; autograd gives its true gradient (0 on the clamp)."""
    return torch.exp(x.clamp(max=MAX_LOG_SIGMA))


def mlp_torch(mlp: Mlp, x: torch.Tensor) -> torch.Tensor:  # [N, in] -> [N, out]
    for i, (w, b) in enumerate(zip(mlp.weights, mlp.biases)):
        x = torch.nn.functional.linear(x, w, b)
        if i + 1 < len(mlp):
            x = torch.relu(x)
    return x


# --------------------------------------------------------------------- encoding
def hash_encode_torch(
    x01: torch.Tensor,  # [N, 3] in [0, 1]
    table: torch.Tensor,  # [L * T, F]
    resolutions: Sequence[int],
    table_size: int,
) -> torch.Tensor:  # [N, L F]
    """Trilinear interpolation in every level of a multiresolution hash grid.

    Level ``l`` has ``res_l + 1`` vertices per axis at ``x01 * res_l``; levels whose
    ``(res_l + 1)^3`` vertices fit the table are indexed densely, the others with
    instant-ngp's spatial hash ``(i * 1) ^ (j * 2654435761) ^ (k * 805459861) mod T``.
    Twice differentiable in ``x01``.
    """
    corners = torch.tensor(
        [[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], device=x01.device
    )  # [8, 3]
    feats = []
    for level, res in enumerate(resolutions):
        p = x01 * res  # [N, 3]
        p0 = torch.floor(p.detach()).clamp(0, res - 1)
        f = p - p0  # [N, 3]
        ijk = p0.long()[:, None, :] + corners  # [N, 8, 3]
        side = res + 1
        if side**3 <= table_size:
            idx = ijk[..., 0] + side * (ijk[..., 1] + side * ijk[..., 2])
        else:
            idx = (ijk[..., 0] * HASH_PRIMES[0]) ^ (ijk[..., 1] * HASH_PRIMES[1]) ^ (ijk[..., 2] * HASH_PRIMES[2])
            idx = idx & (table_size - 1)
        w = torch.where(corners.bool(), f[:, None, :], 1.0 - f[:, None, :]).prod(dim=-1)  # [N, 8]
        vals = table[level * table_size + idx]  # [N, 8, F]
        feats.append((w[..., None] * vals).sum(dim=1))  # [N, F]
    return torch.cat(feats, dim=-1)


def hash_encode(x01: torch.Tensor, grid: HashGrid) -> torch.Tensor:  # [N, 3] -> [N, L F], no gradient
    """:func:`hash_encode_torch` by the kernel where it runs (values only)."""
    if use_kernel(x01, grid.table) and not torch.is_grad_enabled():
        return load_kernel().hash_encode(x01.contiguous(), grid.table, grid.res, grid.T)
    return hash_encode_torch(x01, grid.table, grid.resolutions, grid.T)


# ------------------------------------------------------------------------ field
def field_forward_torch(
    x01: torch.Tensor,  # [N, 3]
    sh: torch.Tensor | None,  # [N, 16]; None: density only
    grid: HashGrid,
    density: Mlp,
    color: Mlp | None,
) -> tuple[torch.Tensor, torch.Tensor | None]:  # sigma [N], rgb [N, 3] or None
    """The reference of :func:`field_forward` and :func:`head_forward` (twice differentiable)."""
    g = mlp_torch(density, hash_encode_torch(x01, grid.table, grid.resolutions, grid.T))
    sigma = clamped_exp(g[:, 0])
    if color is None:
        return sigma, None
    return sigma, torch.sigmoid(mlp_torch(color, torch.cat([g, sh], dim=-1)))


class _FusedField(torch.autograd.Function):
    """The kernel as an autograd function (first derivatives only). With
    ``dens_acts = (ray, rows, *stores)`` (the march's saved inputs of the density
    layers, sample n's in row ``rows[n]`` of each store) the forward evaluates only the
    rest of the field (``head_forward``); the backward is the same."""

    @staticmethod
    def forward(ctx, x01, sh, res, table_size, n_dens, n_col, color, dens_acts, table, *params):
        # with dens_acts = (ray [N], density-layer inputs...), sh is per ray [R, 16]
        ops = load_kernel()
        dens_w, dens_b = list(params[0 : 2 * n_dens : 2]), list(params[1 : 2 * n_dens : 2])
        col_w = list(params[2 * n_dens :: 2]) if color else []
        col_b = list(params[2 * n_dens + 1 :: 2]) if color else []
        rows = torch.empty(0, dtype=torch.long)
        if dens_acts is not None:
            ray, rows, *acts = dens_acts
            out = ops.head_forward(acts[-1], sh, ray, rows, dens_w[-1], dens_b[-1], col_w, col_b)
            sigma, rgb, saved = out[0], out[1], [*acts, *out[2:]]
        else:
            save = torch.is_grad_enabled() or any(ctx.needs_input_grad)
            out = ops.field_forward(x01, sh, table, res, table_size, dens_w, dens_b, col_w, col_b, color, save)
            sigma, rgb, saved = out[0], out[1], out[2:]
        ctx.meta = (table_size, n_dens, n_col, color)
        ctx.save_for_backward(x01, sigma, rgb, res, table, rows, *params, *saved)
        ctx.n_params = len(params)
        return sigma, rgb

    @staticmethod
    def backward(ctx, g_sigma, g_rgb):
        table_size, n_dens, n_col, color = ctx.meta
        saved = ctx.saved_tensors
        x01, sigma, rgb, res, table, rows = saved[:6]
        params = saved[6 : 6 + ctx.n_params]
        acts = list(saved[6 + ctx.n_params :])
        dens_w, dens_b = list(params[0 : 2 * n_dens : 2]), list(params[1 : 2 * n_dens : 2])
        col_w = list(params[2 * n_dens :: 2]) if color else []
        col_b = list(params[2 * n_dens + 1 :: 2]) if color else []
        g_sigma = torch.zeros_like(sigma) if g_sigma is None else g_sigma.contiguous()
        if color:
            g_rgb = torch.zeros_like(rgb) if g_rgb is None else g_rgb.contiguous()
        else:
            g_rgb = torch.empty(0)
        grads = load_kernel().field_backward(
            x01, g_sigma, g_rgb, sigma, rgb, acts, rows, table, res, table_size, dens_w, dens_b, col_w, col_b, color
        )
        return (None, None, None, None, None, None, None, None, *grads)


def field_forward(
    x01: torch.Tensor,  # [N, 3]
    sh: torch.Tensor | None,  # [N, 16]; None: density only
    grid: HashGrid,
    density: Mlp,
    color: Mlp | None,
) -> tuple[torch.Tensor, torch.Tensor | None]:  # sigma [N], rgb [N, 3] or None
    """The field at ``x01`` by the kernel (first derivatives through its fused backward),
    else :func:`field_forward_torch`. The caller decides where twice-differentiable
    values are needed (they take the reference)."""
    if not use_kernel(x01, grid.table):
        return field_forward_torch(x01, sh, grid, density, color)
    x01 = x01.contiguous()
    shc = sh.contiguous() if color is not None else torch.empty(0)
    cols = color if color is not None else Mlp([], [])
    if not torch.is_grad_enabled():
        # inference: nothing to save for a backward. Inside the autograd Function grad mode
        # is always off and needs_input_grad holds even under no_grad, so it cannot tell.
        out = load_kernel().field_forward(x01, shc, grid.table, grid.res, grid.T, list(density.weights),
                                          list(density.biases), list(cols.weights), list(cols.biases),
                                          color is not None, False)
        return out[0], (out[1] if color is not None else None)
    sigma, rgb = _FusedField.apply(x01, shc, grid.res, grid.T, len(density), len(cols), color is not None, None,
                                   grid.table, *density.params(), *cols.params())
    return sigma, (rgb if color is not None else None)


@dataclass(frozen=True)
class MarchState:
    """What the march's density pass leaves: the kept points ``x01 [N, 3]``, ``inside
    [N]`` (in the box), and with ``save`` (for :func:`head_forward`) the pass's saved
    activations ``stores`` (one ``[E, width]`` per density layer, every evaluated
    sample) with kept sample ``n``'s in row ``rows[n]`` (without: both empty)."""

    x01: torch.Tensor
    inside: torch.Tensor
    rows: torch.Tensor
    stores: Sequence[torch.Tensor]


def head_forward(
    state: MarchState,
    sh: torch.Tensor,  # [R, 16] per ray
    ray: torch.Tensor,  # [N] the kept samples' rays
    grid: HashGrid,
    density: Mlp,
    color: Mlp,
) -> tuple[torch.Tensor, torch.Tensor]:  # sigma [N] (0 outside the box), rgb [N, 3]
    """``field_forward(state.x01, sh[ray])`` reusing the march's density activations:
    only the last density layer and the colour MLP run (the direction encoding once
    per ray); the backward is the fused one (the same function of the parameters). A
    kernel-only op: without the kernel the march leaves no state."""
    ops = load_kernel()
    sh, ray = sh.contiguous(), ray.contiguous()
    if not torch.is_grad_enabled():
        out = ops.head_forward(state.stores[-1], sh, ray, state.rows, density.weights[-1], density.biases[-1],
                               list(color.weights), list(color.biases))
        return out[0] * state.inside, out[1]
    sigma, rgb = _FusedField.apply(state.x01, sh, grid.res, grid.T, len(density), len(color), True,
                                   (ray, state.rows, *state.stores), grid.table, *density.params(), *color.params())
    return sigma * state.inside, rgb


@dataclass(frozen=True)
class DensityEvaluator:
    """The density half of the field, ``sigma(x01) [N]``: what the march evaluates,
    without knowing the field's layers. ``kernel`` False keeps it on the torch path."""

    grid: HashGrid
    mlp: Mlp
    kernel: bool = True

    def __call__(self, x01: torch.Tensor) -> torch.Tensor:  # [N, 3] -> [N], no gradient
        if self.kernel:
            return field_forward(x01, None, self.grid, self.mlp, None)[0]
        return field_forward_torch(x01, None, self.grid, self.mlp, None)[0]

    def use_kernel(self, *tensors: torch.Tensor) -> bool:
        return self.kernel and use_kernel(*tensors, self.grid.table)

    def kernel_object(self):
        """The C++ ``DensityField`` over the same tensors (built per call: the MLP's
        transposed copies must follow the optimiser's in-place updates)."""
        load_kernel()
        return torch.classes.mvgnerf_nerf.DensityField(self.grid.table, self.grid.res, self.grid.T,
                                                       list(self.mlp.weights), list(self.mlp.biases))
