"""Radiance fields behind one interface, and the pieces they are made of.

A :class:`Field` maps NeRF-frame points to density and colour::

    field.density(x)   x [N, 3] -> sigma [N]            (>= 0, per NeRF unit of length)
    field(x, d)        x [N, 3], d [N, 3] -> sigma [N], rgb [N, 3] in [0, 1]

``d`` need not be normalised. Points outside ``field.aabb`` have zero density.

* :class:`VanillaField`: the paper's model (NeRF): positional encoding with 10
  frequencies for the position and 4 for the direction, 8 x 256 ReLU MLP with a skip
  connection into layer 5, density from layer 8, colour through one 128 layer.
* :class:`FastField`: a multiresolution hash grid (instant-ngp) with tiny MLPs. On the
  CPU a fused C++ kernel (:mod:`mvgnerf.nerf._ext`) runs the encoding and both MLPs
  forward and backward; elsewhere (CUDA) or without a compiler the pure-torch path
  computes the same function. Density ``σ = clamped_exp(g_0) = exp(min(g_0, 15))``
  with its true gradient, ``σ`` below the clamp and 0 on it. (instant-ngp's trunc_exp
  passes ``exp(15)`` through the clamp; there the loss on the central-difference normals
  kept pushing ``g_0`` up at saturated points, which cannot change ``σ``, until the run
  diverged: benchmarks/RESULTS.md, `nerf-longrun-before-fix`, `nerf-longrun`.)
* :class:`OccupancyGrid`: a binary grid of cells that may hold density (EMA of the
  field's density, as in instant-ngp / nerfacc), used to skip empty space.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from mvgnerf.nerf import _ext
from mvgnerf.nerf.draws import hash32, new_seed, uniform
from mvgnerf.nerf.rendering import density_gradient_fd

HASH_PRIMES = (1, 2654435761, 805459861)
MAX_LOG_SIGMA = 15.0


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


def hash_encode_torch(
    x01: torch.Tensor,  # [N, 3] in [0, 1]
    table: torch.Tensor,  # [L * T, F]
    resolutions: list[int],
    table_size: int,
) -> torch.Tensor:
    """Trilinear interpolation in every level of a multiresolution hash grid: ``[N, L F]``.

    Level ``l`` has ``res_l + 1`` vertices per axis at ``x01 * res_l``; levels whose
    ``(res_l + 1)^3`` vertices fit the table are indexed densely, the others with
    instant-ngp's spatial hash ``(i * 1) ^ (j * 2654435761) ^ (k * 805459861) mod T``.
    The reference implementation of the C++ kernel; twice differentiable in ``x01``.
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


def clamped_exp(x: torch.Tensor) -> torch.Tensor:
    """``exp(min(x, MAX_LOG_SIGMA))``; autograd gives its true gradient (0 on the clamp)."""
    return torch.exp(x.clamp(max=MAX_LOG_SIGMA))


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


class _FusedField(torch.autograd.Function):
    """The C++ kernel as an autograd function (first derivatives only). With
    ``dens_acts = (ray, rows, *stores)`` (the early stop's saved inputs of the density
    layers, sample n's in row ``rows[n]`` of each store) the forward evaluates only the
    rest of the field (``head_forward``); the backward is the same."""

    @staticmethod
    def forward(ctx, x01, sh, res, table_size, n_dens, n_col, color, dens_acts, table, *params):
        # with dens_acts = (ray [N], density-layer inputs...), sh is per ray [R, 16]
        ops = _ext.load_kernel()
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
        grads = _ext.load_kernel().field_backward(
            x01, g_sigma, g_rgb, sigma, rgb, acts, rows, table, res, table_size, dens_w, dens_b, col_w, col_b, color
        )
        return (None, None, None, None, None, None, None, None, *grads)


