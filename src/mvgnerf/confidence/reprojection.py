"""Forward-backward reprojection error and the MVG-NeRF confidence, as pure torch functions.

Every function runs on the device and dtype of its inputs (depth maps decide) and
touches no file. Conventions are those of :mod:`mvgnerf.data.camera`: OpenCV axes,
COLMAP pixel coordinates (pixel ``(i, j)`` has its centre at ``(j + 0.5, i + 0.5)``),
z-depth, ``0`` (or anything ``<= 0``) = no depth. Invalid errors are ``+inf``; an
undefined aggregated error is ``nan``.

The error of reference pixel ``p`` (a pixel centre with depth ``d_r(p) > 0``) against
source view ``s``, with ``[R | t] = s_from_r`` and ``~x`` the homogeneous ``[x, 1]``::

    X   = d_r(p) K_r^-1 ~p                 back-project p with its depth (ref frame)
    q   = pi(K_s (R X + t))                project into the source (z_s > 0 required)
    d_s = D_s(q)                           read the source depth at q (see sample_depth);
                                           invalid if q is outside the source image or
                                           D_s has no depth there
    Y   = R^T (d_s K_s^-1 ~q - t)          back-project q with d_s, back in the ref frame
    p'  = pi(K_r Y)                        re-project into the reference (z_r > 0 required)
    e_s(p) = |p - p'|^2                    squared pixel distance, px^2

Note that ``q`` is back-projected at its continuous position, not at the centre of the
pixel whose depth was read (as COLMAP's geometric-consistency term does), so exact
depth maps give ``e = 0`` up to the interpolation error of ``D_s``.

The per-pixel error is the mean of the ``K`` smallest valid ``e_s(p)`` over the source
views (fewer when fewer are valid, see :func:`aggregate_k_smallest`), and the confidence
``c = exp(-(e / ē)^2)`` with ``ē`` the mean of ``e`` over all valid pixels of all images
(:func:`confidence_from_error`).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

from mvgnerf.data.camera import pixel_centers, project_points, rays_from_pixels

SAMPLING_MODES = ("bilinear", "nearest")


def _identity_pose(like: torch.Tensor) -> torch.Tensor:
    """``[3, 4]`` identity ``[I | 0]`` on the device/dtype of ``like``."""
    return torch.eye(3, 4, device=like.device, dtype=like.dtype)


def sample_depth(
    depth: torch.Tensor,  # [H, W] z-depth, <= 0 = none
    uv: torch.Tensor,  # [..., 2] continuous COLMAP pixel coordinates
    mode: str = "bilinear",
) -> torch.Tensor:  # [...] sampled z-depth, 0 = invalid
    """Read a depth map at continuous pixel coordinates; ``0`` where there is no value.

    A point is inside the image when ``0 <= u < W`` and ``0 <= v < H``; outside, or with
    non-finite coordinates, the result is ``0``.

    * ``nearest``: the depth of the pixel that contains ``(u, v)``, i.e. row
      ``floor(v)``, column ``floor(u)``.
    * ``bilinear``: interpolates **inverse** depth between the four pixel centres around
      ``(u, v)``: with ``x = u - 0.5 = j0 + a`` and ``y = v - 0.5 = i0 + b``
      (``0 <= a, b < 1`` between pixel centres)::

          1 / D(u, v) = (1-a)(1-b)/D[i0, j0] + a(1-b)/D[i0, j0+1]
                      + (1-a) b /D[i0+1, j0] + a b  /D[i0+1, j0+1]

      Inverse depth is affine in pixel coordinates on a plane, so this is exact on
      planar surfaces. Every neighbour with a non-zero weight must have depth, else the
      result is ``0`` (no blending across holes). In the half-pixel band along the
      border (no pixel centre beyond it), the two nearest rows/columns are extrapolated
      linearly (``a`` or ``b`` in ``[-0.5, 0)`` or ``[1, 1.5)``), which stays exact on planes.
    """
    if mode not in SAMPLING_MODES:
        raise ValueError(f"sampling must be one of {SAMPLING_MODES}, got {mode!r}")
    H, W = depth.shape
    u, v = uv[..., 0], uv[..., 1]
    inside = torch.isfinite(u) & torch.isfinite(v) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    # Clamp in the float domain before casting, so that inf/nan/huge values never
    # reach the integer conversion; masked by `inside` afterwards.
    u = torch.nan_to_num(u, nan=-1.0).clamp(-2.0, W + 1.0)
    v = torch.nan_to_num(v, nan=-1.0).clamp(-2.0, H + 1.0)
    zero = torch.zeros((), device=depth.device, dtype=depth.dtype)
    if mode == "nearest":
        j = torch.floor(u).clamp(0, W - 1).long()
        i = torch.floor(v).clamp(0, H - 1).long()
        d = depth[i, j]
        return torch.where(inside & (d > 0), d, zero)

    x, y = u - 0.5, v - 0.5
    # The cell's top-left centre, kept inside the image so that the half-pixel border
    # band extrapolates linearly from the two nearest rows/columns (a, b in [-0.5, 1.5)).
    j0f = torch.floor(x).clamp(0, max(W - 2, 0))
    i0f = torch.floor(y).clamp(0, max(H - 2, 0))
    a, b = x - j0f, y - i0f  # [...] offsets from the cell's top-left centre
    j0, i0 = j0f.long(), i0f.long()
    ok = inside
    inv = torch.zeros_like(u)
    for di, dj, w in ((0, 0, (1 - a) * (1 - b)), (0, 1, a * (1 - b)), (1, 0, (1 - a) * b), (1, 1, a * b)):
        d = depth[(i0 + di).clamp(0, H - 1), (j0 + dj).clamp(0, W - 1)]
        has = d > 0
        ok = ok & (has | (w == 0))
        inv = inv + torch.where(has, w / torch.where(has, d, torch.ones_like(d)), zero)
    good = ok & (inv > 0)
    return torch.where(good, 1.0 / torch.where(good, inv, torch.ones_like(inv)), zero)


def forward_backward_error(
    uv_ref: torch.Tensor,  # [..., 2] reference pixel coordinates (normally pixel centres)
    depth_ref: torch.Tensor,  # [...] their z-depths, <= 0 = none
    K_ref: torch.Tensor,  # [3, 3]
    depth_src: torch.Tensor,  # [Hs, Ws] source z-depth map
    K_src: torch.Tensor,  # [3, 3]
    src_from_ref: torch.Tensor,  # [3, 4] relative pose [R | t]
    sampling: str = "bilinear",
) -> torch.Tensor:  # [...] e_s = |p - p'|^2 in px^2, +inf where invalid
    """Squared forward-backward reprojection error of reference pixels against one source.

    See the module docstring for the math. Invalid (``+inf``) where the reference has
    no depth, the point is behind the source camera, ``q`` falls outside the source
    image, the source has no depth at ``q`` (:func:`sample_depth`), or the re-projected
    point is behind the reference camera.
    """
    dtype, device = depth_src.dtype, depth_src.device
    uv_ref = uv_ref.to(device=device, dtype=dtype)
    depth_ref = depth_ref.to(device=device, dtype=dtype)
    K_ref = K_ref.to(device=device, dtype=dtype)
    K_src = K_src.to(device=device, dtype=dtype)
    src_from_ref = src_from_ref.to(device=device, dtype=dtype)
    eye = _identity_pose(depth_src)  # the reference camera frame is "world" here

    _, ray_ref = rays_from_pixels(uv_ref, K_ref, eye)  # [..., 3] K_r^-1 ~p (z = 1)
    X = ray_ref * depth_ref[..., None]  # [..., 3] ref frame
    q, z_src = project_points(X, K_src, src_from_ref)  # [..., 2], [...]
    valid = (depth_ref > 0) & (z_src > 0)
    d_src = sample_depth(depth_src, q, sampling)  # [...]
    valid = valid & (d_src > 0)
    q = torch.where(valid[..., None], q, torch.zeros_like(q))  # keep inf/nan out of the math
    origin, ray_src = rays_from_pixels(q, K_src, src_from_ref)  # [..., 3] in the ref frame
    Y = origin + ray_src * d_src[..., None]  # [..., 3] R^T (d_s K_s^-1 ~q - t)
    p2, z_back = project_points(Y, K_ref, eye)  # [..., 2], [...]
    valid = valid & (z_back > 0)
    err = ((p2 - uv_ref) ** 2).sum(dim=-1)  # [...]
    inf = torch.full((), float("inf"), device=device, dtype=dtype)
    return torch.where(valid & torch.isfinite(err), err, inf)


def forward_backward_error_map(
    depth_ref: torch.Tensor,  # [H, W]
    K_ref: torch.Tensor,  # [3, 3]
    depth_src: torch.Tensor,  # [Hs, Ws]
    K_src: torch.Tensor,  # [3, 3]
    src_from_ref: torch.Tensor,  # [3, 4]
    sampling: str = "bilinear",
    chunk: int = 1 << 20,
) -> torch.Tensor:  # [H, W] px^2, +inf where invalid
    """:func:`forward_backward_error` for every pixel centre of a reference depth map,
    ``chunk`` pixels at a time (bounded memory on large images)."""
    H, W = depth_ref.shape
    uv = pixel_centers(H, W, device=depth_ref.device, dtype=depth_ref.dtype).reshape(-1, 2)  # [HW, 2]
    d = depth_ref.reshape(-1)  # [HW]
    out = torch.empty_like(d)
    for s in range(0, d.numel(), chunk):
        out[s : s + chunk] = forward_backward_error(
            uv[s : s + chunk], d[s : s + chunk], K_ref, depth_src, K_src, src_from_ref, sampling
        )
    return out.reshape(H, W)


def update_k_smallest(
    best: torch.Tensor,  # [k, ...] current k smallest errors (+inf = none yet)
    err: torch.Tensor,  # [...] errors against one more source view
) -> torch.Tensor:  # [k, ...]
    """Merge one source's errors into a running set of the ``k`` smallest per pixel.

    Streaming the sources through this keeps memory at ``(k + 1) H W`` whatever the
    number of source views.
    """
    k = best.shape[0]
    return torch.topk(torch.cat([best, err[None]], dim=0), k, dim=0, largest=False).values


def aggregate_k_smallest(
    best: torch.Tensor,  # [k, ...] the k smallest errors per pixel, +inf = invalid
    min_valid: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:  # e [...] (nan = undefined), n [...] int64
    """Per-pixel error ``e = mean of the min(n, k) smallest valid errors``.

    ``n`` is the number of valid source views among the ``k`` smallest (``min(#valid,
    k)``). Pixels with ``n < min_valid`` get ``e = nan`` (undefined, hence confidence
    0); so ``min_valid = k`` demands ``k`` valid views, ``min_valid = 1`` takes the mean
    of whatever is available.
    """
    finite = torch.isfinite(best)  # [k, ...]
    n = finite.sum(dim=0)  # [...]
    total = torch.where(finite, best, torch.zeros_like(best)).sum(dim=0)  # [...]
    e = total / n.clamp(min=1).to(best.dtype)
    nan = torch.full((), float("nan"), device=best.device, dtype=best.dtype)
    return torch.where(n >= max(int(min_valid), 1), e, nan), n


def pixel_errors(
    depth_ref: torch.Tensor,  # [H, W]
    K_ref: torch.Tensor,  # [3, 3]
    sources: Iterable[tuple[torch.Tensor, torch.Tensor, torch.Tensor]],  # (depth [Hs, Ws], K_s [3, 3], s_from_r [3, 4])
    k: int = 4,
    min_valid: int = 1,
    sampling: str = "bilinear",
) -> tuple[torch.Tensor, torch.Tensor]:  # e [H, W] px^2 (nan = undefined), n [H, W]
    """``e_uv``: the mean of the ``k`` smallest forward-backward errors over the sources.

    Also ``nan`` where the reference has no depth. ``sources`` is consumed one at a
    time (it may be a generator that loads depth maps lazily).
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    best = torch.full((k, *depth_ref.shape), float("inf"), device=depth_ref.device, dtype=depth_ref.dtype)
    for depth_src, K_src, src_from_ref in sources:
        err = forward_backward_error_map(depth_ref, K_ref, depth_src.to(depth_ref), K_src, src_from_ref, sampling)
        best = update_k_smallest(best, err)
    e, n = aggregate_k_smallest(best, min_valid)
    e = torch.where(depth_ref > 0, e, torch.full_like(e, float("nan")))
    return e, n


def confidence_from_error(
    e: torch.Tensor,  # [...] px^2, nan = undefined
    e_bar: float,  # mean of e over all valid pixels of all images
) -> torch.Tensor:  # [...] in [0, 1]
    """``c = exp(-(e / ē)^2)``; ``c = 0`` where ``e`` is undefined.

    ``ē = 0`` happens only when every defined error is exactly 0; then ``c = 1`` there.
    The formula is scale-free: ``c`` depends on ``e`` only relative to its mean.
    """
    defined = torch.isfinite(e)
    if not (e_bar > 0):  # 0 or nan
        return defined.to(e.dtype)
    c = torch.exp(-((e / e_bar) ** 2))
    return torch.where(defined, c, torch.zeros_like(c))
