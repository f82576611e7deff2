"""Plane hypotheses, plane-induced homographies and forward-backward reprojection.

Conventions (those of :mod:`mvgnerf.data.camera`)
-------------------------------------------------
* A hypothesis at reference pixel ``p = (u, v)`` (COLMAP pixel coordinates, centres
  at ``+0.5``) is a z-depth ``z`` and a camera-frame unit normal ``n`` facing the
  camera. With the ray ``r_p = K_r^-1 [u, v, 1]`` (camera z = 1) the surface point is
  ``X_p = z r_p`` and the plane is ``n · X = n · X_p = -d`` with ``d > 0`` its
  distance from the camera centre (``n · r_p < 0``).
* A source camera sees reference-frame points as ``X_s = R X + t`` (``src_from_ref``).
  The plane induces the homography ``H = K_s (R - t n^T / d) K_r^-1`` mapping
  homogeneous reference pixels to source pixels. It is written here as
  ``H = A + b g^T`` with ``A = K_s R K_r^-1``, ``b = K_s t`` and
  ``g = K_r^-T n / (z n · r_p)``, so that ``A`` and ``b`` are per view and ``g`` per
  pixel.
"""

from __future__ import annotations

import numpy as np
import torch

from mvgnerf.data.camera import View, compose_rigid, invert_rigid


def src_from_ref(ref: View, src: View) -> np.ndarray:
    """``[3, 4]`` rigid transform from the reference camera frame to the source's."""
    return compose_rigid(src.cam_from_world, invert_rigid(ref.cam_from_world))


def homography_terms(
    K_ref: torch.Tensor,  # [3, 3]
    K_src: torch.Tensor,  # [V, 3, 3]
    src_from_ref_: torch.Tensor,  # [V, 3, 4]
) -> tuple[torch.Tensor, torch.Tensor]:
    """The per-view parts of ``H = A + b g^T``: ``A = K_s R K_r^-1 [V, 3, 3]``, ``b = K_s t [V, 3]``."""
    R, t = src_from_ref_[..., :3], src_from_ref_[..., 3]
    A = K_src @ R @ torch.linalg.inv(K_ref)
    b = (K_src @ t[..., None])[..., 0]
    return A, b


