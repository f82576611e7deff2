"""PatchMatch on analytic textured planes whose depth and normal are known exactly."""

import numpy as np
import pytest
import torch

from mvgnerf.mvs.kernel import load_kernel
from mvgnerf.mvs.patchmatch import PatchMatchOptions, ViewSet, patch_match

# sigma_color is COLMAP's 0.2, as when these bounds were set. The default 0.1 is for depth edges,
# which these single planes do not have; on the slanted one it is worse (within 1 % 0.960 -> 0.918,
# median normal error 2.7 -> 4.4 degrees), as the smaller colour sigma leaves fewer samples per window.
FAST = PatchMatchOptions(window_radius=4, window_step=2, num_iterations=3, num_scales=1, geom_iterations=1,
                         sigma_color=0.2)
BORDER = 6  # the window needs some image around it


def _errors(result, scene):
    H, W = scene.depth.shape
    inner = np.zeros((H, W), bool)
    inner[BORDER:-BORDER, BORDER:-BORDER] = True
    depth = result.depth.numpy()
    normal = result.normal.numpy()
    valid = depth > 0
    sel = inner & valid
    rel = np.abs(depth[sel] - scene.depth[sel]) / scene.depth[sel]
    angle = np.degrees(np.arccos(np.clip(normal[sel] @ scene.normal, -1, 1)))
    return rel, angle, valid[inner].mean()


@pytest.mark.parametrize("plane", ["fronto_plane", "slanted_plane"])
def test_recovers_depth_and_normal_of_a_plane(plane, request):
    scene = request.getfixturevalue(plane)
    result = patch_match(scene.viewset(), FAST, torch.Generator().manual_seed(0))
    rel, angle, completeness = _errors(result, scene)
    assert completeness > 0.9
    assert np.mean(rel < 0.01) > 0.92
    assert np.median(rel) < 0.003  # ~0.01 px of disparity
    assert np.median(angle) < 4.0
    # normals face the camera and are unit length; filtered pixels are exactly zero
    n = result.normal.reshape(-1, 3)
    valid = result.depth.reshape(-1) > 0
    H, W = scene.depth.shape
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    rays = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3) @ torch.linalg.inv(
        torch.tensor(scene.K, dtype=torch.float32)).T
    assert torch.allclose(n[valid].norm(dim=-1), torch.ones(int(valid.sum())), atol=1e-4)
    assert ((n * rays).sum(-1)[valid] < 0).all()
    assert (n[~valid] == 0).all()


def test_coarse_to_fine_and_torch_fallback_agree_with_the_truth(slanted_plane):
    """Two scales of one iteration each; and the pure-torch cost (the path without a compiler,
    and on GPUs), which is ~25x slower on CPU, hence the single iterations."""
    opts = PatchMatchOptions(window_radius=4, window_step=2, num_iterations=1, num_scales=2, kernel="torch")
    result = patch_match(slanted_plane.viewset(), opts, torch.Generator().manual_seed(1))
    rel, angle, completeness = _errors(result, slanted_plane)
    assert completeness > 0.85 and np.mean(rel < 0.01) > 0.8 and np.median(angle) < 6.0
    if load_kernel() is not None:
        cpp = patch_match(slanted_plane.viewset(), PatchMatchOptions(**{**opts.__dict__, "kernel": "cpp"}),
                          torch.Generator().manual_seed(1))
        rel_c, _, completeness_c = _errors(cpp, slanted_plane)
        assert abs(np.mean(rel_c < 0.01) - np.mean(rel < 0.01)) < 0.05
        assert abs(completeness_c - completeness) < 0.05


def test_geometric_pass_keeps_consistent_and_drops_inconsistent_pixels(fronto_plane):
    scene = fronto_plane
    photo = patch_match(scene.viewset(), FAST, torch.Generator().manual_seed(0))
    # Exact source depth maps: the geometric pass keeps (almost) everything it had.
    src_depth = [_source_depth(scene, i) for i in range(1, len(scene.poses))]
    geo = patch_match(scene.viewset(src_depth=src_depth), FAST, torch.Generator().manual_seed(0),
                      init=(photo.raw_depth, photo.raw_normal), geometric=True)
    rel, _, completeness = _errors(geo, scene)
    assert completeness > 0.85 and np.mean(rel < 0.01) > 0.97
    strict = patch_match(scene.viewset(src_depth=src_depth),
                         PatchMatchOptions(**{**FAST.__dict__, "geom_weight": 0.0, "filter_min_consistent": 3}),
                         torch.Generator().manual_seed(0), init=(photo.raw_depth, photo.raw_normal), geometric=True)
    assert _errors(strict, scene)[2] > 0.8
    # Source depth maps of random depths: the (correct) planes are consistent with none, so the
    # support filter drops them. (geom_weight 0 keeps the planes; with a weight the search would
    # hunt for chance agreement with the noise.) With these short baselines a random depth is
    # within 1 px by chance for ~20 % of pixels per view, so ask for 3 of the 4 views.
    rng = np.random.default_rng(0)
    bad = [rng.uniform(1.0, 4.0, d.shape) for d in src_depth]
    no_pull = PatchMatchOptions(**{**FAST.__dict__, "geom_weight": 0.0, "filter_min_consistent": 3})
    geo_bad = patch_match(scene.viewset(src_depth=bad), no_pull, torch.Generator().manual_seed(0),
                          init=(photo.raw_depth, photo.raw_normal), geometric=True)
    assert (geo_bad.depth > 0).float().mean() < 0.1


def _source_depth(scene, i):
    """Exact z-depth of the plane in source camera ``i``."""
    R, t = scene.poses[i][:, :3], scene.poses[i][:, 3]
    n_s = R @ scene.normal
    d_s = scene.d - n_s @ t
    H, W = scene.depth.shape
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(scene.K).T
    return -d_s / (rays @ n_s)


def test_unmatchable_views_are_filtered(fronto_plane):
    """Sources of pure noise: optimised planes still reach costs ~0.4-0.7 by chance (which is
    why the geometric pass matters), far above true matches (~0.01); a cost threshold between
    the two keeps the plane and drops the noise."""
    scene = fronto_plane
    vs = scene.viewset()
    noise = torch.rand(vs.src.shape, generator=torch.Generator().manual_seed(5))
    noisy = ViewSet(vs.ref, vs.K, noise, vs.src_sizes, vs.K_src, vs.src_from_ref, vs.depth_range)
    strict = PatchMatchOptions(**{**FAST.__dict__, "filter_max_cost": 0.3})
    kept_noise = (patch_match(noisy, strict, torch.Generator().manual_seed(0)).depth > 0).float().mean()
    kept_true = (patch_match(vs, strict, torch.Generator().manual_seed(0)).depth > 0).float().mean()
    assert kept_noise < 0.03 and kept_true > 0.8
