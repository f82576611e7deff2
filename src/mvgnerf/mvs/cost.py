"""The PatchMatch matching cost: bilateral-weighted NCC over a plane-warped window.

For a reference pixel ``p`` with plane hypothesis ``(z, n)`` and one source view, the
window samples ``q = p + δ`` (``δ`` on a ``[-r, r]`` grid with step ``s``, as COLMAP's
``window_radius`` / ``window_step``) are mapped into the source by the plane-induced
homography ``H = A + b g^T`` (see :mod:`mvgnerf.mvs.geometry`) and sampled there
bilinearly. With the bilateral weights of the reference window (COLMAP's)::

    w_δ ∝ exp(-|δ|² / (2 σ_s²) - (I_r(q) - I_r(p))² / (2 σ_c²)),   Σ w_δ = 1

the cost is ``1 - NCC_w`` with the weighted correlation::

    NCC_w = Σ w (r - μ_r)(s - μ_s) / sqrt(Σ w (r - μ_r)² · Σ w (s - μ_s)²)

in ``[0, 2]``. It is ``MAX_COST = 2`` where the window centre leaves the source
image, any sample falls behind the source camera, or either window has a weighted
variance below ``min_var`` (no texture to match). Samples that fall outside the
source image read its nearest border pixel; window samples outside the reference
image get weight 0.

Intensities are grey values in ``[0, 1]``. Three implementations compute the same
numbers: :func:`plane_costs_torch` (vectorised, any device), the C++ kernel of
:mod:`mvgnerf.mvs.kernel` (CPU, much faster there) and :func:`reference_costs`
(per-pixel float64 loops with the textbook homography; slow, for tests).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

MAX_COST = 2.0
# Samples whose homogeneous source depth is below this count as behind the camera.
_MIN_HZ = 1e-6


def window_offsets(radius: int, step: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Window offsets ``[S, 2]`` as ``(δx, δy)``: COLMAP's ``-r, -r + s, …, <= r`` in each axis."""
    if radius < 0 or step < 1:
        raise ValueError(f"window radius must be >= 0 and step >= 1, got {radius}, {step}")
    r = torch.arange(-radius, radius + 1, step, device=device, dtype=dtype)
    dy, dx = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([dx.reshape(-1), dy.reshape(-1)], dim=-1)


@dataclass
class RefWindow:
    """Per reference pixel window tables, hypothesis-independent (computed once per image).

    ``weights[p, k]`` is ``w_δk`` (zero outside the image, rows sum to 1), ``wrc`` is
    ``w (r - μ_r)`` and ``var`` is ``Σ w (r - μ_r)²``; the pixel index ``p`` is
    row-major ``i * W + j``.
    """

    offsets: torch.Tensor  # [S, 2] (δx, δy)
    weights: torch.Tensor  # [H*W, S]
    wrc: torch.Tensor  # [H*W, S]
    var: torch.Tensor  # [H*W]
    height: int
    width: int


def reference_window(
    gray: torch.Tensor,  # [H, W] reference grey image in [0, 1]
    radius: int,
    step: int,
    sigma_spatial: float,
    sigma_color: float,
) -> RefWindow:
    """Bilateral weights and centred reference values of every pixel's window."""
    H, W = gray.shape
    offsets = window_offsets(radius, step, gray.device, gray.dtype)  # [S, 2]
    pad = radius
    padded = F.pad(gray[None, None], (pad, pad, pad, pad), value=float("nan"))[0, 0]  # [H+2r, W+2r]
    samples = torch.stack(
        [padded[pad + int(dy) : pad + int(dy) + H, pad + int(dx) : pad + int(dx) + W] for dx, dy in offsets.tolist()],
        dim=-1,
    ).reshape(H * W, -1)  # [H*W, S]
    inside = ~torch.isnan(samples)
    values = torch.nan_to_num(samples, nan=0.0)
    center = gray.reshape(H * W, 1)
    spatial = (offsets**2).sum(-1) / (2.0 * sigma_spatial**2)  # [S]
    color = (values - center) ** 2 / (2.0 * sigma_color**2)
    weights = torch.exp(-spatial[None, :] - color) * inside
    weights = weights / weights.sum(-1, keepdim=True)
    mean = (weights * values).sum(-1, keepdim=True)
    wrc = weights * (values - mean) * inside
    var = (wrc * (values - mean)).sum(-1)
    return RefWindow(offsets, weights.contiguous(), wrc.contiguous(), var.contiguous(), H, W)