def pixel_rays(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Camera-frame rays ``K^-1 [u, v, 1]`` (z = 1) through every pixel centre ``[H, W, 3]``."""
    v, u = torch.meshgrid(
        torch.arange(height, device=K.device, dtype=K.dtype) + 0.5,
        torch.arange(width, device=K.device, dtype=K.dtype) + 0.5,
        indexing="ij",
    )
    uv1 = torch.stack([u, v, torch.ones_like(u)], dim=-1)
    return uv1 @ torch.linalg.inv(K).T


def plane_vector(
    depth: torch.Tensor,  # [N]
    normal: torch.Tensor,  # [N, 3]
    rays: torch.Tensor,  # [N, 3] K^-1 p~ at the hypothesis' own pixel
    K_inv: torch.Tensor,  # [3, 3]
) -> torch.Tensor:
    """``g = K_r^-T n / (z n · r_p)`` ``[N, 3]``: the per-pixel part of the homography.

    ``g · q~ = 1 / t_q`` where ``t_q`` is the z-depth of the plane on the ray of pixel
    ``q``; in particular ``g · p~ = 1 / z``.
    """
    ndr = (normal * rays).sum(-1)  # [N] n · r_p, negative for a plane facing the camera
    return (normal @ K_inv) / (depth * ndr)[:, None]


def transfer_depth(
    depth: torch.Tensor,  # [...] z-depth of the plane at its own pixel q
    normal: torch.Tensor,  # [..., 3]
    rays_from: torch.Tensor,  # [..., 3] r_q
    rays_to: torch.Tensor,  # [..., 3] r_p
) -> torch.Tensor:
    """z-depth at pixel ``p`` of the plane through ``z_q r_q`` with normal ``n``.

    ``z_p = z_q (n · r_q) / (n · r_p)``; ``nan``-free: returns ``-1`` where the plane
    is seen edge-on or from behind at ``p`` (``n · r_p >= 0``), which callers treat as
    invalid.
    """
    num = (normal * rays_from).sum(-1)
    den = (normal * rays_to).sum(-1)
    ok = den < -1e-6
    return torch.where(ok, depth * num / torch.where(ok, den, -torch.ones_like(den)), -torch.ones_like(den))


def orient_towards_camera(normal: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
    """Unit normals ``[..., 3]`` flipped where needed so that ``n · r < 0``."""
    normal = torch.nn.functional.normalize(normal, dim=-1)
    flip = (normal * rays).sum(-1, keepdim=True) > 0
    return torch.where(flip, -normal, normal)


def reprojection_error(
    depth: torch.Tensor,  # [N] reference hypothesis depth
    points_ref: torch.Tensor,  # [N, 3] z = 1 rays of the reference pixels
    uv_ref: torch.Tensor,  # [N, 2] reference pixel coordinates
    K_ref: torch.Tensor,  # [3, 3]
    K_src: torch.Tensor,  # [V, 3, 3]
    src_from_ref_: torch.Tensor,  # [V, 3, 4]
    src_depths: torch.Tensor,  # [V, Hm, Wm] source depth maps, 0 = none
    src_sizes: torch.Tensor,  # [V, 2] (width, height) of each source
    max_error: float,
) -> torch.Tensor:
    """Forward-backward reprojection error ``[V, N]`` in reference pixels (COLMAP's geometric term).

    ``p`` at depth ``z`` projects to ``x_s`` in the source; the source depth map read
    there (nearest pixel) lifts ``x_s`` to ``X_s'``, which projects back to ``p'`` in
    the reference: the error is ``|p - p'|``, capped at ``max_error``; pixels that
    leave the source image or meet no source depth get ``max_error``.
    """
    R, t = src_from_ref_[..., :3], src_from_ref_[..., 3]  # [V, 3, 3], [V, 3]
    X = points_ref * depth[:, None]  # [N, 3]
    Xs = torch.einsum("vij,nj->vni", R, X) + t[:, None, :]  # [V, N, 3]
    hs = torch.einsum("vij,vnj->vni", K_src, Xs)  # [V, N, 3]
    zs = hs[..., 2]
    ok = zs > 1e-6
    us = hs[..., 0] / torch.where(ok, zs, torch.ones_like(zs))
    vs = hs[..., 1] / torch.where(ok, zs, torch.ones_like(zs))
    w = src_sizes[:, 0:1].to(us)
    h = src_sizes[:, 1:2].to(us)
    ok &= (us >= 0) & (us < w) & (vs >= 0) & (vs < h)
    col = us.clamp(min=0).floor().long().clamp(max=src_depths.shape[2] - 1)
    row = vs.clamp(min=0).floor().long().clamp(max=src_depths.shape[1] - 1)
    V = src_depths.shape[0]
    flat = src_depths.reshape(V, -1)
    zsrc = torch.gather(flat, 1, row * src_depths.shape[2] + col)  # [V, N]
    ok &= zsrc > 0
    # back: X_s' = z_src K_s^-1 [us, vs, 1], X_r' = R^T (X_s' - t)
    uvs1 = torch.stack([us, vs, torch.ones_like(us)], dim=-1)  # [V, N, 3]
    Xs_back = torch.einsum("vij,vnj->vni", torch.linalg.inv(K_src), uvs1) * zsrc[..., None]
    Xr_back = torch.einsum("vji,vnj->vni", R, Xs_back - t[:, None, :])  # R^T (.)
    hr = Xr_back @ K_ref.T  # [V, N, 3]
    zr = hr[..., 2]
    ok &= zr > 1e-6
    zr = torch.where(ok, zr, torch.ones_like(zr))
    err = torch.sqrt((hr[..., 0] / zr - uv_ref[:, 0]) ** 2 + (hr[..., 1] / zr - uv_ref[:, 1]) ** 2)
    return torch.where(ok, err.clamp(max=max_error), torch.full_like(err, max_error))


def triangulation_angle(
    depth: torch.Tensor,  # [N]
    rays: torch.Tensor,  # [N, 3] z = 1 rays in the reference frame
    src_centers: torch.Tensor,  # [V, 3] source camera centres in the reference frame
) -> torch.Tensor:
    """Angle ``[V, N]`` (radians) at the surface point between the rays to the two camera centres."""
    X = rays * depth[:, None]  # [N, 3]
    a = torch.nn.functional.normalize(-X, dim=-1)[None]  # towards the reference centre (origin)
    b = torch.nn.functional.normalize(src_centers[:, None, :] - X[None], dim=-1)  # [V, N, 3]
    return torch.arccos((a * b).sum(-1).clamp(-1.0, 1.0))
