"""The pure torch functions against independent references: a per-pixel python loop,
closed-form rectified stereo, and brute-force sorting."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mvgnerf.confidence import (
    aggregate_k_smallest,
    confidence_from_error,
    forward_backward_error,
    forward_backward_error_map,
    pixel_errors,
    sample_depth,
    update_k_smallest,
)
from mvgnerf.data.arrays import read_array
from mvgnerf.data.camera import compose_rigid, invert_rigid, pixel_centers

from confidence_helpers import ground_rig, plane_depth

INF = float("inf")


def t64(a):
    return torch.as_tensor(np.asarray(a), dtype=torch.float64)


# ---------------------------------------------------------------------- sampling


def test_sample_depth_bilinear_is_exact_on_a_plane_in_inverse_depth():
    H, W = 6, 8
    uv = pixel_centers(H, W, dtype=torch.float64)
    inv = 0.3 + 0.02 * uv[..., 0] - 0.01 * uv[..., 1]  # a plane: 1/z affine in (u, v)
    depth = 1.0 / inv
    q = torch.tensor([[0.5, 0.5], [3.7, 2.2], [7.49, 5.49], [0.1, 0.2], [7.9, 5.9]], dtype=torch.float64)
    got = sample_depth(depth, q, "bilinear")
    # exact inside, and in the half-pixel border band (linear extrapolation) too
    assert torch.allclose(got, 1.0 / (0.3 + 0.02 * q[:, 0] - 0.01 * q[:, 1]), rtol=1e-12)
    near = sample_depth(depth, q, "nearest")
    assert torch.equal(near, depth[q[:, 1].long(), q[:, 0].long()])


def test_sample_depth_invalid_outside_and_at_holes():
    depth = torch.full((4, 5), 2.0, dtype=torch.float64)
    depth[1, 2] = 0.0
    q = torch.tensor(
        [[-0.01, 1.0], [5.0, 1.0], [1.0, 4.0], [float("nan"), 1.0], [INF, 1.0], [2.5, 1.5], [2.0, 1.0], [3.5, 2.5], [4.99, 3.99]],
        dtype=torch.float64,
    )
    bil = sample_depth(depth, q, "bilinear")
    near = sample_depth(depth, q, "nearest")
    # outside / non-finite -> 0 in both modes
    assert torch.all(bil[:5] == 0) and torch.all(near[:5] == 0)
    # (2.5, 1.5) is the hole's centre; (2.0, 1.0) interpolates with it
    assert bil[5] == 0 and bil[6] == 0 and near[5] == 0 and near[6] == 0
    # (3.5, 2.5) is a pixel centre away from the hole: weight-0 neighbours do not matter
    assert bil[7] == 2.0 and near[7] == 2.0 and float(bil[8]) == pytest.approx(2.0) and near[8] == 2.0


# ---------------------------------------------------------------------- brute force


def _bilinear_inverse(D, x, y):
    H, W = D.shape
    gx, gy = x - 0.5, y - 0.5
    j0, i0 = min(max(math.floor(gx), 0), W - 2), min(max(math.floor(gy), 0), H - 2)
    a, b = gx - j0, gy - i0
    inv = 0.0
    for di, dj, w in ((0, 0, (1 - a) * (1 - b)), (0, 1, a * (1 - b)), (1, 0, (1 - a) * b), (1, 1, a * b)):
        if w == 0:
            continue
        d = D[i0 + di, j0 + dj]
        if d <= 0:
            return 0.0
        inv += w / d
    return 1.0 / inv


def brute_force_error(i, j, D_r, view_r, D_s, view_s, sampling):
    """The paper's recipe for one pixel, scalar by scalar, through world coordinates."""
    d = float(D_r[i, j])
    if d <= 0:
        return INF
    p = np.array([j + 0.5, i + 0.5, 1.0])
    X_world = view_r.R.T @ (d * np.linalg.solve(view_r.camera.K, p) - view_r.t)
    Xs = view_s.R @ X_world + view_s.t
    if Xs[2] <= 0:
        return INF
    qh = view_s.camera.K @ Xs
    qu, qv = qh[0] / qh[2], qh[1] / qh[2]
    H, W = D_s.shape
    if not (0 <= qu < W and 0 <= qv < H):
        return INF
    if sampling == "nearest":
        ds = float(D_s[int(math.floor(qv)), int(math.floor(qu))])
    else:
        ds = _bilinear_inverse(D_s, qu, qv)
    if ds <= 0:
        return INF
    Y_world = view_s.R.T @ (ds * np.linalg.solve(view_s.camera.K, [qu, qv, 1.0]) - view_s.t)
    Yr = view_r.R @ Y_world + view_r.t
    if Yr[2] <= 0:
        return INF
    ph = view_r.camera.K @ Yr
    return (ph[0] / ph[2] - p[0]) ** 2 + (ph[1] / ph[2] - p[1]) ** 2


