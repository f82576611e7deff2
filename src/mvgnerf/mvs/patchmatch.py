"""PatchMatch stereo for one reference image: slanted-plane hypotheses, red-black propagation.

The algorithm is in the family of Gipuma / ACMH / COLMAP, vectorised over all pixels
of one checkerboard colour (so it runs on any torch device):

1. **Initialisation**: every pixel gets a random plane: z-depth uniform in inverse
   depth over the reference view's depth range, a random unit normal facing the camera.
2. **Propagation** (per colour, red then black): ACMH's adaptive checkerboard sampling.
   Around each pixel, 4 near V-shaped regions of 7 pixels and 4 far strips of 11 pixels
   (all of the other colour, up to 23 px away); from each region the neighbour with
   the lowest current cost proposes its plane, re-intersected with the pixel's own ray
   (``z_p = z_q (n · r_q) / (n · r_p)``, see :func:`~mvgnerf.mvs.geometry.transfer_depth`).
   The best of the 8 proposals and the current plane wins.
3. **Refinement** (same colour): candidates that mix the current depth / normal with
   perturbed and random ones; perturbations shrink by half every iteration.
4. **Cost**: per source view the bilateral-weighted NCC cost of :mod:`mvgnerf.mvs.cost`;
   the pixel's cost is the mean of its ``top_k`` best views (occlusion robust). In the
   geometric pass each view's cost adds ``λ · min(e, e_max)``, ``e`` the
   forward-backward reprojection error through that source's depth map (COLMAP's
   geometric consistency term).
5. **Coarse to fine**: with ``num_scales > 1`` the images are halved repeatedly; each
   scale starts from the planes of the coarser one.
6. **Filtering**: a pixel is kept when its cost is at most ``filter_max_cost`` and at
   least ``filter_min_consistent`` source views support it (view cost at most
   ``filter_max_view_cost``, triangulation angle at least ``filter_min_angle_deg``
   and, in the geometric pass, reprojection error at most ``filter_geom_max_error``
   px); other pixels get depth 0 and normal 0.

Depth is z-depth in the reference camera frame; normals are camera-frame unit vectors
facing the camera (``n · x_cam < 0``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from mvgnerf.mvs.cost import RefWindow, plane_costs_torch, reference_window
from mvgnerf.mvs.geometry import (
    homography_terms,
    orient_towards_camera,
    pixel_rays,
    reprojection_error,
    transfer_depth,
    triangulation_angle,
)
from mvgnerf.mvs.kernel import (
    kernel_status,
    load_kernel,
    plane_costs_cpp,
    reprojection_errors_cpp,
    reprojection_terms,
)


@dataclass(frozen=True)
class PatchMatchOptions:
    """Numerical settings of :func:`patch_match` (``mvgnerf mvs`` nests them: ``MvsConfig.patchmatch``)."""

    window_radius: int = 5
    """Half size of the matching window in pixels (COLMAP's window_radius)."""
    window_step: int = 2
    """Sample every window_step-th pixel of the window (COLMAP's window_step; 2 is 3.4x faster than 1 at radius 5)."""
    sigma_spatial: float = -1.0
    """Spatial sigma of the bilateral NCC weights in pixels (<= 0: the window radius, as COLMAP)."""
    sigma_color: float = 0.1
    """Colour sigma of the bilateral NCC weights (grey values in [0, 1]; COLMAP's sigma_color, whose default is 0.2). 0.1 puts less of the other side of a depth edge into a window: within 1 % 0.962 -> 0.974 on truck, 0.971 -> 0.982 on object, for 3-4 % of completeness that the planar fill more than gives back (benchmarks/RESULTS.md, `mvs-speed-accuracy`). On a textured plane without edges it is worse (fewer samples count): tests/mvs/test_patchmatch.py."""
    min_var: float = 1e-5
    """Weighted window variance below which a patch is textureless (its cost is the worst)."""
    num_iterations: int = 2
    """PatchMatch iterations (red + black sweeps with propagation and refinement) per scale of the photometric pass."""
    num_scales: int = 2
    """Coarse-to-fine scales (1: full resolution only; 2: half, then full)."""
    top_k: int = 2
    """Per pixel, average the costs of this many best source views (0: half of them, rounded up)."""
    depth_perturbation: float = 0.05
    """Relative depth perturbation of the refinement's candidates in the first iteration (halved every iteration)."""
    normal_perturbation: float = 0.25
    """Std of the vector added to a normal by the refinement in the first iteration (halved every iteration)."""
    geom_iterations: int = 2
    """PatchMatch iterations of the geometric pass (full resolution)."""
    geom_weight: float = 0.3
    """Weight of the forward-backward reprojection error (px) in the geometric pass's cost (COLMAP's regulariser)."""
    geom_max_error: float = 3.0
    """The reprojection error in the geometric cost is clamped at this many pixels."""
    filter_max_cost: float = 0.6
    """Drop pixels whose aggregated cost (1 - NCC, mean of the best views) is above this."""
    filter_max_view_cost: float = 0.8
    """A source view supports a pixel only if its own cost is at most this."""
    filter_min_consistent: int = 2
    """Drop pixels supported by fewer source views than this."""
    filter_geom_max_error: float = 1.0
    """In the geometric pass a supporting view must also reproject forward-backward within this many pixels."""
    filter_min_angle_deg: float = 1.0
    """A supporting view must see the point under at least this triangulation angle (degrees)."""
    kernel: Literal["auto", "cpp", "torch"] = "auto"
    """Cost implementation on CPU: 'cpp' the compiled C++ kernel (built once into ~/.cache/mvgnerf/ext; an error where it cannot be built or MVGNERF_NO_EXT=1), 'torch' pure PyTorch, 'auto' cpp when it builds."""


@dataclass
class ViewSet:
    """One reference view and its sources at one scale, as tensors on one device."""

    ref: torch.Tensor  # [H, W] grey in [0, 1]
    K: torch.Tensor  # [3, 3]
    src: torch.Tensor  # [V, Hm, Wm] grey, edge-padded to a common size
    src_sizes: torch.Tensor  # [V, 2] (W, H) of each source
    K_src: torch.Tensor  # [V, 3, 3]
    src_from_ref: torch.Tensor  # [V, 3, 4]
    depth_range: tuple[float, float]
    src_depth: torch.Tensor | None = None  # [V, Hm, Wm] for the geometric pass, 0 = none

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.ref.shape[0]), int(self.ref.shape[1])

    def to(self, device: torch.device | str) -> "ViewSet":
        """The same views with every tensor on ``device``."""
        return ViewSet(*(getattr(self, f.name).to(device) if isinstance(getattr(self, f.name), torch.Tensor)
                         else getattr(self, f.name) for f in dataclasses.fields(self)))

    @property
    def num_sources(self) -> int:
        return int(self.src.shape[0])

    def downsampled(self, factor: int) -> "ViewSet":
        """Images averaged over ``factor x factor`` blocks; ``K`` scaled by ``1/factor``.

        In COLMAP's pixel convention (corner at 0) scaling ``u`` by ``1/f`` maps pixel
        centres onto pixel centres, so ``K' = diag(1/f, 1/f, 1) K`` exactly.
        """
        if factor == 1:
            return self
        S = torch.diag(torch.tensor([1.0 / factor, 1.0 / factor, 1.0], device=self.K.device, dtype=self.K.dtype))
        ref = F.avg_pool2d(self.ref[None, None], factor)[0, 0]
        src = F.avg_pool2d(self.src[:, None], factor)[:, 0]
        depth = None
        if self.src_depth is not None:  # nearest: depth must not be blurred across edges
            depth = self.src_depth[:, factor // 2 :: factor, factor // 2 :: factor][:, : src.shape[1], : src.shape[2]]
        return ViewSet(
            ref, S @ self.K, src.contiguous(), torch.div(self.src_sizes, factor, rounding_mode="floor"),
            S @ self.K_src, self.src_from_ref, self.depth_range, depth,
        )


@dataclass
class PatchMatchResult:
    depth: torch.Tensor  # [H, W] z-depth, 0 = filtered
    normal: torch.Tensor  # [H, W, 3] camera frame, facing the camera; 0 = filtered
    cost: torch.Tensor  # [H, W] aggregated cost of the final planes (before filtering)
    support: torch.Tensor  # [H, W] number of supporting source views
    raw_depth: torch.Tensor  # [H, W] unfiltered
    raw_normal: torch.Tensor  # [H, W, 3] unfiltered


# ACMH's adaptive checkerboard: (di, dj) offsets of the other colour, per region.
def _regions() -> list[list[tuple[int, int]]]:
    v_up = [(-1, 0), (-2, -1), (-2, 1), (-3, -2), (-3, 2), (-4, -3), (-4, 3)]
    strip_up = [(-k, 0) for k in range(3, 25, 2)]
    regions = []
    for base in (v_up, strip_up):
        regions.append(base)  # up
        regions.append([(-di, dj) for di, dj in base])  # down
        regions.append([(dj, di) for di, dj in base])  # left
        regions.append([(dj, -di) for di, dj in base])  # right
    return regions


REGIONS = _regions()
# Hypotheses scored at once: bounds the [V, N, 3] temporaries of the geometric term (memory).
_SCORE_CHUNK = 1 << 19
_PAD = max(max(abs(di), abs(dj)) for r in REGIONS for di, dj in r)


def resolve_kernel(name: str, device: torch.device):
    """The compiled CPU kernel for ``auto``/``cpp`` on CPU, else ``None`` (pure torch)."""
    if name == "torch" or device.type != "cpu":
        return None
    kernel = load_kernel()
    if kernel is None and name == "cpp":
        raise RuntimeError(f"the C++ PatchMatch kernel could not be built or is disabled: {kernel_status()}")
    return kernel


class _Scorer:
    """Costs of plane hypotheses against one :class:`ViewSet`."""

    def __init__(self, views: ViewSet, options: PatchMatchOptions, geometric: bool, kernel,
                 num_threads: int = 1) -> None:
        self.views, self.options, self.geometric = views, options, geometric
        H, W = views.shape
        sigma_s = options.sigma_spatial if options.sigma_spatial > 0 else float(max(options.window_radius, 1))
        self.window: RefWindow = reference_window(
            views.ref, options.window_radius, options.window_step, sigma_s, options.sigma_color
        )
        self.A, self.b = homography_terms(views.K, views.K_src, views.src_from_ref)
        self.K_inv = torch.linalg.inv(views.K)
        self.rays = pixel_rays(views.K, H, W).reshape(-1, 3)  # [HW, 3]
        v, u = torch.meshgrid(
            torch.arange(H, device=views.K.device, dtype=views.K.dtype) + 0.5,
            torch.arange(W, device=views.K.device, dtype=views.K.dtype) + 0.5,
            indexing="ij",
        )
        self.uv = torch.stack([u, v], -1).reshape(-1, 2)  # [HW, 2]
        R, t = views.src_from_ref[..., :3], views.src_from_ref[..., 3]
        self.src_centers = -(R.transpose(1, 2) @ t[..., None])[..., 0]  # [V, 3] in the reference frame
        V = views.num_sources
        self.top_k = options.top_k if options.top_k > 0 else math.ceil(V / 2)
        self.top_k = min(self.top_k, V)
        self.kernel = kernel
        self.num_threads = num_threads
        if geometric and views.src_depth is None:
            raise ValueError("the geometric pass needs the sources' depth maps")
        self.B, self.c = reprojection_terms(views.K, views.K_src, views.src_from_ref)

    def photometric(self, pix: torch.Tensor, depth: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
        """Per-view photometric costs ``[V, N]``."""
        v, o = self.views, self.options
        if self.kernel is not None:
            return plane_costs_cpp(self.kernel, v.src, v.src_sizes, self.A, self.b, self.K_inv, self.window,
                                   pix, depth, normal, o.min_var, self.num_threads)
        return plane_costs_torch(v.src, v.src_sizes, self.A, self.b, self.K_inv, self.window, pix, depth, normal,
                                 o.min_var)

    def reproj(self, pix: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Forward-backward reprojection error ``[V, N]`` (px) through the sources' depth maps."""
        v = self.views
        if self.kernel is not None:
            return reprojection_errors_cpp(self.kernel, v.src_depth, v.src_sizes, self.A, self.b, self.B, self.c,
                                           pix, depth, v.shape[1], self.options.geom_max_error, self.num_threads)
        return reprojection_error(depth, self.rays[pix], self.uv[pix], v.K, v.K_src, v.src_from_ref,
                                  v.src_depth, v.src_sizes, self.options.geom_max_error)

    def view_costs(self, pix: torch.Tensor, depth: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
        """Per-view costs ``[V, N]`` including the geometric term in the geometric pass."""
        costs = self.photometric(pix, depth, normal)
        if self.geometric:
            costs = costs + self.options.geom_weight * self.reproj(pix, depth)
        return costs

    def aggregate(self, view_costs: torch.Tensor) -> torch.Tensor:
        """Mean of the ``top_k`` smallest view costs ``[V, ...] -> [...]``."""
        return torch.topk(view_costs, self.top_k, dim=0, largest=False).values.mean(0)

    def score(self, pix: torch.Tensor, depth: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
        """Aggregated cost ``[C, P]`` of candidates ``depth [C, P]``, ``normal [C, P, 3]`` at ``pix [P]``;
        ``inf`` for depths outside the depth range (or invalid planes)."""
        C, P = depth.shape
        lo, hi = self.views.depth_range
        ok = (depth >= lo) & (depth <= hi)
        safe = torch.where(ok, depth, torch.full_like(depth, lo)).reshape(-1)
        flat_pix, flat_normal = pix.repeat(C), normal.reshape(-1, 3)
        agg = torch.cat([
            self.aggregate(self.view_costs(flat_pix[s], safe[s], flat_normal[s]))
            for s in (slice(a, a + _SCORE_CHUNK) for a in range(0, C * P, _SCORE_CHUNK))
        ]).reshape(C, P)
        return torch.where(ok, agg, torch.full_like(agg, float("inf")))


def _random_depth(shape, depth_range, generator, device, dtype) -> torch.Tensor:
    """Depths uniform in inverse depth over ``[lo, hi]``."""
    lo, hi = depth_range
    u = torch.rand(shape, generator=generator, device=device, dtype=dtype)
    return 1.0 / (1.0 / hi + u * (1.0 / lo - 1.0 / hi))


def _random_normal(rays: torch.Tensor, generator) -> torch.Tensor:
    """Random unit normals ``[..., 3]`` facing the camera along ``rays``."""
    n = torch.randn(rays.shape, generator=generator, device=rays.device, dtype=rays.dtype)
    return orient_towards_camera(n, rays)


def _perturb_normal(normal: torch.Tensor, rays: torch.Tensor, scale: float, generator) -> torch.Tensor:
    noise = torch.randn(normal.shape, generator=generator, device=normal.device, dtype=normal.dtype)
    return orient_towards_camera(normal + scale * noise, rays)


def _colour_pixels(H: int, W: int, device) -> list[torch.Tensor]:
    """Row-major indices of the red ((i + j) even) and black pixels."""
    idx = torch.arange(H * W, device=device)
    parity = (torch.div(idx, W, rounding_mode="floor") + idx % W) % 2
    return [idx[parity == 0], idx[parity == 1]]


class _State:
    def __init__(self, depth: torch.Tensor, normal: torch.Tensor, cost: torch.Tensor) -> None:
        self.depth, self.normal, self.cost = depth, normal, cost  # [HW], [HW, 3], [HW]


class _Neighbourhood:
    """Offsets of :data:`REGIONS` as flat index steps in a cost map padded by ``_PAD``."""

    def __init__(self, H: int, W: int, device) -> None:
        K = max(len(r) for r in REGIONS)
        offs = [r + [r[-1]] * (K - len(r)) for r in REGIONS]  # repeat the last offset: the min is unaffected
        self.di = torch.tensor([[o[0] for o in r] for r in offs], device=device)  # [R, K]
        self.dj = torch.tensor([[o[1] for o in r] for r in offs], device=device)
        self.H, self.W, self.R, self.K = H, W, len(REGIONS), K
        self.Wp = W + 2 * _PAD
        self.step = (self.di * self.Wp + self.dj).reshape(-1)  # [R*K] flat steps in the padded map

    def best_neighbours(self, cost: torch.Tensor, pix: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per region, the cheapest neighbour of each pixel in ``pix``: its cost ``[R, P]`` (``inf``
        when the region lies outside the image) and its pixel index ``[R, P]``."""
        H, W = self.H, self.W
        padded = F.pad(cost.reshape(1, H, W), (_PAD, _PAD, _PAD, _PAD), value=float("inf")).reshape(-1)
        base = (torch.div(pix, W, rounding_mode="floor") + _PAD) * self.Wp + (pix % W + _PAD)  # [P]
        steps = self.step.reshape(self.R, self.K)
        costs, picks = [], []
        for r in range(self.R):  # one region at a time bounds the [K, P] temporaries
            c, k = padded[base[None, :] + steps[r][:, None]].min(0)  # [P]
            costs.append(c)
            picks.append(pix + self.di[r][k] * W + self.dj[r][k])
        return torch.stack(costs), torch.stack(picks)


def _propagate(scorer: _Scorer, state: _State, pix: torch.Tensor, nb: "_Neighbourhood") -> None:
    """Adaptive checkerboard propagation into the pixels ``pix`` (one colour), in place."""
    best_cost, q = nb.best_neighbours(state.cost, pix)  # [R, P]
    q = torch.where(torch.isinf(best_cost), pix[None], q)  # [R, P] neighbour pixel per region
    n_q = state.normal[q]  # [R, P, 3]
    z_p = transfer_depth(state.depth[q], n_q, scorer.rays[q], scorer.rays[pix][None])
    _accept(scorer, state, pix, z_p, n_q)


def _refine(scorer: _Scorer, state: _State, pix: torch.Tensor, it: int, generator) -> None:
    """Perturbed and random candidates mixed with the current plane, in place."""
    o = scorer.options
    z, n, rays = state.depth[pix], state.normal[pix], scorer.rays[pix]
    dev, dt = z.device, z.dtype
    scale = 0.5**it
    z_rand = _random_depth(z.shape, scorer.views.depth_range, generator, dev, dt)
    n_rand = _random_normal(rays, generator)
    u = torch.rand(z.shape, generator=generator, device=dev, dtype=dt) * 2 - 1
    z_pert = z * (1.0 + o.depth_perturbation * scale * u)
    n_pert = _perturb_normal(n, rays, o.normal_perturbation * scale, generator)
    depth = torch.stack([z_rand, z, z_pert, z, z_pert])
    normal = torch.stack([n, n_rand, n, n_pert, n_pert])
    _accept(scorer, state, pix, depth, normal)


def _accept(scorer: _Scorer, state: _State, pix, depth: torch.Tensor, normal: torch.Tensor) -> None:
    """Replace the planes at ``pix`` by the cheapest of the candidates ``[C, P]`` where it is cheaper."""
    cost = scorer.score(pix, depth, normal)  # [C, P]
    best_cost, best = cost.min(0)  # [P]
    better = torch.nonzero(best_cost < state.cost[pix])[:, 0]  # positions within pix
    b = best[better]
    target = pix[better]
    state.depth[target] = depth[b, better]
    state.normal[target] = normal[b, better]
    state.cost[target] = best_cost[better]


def _init_state(
    scorer: _Scorer, generator, init: tuple[torch.Tensor, torch.Tensor] | None
) -> _State:
    H, W = scorer.views.shape
    dev, dt = scorer.rays.device, scorer.rays.dtype
    depth = _random_depth((H * W,), scorer.views.depth_range, generator, dev, dt)
    normal = _random_normal(scorer.rays, generator)
    if init is not None:
        z0, n0 = init[0].reshape(-1), init[1].reshape(-1, 3)
        lo, hi = scorer.views.depth_range
        ok = (z0 >= lo) & (z0 <= hi) & ((n0 * scorer.rays).sum(-1) < -1e-6)
        depth = torch.where(ok, z0, depth)
        normal = torch.where(ok[:, None], n0, normal)
    pix = torch.arange(H * W, device=dev)
    cost = scorer.score(pix, depth[None], normal[None])[0]
    return _State(depth, normal, cost)


def _upsample_planes(
    depth: torch.Tensor, normal: torch.Tensor, K_coarse: torch.Tensor, K_fine: torch.Tensor, fine_hw: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Planes of a coarse scale carried to every pixel of the next finer one (re-intersected with its rays)."""
    Hc, Wc = depth.shape
    H, W = fine_hw
    ic = (torch.arange(H, device=depth.device) * Hc // H).clamp(max=Hc - 1)
    jc = (torch.arange(W, device=depth.device) * Wc // W).clamp(max=Wc - 1)
    zq = depth[ic][:, jc]  # [H, W]
    nq = normal[ic][:, jc]  # [H, W, 3]
    rq = pixel_rays(K_coarse, Hc, Wc)[ic][:, jc]
    rp = pixel_rays(K_fine, H, W)
    return transfer_depth(zq, nq, rq, rp), nq


def _iterate(scorer: _Scorer, state: _State, iterations: int, generator) -> None:
    H, W = scorer.views.shape
    colours = _colour_pixels(H, W, scorer.rays.device)
    nb = _Neighbourhood(H, W, scorer.rays.device)
    for it in range(iterations):
        for pix in colours:
            _propagate(scorer, state, pix, nb)
            _refine(scorer, state, pix, it, generator)


def _filter(scorer: _Scorer, state: _State) -> tuple[torch.Tensor, torch.Tensor]:
    """``keep [HW]`` bool and ``support [HW]`` (number of supporting views) of the final planes."""
    o = scorer.options
    H, W = scorer.views.shape
    pix = torch.arange(H * W, device=state.depth.device)
    photo = scorer.photometric(pix, state.depth, state.normal)  # [V, HW]
    supported = photo <= o.filter_max_view_cost
    if scorer.geometric:
        supported &= scorer.reproj(pix, state.depth) <= o.filter_geom_max_error
    angle = triangulation_angle(state.depth, scorer.rays, scorer.src_centers)  # [V, HW]
    supported &= angle >= math.radians(o.filter_min_angle_deg)
    support = supported.sum(0)
    lo, hi = scorer.views.depth_range
    keep = (scorer.aggregate(photo) <= o.filter_max_cost) & (support >= o.filter_min_consistent)
    keep &= (state.depth >= lo) & (state.depth <= hi)
    return keep, support


def patch_match(
    views: ViewSet,
    options: PatchMatchOptions,
    generator: torch.Generator,
    init: tuple[torch.Tensor, torch.Tensor] | None = None,
    geometric: bool = False,
) -> PatchMatchResult:
    """Depth and normal maps of ``views.ref`` (see the module docstring).

    ``init`` (depth ``[H, W]``, normal ``[H, W, 3]``; depth 0 = none) starts from given
    planes at full resolution instead of the coarse-to-fine random start; the geometric
    pass (``geometric=True``, needs ``views.src_depth``) runs ``geom_iterations`` there.
    """
    kernel = resolve_kernel(options.kernel, views.ref.device)
    threads = torch.get_num_threads()
    # With the kernel, only it runs in parallel (its own threads): the remaining torch ops are
    # small, and on a shared machine their parallel regions wait on descheduled threads.
    if kernel is not None:
        torch.set_num_threads(1)
    try:
        return _patch_match(views, options, generator, init, geometric, kernel, threads)
    finally:
        torch.set_num_threads(threads)


def _coarse_to_fine(views: ViewSet, options: PatchMatchOptions, generator, kernel, threads: int):
    """Random start at the coarsest scale; each finer scale starts from the planes of the last."""
    planes = None  # depth [h, w], normal [h, w, 3] and K of the previous (coarser) scale
    for level in reversed(range(max(options.num_scales, 1))):
        vs = views.downsampled(2**level)
        scorer = _Scorer(vs, options, geometric=False, kernel=kernel, num_threads=threads)
        start = None if planes is None else _upsample_planes(*planes, vs.K, vs.shape)
        state = _init_state(scorer, generator, start)
        _iterate(scorer, state, options.num_iterations, generator)
        planes = (state.depth.reshape(vs.shape), state.normal.reshape(*vs.shape, 3), vs.K)
    return scorer, state


def _patch_match(views, options, generator, init, geometric, kernel, threads) -> PatchMatchResult:
    if init is None and not geometric:
        scorer, state = _coarse_to_fine(views, options, generator, kernel, threads)
    else:
        scorer = _Scorer(views, options, geometric=geometric, kernel=kernel, num_threads=threads)
        state = _init_state(scorer, generator, init)
        _iterate(scorer, state, options.geom_iterations if geometric else options.num_iterations, generator)
    keep, support = _filter(scorer, state)
    H, W = views.shape
    depth = torch.where(keep, state.depth, torch.zeros_like(state.depth))
    normal = torch.where(keep[:, None], state.normal, torch.zeros_like(state.normal))
    return PatchMatchResult(
        depth.reshape(H, W), normal.reshape(H, W, 3), state.cost.reshape(H, W), support.reshape(H, W),
        state.depth.reshape(H, W), state.normal.reshape(H, W, 3),
    )
