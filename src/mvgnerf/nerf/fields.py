"""Radiance fields behind one interface, and the pieces they are made of.

A :class:`Field` maps NeRF-frame points to density and colour::

    field.density(x)   x [N, 3] -> sigma [N]            (>= 0, per NeRF unit of length)
    field(x, d)        x [N, 3], d [N, 3] -> sigma [N], rgb [N, 3] in [0, 1]

``d`` need not be normalised. Points outside ``field.aabb`` have zero density.

* :class:`VanillaField`: the paper's model (NeRF): positional encoding with 10
  frequencies for the position and 4 for the direction, 8 x 256 ReLU MLP with a skip
  connection into layer 5, density from layer 8, colour through one 128 layer.
* :class:`FastField`: a multiresolution hash grid (instant-ngp) with tiny MLPs. On the
  CPU the fused C++ kernel (:mod:`mvgnerf.nerf.ops.hash_mlp`) runs the encoding and both
  MLPs forward and backward; elsewhere (CUDA) or without a compiler its pure-torch
  reference computes the same function. Density ``σ = clamped_exp(g_0) = exp(min(g_0, 15))``
  with its true gradient, ``σ`` below the clamp and 0 on it. (instant-ngp's trunc_exp
  passes ``exp(15)`` through the clamp; there the loss on the central-difference normals
  kept pushing ``g_0`` up at saturated points, which cannot change ``σ``, until the run
  diverged: benchmarks/RESULTS.md, `nerf-longrun-before-fix`, `nerf-longrun`.)
The fast field's occupancy grid is :mod:`mvgnerf.nerf.occupancy`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from mvgnerf.nerf import ops
from mvgnerf.nerf.ops.hash_mlp import DensityEvaluator, HashGrid, MarchState, Mlp, field_forward, field_forward_torch
from mvgnerf.nerf.ops.hash_mlp import head_forward
from mvgnerf.nerf.ops.normals import fd_points
from mvgnerf.nerf.rendering import density_gradient_fd, fd_gradient


# ------------------------------------------------------------------- encodings


def positional_encoding(x: torch.Tensor, num_freqs: int) -> torch.Tensor:
    """``[x, sin(2^k x), cos(2^k x)]_{k<L}`` (NeRF's γ, without π): ``[N, D (1 + 2L)]``."""
    freqs = 2.0 ** torch.arange(num_freqs, device=x.device, dtype=x.dtype)  # [L]
    xb = (x[..., None, :] * freqs[:, None]).flatten(-2)  # [N, L*D]
    return torch.cat([x, torch.sin(xb), torch.cos(xb)], dim=-1)


def spherical_harmonics(d: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics up to degree 3 (16 values) of unit directions ``[N, 3]``."""
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = d.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    return torch.stack(
        [
            torch.full_like(x, 0.28209479177387814),
            -0.48860251190291987 * y,
            0.48860251190291987 * z,
            -0.48860251190291987 * x,
            1.0925484305920792 * x * y,
            -1.0925484305920792 * y * z,
            0.94617469575755997 * zz - 0.31539156525251999,
            -1.0925484305920792 * x * z,
            0.54627421529603959 * (xx - yy),
            0.59004358992664352 * y * (-3.0 * xx + yy),
            2.8906114426405538 * x * y * z,
            0.45704579946446572 * y * (1.0 - 5.0 * zz),
            0.3731763325901154 * z * (5.0 * zz - 3.0),
            0.45704579946446572 * x * (1.0 - 5.0 * zz),
            1.4453057213202769 * z * (xx - yy),
            0.59004358992664352 * x * (-xx + 3.0 * yy),
        ],
        dim=-1,
    )


def hash_grid_resolutions(levels: int, base: int, finest: int) -> list[int]:
    """Per-level grid resolutions growing geometrically from ``base`` to ``finest``."""
    if levels == 1:
        return [base]
    b = math.exp((math.log(finest) - math.log(base)) / (levels - 1))
    return [int(math.floor(base * b**level)) for level in range(levels)]


# ---------------------------------------------------------------------- fields


def box(half: float | Sequence[float]) -> torch.Tensor:
    """The centred box ``[2, 3]`` (min, max) of half-size ``half`` (one or per axis)."""
    h = torch.tensor(half, dtype=torch.float32).expand(3)
    return torch.stack([-h, h])


class Field(nn.Module):
    """Interface of the radiance fields (see the module docstring)."""

    aabb: torch.Tensor  # [2, 3]

    def density(self, x: torch.Tensor) -> torch.Tensor:  # [N, 3] -> [N]
        raise NotImplementedError

    def forward(self, x: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def inside(self, x: torch.Tensor) -> torch.Tensor:  # [N, 3] -> [N] bool
        return ((x >= self.aabb[0]) & (x <= self.aabb[1])).all(dim=-1)

    def density_gradient_fd(self, x: torch.Tensor, h: float) -> tuple[torch.Tensor, torch.Tensor]:
        """``∇σ [N, 3]`` by central differences and the mean of the six densities ``[N]``
        (:func:`~mvgnerf.nerf.rendering.density_gradient_fd`); fields may fuse it."""
        return density_gradient_fd(self.density, x, h, return_density=True)

    def fd_densities(self, x: torch.Tensor, h: float) -> torch.Tensor:  # [N, 3] -> [N, 6]
        """``σ`` at the six points ``x ± h e_k``, point-major: columns ``+x, +y, +z, -x, -y, -z``."""
        eye = torch.eye(3, device=x.device, dtype=x.dtype) * h
        return self.density((x[:, None, :] + torch.cat([eye, -eye])[None]).reshape(-1, 3)).view(-1, 6)


class VanillaField(Field):
    """NeRF's MLP (Mildenhall et al. 2020), as used by MVG-NeRF."""

    def __init__(self, bound: float | Sequence[float], pos_freqs: int = 10, dir_freqs: int = 4, width: int = 256,
                 depth: int = 8, skip: int = 4) -> None:
        super().__init__()
        self.register_buffer("aabb", box(bound))
        self.pos_freqs, self.dir_freqs, self.skip = pos_freqs, dir_freqs, skip
        d_pos, d_dir = 3 * (1 + 2 * pos_freqs), 3 * (1 + 2 * dir_freqs)
        layers = []
        for i in range(depth):
            d_in = d_pos if i == 0 else width + (d_pos if i == skip + 1 else 0)
            layers.append(nn.Linear(d_in, width))
        self.layers = nn.ModuleList(layers)
        self.sigma_head = nn.Linear(width, 1)
        self.feature = nn.Linear(width, width)
        self.color_hidden = nn.Linear(width + d_dir, width // 2)
        self.color_head = nn.Linear(width // 2, 3)

    def _trunk(self, x: torch.Tensor) -> torch.Tensor:
        pe = positional_encoding(x, self.pos_freqs)
        h = pe
        for i, layer in enumerate(self.layers):
            if i == self.skip + 1:
                h = torch.cat([h, pe], dim=-1)
            h = torch.relu(layer(h))
        return h

    def density(self, x: torch.Tensor) -> torch.Tensor:
        sigma = torch.relu(self.sigma_head(self._trunk(x))[:, 0])
        return sigma * self.inside(x)

    def forward(self, x: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self._trunk(x)
        sigma = torch.relu(self.sigma_head(h)[:, 0]) * self.inside(x)
        d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        c = torch.relu(self.color_hidden(torch.cat([self.feature(h), positional_encoding(d, self.dir_freqs)], -1)))
        return sigma, torch.sigmoid(self.color_head(c))


class FastField(Field):
    """Hash grid + tiny MLPs (instant-ngp style), with a fused CPU kernel."""

    def __init__(
        self,
        bound: float | Sequence[float],
        levels: int = 16,
        features: int = 2,
        log2_table: int = 15,
        base_resolution: int = 16,
        finest_resolution: int = 1024,
        hidden: int = 64,
        geo_features: int = 16,
        color_layers: int = 1,
        density_bias: float = -1.0,
        use_kernel: bool | None = None,
    ) -> None:
        super().__init__()
        self.register_buffer("aabb", box(bound))
        self.table_size = 2**log2_table
        self.resolutions = hash_grid_resolutions(levels, base_resolution, finest_resolution)
        self.register_buffer("res", torch.tensor(self.resolutions, dtype=torch.long), persistent=False)
        self.table = nn.Parameter(torch.empty(levels * self.table_size, features).uniform_(-1e-4, 1e-4))
        self.density_mlp = nn.Sequential(
            nn.Linear(levels * features, hidden), nn.ReLU(), nn.Linear(hidden, geo_features)
        )
        col: list[nn.Module] = [nn.Linear(geo_features + 16, hidden), nn.ReLU()]
        for _ in range(color_layers - 1):
            col += [nn.Linear(hidden, hidden), nn.ReLU()]
        col.append(nn.Linear(hidden, 3))
        self.color_mlp = nn.Sequential(*col)
        with torch.no_grad():
            # start at σ ≈ exp(-1) (nerfacto's shift): below the occupancy grid's
            # threshold, so its mean-clamped test prunes relatively from the first update
            self.density_mlp[-1].bias[0] = density_bias
        self.use_kernel = use_kernel  # None: the kernel on CPU when it builds

    @staticmethod
    def _mlp(seq: nn.Sequential) -> Mlp:
        lins = [m for m in seq if isinstance(m, nn.Linear)]
        return Mlp([m.weight for m in lins], [m.bias for m in lins])

    def grid(self) -> HashGrid:
        return HashGrid(self.table, self.res, self.resolutions, self.table_size)

    def density_evaluator(self) -> DensityEvaluator:
        """The density half (hash grid + density MLP) for the march: ``σ(x01)``."""
        return DensityEvaluator(self.grid(), self._mlp(self.density_mlp), kernel=self.use_kernel is not False)

    def kernel_active(self, x: torch.Tensor) -> bool:
        if self.use_kernel is False or x.requires_grad:  # autograd normals need second derivatives: torch path
            return False
        active = ops.use_kernel(x, self.table)
        if not active and self.use_kernel and ops.load_kernel() is None:
            raise RuntimeError("FastField(use_kernel=True) but the C++ kernel is unavailable")
        return active

    def _x01(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.aabb[0]) / (self.aabb[1] - self.aabb[0])).clamp(0.0, 1.0)

    def _eval(self, x01: torch.Tensor, sh: torch.Tensor | None, color: bool, kernel: bool):
        fn = field_forward if kernel else field_forward_torch
        return fn(x01, sh, self.grid(), self._mlp(self.density_mlp), self._mlp(self.color_mlp) if color else None)

    def forward_packed(self, state: MarchState, directions: torch.Tensor, ray: torch.Tensor,
                       sh: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``field(x, d)`` at the kept samples of the kernel's march (its ``state``) on rays
        ``ray [N]`` with ``directions [R, 3]`` (``sh [R, 16]`` if the caller has it),
        reusing the march's density activations (:func:`~mvgnerf.nerf.ops.hash_mlp.head_forward`)."""
        sh = spherical_harmonics(directions) if sh is None else sh  # [R, 16]
        return head_forward(state, sh, ray, self.grid(), self._mlp(self.density_mlp), self._mlp(self.color_mlp))

    def density_gradient_fd(self, x: torch.Tensor, h: float) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`~mvgnerf.nerf.rendering.density_gradient_fd` with ``return_density``
        (``∇σ [P, 3]`` by central differences, the mean of the six densities ``[P]``):
        on the CPU the six points of each ``x`` are made by the kernel and evaluated in
        one fused call, point-major; else the generic function."""
        if x.shape[0] == 0 or not self.kernel_active(x):
            return super().density_gradient_fd(x, h)
        return fd_gradient(self.fd_densities(x, h), h)

    def fd_densities(self, x: torch.Tensor, h: float) -> torch.Tensor:  # [P, 3] -> [P, 6]
        """The six densities of :meth:`Field.fd_densities`, made and evaluated in one fused
        call by the kernel on the CPU."""
        if x.shape[0] == 0 or not self.kernel_active(x):
            return super().fd_densities(x, h)
        x01, inside = fd_points(x, h, self.aabb)
        sigma, _ = self._eval(x01, None, False, kernel=True)
        return (sigma * inside).view(-1, 6)

    def density(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[0] == 0:
            return x.new_zeros(0)
        sigma, _ = self._eval(self._x01(x), None, False, self.kernel_active(x))
        return sigma * self.inside(x)

    def forward(self, x: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if x.shape[0] == 0:
            return x.new_zeros(0), x.new_zeros(0, 3)
        sigma, rgb = self._eval(self._x01(x), spherical_harmonics(d), True, self.kernel_active(x))
        return sigma * self.inside(x), rgb


ENVMAP_LEVELS = ((8, 16), (32, 64), (128, 256))  # (rows, columns): elevation x azimuth


def envmap_lookup(
    d: torch.Tensor,  # [R, 3] directions (any length)
    texture: torch.Tensor,  # [H, W, C] equirectangular: rows from z = -1 up, columns from azimuth -pi
) -> torch.Tensor:
    """Bilinear lookup ``[R, C]`` of an equirectangular texture by direction: texel
    ``(i, j)`` is centred at elevation ``-π/2 + (i + ½) π / H`` (``asin z``) and azimuth
    ``-π + (j + ½) 2π / W`` (``atan2(y, x)``); azimuth wraps around, elevation is clamped
    at the poles."""
    H, W = texture.shape[0], texture.shape[1]
    u = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    el = torch.asin(u[:, 2].clamp(-1.0, 1.0))
    az = torch.atan2(u[:, 1], u[:, 0])
    fi = ((el + 0.5 * math.pi) / math.pi * H - 0.5).clamp(0.0, H - 1.0)
    fj = (az + math.pi) / (2.0 * math.pi) * W - 0.5
    i0, j0 = fi.floor(), fj.floor()
    wi, wj = (fi - i0)[:, None], (fj - j0)[:, None]
    i0 = i0.long()
    i1 = (i0 + 1).clamp(max=H - 1)
    j0 = j0.long() % W
    j1 = (j0 + 1) % W
    return ((1 - wi) * ((1 - wj) * texture[i0, j0] + wj * texture[i0, j1])
            + wi * ((1 - wj) * texture[i1, j0] + wj * texture[i1, j1]))


class Background(nn.Module):
    """Colour of rays that leave the field, by direction: ``learned`` (a small MLP on the
    direction's spherical harmonics), ``envmap`` (the sigmoid of a sum of learned
    equirectangular textures at :data:`ENVMAP_LEVELS`, sharp enough for a real sky), or
    fixed ``white`` / ``black``."""

    def __init__(self, kind: str = "learned", hidden: int = 32) -> None:
        super().__init__()
        self.kind = kind
        if kind == "learned":
            self.mlp = nn.Sequential(nn.Linear(16, hidden), nn.ReLU(), nn.Linear(hidden, 3))
        elif kind == "envmap":
            self.textures = nn.ParameterList([nn.Parameter(torch.zeros(h, w, 3)) for h, w in ENVMAP_LEVELS])
        elif kind not in ("white", "black"):
            raise ValueError(f"unknown background {kind!r}")

    def forward(self, d: torch.Tensor, sh: torch.Tensor | None = None) -> torch.Tensor:  # [R, 3] -> [R, 3]
        """``sh``: ``spherical_harmonics(d)`` if the caller has it."""
        if self.kind == "learned":
            return torch.sigmoid(self.mlp(spherical_harmonics(d) if sh is None else sh))
        if self.kind == "envmap":
            return torch.sigmoid(sum(envmap_lookup(d, tex) for tex in self.textures))
        value = 1.0 if self.kind == "white" else 0.0
        return torch.full_like(d, value)
