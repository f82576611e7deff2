"""Volume rendering as small pure functions (in the style of nerfacc's ``volrend.py``).

Conventions (see :mod:`mvgnerf.data.camera`)
--------------------------------------------
* Rays live in the NeRF frame: ``x(t) = o + t d`` where ``d`` has camera-frame
  z = 1 (``rays_from_pixels`` with ``cam_from_nerf``), so the ray parameter ``t``
  *is* the camera z-depth in NeRF units (``scale`` times the world z-depth).
* Samples along a ray are ``t [R, S]`` sorted ascending. Each sample owns the interval
  between the midpoints to its neighbours (the first starts at ``near``, the last
  ends at ``far``): the intervals partition ``[near, far]`` for any sample set, a
  stratified one, a coarse+fine union or an occupancy-filtered one.
* Density ``σ`` is per unit *Euclidean* length, so the optical thickness of an
  interval is ``σ_i δ_i`` with ``δ_i = (end_i - start_i) |d|``.
* Weights: ``α_i = 1 - exp(-σ_i δ_i)``, ``T_i = exp(-Σ_{j<i} σ_j δ_j)``,
  ``w_i = T_i α_i``; ``Σ_i w_i = 1 - T_{S} ≤ 1`` is the accumulated opacity.
* Depth ``D̂ = Σ_i w_i t_i`` is therefore a camera z-depth (NeRF units), directly
  comparable with COLMAP's z-depth maps times ``scale``; no cosine correction.
* Normals: ``n = -∇σ / |∇σ|`` (outward, NeRF frame); the composited
  ``N̂ = Σ_i w_i n_i`` is rotated into the camera frame with the camera's ``R``.
  An outward normal of a surface seen from outside already faces the camera
  (``n · x_cam < 0``), the orientation of MVS normal maps, so nothing is flipped:
  a flip would hide wrongly oriented geometry from the normal loss.

Packed samples (the fast sampler, as nerfacc's): ``N`` samples in one flat array with
``ray_indices [N]`` non-decreasing, each ray's samples contiguous and in order along
the ray; the ``*_packed`` functions equal their dense versions on the same samples.
The fused kernel versions of some of these (compositing, sampling, normal selection)
are in :mod:`mvgnerf.nerf.ops`, which uses these as their references.

Shapes are in comments: ``R`` rays, ``S`` samples per ray, ``N`` points.
"""

from __future__ import annotations

from collections.abc import Callable

import torch


DensityFn = Callable[[torch.Tensor], torch.Tensor]  # x [N, 3] -> sigma [N]


