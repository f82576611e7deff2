"""Plane homographies, depth transfer and forward-backward reprojection against closed forms."""

import numpy as np
import torch

from mvgnerf.data.camera import look_at
from mvgnerf.mvs.geometry import (
    homography_terms,
    pixel_rays,
    plane_vector,
    reprojection_error,
    transfer_depth,
    triangulation_angle,
)

K = np.array([[50.0, 0.0, 32.0], [0.0, 52.0, 24.0], [0.0, 0.0, 1.0]])


def _t(x):
    return torch.tensor(np.asarray(x), dtype=torch.float64)


def test_homography_is_the_textbook_plane_homography():
    rng = np.random.default_rng(0)
    T = look_at(np.array([0.4, -0.1, 0.1]), np.array([0.0, 0.0, 3.0]), np.array([0.0, -1.0, 0.0]))
    R, t = T[:, :3], T[:, 3]
    A, b = homography_terms(_t(K), _t(K[None]), _t(T[None]))
    for _ in range(5):
        u, v, z = rng.uniform(0, 64), rng.uniform(0, 48), rng.uniform(1, 5)
        n = np.array([rng.normal(0, 0.3), rng.normal(0, 0.3), -1.0])
        n /= np.linalg.norm(n)
        ray = np.linalg.inv(K) @ [u, v, 1.0]
        d = -n @ (z * ray)
        H_ref = K @ (R - np.outer(t, n) / d) @ np.linalg.inv(K)
        g = plane_vector(_t([z]), _t(n[None]), _t(ray[None]), _t(np.linalg.inv(K)))[0].numpy()
        H = A[0].numpy() + np.outer(b[0].numpy(), g)
        np.testing.assert_allclose(H / H[2, 2], H_ref / H_ref[2, 2], rtol=1e-9, atol=1e-9)
        # and a point of the plane lands where the source camera sees it
        q = np.array([u + 3.0, v - 2.0, 1.0])
        rq = np.linalg.inv(K) @ q
        X = rq * (-d / (n @ rq))
        x_s = K @ (R @ X + t)
        h = H @ q
        np.testing.assert_allclose(h[:2] / h[2], x_s[:2] / x_s[2], rtol=1e-9)


def test_transfer_depth_follows_the_plane():
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    d = 2.5
    rays = pixel_rays(_t(K), 48, 64).numpy()
    z_true = -d / (rays @ n)  # [H, W] depth of the plane on each ray
    zq = _t(z_true[10, 10])
    out = transfer_depth(zq, _t(n), _t(rays[10, 10]), _t(rays[30, 50]))
    np.testing.assert_allclose(out.item(), z_true[30, 50], rtol=1e-12)
    # seen from behind: invalid (-1)
    assert transfer_depth(zq, _t(-n), _t(rays[10, 10]), _t(rays[30, 50])).item() == -1.0


def _two_cameras_and_plane():
    T = look_at(np.array([0.5, 0.0, 0.0]), np.array([0.0, 0.0, 3.0]), np.array([0.0, -1.0, 0.0]))
    n = np.array([0.2, 0.1, -1.0])
    n /= np.linalg.norm(n)
    d = 3.0
    H, W = 48, 64
    rays_ref = pixel_rays(_t(K), H, W).numpy()
    z_ref = -d / (rays_ref @ n)
    # the source's own depth map of the same plane: plane in the source frame n_s = R n, d_s = d - n_s . t
    R, t = T[:, :3], T[:, 3]
    n_s = R @ n
    d_s = d - n_s @ t
    z_src = -d_s / (pixel_rays(_t(K), H, W).numpy() @ n_s)
    return T, z_ref, z_src, rays_ref


def test_reprojection_error_vanishes_for_consistent_depths():
    T, z_ref, z_src, rays = _two_cameras_and_plane()
    H, W = z_ref.shape
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    uv = np.stack([u, v], -1).reshape(-1, 2)
    args = dict(K_ref=_t(K), K_src=_t(K[None]), src_from_ref_=_t(T[None]), src_sizes=torch.tensor([[W, H]]),
                max_error=3.0)
    err = reprojection_error(_t(z_ref.ravel()), _t(rays.reshape(-1, 3)), _t(uv), src_depths=_t(z_src[None]), **args)
    inside = err[0] < 3.0
    assert inside.float().mean() > 0.5
    # the source depth is read at the nearest pixel centre: at most the plane's slope over half a pixel
    assert err[0][inside].max() < 0.3
    wrong = reprojection_error(_t(z_ref.ravel() * 1.3), _t(rays.reshape(-1, 3)), _t(uv),
                               src_depths=_t(z_src[None]), **args)
    assert wrong[0][inside].median() > 1.0
    empty = reprojection_error(_t(z_ref.ravel()), _t(rays.reshape(-1, 3)), _t(uv),
                               src_depths=_t(np.zeros_like(z_src)[None]), **args)
    assert (empty == 3.0).all()


def test_triangulation_angle():
    angle = triangulation_angle(_t([1.0]), _t([[0.0, 0.0, 1.0]]), _t([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(np.degrees(angle.item()), 45.0, rtol=1e-12)


def test_cpp_reprojection_matches_torch():
    import pytest

    from mvgnerf.mvs.kernel import load_kernel, reprojection_errors_cpp, reprojection_terms

    kernel = load_kernel()
    if kernel is None:
        pytest.skip("the C++ kernel cannot be built here (no compiler)")
    T, z_ref, z_src, rays = _two_cameras_and_plane()
    H, W = z_ref.shape
    f = torch.float32
    rng = np.random.default_rng(0)
    depth = z_ref.ravel() * rng.uniform(0.97, 1.03, H * W)  # errors from 0 to a few px
    src = z_src.copy()
    src[:, :5] = 0.0  # no source depth: max error
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    uv = np.stack([u, v], -1).reshape(-1, 2)
    Kt, Ks, Tt = torch.tensor(K, dtype=f), torch.tensor(K[None], dtype=f), torch.tensor(T[None], dtype=f)
    sizes = torch.tensor([[W, H]])
    ref = reprojection_error(torch.tensor(depth, dtype=f), torch.tensor(rays.reshape(-1, 3), dtype=f),
                             torch.tensor(uv, dtype=f), Kt, Ks, Tt, torch.tensor(src[None], dtype=f), sizes, 3.0)
    A, b = homography_terms(Kt, Ks, Tt)
    B, c = reprojection_terms(Kt, Ks, Tt)
    cpp = reprojection_errors_cpp(kernel, torch.tensor(src[None], dtype=f), sizes, A, b, B, c,
                                  torch.arange(H * W), torch.tensor(depth, dtype=f), W, 3.0)
    assert (ref < 3.0).float().mean() > 0.3 and (ref == 3.0).any()
    close = (cpp - ref).abs() < 1e-3
    # float32 rounding can move a projection across a pixel border (another nearest source pixel)
    assert close.float().mean() > 0.99
    assert ((cpp - ref).abs() < 0.3).all()
