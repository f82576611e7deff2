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
* :class:`OccupancyGrid`: a binary grid of cells that may hold density (EMA of the
  field's density, as in instant-ngp / nerfacc), used to skip empty space.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from mvgnerf.data.camera import backproject_depth
from mvgnerf.nerf import ops
from mvgnerf.nerf.draws import new_seed
from mvgnerf.nerf.ops.hash_mlp import DensityEvaluator, HashGrid, MarchState, Mlp, field_forward, field_forward_torch
from mvgnerf.nerf.ops.hash_mlp import head_forward
from mvgnerf.nerf.ops.normals import fd_points
from mvgnerf.nerf.ops.occupancy import (
    cell_index,
    cell_points,
    occupancy_finish,
    occupancy_mask,
    occupancy_query_torch,
    occupancy_select,
)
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


def project_cells(
    x: torch.Tensor,  # [C, 3] NeRF-frame points
    K: torch.Tensor,  # [3, 3]
    cam_from_nerf: torch.Tensor,  # [3, 4]
    width: int,
    height: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:  # inside [C], z [C], u [C], w [C]
    """Camera z-depth and pixel coordinates (COLMAP's: pixel ``i`` covers ``[i, i + 1)``) of
    ``x``, and whether it lies in front of the camera and inside the image."""
    xc = x @ cam_from_nerf[:, :3].T + cam_from_nerf[:, 3]
    uvw = xc @ K.T
    z = uvw[:, 2]
    u, w = uvw[:, 0] / z.clamp_min(1e-9), uvw[:, 1] / z.clamp_min(1e-9)
    return (z > 0) & (u >= 0) & (u < width) & (w >= 0) & (w < height), z, u, w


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
        # cells the MVS priors see through (free_from_priors); recomputed by every run, not saved
        self.register_buffer("prior_free", torch.zeros(resolution**3, dtype=torch.bool), persistent=False)
        # cells confident MVS points of several views fall in (hold_from_priors); the same
        self.register_buffer("prior_held", torch.zeros(resolution**3, dtype=torch.bool), persistent=False)

    def cell_centers(self, idx: torch.Tensor, jitter: torch.Tensor | None = None) -> torch.Tensor:
        return cell_points(idx, self.resolution, self.aabb, jitter)

    def cell_index(self, x: torch.Tensor) -> torch.Tensor:
        return cell_index(x, self.resolution, self.aabb)

    def query(self, x: torch.Tensor) -> torch.Tensor:  # [..., 3] -> [...] bool
        return occupancy_query_torch(x, self.binary, self.aabb)

    def query_rays(
        self,
        origins: torch.Tensor,  # [R, 3]
        directions: torch.Tensor,  # [R, 3]
        t: torch.Tensor,  # [R, S]
    ) -> torch.Tensor:  # [R, S] bool
        """``query(o + t d)`` without the ``[R, S, 3]`` points where the kernel runs."""
        return occupancy_mask(origins, directions, t, self.binary, self.aabb)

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
            unseen = torch.arange(len(idx), device=x.device)  # each view projects only the cells none saw yet
            for v in range(cams_from_nerf.shape[0]):
                if unseen.numel() == 0:
                    break
                hit = project_cells(x[unseen], K[v], cams_from_nerf[v], int(sizes[v, 0]), int(sizes[v, 1]))[0]
                unseen = unseen[~hit]
            self.occs[idx[unseen]] = -1.0
        self.binary &= self.occs >= 0

    @torch.no_grad()
    def free_from_priors(
        self,
        K: torch.Tensor,  # [V, 3, 3]
        cams_from_nerf: torch.Tensor,  # [V, 3, 4]
        depth: torch.Tensor,  # [V, H, W] NeRF-frame z-depth, 0 = no prior
        confidence: torch.Tensor,  # [V, H, W] in [0, 1]
        min_confidence: float = 0.5,
        min_views: int = 2,
        margin: float = 0.02,
        window: int = 5,
        chunk: int = 1 << 18,
    ) -> int:
        """Set ``prior_free``: the cells that confident MVS depth sees through; returns their number.

        View ``v`` *carves* a cell when its centre projects into the image at camera
        depth ``z > 0`` and ``z + m < D_min``, where ``D_min`` is the smallest depth in a
        ``window`` x ``window`` pixel neighbourhood whose pixels all have a depth and
        confidence ``>= min_confidence`` (one unsure pixel: no carving there), and
        ``m = margin D_min`` plus the cell's diagonal. A cell is free when at least
        ``min_views`` views carve it, so one view's confidently wrong depth removes
        nothing. Cells seen by no view (``occs < 0``) are left alone.
        """
        V, H, W = depth.shape
        ok = (depth > 0) & (confidence >= min_confidence)
        pad = window // 2
        big = torch.finfo(depth.dtype).max
        # min-pool of the depth with unsure pixels as 0 (-max-pool of the negation), then 0 -> no carving
        masked = torch.where(ok, depth, torch.zeros_like(depth))
        d_min = -torch.nn.functional.max_pool2d(-masked[:, None], window, 1, pad)[:, 0]  # [V, H, W]
        all_ok = -torch.nn.functional.max_pool2d(-ok[:, None].to(depth.dtype), window, 1, pad)[:, 0] > 0.5
        d_min = torch.where(all_ok, d_min, torch.full_like(d_min, -big))
        diag = float(((self.aabb[1] - self.aabb[0]) / self.resolution).norm())
        n = self.resolution**3
        free = torch.zeros(n, dtype=torch.bool, device=self.occs.device)
        for start in range(0, n, chunk):
            idx = torch.arange(start, min(start + chunk, n), device=self.occs.device)
            x = self.cell_centers(idx)  # [C, 3]
            count = torch.zeros(len(idx), dtype=torch.int32, device=x.device)
            for v in range(V):
                inside, z, u, w = project_cells(x, K[v], cams_from_nerf[v], W, H)
                dm = d_min[v][w.long().clamp(0, H - 1), u.long().clamp(0, W - 1)]
                count += (inside & (z + margin * dm + diag < dm)).to(torch.int32)
            free[idx] = count >= min_views
        free &= self.occs >= 0
        self.prior_free = free
        return int(free.sum())

    @torch.no_grad()
    def hold_from_priors(
        self,
        K: torch.Tensor,  # [V, 3, 3]
        cams_from_nerf: torch.Tensor,  # [V, 3, 4]
        depth: torch.Tensor,  # [V, H, W] NeRF-frame z-depth, 0 = no prior
        confidence: torch.Tensor,  # [V, H, W] in [0, 1]
        min_confidence: float = 0.5,
        min_views: int = 2,
    ) -> int:
        """Set ``prior_held``: the cells holding a confident MVS point of at least
        ``min_views`` views; returns their number.

        Each view's pixels with depth ``z > 0`` and confidence ``>= min_confidence`` are
        lifted to NeRF points (:func:`~mvgnerf.data.camera.backproject_depth`); a cell
        counts each view once. Held cells stay
        occupied (:meth:`update`), so a structure thinner than a cell, which the EMA of a
        random point per cell misses while its density is still low, keeps its samples.
        """
        V = depth.shape[0]
        n = self.resolution**3
        count = torch.zeros(n, dtype=torch.int32, device=self.occs.device)
        for v in range(V):
            ok = (depth[v] > 0) & (confidence[v] >= min_confidence)
            if not ok.any():
                continue
            x = backproject_depth(depth[v], K[v], cams_from_nerf[v])[ok]  # [P, 3]
            inside = ((x >= self.aabb[0]) & (x <= self.aabb[1])).all(dim=-1)
            cells = torch.unique(self.cell_index(x[inside]))
            count[cells] += 1
        held = (count >= min_views) & (self.occs >= 0)
        self.prior_held = held
        return int(held.sum())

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
               skip_above: float = 16.0, hold_free: bool = False, hold_occupied: bool = False) -> None:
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
        index, so the C++ kernel (CPU) and the torch path pick the same cells. With
        ``hold_free`` the cells of ``prior_free`` stay unoccupied whatever their value
        (their values are still updated); with ``hold_occupied`` those of ``prior_held``
        stay occupied."""
        p_uniform, p_occupied = self.visit_thresholds(fraction, warmup)
        seed = new_seed(generator, self.occs.device)
        idx, x = occupancy_select(self.occs, self.binary, self.aabb, p_uniform, p_occupied, seed, decay,
                                  skip_above * threshold)
        new = torch.cat([density_fn(x[s : s + chunk]) for s in range(0, len(idx), chunk)]) if len(idx) else x[:, 0]
        self.binary = occupancy_finish(self.occs, idx, new, threshold)
        if hold_free:
            self.binary &= ~self.prior_free
        if hold_occupied:
            self.binary |= self.prior_held