@pytest.mark.parametrize("sampling", ["bilinear", "nearest"])
def test_vectorised_error_equals_a_per_pixel_loop(small_scene, sampling):
    ws, _ = small_scene
    views = ws.views()
    rng = np.random.default_rng(3)
    ref, src = views[0], views[1]
    D_r = read_array(ws.gt_dir / "depth_maps" / f"{ref.name}.bin").astype(np.float64)
    D_s = read_array(ws.gt_dir / "depth_maps" / f"{src.name}.bin").astype(np.float64)
    D_s = np.where(D_s > 0, D_s * (1 + 0.01 * rng.standard_normal(D_s.shape)), 0.0)  # make it non-trivial
    D_s[20:30, 40:50] = 0.0  # a hole
    rel = t64(compose_rigid(src.cam_from_world, invert_rigid(ref.cam_from_world)))
    emap = forward_backward_error_map(t64(D_r), t64(ref.camera.K), t64(D_s), t64(src.camera.K), rel, sampling).numpy()
    H, W = D_r.shape
    pixels = [(int(rng.integers(H)), int(rng.integers(W))) for _ in range(150)]
    n_finite = 0
    for i, j in pixels:
        ref_e = brute_force_error(i, j, D_r, ref, D_s, src, sampling)
        if math.isinf(ref_e):
            assert math.isinf(emap[i, j]), (i, j, emap[i, j])
        else:
            n_finite += 1
            assert emap[i, j] == pytest.approx(ref_e, rel=1e-7, abs=1e-9), (i, j)
    assert n_finite > 30
    # the pixel-set entry point gives the same numbers as the map
    ii, jj = np.array(pixels).T
    uv = t64(np.stack([jj + 0.5, ii + 0.5], axis=1))
    e = forward_backward_error(uv, t64(D_r[ii, jj]), t64(ref.camera.K), t64(D_s), t64(src.camera.K), rel, sampling)
    assert np.array_equal(e.numpy(), emap[ii, jj])


# ---------------------------------------------------------------------- closed form