def ray_aabb(
    origins: torch.Tensor,  # [R, 3]
    directions: torch.Tensor,  # [R, 3]
    aabb: torch.Tensor,  # [2, 3] min, max
    near_min: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab intersection of rays with a box: ``t_near [R]``, ``t_far [R]``, ``hit [R]``.

    ``t_near`` is at least ``near_min`` (cameras inside the box start there); rays that
    miss get ``t_near = t_far`` (an empty interval) and ``hit = False``.
    """
    inv = 1.0 / torch.where(directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions)
    t0 = (aabb[0] - origins) * inv  # [R, 3]
    t1 = (aabb[1] - origins) * inv
    t_near = torch.minimum(t0, t1).amax(dim=-1).clamp_min(near_min)  # [R]
    t_far = torch.maximum(t0, t1).amin(dim=-1)  # [R]
    hit = t_far > t_near
    t_far = torch.where(hit, t_far, t_near)
    return t_near, t_far, hit


def stratified_samples(
    near: torch.Tensor,  # [R]
    far: torch.Tensor,  # [R]
    num: int,
    u: torch.Tensor | None = None,  # [R, num] in [0, 1); None = bin centres
) -> torch.Tensor:
    """One sample in each of ``num`` equal bins of ``[near, far]``: ``t [R, num]``.

    ``t_k = near + (k + u_k) (far - near) / num``; ``u = 0.5`` gives the bin centres
    (deterministic rendering), ``u ~ U[0, 1)`` the stratified training samples.
    """
    k = torch.arange(num, device=near.device, dtype=near.dtype)  # [S]
    # without u, k + 0.5 once for all rays: the same values, half the passes over [R, S]
    ku = k + 0.5 if u is None else k + u  # [S] or [R, S]
    return near[:, None] + ku * ((far - near) / num)[:, None]  # [R, S]


def sample_intervals(
    t: torch.Tensor,  # [R, S] sorted
    near: torch.Tensor,  # [R]
    far: torch.Tensor,  # [R]
) -> tuple[torch.Tensor, torch.Tensor]:
    """``starts, ends [R, S]``: the midpoints between neighbouring samples, clamped to
    ``[near, far]``; the intervals partition ``[near, far]``."""
    mid = 0.5 * (t[:, 1:] + t[:, :-1])  # [R, S-1]
    starts = torch.cat([near[:, None], mid], dim=-1)
    ends = torch.cat([mid, far[:, None]], dim=-1)
    starts = torch.minimum(torch.maximum(starts, near[:, None]), far[:, None])
    ends = torch.minimum(torch.maximum(ends, near[:, None]), far[:, None])
    return starts, ends


def render_weights(
    sigma: torch.Tensor,  # [R, S] >= 0
    deltas: torch.Tensor,  # [R, S] Euclidean interval lengths
) -> tuple[torch.Tensor, torch.Tensor]:
    """``w_i = T_i (1 - exp(-σ_i δ_i))`` and the transmittance ``T_i`` before each sample.

    ``T_i = exp(-Σ_{j<i} σ_j δ_j)`` uses an exclusive cumulative sum of optical
    thickness rather than a product of ``1 - α``, which is exact and stable.
    Returns ``weights [R, S]``, ``transmittance [R, S]``.
    """
    tau = sigma * deltas  # [R, S]
    tau_excl = torch.cumsum(tau, dim=-1) - tau  # [R, S]  Σ_{j<i}
    trans = torch.exp(-tau_excl)
    alpha = 1.0 - torch.exp(-tau)
    return trans * alpha, trans


def packed_ray_starts(ray_indices: torch.Tensor, num_rays: int) -> torch.Tensor:
    """``[N]``: the index of each packed sample's ray's first sample (``ray_indices [N]``
    non-decreasing)."""
    counts = torch.bincount(ray_indices, minlength=num_rays)  # [R]
    return (torch.cumsum(counts, dim=0) - counts)[ray_indices]


def exclusive_sum_packed(values: torch.Tensor, ray_indices: torch.Tensor, num_rays: int) -> torch.Tensor:
    """``Σ_{j<i} v_j`` within each ray of packed samples ``[N]``: a cumulative sum over the
    whole pack minus its value at the ray's first sample, in float64: the pack's total
    grows with every ray before, and float32 would lose the small sums after it."""
    v = values.double()
    excl = torch.cumsum(v, dim=0) - v  # Σ over all earlier samples of the pack
    return (excl - excl[packed_ray_starts(ray_indices, num_rays)]).to(values.dtype)


def render_weights_packed(
    sigma: torch.Tensor,  # [N] >= 0
    deltas: torch.Tensor,  # [N] Euclidean interval lengths
    ray_indices: torch.Tensor,  # [N] int64, non-decreasing
    num_rays: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`render_weights` on packed samples: ``weights [N]``, ``transmittance [N]``
    (the exclusive sums of ``σ δ`` by :func:`exclusive_sum_packed`)."""
    tau = sigma * deltas  # [N]
    trans = torch.exp(-exclusive_sum_packed(tau, ray_indices, num_rays))
    alpha = 1.0 - torch.exp(-tau)
    return trans * alpha, trans


def accumulate_packed(
    weights: torch.Tensor,  # [N]
    values: torch.Tensor | None,  # [N, C] or [N]; None = opacity
    ray_indices: torch.Tensor,  # [N] int64
    num_rays: int,
) -> torch.Tensor:
    """``Σ_i w_i v_i`` per ray on packed samples: ``[R, C]`` (``[R]`` for scalars or opacity)."""
    if values is None:
        return weights.new_zeros(num_rays).index_add(0, ray_indices, weights)
    if values.dim() == 1:
        return weights.new_zeros(num_rays).index_add(0, ray_indices, weights * values)
    return weights.new_zeros(num_rays, values.shape[1]).index_add(0, ray_indices, weights[:, None] * values)


def distortion_packed(
    weights: torch.Tensor,  # [N]
    s: torch.Tensor,  # [N] sample positions along the ray (Euclidean, non-decreasing per ray)
    deltas: torch.Tensor,  # [N] Euclidean interval lengths
    ray_indices: torch.Tensor,  # [N] int64, non-decreasing
    num_rays: int,
) -> torch.Tensor:
    """Mip-NeRF 360's distortion loss per ray ``[R]`` on packed samples:

    ``L = Σ_{i,j} w_i w_j |s_i - s_j| + (1/3) Σ_i w_i² δ_i``

    small when the weight concentrates in one short stretch of the ray (a surface),
    large when it splits between a floater and the surface. The double sum is
    ``2 Σ_i w_i (s_i W_i - U_i)`` with the exclusive per-ray sums ``W_i = Σ_{j<i} w_j``
    and ``U_i = Σ_{j<i} w_j s_j`` (samples in order along each ray,
    :func:`exclusive_sum_packed`). ``s`` is taken at the samples, not at the interval
    midpoints; units: length along the ray (NeRF units).
    """
    W = exclusive_sum_packed(weights, ray_indices, num_rays)
    U = exclusive_sum_packed(weights * s, ray_indices, num_rays)
    per_sample = 2.0 * weights * (s * W - U) + weights * weights * deltas / 3.0
    return weights.new_zeros(num_rays).index_add(0, ray_indices, per_sample)


def free_mass(
    weights: torch.Tensor,  # [N]
    t: torch.Tensor,  # [N] z-depth of each sample
    ray_indices: torch.Tensor,  # [N] int64
    free_depth: torch.Tensor,  # [R] z-depth in front of which a ray should be empty
) -> torch.Tensor:  # [R]
    """The weight a ray puts in front of ``free_depth``: ``Σ_{i: t_i < z} w_i = 1 - T(z)``
    up to the sample in which ``z`` falls (packed or, with ``ray_indices`` from a dense
    layout, dense samples). In ``[0, 1]``; 0 for rays with ``free_depth <= near``."""
    front = (t < free_depth[ray_indices]).to(weights.dtype)
    return weights.new_zeros(free_depth.shape[0]).index_add(0, ray_indices, weights * front)


def accumulate(
    weights: torch.Tensor,  # [R, S]
    values: torch.Tensor | None = None,  # [R, S, C] or [R, S]; None = opacity
) -> torch.Tensor:
    """``Σ_i w_i v_i`` along each ray: ``[R, C]`` (``[R]`` for scalar values or opacity)."""
    if values is None:
        return weights.sum(dim=-1)
    if values.dim() == weights.dim():
        return (weights * values).sum(dim=-1)
    return (weights[..., None] * values).sum(dim=-2)


def composite_rgb(
    weights: torch.Tensor,  # [R, S]
    rgb: torch.Tensor,  # [R, S, 3]
    background: torch.Tensor | None = None,  # [R, 3] or [3]
) -> torch.Tensor:
    """``Ĉ = Σ w_i c_i + (1 - Σ w_i) c_bg``: ``[R, 3]``."""
    color = accumulate(weights, rgb)
    if background is not None:
        color = color + (1.0 - weights.sum(dim=-1, keepdim=True)) * background
    return color


def render_depth(
    weights: torch.Tensor,  # [R, S]
    t: torch.Tensor,  # [R, S] sample parameters
    normalize: bool = False,
) -> torch.Tensor:
    """``D̂ = Σ w_i t_i``: camera z-depth in NeRF units, ``[R]`` (see module doc).

    The losses use the unnormalised sum, as the paper; ``normalize=True`` divides by
    the opacity (for depth maps of partly transparent rays).
    """
    depth = accumulate(weights, t)
    if normalize:
        depth = depth / weights.sum(dim=-1).clamp_min(1e-6)
    return depth


def median_depth(
    weights: torch.Tensor,  # [R, S]
    t: torch.Tensor,  # [R, S] sample parameters, ascending
    level: float = 0.5,
) -> torch.Tensor:
    """``[R]``: ``t`` of each ray's first sample whose inclusive weight sum ``Σ_{j<=i} w_j``
    reaches ``level`` (nerfacto's "median" depth), ``0`` where the ray never does. Unlike
    ``D̂`` it lies on one sample, so a half-transparent thin surface in front of the
    background is not averaged with it."""
    reached = torch.cumsum(weights, dim=-1) >= level  # [R, S]
    first = reached.int().argmax(dim=-1)  # [R]: the first True (0 where none)
    return torch.where(reached.any(dim=-1), t.gather(-1, first[:, None])[:, 0], torch.zeros_like(first, dtype=t.dtype))


def median_depth_packed(
    weights: torch.Tensor,  # [N]
    t: torch.Tensor,  # [N]
    ray_indices: torch.Tensor,  # [N] int64, non-decreasing
    num_rays: int,
    level: float = 0.5,
) -> torch.Tensor:
    """:func:`median_depth` on packed samples, ``[R]``."""
    reached = (exclusive_sum_packed(weights, ray_indices, num_rays) + weights) >= level  # [N]
    n = torch.arange(weights.shape[0], device=weights.device)
    first = torch.full((num_rays,), weights.shape[0], dtype=torch.int64, device=weights.device)
    first = first.scatter_reduce(0, ray_indices[reached], n[reached], reduce="amin")
    hit = first < weights.shape[0]
    out = t.new_zeros(num_rays)
    out[hit] = t[first[hit]]
    return out


def sample_pdf(
    bins: torch.Tensor,  # [R, B+1] sorted bin edges
    weights: torch.Tensor,  # [R, B] >= 0
    num: int,
    u: torch.Tensor | None = None,  # [R, num] sorted in [0, 1); None = evenly spaced
    eps: float = 1e-5,
) -> torch.Tensor:
    """Hierarchical sampling: ``num`` samples ``[R, num]`` from the piecewise-constant
    PDF ``p ∝ weights`` on ``bins``, by inverting its piecewise-linear CDF.

    ``eps`` is added to every weight so empty rays sample uniformly. With sorted ``u``
    the samples come out sorted. No gradient flows into the samples.
    """
    weights = weights.detach() + eps
    pdf = weights / weights.sum(dim=-1, keepdim=True)  # [R, B]
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, dim=-1)], dim=-1)  # [R, B+1]
    cdf[:, -1] = 1.0
    if u is None:
        u = torch.linspace(0.5 / num, 1.0 - 0.5 / num, num, device=bins.device, dtype=bins.dtype)
        u = u.expand(bins.shape[0], num)
    u = u.contiguous()
    idx = torch.searchsorted(cdf.contiguous(), u, right=True)  # [R, num] in [1, B+1]
    below = (idx - 1).clamp(0, cdf.shape[-1] - 1)
    above = idx.clamp(0, cdf.shape[-1] - 1)
    cdf_lo, cdf_hi = cdf.gather(-1, below), cdf.gather(-1, above)
    bin_lo, bin_hi = bins.detach().gather(-1, below), bins.detach().gather(-1, above)
    denom = torch.where(cdf_hi - cdf_lo < 1e-12, torch.ones_like(cdf_lo), cdf_hi - cdf_lo)
    frac = ((u - cdf_lo) / denom).clamp(0.0, 1.0)
    return bin_lo + frac * (bin_hi - bin_lo)


