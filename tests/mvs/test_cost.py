"""The matching cost: vectorised torch and the C++ kernel against a float64 per-pixel loop."""

import numpy as np
import pytest
import torch

from mvgnerf.mvs.cost import MAX_COST, pad_sources, plane_costs_torch, reference_costs, reference_window, window_offsets
from mvgnerf.mvs.geometry import homography_terms
from mvgnerf.mvs.kernel import load_kernel, plane_costs_cpp

RADIUS, STEP, SIGMA_S, SIGMA_C, MIN_VAR = 4, 2, 4.0, 0.2, 1e-5


def _setup(scene, crop_second=True):
    """Sources of different sizes (the second one cropped) to exercise padding and borders."""
    srcs = [im.astype(np.float32) for im in scene.images[1:]]
    if crop_second:
        srcs[1] = srcs[1][:-6, :-9]
    K = scene.K
    Ks = [K] * len(srcs)
    Ts = scene.poses[1:]
    src, sizes = pad_sources([torch.from_numpy(s) for s in srcs])
    A, b = homography_terms(torch.tensor(K, dtype=torch.float32), torch.tensor(np.stack(Ks), dtype=torch.float32),
                            torch.tensor(np.stack(Ts), dtype=torch.float32))
    ref = torch.from_numpy(scene.images[0].astype(np.float32))
    win = reference_window(ref, RADIUS, STEP, SIGMA_S, SIGMA_C)
    Kinv = torch.linalg.inv(torch.tensor(K, dtype=torch.float32))
    return srcs, Ks, Ts, src, sizes, A, b, win, Kinv


def _hypotheses(scene, n=120, seed=0):
    """Around the truth, far from it, and pixels on the border of the image."""
    rng = np.random.default_rng(seed)
    H, W = scene.depth.shape
    rows = rng.integers(0, H, n)
    cols = rng.integers(0, W, n)
    rows[:6], cols[:6] = [0, H - 1, 0, H - 1, 3, H // 2], [0, W - 1, W - 1, 0, 1, W - 2]
    z = scene.depth[rows, cols] * rng.uniform(0.8, 1.2, n)
    normals = scene.normal + rng.normal(0, 0.3, (n, 3))
    normals[:, 2] = -np.abs(normals[:, 2]) - 0.3  # facing the camera
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    pix = torch.tensor(rows * W + cols)
    return rows, cols, z, normals, pix


def test_window_offsets_follow_colmap():
    off = window_offsets(5, 2)
    assert off.shape == (36, 2)
    assert sorted(set(off[:, 0].tolist())) == [-5, -3, -1, 1, 3, 5]
    assert window_offsets(2, 1).shape == (25, 2)


def test_torch_cost_matches_float64_reference(slanted_plane):
    scene = slanted_plane
    srcs, Ks, Ts, src, sizes, A, b, win, Kinv = _setup(scene)
    rows, cols, z, normals, pix = _hypotheses(scene)
    fast = plane_costs_torch(src, sizes, A, b, Kinv, win, pix, torch.tensor(z, dtype=torch.float32),
                             torch.tensor(normals, dtype=torch.float32), MIN_VAR).numpy()
    ref = reference_costs(scene.images[0], [s.astype(np.float64) for s in srcs], scene.K, Ks, Ts,
                          list(zip(rows.tolist(), cols.tolist())), z.tolist(), list(normals),
                          RADIUS, STEP, SIGMA_S, SIGMA_C, MIN_VAR)
    assert (ref < MAX_COST).mean() > 0.5  # most hypotheses are valid: the comparison means something
    assert (ref == MAX_COST).any()  # and some leave a source image
    np.testing.assert_allclose(fast, ref, atol=2e-4)


def test_cpp_kernel_matches_torch(slanted_plane):
    kernel = load_kernel()
    if kernel is None:
        pytest.skip("the C++ kernel cannot be built here (no compiler)")
    scene = slanted_plane
    _, _, _, src, sizes, A, b, win, Kinv = _setup(scene)
    _, _, z, normals, pix = _hypotheses(scene, n=2000, seed=1)
    z = torch.tensor(z, dtype=torch.float32)
    n = torch.tensor(normals, dtype=torch.float32)
    z[:5] = -1.0  # invalid depth: max cost in both
    fast = plane_costs_torch(src, sizes, A, b, Kinv, win, pix, z, n, MIN_VAR)
    for threads in (1, 2):
        cpp = plane_costs_cpp(kernel, src, sizes, A, b, Kinv, win, pix, z, n, MIN_VAR, num_threads=threads)
        assert cpp.shape == fast.shape
        torch.testing.assert_close(cpp, fast, atol=2e-4, rtol=0)
    assert (fast[:, :5] == MAX_COST).all()


def test_true_plane_is_the_cheapest(fronto_plane):
    """At the exact depth and normal the cost is near 0 and below that of depths 2 % off."""
    scene = fronto_plane
    _, _, _, src, sizes, A, b, win, Kinv = _setup(scene, crop_second=False)
    H, W = scene.depth.shape
    rows, cols = np.meshgrid(np.arange(8, H - 8), np.arange(8, W - 8), indexing="ij")
    pix = torch.tensor((rows * W + cols).ravel())
    z = torch.tensor(scene.depth[rows, cols].ravel(), dtype=torch.float32)
    n = torch.tensor(scene.normal, dtype=torch.float32).expand(len(pix), 3).contiguous()

    def agg(depth):
        return plane_costs_torch(src, sizes, A, b, Kinv, win, pix, depth, n, MIN_VAR).sort(0).values[:2].mean(0)

    at_truth = agg(z)
    assert at_truth.median() < 0.02
    assert (at_truth < agg(z * 1.02)).float().mean() > 0.95
    assert (at_truth < agg(z * 0.98)).float().mean() > 0.95


def test_textureless_window_costs_max():
    flat = torch.full((20, 20), 0.5)
    win = reference_window(flat, 2, 1, 2.0, 0.2)
    assert (win.var < MIN_VAR).all()
    K = torch.tensor([[20.0, 0, 10], [0, 20.0, 10], [0, 0, 1]])
    T = torch.tensor([[[1.0, 0, 0, -0.1], [0, 1, 0, 0], [0, 0, 1, 0]]])
    A, b = homography_terms(K, K[None], T)
    src, sizes = pad_sources([torch.rand(20, 20)])
    pix = torch.arange(400)
    costs = plane_costs_torch(src, sizes, A, b, torch.linalg.inv(K), win, pix, torch.full((400,), 2.0),
                              torch.tensor([0.0, 0.0, -1.0]).expand(400, 3), MIN_VAR)
    assert (costs == MAX_COST).all()


def test_kernel_can_be_switched_off(monkeypatch):
    """MVGNERF_NO_EXT=1 (or no compiler) gives None, and callers use the torch cost."""
    import mvgnerf.mvs.kernel as km
    from mvgnerf import ext
    from mvgnerf.mvs.patchmatch import resolve_kernel

    monkeypatch.setattr(ext, "_loaded", {})  # a fresh process as far as the builder knows
    monkeypatch.setenv("MVGNERF_NO_EXT", "1")
    with pytest.warns(RuntimeWarning, match="patchmatch C.. kernel is unavailable"):
        assert km.load_kernel() is None
    assert resolve_kernel("auto", torch.device("cpu")) is None
    with pytest.raises(RuntimeError, match="could not be built or is disabled.*MVGNERF_NO_EXT"):
        resolve_kernel("cpp", torch.device("cpu"))
    assert resolve_kernel("torch", torch.device("cpu")) is None