class FastField(Field):
    """Hash grid + tiny MLPs (instant-ngp style), with a fused CPU kernel."""

    def __init__(
        self,
        bound: float | Sequence[float],
        levels: int = 16,
        features: int = 2,
        log2_table: int = 17,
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

    def _linears(self, mlp: nn.Sequential) -> list[nn.Linear]:
        return [m for m in mlp if isinstance(m, nn.Linear)]

    def kernel_active(self, x: torch.Tensor) -> bool:
        if self.use_kernel is False or x.device.type != "cpu" or x.dtype != torch.float32:
            return False
        if x.requires_grad:  # autograd normals need second derivatives: torch path
            return False
        ops = _ext.load_kernel()
        if ops is None and self.use_kernel:
            raise RuntimeError("FastField(use_kernel=True) but the C++ kernel is unavailable")
        return ops is not None

    def _x01(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.aabb[0]) / (self.aabb[1] - self.aabb[0])).clamp(0.0, 1.0)

    def _fused(self, x: torch.Tensor, sh: torch.Tensor | None, color: bool):
        dens, cols = self._linears(self.density_mlp), self._linears(self.color_mlp)
        params = [p for m in dens for p in (m.weight, m.bias)]
        if color:
            params += [p for m in cols for p in (m.weight, m.bias)]
        sh = sh.contiguous() if sh is not None else torch.empty(0)
        if not torch.is_grad_enabled():
            # inference (e.g. the early-stop pass): nothing to save for a backward. Inside
            # the autograd Function grad mode is always off and needs_input_grad holds even
            # under no_grad, so it cannot tell this case apart.
            ops = _ext.load_kernel()
            dw, db = [m.weight for m in dens], [m.bias for m in dens]
            cw, cb = ([m.weight for m in cols], [m.bias for m in cols]) if color else ([], [])
            out = ops.field_forward(self._x01(x).contiguous(), sh, self.table, self.res, self.table_size,
                                    dw, db, cw, cb, color, False)
            return out[0], (out[1] if color else None)
        return _FusedField.apply(
            self._x01(x).contiguous(), sh, self.res, self.table_size, len(dens), len(cols), color, None, self.table, *params
        )

    def _torch(self, x: torch.Tensor, sh: torch.Tensor | None, color: bool):
        enc = hash_encode_torch(self._x01(x), self.table, self.resolutions, self.table_size)
        g = self.density_mlp(enc)
        sigma = clamped_exp(g[:, 0])
        rgb = torch.sigmoid(self.color_mlp(torch.cat([g, sh], dim=-1))) if color else None
        return sigma, rgb

    @torch.no_grad()
    def march(self, origins, directions, t, near, far, binary, eps: float, width: int, save: bool):
        """The fast sampler in one C++ pass (:meth:`RadianceModel._march_torch` is its
        reference): the samples of ``t [R, S]`` that are occupied (by the grid
        ``binary``) and kept by the early stop,
        as ``idx [N]`` (flat indices into ``[R, S]``, ascending), their intervals
        ``delta [N]`` and, with ``save``, the state for :meth:`forward_packed` (the kept
        points, and the density pass's layer inputs of every evaluated sample with the
        row of each kept one: pointing at rows costs less than copying them out); None
        where the kernel does not run."""
        if not self.kernel_active(t):
            return None
        dens = self._linears(self.density_mlp)
        dnorm = directions.norm(dim=-1)
        idx, delta, x01, inside, rows, *stores = _ext.load_kernel().march(
            origins.contiguous(), directions.contiguous(), t.contiguous(), near.contiguous(), far.contiguous(),
            dnorm.contiguous(), binary.contiguous(), self.aabb.contiguous(), float(eps), int(width), self.table, self.res, self.table_size,
            [m.weight for m in dens], [m.bias for m in dens], save,
        )
        return idx, delta, ((x01, inside, rows, stores) if save else None)

    def forward_packed(self, state, directions: torch.Tensor, ray: torch.Tensor,
                       sh: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``field(x, d)`` at the samples of :meth:`march` (its ``state``) on rays ``ray [N]``
        with ``directions [R, 3]``, reusing the density activations the march computed:
        only the last density layer and the colour MLP run, the direction encoding once
        per ray (``sh [R, 16]`` if the caller has it); the backward is the fused one (the
        same function of the parameters)."""
        x01, inside, rows, stores = state
        sh = (spherical_harmonics(directions) if sh is None else sh).contiguous()  # [R, 16]
        ray = ray.contiguous()
        dens, cols = self._linears(self.density_mlp), self._linears(self.color_mlp)
        if not torch.is_grad_enabled():
            out = _ext.load_kernel().head_forward(stores[-1], sh, ray, rows, dens[-1].weight, dens[-1].bias,
                                                  [m.weight for m in cols], [m.bias for m in cols])
            return out[0] * inside, out[1]
        params = [p for m in dens + cols for p in (m.weight, m.bias)]
        sigma, rgb = _FusedField.apply(x01, sh, self.res, self.table_size, len(dens), len(cols), True, (ray, rows, *stores),
                                       self.table, *params)
        return sigma * inside, rgb

    def density_gradient_fd(self, x: torch.Tensor, h: float) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`~mvgnerf.nerf.rendering.density_gradient_fd` with ``return_density``
        (``∇σ [P, 3]`` by central differences, the mean of the six densities ``[P]``):
        on the CPU the six points of each ``x`` are made in C++ and evaluated in one
        fused call, point-major; else the generic function."""
        if x.shape[0] == 0 or not self.kernel_active(x):
            return super().density_gradient_fd(x, h)
        x01, inside = _ext.load_kernel().fd_points(x.contiguous(), float(h), self.aabb.contiguous())
        dens = self._linears(self.density_mlp)
        params = [p for m in dens for p in (m.weight, m.bias)]
        if torch.is_grad_enabled():
            sigma, _ = _FusedField.apply(x01, torch.empty(0), self.res, self.table_size, len(dens), 0, False, None,
                                         self.table, *params)
        else:
            sigma = _ext.load_kernel().field_forward(x01, torch.empty(0), self.table, self.res, self.table_size,
                                                     params[0::2], params[1::2], [], [], False, False)[0]
        sig = (sigma * inside).view(-1, 6)  # [P, 6]: +x, +y, +z, -x, -y, -z
        return (sig[:, :3] - sig[:, 3:]) / (2.0 * h), sig.mean(dim=1)

    def density(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[0] == 0:
            return x.new_zeros(0)
        fn = self._fused if self.kernel_active(x) else self._torch
        sigma, _ = fn(x, None, False)
        return sigma * self.inside(x)

    def forward(self, x: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if x.shape[0] == 0:
            return x.new_zeros(0), x.new_zeros(0, 3)
        sh = spherical_harmonics(d)
        fn = self._fused if self.kernel_active(x) else self._torch
        sigma, rgb = fn(x, sh, True)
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


class OccupancyGrid(nn.Module):
    """Cells of the field's box that may hold density (nerfacc's ``OccGridEstimator``).

    ``occs`` keeps an exponential moving maximum of the density sampled in each cell;
    a cell is occupied when it exceeds ``min(mean, threshold)``. Cells seen by no
    training camera are fixed at -1 (never occupied) so nothing grows there.
    """

    def __init__(self, aabb: torch.Tensor, resolution: int = 128) -> None:
        super().__init__()
        self.resolution = resolution
        self.register_buffer("aabb", aabb.clone())
        self.register_buffer("occs", torch.zeros(resolution**3))
        self.register_buffer("binary", torch.ones(resolution**3, dtype=torch.bool))

    def cell_centers(self, idx: torch.Tensor, jitter: torch.Tensor | None = None) -> torch.Tensor:
        r = self.resolution
        ijk = torch.stack([idx // (r * r), (idx // r) % r, idx % r], dim=-1).to(self.aabb.dtype)  # [N, 3]
        off = 0.5 if jitter is None else jitter
        return self.aabb[0] + (ijk + off) / r * (self.aabb[1] - self.aabb[0])

    def cell_index(self, x: torch.Tensor) -> torch.Tensor:
        r = self.resolution
        ijk = ((x - self.aabb[0]) / (self.aabb[1] - self.aabb[0]) * r).long().clamp(0, r - 1)
        return (ijk[..., 0] * r + ijk[..., 1]) * r + ijk[..., 2]

    def query(self, x: torch.Tensor) -> torch.Tensor:  # [..., 3] -> [...] bool
        inside = ((x >= self.aabb[0]) & (x <= self.aabb[1])).all(dim=-1)
        return self.binary[self.cell_index(x)] & inside

    def query_rays(
        self,
        origins: torch.Tensor,  # [R, 3]
        directions: torch.Tensor,  # [R, 3]
        t: torch.Tensor,  # [R, S]
    ) -> torch.Tensor:  # [R, S] bool
        """``query(o + t d)`` without the ``[R, S, 3]`` points: the C++ kernel on the CPU."""
        ops = _ext.load_kernel() if t.device.type == "cpu" and t.dtype == torch.float32 else None
        if ops is None:
            return self.query(origins[:, None, :] + t[..., None] * directions[:, None, :])
        return ops.occupancy_mask(origins.contiguous(), directions.contiguous(), t.contiguous(), self.binary.contiguous(),
                                  self.aabb.contiguous())

    @torch.no_grad()
    def mark_unseen(self, K: torch.Tensor, cams_from_nerf: torch.Tensor, sizes: torch.Tensor,
                    chunk: int = 1 << 18) -> None:
        """Fix cells whose centre no camera sees at -1 (never occupied).

        ``K [V, 3, 3]``, ``cams_from_nerf [V, 3, 4]``, ``sizes [V, 2]`` (width, height).
        """
        n = self.resolution**3
        for start in range(0, n, chunk):
            idx = torch.arange(start, min(start + chunk, n), device=self.occs.device)
            x = self.cell_centers(idx)  # [C, 3]
            seen = torch.zeros(len(idx), dtype=torch.bool, device=x.device)
            for v in range(cams_from_nerf.shape[0]):
                xc = x @ cams_from_nerf[v, :, :3].T + cams_from_nerf[v, :, 3]
                uvw = xc @ K[v].T
                z = uvw[:, 2]
                u, w = uvw[:, 0] / z.clamp_min(1e-9), uvw[:, 1] / z.clamp_min(1e-9)
                seen |= (z > 0) & (u >= 0) & (u < sizes[v, 0]) & (w >= 0) & (w < sizes[v, 1])
            self.occs[idx[~seen]] = -1.0
        self.binary &= self.occs >= 0

    def visit_thresholds(self, fraction: float, warmup: bool) -> tuple[int, int]:
        """24-bit thresholds of the per-cell draws that pick the visited cells: all
        during warm-up (grids up to 64^3); else each cell with the probability of being
        among ``n * fraction`` draws with replacement, ``1 - exp(-fraction)``, and each
        occupied cell also with that of being among as many draws from the occupied
        cells (all of them when they are fewer)."""
        n = self.resolution**3
        if warmup and n <= 1 << 18:
            return 1 << 24, 1 << 24
        m = max(int(n * fraction), 1)
        n_occ = int(self.binary.sum())
        p_occ = 1.0 if n_occ <= m else 1.0 - math.exp(-m / n_occ)
        return int((1.0 - math.exp(-fraction)) * (1 << 24)), int(p_occ * (1 << 24))

    @torch.no_grad()
    def update(self, density_fn, threshold: float, decay: float = 0.95, warmup: bool = False,
               generator: torch.Generator | None = None, chunk: int = 1 << 18, fraction: float = 0.25,
               skip_above: float = 16.0) -> None:
        """One EMA update ``occ <- max(decay * occ, σ(x))`` of the visited cells
        (:meth:`visit_thresholds`), each at a random point inside the cell; then a cell is
        occupied when its value exceeds ``min(mean over seen cells, threshold)``.

        A visited cell with ``decay * occ > skip_above * threshold`` only decays, without
        an evaluation: it stays occupied whatever its density, and its value can fall
        below the threshold only after ``log(skip_above) / -log(decay)`` more visits (54
        at the defaults), all of them evaluated, any one of which that finds density
        restores it, as the full update would. (Skipping every cell above the threshold
        pruned cells that hold density in a small part of their volume on a single
        unlucky point.) Mid-training this skips the unseen insides of things, a large
        share of the occupied cells. The draws are :mod:`~mvgnerf.nerf.draws` of the cell
        index, so the C++ kernel (CPU) and the torch path pick the same cells."""
        p_uniform, p_occupied = self.visit_thresholds(fraction, warmup)
        seed = new_seed(generator, self.occs.device)
        ops = _ext.load_kernel() if self.occs.device.type == "cpu" and self.occs.dtype == torch.float32 else None
        if ops is not None:
            idx, x = ops.occupancy_select(self.occs, self.binary, self.aabb.contiguous(), p_uniform, p_occupied, seed,
                                          decay, skip_above * threshold)
        else:
            idx, x = self._select_torch(p_uniform, p_occupied, seed, decay, skip_above * threshold)
        new = torch.cat([density_fn(x[s : s + chunk]) for s in range(0, len(idx), chunk)]) if len(idx) else x[:, 0]
        if ops is not None:
            self.binary = ops.occupancy_finish(self.occs, idx, new.contiguous(), threshold)
        else:
            self.binary = self._finish_torch(idx, new, threshold)

    def _select_torch(self, p_uniform: int, p_occupied: int, seed: int, decay: float, skip_level: float):
        """Reference of the kernel's ``occupancy_select``: decays the visited seen cells
        in place; returns those at or below ``skip_level`` (``idx [E]``, ascending) and a
        random point in each ``[E, 3]``."""
        cells = torch.arange(self.resolution**3, device=self.occs.device)
        visit = (hash32(cells, seed, 0) >> 8 < p_uniform) | (self.binary & (hash32(cells, seed, 1) >> 8 < p_occupied))
        idx = torch.nonzero(visit & (self.occs >= 0)).flatten()
        decayed = self.occs[idx] * decay
        self.occs[idx] = decayed
        idx = idx[decayed <= skip_level]
        jitter = torch.stack([uniform(idx, seed, k, self.occs.dtype) for k in (2, 3, 4)], dim=-1)
        return idx, self.cell_centers(idx, jitter)

    def _finish_torch(self, idx: torch.Tensor, new: torch.Tensor, threshold: float) -> torch.Tensor:
        """Reference of the kernel's ``occupancy_finish``: ``occs[idx] = max(occs[idx],
        σ)`` and the new binary grid."""
        self.occs[idx] = torch.maximum(self.occs[idx], new)
        valid = self.occs >= 0
        mean = self.occs[valid].double().mean().item() if valid.any() else 0.0
        return (self.occs > torch.tensor(min(mean, threshold), dtype=self.occs.dtype)) & valid