def _rectified(width=40, height=10, f=50.0, b=0.212):
    """Reference at the origin, source translated by b along x; both look down +z."""
    K = t64([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    src_from_ref = t64([[1, 0, 0, -b], [0, 1, 0, 0], [0, 0, 1, 0]])
    return K, src_from_ref


@pytest.mark.parametrize("sampling", ["bilinear", "nearest"])
def test_offset_source_depth_gives_the_closed_form_error_pattern(sampling):
    """Fronto-parallel plane z = Z0. The source's left half reads Z0 + δ: a reference pixel
    landing there moves back by f b (1/(Z0+δ) - 1/Z0) px along the baseline; elsewhere 0."""
    W, H, f, b, Z0, delta = 40, 10, 50.0, 0.212, 2.0, 0.1
    K, rel = _rectified(W, H, f, b)
    depth_ref = torch.full((H, W), Z0, dtype=torch.float64)
    depth_src = depth_ref.clone()
    depth_src[:, : W // 2] += delta
    e = forward_backward_error_map(depth_ref, K, depth_src, K, rel, sampling).numpy()
    expected = (f * b * (1 / (Z0 + delta) - 1 / Z0)) ** 2
    q = np.arange(W) + 0.5 - f * b / Z0  # source column of each reference column (5.3 px disparity)
    assert np.all(np.isinf(e[:, q < 0])) and np.all(np.isfinite(e[:, q >= 0]))
    if sampling == "nearest":
        corrupted, exact = np.floor(q) < W // 2, np.floor(q) >= W // 2
    else:  # pixel centres of the corrupted columns end at W/2 - 0.5; between them it blends
        corrupted, exact = q <= W // 2 - 0.5, q >= W // 2 + 0.5
    corrupted &= q >= 0
    assert corrupted.sum() > 10 and exact.sum() > 10
    assert np.allclose(e[:, corrupted], expected, rtol=1e-9)
    assert np.all(e[:, exact] < 1e-20)
    blend = ~corrupted & ~exact & (q >= 0)
    assert np.all((e[:, blend] > 0) & (e[:, blend] < expected))


def test_offset_reference_depth_gives_the_same_closed_form_error():
    W, H, f, b, Z0, delta = 40, 10, 50.0, 0.212, 2.0, -0.15
    K, rel = _rectified(W, H, f, b)
    depth_src = torch.full((H, W), Z0, dtype=torch.float64)
    e = forward_backward_error_map(depth_src + delta, K, depth_src, K, rel).numpy()
    q = np.arange(W) + 0.5 - f * b / (Z0 + delta)
    expected = (f * b * (1 / Z0 - 1 / (Z0 + delta))) ** 2
    assert np.all(np.isinf(e[:, q < 0]))
    assert np.allclose(e[:, q >= 0], expected, rtol=1e-9)


def test_exact_planar_multiview_gives_zero_error():
    views = ground_rig()
    D = {v.name: t64(plane_depth(v, [0, 0, 1], 0.0)) for v in views}
    ref = views[0]
    sources = [
        (D[v.name], t64(v.camera.K), t64(compose_rigid(v.cam_from_world, invert_rigid(ref.cam_from_world))))
        for v in views[1:]
    ]
    e, n = pixel_errors(D[ref.name], t64(ref.camera.K), sources, k=4)
    assert torch.isfinite(e).float().mean() > 0.9
    assert n.max() == 4 and (n == 4).float().mean() > 0.5
    assert e[torch.isfinite(e)].max() < 1e-6  # float32 depth maps: rounding only


@pytest.mark.device
def test_runs_on_the_device_of_its_inputs(device):
    W, H = 40, 10
    K, rel = _rectified(W, H)
    depth = torch.full((H, W), 2.0)
    e = forward_backward_error_map(depth.to(device), K, (depth + 0.1).to(device), K, rel)
    assert e.device.type == device.type and e.dtype == torch.float32
    ref = forward_backward_error_map(depth.double(), K, depth.double() + 0.1, K, rel)
    assert torch.allclose(e.cpu().double(), ref, rtol=1e-4)


# ---------------------------------------------------------------------- aggregation


def test_streaming_k_smallest_equals_sorting():
    rng = np.random.default_rng(0)
    errs = rng.exponential(size=(7, 5, 6))
    errs[rng.random(errs.shape) < 0.4] = INF
    best = torch.full((4, 5, 6), INF, dtype=torch.float64)
    for s in range(7):
        best = update_k_smallest(best, t64(errs[s]))
    e, n = aggregate_k_smallest(best, min_valid=1)
    srt = np.sort(errs, axis=0)[:4]
    n_ref = np.isfinite(srt).sum(axis=0)
    with np.errstate(invalid="ignore"):
        e_ref = np.where(np.isfinite(srt), srt, 0).sum(axis=0) / n_ref
    assert np.array_equal(n.numpy(), n_ref)
    assert np.allclose(e.numpy()[n_ref > 0], e_ref[n_ref > 0])
    assert np.all(np.isnan(e.numpy()[n_ref == 0]))


def test_fewer_than_k_valid_views_follow_min_valid():
    # per pixel: 4, 3, 1 and 0 valid errors among the k = 4 smallest
    best = t64([[1.0, 2.0, 5.0, INF], [3.0, 4.0, INF, INF], [5.0, 6.0, INF, INF], [7.0, INF, INF, INF]])
    e, n = aggregate_k_smallest(best, min_valid=1)
    assert n.tolist() == [4, 3, 1, 0]
    assert e[:3].tolist() == [4.0, 4.0, 5.0] and math.isnan(e[3])
    e, _ = aggregate_k_smallest(best, min_valid=3)
    assert e[:2].tolist() == [4.0, 4.0] and torch.isnan(e[2:]).all()
    e, _ = aggregate_k_smallest(best, min_valid=4)
    assert e[0] == 4.0 and torch.isnan(e[1:]).all()
    c = confidence_from_error(e, 4.0)
    assert c.tolist() == pytest.approx([math.exp(-1), 0, 0, 0])


def test_missing_reference_depth_is_undefined():
    W, H = 40, 10
    K, rel = _rectified(W, H)
    src = torch.full((H, W), 2.0, dtype=torch.float64)
    depth = src.clone()
    depth[3, 20] = 0.0
    e, n = pixel_errors(depth, K, [(src, K, rel)], k=4)
    assert torch.isnan(e[3, 20]) and n[3, 20] == 0
    assert torch.isfinite(e[3, 10:]).sum() == W - 10 - 1  # the first 5.3 columns leave the source
    assert confidence_from_error(e, 1.0)[3, 20] == 0.0


def test_confidence_formula():
    e = t64([0.0, 0.5, 1.0, 2.0, float("nan")])
    c = confidence_from_error(e, 1.0)
    assert torch.allclose(c, t64([1.0, math.exp(-0.25), math.exp(-1.0), math.exp(-4.0), 0.0]))
    # scale-free: only e / ē matters
    assert torch.allclose(confidence_from_error(e * 1e-6, 1e-6), c)
    # ē = 0 only when every defined error is 0
    assert confidence_from_error(t64([0.0, float("nan")]), 0.0).tolist() == [1.0, 0.0]