def density_gradient_fd(
    density_fn: DensityFn,
    x: torch.Tensor,  # [N, 3]
    h: float,
    return_density: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """``∇σ(x) [N, 3]`` by central differences ``(σ(x + h e_k) - σ(x - h e_k)) / 2h``.

    ``h`` is in NeRF units; the six offsets are evaluated in one batch of ``6N``
    points. Gradients flow into the field's parameters through all six. With
    ``return_density`` also the mean of the six densities ``[N]``, the scale of ``σ``
    at ``x`` (for :func:`flat_density`).
    """
    eye = torch.eye(3, device=x.device, dtype=x.dtype) * h  # [3, 3]
    offsets = torch.cat([eye, -eye], dim=0)  # [6, 3]
    pts = (x[None, :, :] + offsets[:, None, :]).reshape(-1, 3)  # [6N, 3]
    sig = density_fn(pts).reshape(6, -1)  # [6, N]
    grad = ((sig[:3] - sig[3:]) / (2.0 * h)).T  # [N, 3]
    return (grad, sig.mean(dim=0)) if return_density else grad


def fd_gradient(
    sig6: torch.Tensor,  # [N, 6] σ at x + h e_k (columns 0..2), x - h e_k (3..5)
    h: float,
) -> tuple[torch.Tensor, torch.Tensor]:  # ∇σ [N, 3], mean of the six [N]
    """:func:`density_gradient_fd` with ``return_density`` from the six densities, point-major."""
    return (sig6[:, :3] - sig6[:, 3:]) / (2.0 * h), sig6.mean(dim=1)


def fd_log_gradient(
    sig6: torch.Tensor,  # [N, 6] σ at x + h e_k (columns 0..2), x - h e_k (3..5)
    h: float,
    floor: float = 1e-10,
    ceiling: float = float("inf"),
) -> tuple[torch.Tensor, torch.Tensor]:  # ∇ log σ [N, 3], valid [N] bool
    """``∇ log σ ≈ (log σ(x + h e_k) - log σ(x - h e_k)) / 2h``: exact for a log-density
    that is linear along each axis (an exponential density, as VolSDF's outside a
    surface), where ``∇σ / σ`` from differences of ``σ`` is off by ``sinh(hg) / (hg)``
    (1.18 at ``hg = 1``). Valid where all six densities lie in ``(floor, ceiling)``
    (not outside the box, not on a clamp)."""
    valid = ((sig6 > floor) & (sig6 < ceiling)).all(dim=1)
    ls = torch.log(sig6.clamp_min(floor))
    return (ls[:, :3] - ls[:, 3:]) / (2.0 * h), valid


def eikonal_residual(
    log_grad: torch.Tensor,  # [N, 3] ∇ log σ
    beta: float,
) -> torch.Tensor:  # [N]
    """``(|∇s| - 1)²`` of the signed distance ``s = -β (log σ + log 2β)`` (VolSDF's Laplace
    density outside a surface, ``σ = exp(-s/β) / 2β``): ``∇s = -β ∇ log σ``."""
    return (beta * torch.sqrt((log_grad * log_grad).sum(dim=-1) + 1e-12) - 1.0) ** 2


def density_gradient_autograd(
    density_fn: DensityFn,
    x: torch.Tensor,  # [N, 3]
    create_graph: bool = True,
    return_density: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """``∇σ(x) [N, 3]`` by autograd (needs a field whose density is twice differentiable
    when ``create_graph`` is used for training); with ``return_density`` also ``σ(x) [N]``."""
    with torch.enable_grad():
        x = x.detach().requires_grad_(True)
        sigma = density_fn(x)
        (grad,) = torch.autograd.grad(sigma.sum(), x, create_graph=create_graph)
    return (grad, sigma) if return_density else grad


def flat_density(
    grad: torch.Tensor,  # [N, 3] ∇σ
    density: torch.Tensor,  # [N] σ (its scale at the point)
    min_log_gradient: float,
) -> torch.Tensor:
    """``[N]`` bool: points where ``|∇σ| <= min_log_gradient · σ``, i.e. ``|∇ log σ|`` is
    at most ``min_log_gradient`` per NeRF unit: flat or saturated density (inside an
    opaque region the density sits at its clamp and ``∇σ = 0``). Their normal is
    undefined, and the Jacobian of ``∇σ / |∇σ|`` with respect to the field's
    log-density, about ``1 / (2h |∇ log σ|)``, is unbounded there: such points must not
    carry a normal loss."""
    g = grad.detach().norm(dim=-1)
    return g <= min_log_gradient * density.detach().clamp_min(0.0)


def normals_from_gradient(
    grad: torch.Tensor,  # [N, 3]
    eps: float = 1e-8,
) -> torch.Tensor:
    """Outward unit normals ``n = -∇σ / |∇σ|``, ``[N, 3]`` (zero where ``∇σ = 0``)."""
    return -grad / torch.sqrt((grad * grad).sum(dim=-1, keepdim=True) + eps)


def rotate_to_camera(
    vectors: torch.Tensor,  # [R, 3] NeRF frame
    R: torch.Tensor,  # [R, 3, 3] or [3, 3] camera rotations (cam_from_nerf)
) -> torch.Tensor:
    """``R v``: NeRF-frame vectors into each ray's camera frame, ``[R, 3]``."""
    if R.dim() == 2:
        return vectors @ R.T
    return torch.einsum("rij,rj->ri", R, vectors)