def pad_sources(images: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack grey images of different sizes into ``[V, Hm, Wm]`` (edge-replicated) and their ``[V, 2]`` (W, H)."""
    Hm = max(im.shape[0] for im in images)
    Wm = max(im.shape[1] for im in images)
    out = []
    for im in images:
        ph, pw = Hm - im.shape[0], Wm - im.shape[1]
        out.append(F.pad(im[None, None], (0, pw, 0, ph), mode="replicate")[0, 0] if ph or pw else im)
    sizes = torch.tensor([[im.shape[1], im.shape[0]] for im in images], device=images[0].device)
    return torch.stack(out).contiguous(), sizes


def plane_costs_torch(
    src: torch.Tensor,  # [V, Hm, Wm] grey sources
    src_sizes: torch.Tensor,  # [V, 2] (W, H)
    A: torch.Tensor,  # [V, 3, 3]
    b: torch.Tensor,  # [V, 3]
    K_inv: torch.Tensor,  # [3, 3] reference
    window: RefWindow,
    pix: torch.Tensor,  # [N] row-major reference pixel index
    depth: torch.Tensor,  # [N]
    normal: torch.Tensor,  # [N, 3]
    min_var: float,
    max_elements: int = 1 << 22,
) -> torch.Tensor:
    """Costs ``[V, N]`` of ``N`` plane hypotheses, vectorised (chunks of ``max_elements`` samples)."""
    V = src.shape[0]
    S = window.offsets.shape[0]
    chunk = max(1, max_elements // (V * S))
    out = []
    for start in range(0, pix.shape[0], chunk):
        sl = slice(start, start + chunk)
        out.append(_plane_costs_chunk(src, src_sizes, A, b, K_inv, window, pix[sl], depth[sl], normal[sl], min_var))
    if not out:
        return torch.empty(V, 0, device=src.device, dtype=src.dtype)
    return torch.cat(out, dim=1)


def _plane_costs_chunk(src, src_sizes, A, b, K_inv, window: RefWindow, pix, depth, normal, min_var):
    V, Hm, Wm = src.shape
    W = window.width
    u = (pix % W).to(src.dtype) + 0.5
    v = torch.div(pix, W, rounding_mode="floor").to(src.dtype) + 0.5
    p1 = torch.stack([u, v, torch.ones_like(u)], dim=-1)  # [n, 3]
    rays = p1 @ K_inv.T  # [n, 3]
    ndr = (normal * rays).sum(-1)  # [n]
    ok_pixel = (depth > 0) & (ndr < -1e-6) & (window.var[pix] >= min_var)
    denom = torch.where(ok_pixel, depth * ndr, -torch.ones_like(ndr))
    g = (normal @ K_inv) / denom[:, None]  # [n, 3]  K^-T n / (z n·r)
    H = A[None] + b[None, :, :, None] * g[:, None, None, :]  # [n, V, 3, 3]
    h0 = (H @ p1[:, None, :, None])[..., 0]  # [n, V, 3] the window centre
    h = h0[..., None] + H[..., :2] @ window.offsets.T  # [n, V, 3, S]
    hz = h[:, :, 2]  # [n, V, S]
    ok = ok_pixel[:, None] & (hz > _MIN_HZ).all(-1) & (h0[..., 2] > _MIN_HZ)  # [n, V]
    hz = torch.where(hz > _MIN_HZ, hz, torch.ones_like(hz))
    c0z = torch.where(h0[..., 2] > _MIN_HZ, h0[..., 2], torch.ones_like(h0[..., 2]))
    uc, vc = h0[..., 0] / c0z, h0[..., 1] / c0z  # [n, V]
    sw = src_sizes[:, 0].to(src.dtype)  # [V]
    sh = src_sizes[:, 1].to(src.dtype)
    ok &= (uc >= 0) & (uc < sw) & (vc >= 0) & (vc < sh)
    # Clamp to the view's own border pixel centres (its padding is never read).
    us = torch.minimum(torch.maximum(h[:, :, 0] / hz, torch.full_like(hz, 0.5)), (sw - 0.5)[None, :, None])
    vs = torch.minimum(torch.maximum(h[:, :, 1] / hz, torch.full_like(hz, 0.5)), (sh - 0.5)[None, :, None])
    grid = torch.stack([2.0 * us / Wm - 1.0, 2.0 * vs / Hm - 1.0], dim=-1)  # [n, V, S, 2]
    s = F.grid_sample(
        src[:, None], grid.permute(1, 0, 2, 3), mode="bilinear", padding_mode="border", align_corners=False
    )[:, 0]  # [V, n, S]
    w = window.weights[pix][None]  # [1, n, S]
    sw_ = s * w
    mean = sw_.sum(-1)  # [V, n]
    var_s = (sw_ * s).sum(-1) - mean**2
    cov = (s * window.wrc[pix][None]).sum(-1)
    var_r = window.var[pix][None]
    ok = ok.T & (var_s >= min_var)  # [V, n]
    ncc = cov / torch.sqrt(torch.where(ok, var_r * var_s, torch.ones_like(var_s)))
    cost = (1.0 - ncc).clamp(0.0, MAX_COST)
    return torch.where(ok, cost, torch.full_like(cost, MAX_COST))


# --------------------------------------------------------------------------- reference


def _bilinear_border(img: np.ndarray, u: float, v: float) -> float:
    """Bilinear sample of ``img [H, W]`` at COLMAP pixel coordinates, clamped to the border pixels."""
    H, W = img.shape
    x = min(max(u - 0.5, 0.0), W - 1.0)
    y = min(max(v - 0.5, 0.0), H - 1.0)
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    x1, y1 = min(x0 + 1, W - 1), min(y0 + 1, H - 1)
    fx, fy = x - x0, y - y0
    top = (1 - fx) * img[y0, x0] + fx * img[y0, x1]
    bottom = (1 - fx) * img[y1, x0] + fx * img[y1, x1]
    return (1 - fy) * top + fy * bottom


def reference_costs(
    ref_gray: np.ndarray,  # [H, W]
    src_grays: list[np.ndarray],  # V x [Hs, Ws]
    K_ref: np.ndarray,  # [3, 3]
    K_srcs: list[np.ndarray],  # V x [3, 3]
    src_from_ref_: list[np.ndarray],  # V x [3, 4]
    pixels: list[tuple[int, int]],  # (row, col)
    depths: list[float],
    normals: list[np.ndarray],  # [3] each
    radius: int,
    step: int,
    sigma_spatial: float,
    sigma_color: float,
    min_var: float,
) -> np.ndarray:
    """Costs ``[V, N]`` by explicit loops in float64: ``H = K_s (R - t n^T / d) K_r^-1`` per pixel."""
    H_img, W_img = ref_gray.shape
    K_inv = np.linalg.inv(K_ref)
    out = np.full((len(src_grays), len(pixels)), MAX_COST)
    deltas = np.arange(-radius, radius + 1, step)
    for k, ((row, col), z, n) in enumerate(zip(pixels, depths, normals)):
        n = np.asarray(n, dtype=np.float64)
        p = np.array([col + 0.5, row + 0.5, 1.0])
        X = z * (K_inv @ p)
        d = -float(n @ X)  # plane n·X + d = 0, d > 0 when it faces the camera
        # reference window: values and bilateral weights
        samples, weights = [], []
        for dy in deltas:
            for dx in deltas:
                r, c = row + int(dy), col + int(dx)
                if 0 <= r < H_img and 0 <= c < W_img:
                    val = float(ref_gray[r, c])
                    wgt = np.exp(-(dx * dx + dy * dy) / (2 * sigma_spatial**2)
                                 - (val - ref_gray[row, col]) ** 2 / (2 * sigma_color**2))
                    samples.append((dx, dy, val))
                    weights.append(wgt)
        wts = np.array(weights) / np.sum(weights)
        r_vals = np.array([s[2] for s in samples])
        mu_r = float(wts @ r_vals)
        var_r = float(wts @ (r_vals - mu_r) ** 2)
        if not (z > 0 and d > 0 and var_r >= min_var):
            continue
        for vi, (img, Ks, T) in enumerate(zip(src_grays, K_srcs, src_from_ref_)):
            R, t = T[:, :3], T[:, 3]
            Hmat = Ks @ (R - np.outer(t, n) / d) @ K_inv
            hc = Hmat @ p
            Hs, Ws = img.shape
            if hc[2] <= _MIN_HZ or not (0 <= hc[0] / hc[2] < Ws and 0 <= hc[1] / hc[2] < Hs):
                continue
            s_vals, behind = [], False
            for dx, dy, _ in samples:
                hq = Hmat @ np.array([p[0] + dx, p[1] + dy, 1.0])
                if hq[2] <= _MIN_HZ:
                    behind = True
                    break
                s_vals.append(_bilinear_border(img, hq[0] / hq[2], hq[1] / hq[2]))
            # Samples outside the reference window were skipped, so every view sees the same set.
            if behind:
                continue
            s_vals = np.array(s_vals)
            mu_s = float(wts @ s_vals)
            var_s = float(wts @ (s_vals - mu_s) ** 2)
            if var_s < min_var:
                continue
            ncc = float(wts @ ((r_vals - mu_r) * (s_vals - mu_s))) / np.sqrt(var_r * var_s)
            out[vi, k] = min(max(1.0 - ncc, 0.0), MAX_COST)
    return out
