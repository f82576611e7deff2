"""Choosing the density threshold from the rendered opacity (``--threshold auto``).

A fixed ``tau`` (the paper's 50) depends on how sharp the trained density is and on
the normalisation (:mod:`mvgnerf.mesh.extract` explains the units). ``auto`` picks the
level set that agrees with what the NeRF *renders*: along each camera ray the
transmittance is ``T(t) = exp(-int_0^t sigma(s) ds)`` and the rendered (median) depth
is where ``T`` falls to 1/2, i.e. where the optical depth reaches ``ln 2``. The density
at that point is the iso-value whose surface passes through the rendered depth on
that ray; the median over many rays is the threshold:

    tau_auto = median_rays sigma(t*),   int_near^{t*} sigma ds = ln 2

Rays whose optical depth never reaches ``ln 2`` inside the box (they miss the scene)
are ignored. The integral uses ``num_samples`` midpoint samples between the ray's box
entry and exit; within the crossing segment the optical depth is interpolated
linearly and ``sigma`` is queried once more at ``t*``. For a step of height ``H`` (a
hard surface) ``tau_auto = H``, for a ramp it is the level crossed at ``T = 1/2``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from mvgnerf.errors import MvgnerfError
from mvgnerf.mesh.extract import DEFAULT_CHUNK, DensityFn

LN2 = math.log(2.0)


def ray_box_intersection(
    origins: torch.Tensor,  # [R, 3]
    directions: torch.Tensor,  # [R, 3]
    box_min: torch.Tensor,  # [3]
    box_max: torch.Tensor,  # [3]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab test: entry ``near [R]``, exit ``far [R]`` (``near >= 0``) and ``hit [R]``."""
    inv = 1.0 / torch.where(directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions)
    t0 = (box_min - origins) * inv  # [R, 3]
    t1 = (box_max - origins) * inv
    near = torch.minimum(t0, t1).amax(dim=-1).clamp_min(0.0)
    far = torch.maximum(t0, t1).amin(dim=-1)
    return near, far, far > near


@torch.no_grad()
def opacity_crossings(
    density_fn: DensityFn,
    origins: torch.Tensor,  # [R, 3]
    directions: torch.Tensor,  # [R, 3] unit
    near: torch.Tensor,  # [R]
    far: torch.Tensor,  # [R]
    num_samples: int = 256,
    chunk: int = DEFAULT_CHUNK,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per ray, the distance ``t*`` where the optical depth reaches ln 2, and whether it does.

    Returns ``t_star [R]`` and ``crossed [R]`` (bool); ``t_star`` is meaningless where
    ``crossed`` is false.
    """
    num_rays = origins.shape[0]
    u = (torch.arange(num_samples, device=origins.device, dtype=origins.dtype) + 0.5) / num_samples  # [S]
    step = (far - near) / num_samples  # [R] segment length (unit directions: NeRF length)
    t = near[:, None] + (far - near)[:, None] * u[None, :]  # [R, S] midpoints
    points = origins[:, None, :] + directions[:, None, :] * t[..., None]  # [R, S, 3]
    flat = points.reshape(-1, 3)
    sigma = torch.cat(
        [density_fn(flat[i : i + chunk]).reshape(-1).float() for i in range(0, flat.shape[0], chunk)]
    ).reshape(num_rays, num_samples)
    sigma = torch.nan_to_num(sigma, nan=0.0, posinf=1e30).clamp_min(0.0).to(origins.dtype)
    depth = torch.cumsum(sigma * step[:, None], dim=1)  # [R, S] optical depth at each segment's end
    crossed = depth[:, -1] >= LN2
    k = torch.searchsorted(depth, torch.full((num_rays, 1), LN2, device=depth.device, dtype=depth.dtype))
    k = k.clamp_max(num_samples - 1).squeeze(1)  # [R] first segment whose end reaches ln 2
    before = torch.where(k > 0, depth.gather(1, (k - 1).clamp_min(0)[:, None]).squeeze(1), torch.zeros_like(near))
    sigma_k = sigma.gather(1, k[:, None]).squeeze(1).clamp_min(1e-30)
    start = near + step * k.to(near.dtype)  # [R] segment start
    t_star = torch.minimum(start + ((LN2 - before) / sigma_k).clamp_min(0.0), start + step)
    return t_star, crossed


@torch.no_grad()
def auto_threshold(
    density_fn: DensityFn,
    origins: torch.Tensor,  # [R, 3] NeRF frame
    directions: torch.Tensor,  # [R, 3] any length
    box_min: np.ndarray,  # [3] NeRF frame
    box_max: np.ndarray,
    num_samples: int = 256,
    quantile: float = 0.5,
    chunk: int = DEFAULT_CHUNK,
) -> dict:
    """``tau_auto`` (module doc) and its statistics, from rays on the device of ``origins``.

    Returns ``{"threshold", "rays", "rays_crossing", "quantiles": {q: sigma}}``.
    Raises :class:`MvgnerfError` when no ray becomes half opaque inside the box.
    """
    directions = directions / directions.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    lo = torch.as_tensor(np.asarray(box_min), dtype=origins.dtype, device=origins.device)
    hi = torch.as_tensor(np.asarray(box_max), dtype=origins.dtype, device=origins.device)
    near, far, hit = ray_box_intersection(origins, directions, lo, hi)
    o, d, near, far = origins[hit], directions[hit], near[hit], far[hit]
    t_star, crossed = opacity_crossings(density_fn, o, d, near, far, num_samples, chunk)
    if not bool(crossed.any()):
        raise MvgnerfError(
            "no camera ray becomes half opaque inside the box: the field is empty there",
            hint="check the training run, or pass a fixed --threshold",
        )
    x = o[crossed] + d[crossed] * t_star[crossed, None]  # [M, 3] points of T = 1/2
    sigma = torch.cat([density_fn(x[i : i + chunk]).reshape(-1).float() for i in range(0, x.shape[0], chunk)])
    sigma = torch.nan_to_num(sigma, nan=0.0).double().cpu().numpy()
    qs = (0.1, 0.25, 0.5, 0.75, 0.9)
    return {
        "threshold": float(np.quantile(sigma, quantile)),
        "quantile": quantile,
        "rays": int(origins.shape[0]),
        "rays_crossing": int(crossed.sum()),
        "sigma_quantiles": {str(q): float(np.quantile(sigma, q)) for q in qs},
    }
