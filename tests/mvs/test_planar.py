"""Planar fill of textureless holes: each step against brute force or an analytic plane,
and the stage on a synthetic scene against its exact depth."""

import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

from mvgnerf.data.arrays import read_array
from mvgnerf.data.camera import look_at
from mvgnerf.data.images import read_mask
from mvgnerf.data.workspace import Workspace
from mvgnerf.mvs import MvsConfig, run_mvs
from mvgnerf.mvs.metrics import load_ground_truth
from mvgnerf.mvs.planar import (
    PlanarOptions,
    consistent_candidates,
    planar_candidates,
    select_anchors,
    window_variance,
)

K = np.array([[80.0, 0, 32], [0, 80.0, 24], [0, 0, 1]])
H, W = 48, 64


def test_window_variance_matches_a_per_pixel_loop():
    g = torch.from_numpy(np.random.default_rng(0).random((13, 17)))
    r = 2
    var = window_variance(g, r).numpy()
    a = g.numpy()
    for i in range(13):
        for j in range(17):
            w = a[max(i - r, 0):i + r + 1, max(j - r, 0):j + r + 1]
            assert var[i, j] == pytest.approx(w.var(), abs=1e-12)


def test_anchors_are_the_valid_pixels_nearest_each_cell_centre():
    rng = np.random.default_rng(1)
    valid = rng.random((23, 31)) < 0.3
    cell = 5
    rows, cols = select_anchors(valid, cell)
    got = set(zip(rows.tolist(), cols.tolist()))
    want = set()
    c = (cell - 1) / 2
    for bi in range(0, 23, cell):
        for bj in range(0, 31, cell):
            best = None
            for i in range(bi, min(bi + cell, 23)):
                for j in range(bj, min(bj + cell, 31)):
                    if valid[i, j]:
                        d = (i - bi - c) ** 2 + (j - bj - c) ** 2
                        if best is None or d < best[0]:
                            best = (d, i, j)
            if best is not None:
                want.add(best[1:])
    assert got == want


def _plane_depth(n, d, K, H, W):
    """z-depth of the plane ``n · X = d`` through every pixel centre."""
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    return d / (rays @ n)


def _tilted_plane():
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    d = -2.0 * np.linalg.norm(n * [0, 0, 1])  # passes through z ~ 2 on the axis
    return n, d


def test_a_hole_in_a_plane_is_filled_with_the_plane():
    n, d = _tilted_plane()
    depth = _plane_depth(n, d, K, H, W).astype(np.float32)
    normal = np.broadcast_to(n, (H, W, 3)).astype(np.float32).copy()
    hole = np.zeros((H, W), bool)
    hole[12:36, 16:48] = True
    textured = np.zeros((H, W), bool)
    textured[20:24, 20:40] = True  # texture inside the hole: no fill there
    var = np.where(textured, 1.0, 0.0)
    est_d = np.where(hole, 0, depth)
    cand_d, cand_n = planar_candidates(est_d, var, K, (0.5, 10.0), PlanarOptions(cell=4))
    filled = cand_d > 0
    assert (filled == (hole & ~textured)).all()
    np.testing.assert_allclose(cand_d[filled], depth[filled], rtol=1e-5)
    np.testing.assert_allclose(cand_n[filled], normal[filled], atol=1e-5)
    # out of the depth range: nothing
    none_d, _ = planar_candidates(est_d, var, K, (5.0, 10.0), PlanarOptions(cell=4))
    assert not (none_d > 0).any()


def test_long_triangles_are_not_used():
    n, d = _tilted_plane()
    depth = _plane_depth(n, d, K, H, W).astype(np.float32)
    est = np.zeros_like(depth)
    est[:, :4], est[:, -4:] = depth[:, :4], depth[:, -4:]  # only two far strips
    cand, _ = planar_candidates(est, np.zeros((H, W)), K, (0.5, 10.0), PlanarOptions(cell=4, max_edge=0.5))
    assert not (cand[:, 16:48] > 0).any()  # every triangle across the gap is longer than 32 px
    cand, _ = planar_candidates(est, np.zeros((H, W)), K, (0.5, 10.0), PlanarOptions(cell=4, max_edge=1.5))
    assert (cand[4:-4, 16:48] > 0).all()


def test_candidates_are_kept_only_where_sources_agree():
    """A source 0.4 to the side sees the plane z = 2 (reference frame = world): the exact
    depth reprojects onto itself, 5 % off does not, and one source is one vote."""
    src_from_world = look_at(np.array([0.4, 0.0, 0.0]), np.array([0.0, 0.0, 2.0]), up=np.array([0.0, -1.0, 0.0]))
    R, t = src_from_world[:, :3], src_from_world[:, 3]
    C = -R.T @ t
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    dirs = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ R  # world directions, source z = 1
    src_depth = ((2.0 - C[2]) / dirs[..., 2]).astype(np.float32)  # ray C + s dirs meets z = 2 at s = z-depth
    ref_depth = np.full((H, W), 2.0, np.float32)
    T = src_from_world[None]
    keep = consistent_candidates(ref_depth, K, K[None], T, [src_depth], PlanarOptions(min_consistent=1))
    assert keep[16:32, 16:48].all()  # the centre of the reference is in the source's view
    assert keep.mean() > 0.5
    off = consistent_candidates(ref_depth * 1.25, K, K[None], T, [src_depth], PlanarOptions(min_consistent=1))
    assert not off.any()
    two = consistent_candidates(ref_depth, K, K[None], T, [src_depth], PlanarOptions(min_consistent=2))
    assert not two.any()


# --------------------------------------------------------------------------- the stage


# the fixture's maps are 112x84: a finer anchor grid and window than at 320x240
SMALL = PlanarOptions(cell=3, window_radius=1)


@pytest.fixture(scope="module")
def filled(mvs_done, tmp_path_factory, quick):
    """A copy of ``mvs_done``, filled again with :data:`SMALL` (PatchMatch's maps resumed)."""
    root = tmp_path_factory.mktemp("planar") / "ws"
    shutil.copytree(mvs_done.root, root)
    run_mvs(MvsConfig(workspace=root, planar=SMALL, **quick))
    return Workspace(root)


def _textureless(ws, name, shape):
    gt_depth, _, ids, _, objects = load_ground_truth(ws, name, shape)
    plain = [int(i) for i, o in objects.items() if "textureless" in o.get("tags", ())]
    return np.isin(ids, plain) & (gt_depth > 0), gt_depth


def test_the_fill_adds_accurate_depth_on_textureless_objects_and_can_be_undone(mvs_done, filled, quick):
    ws = filled
    names = sorted(ws.split().train)
    masks = [ws.planar_mask_path(n) for n in names]
    assert any(p.exists() for p in masks)
    n_plain = n_filled_plain = n_good = n_filled = 0
    for name in names:
        depth = read_array(ws.depth_map_path(name, "geometric"))
        normal = read_array(ws.normal_map_path(name, "geometric"))
        plain, gt = _textureless(ws, name, depth.shape)
        if not ws.planar_mask_path(name).exists():
            continue
        m = read_mask(ws.planar_mask_path(name))
        assert (depth[m] > 0).all() and np.allclose(np.linalg.norm(normal[m], axis=-1), 1.0, atol=1e-4)
        n_plain += plain.sum()
        n_filled_plain += (m & plain).sum()
        sel = m & (gt > 0)
        n_filled += sel.sum()
        n_good += (np.abs(depth[sel] - gt[sel]) < 0.05 * gt[sel]).sum()
    assert n_filled_plain > 0.02 * n_plain, (n_filled_plain, n_plain)
    assert n_good > 0.8 * n_filled, (n_good, n_filled)
    before = {n: (read_array(ws.depth_map_path(n, "geometric")), ws.depth_map_path(n, "geometric").stat().st_mtime_ns)
              for n in names}
    # resumed with the fill again: nothing changes on disk
    run_mvs(MvsConfig(workspace=ws.root, planar=SMALL, **quick))
    assert {n: ws.depth_map_path(n, "geometric").stat().st_mtime_ns for n in names} == {n: b[1] for n, b in before.items()}
    # without it: the filled pixels are empty again and the masks are gone
    run_mvs(MvsConfig(workspace=ws.root, planar=replace(SMALL, enable=False), **quick))
    for n, (d, _) in before.items():
        now = read_array(ws.depth_map_path(n, "geometric"))
        assert not ws.planar_mask_path(n).exists()
        assert ((now == d) | (now == 0)).all()
    assert sum((read_array(ws.depth_map_path(n, "geometric")) > 0).sum() for n in names) < sum(
        (b[0] > 0).sum() for b in before.values())
    # and on again: the same fill as at first
    run_mvs(MvsConfig(workspace=ws.root, planar=SMALL, **quick))
    for n, (d, _) in before.items():
        np.testing.assert_array_equal(read_array(ws.depth_map_path(n, "geometric")), d)
    assert "planar" in ws.stage("mvs")["timings"]


def test_flat_options_reach_the_planar_settings(tmp_path):
    cfg = MvsConfig.from_flat(tmp_path, planar_cell=3, planar_enable=False, window_radius=2)
    assert cfg.planar == PlanarOptions(cell=3, enable=False) and cfg.patchmatch.window_radius == 2


def test_photometric_runs_leave_the_fill_alone_and_other_backends_drop_its_masks(filled, tmp_path, quick):
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(filled.root, ws.root)
    names = sorted(ws.split().train)
    masks = {n: ws.planar_mask_path(n).exists() for n in names}
    geometric = {n: read_array(ws.depth_map_path(n, "geometric")) for n in names}
    run_mvs(MvsConfig(workspace=ws.root, geometric=False, planar=SMALL, **quick))  # photometric maps resumed
    assert "planar" not in ws.stage("mvs")["timings"]
    assert {n: ws.planar_mask_path(n).exists() for n in names} == masks
    for n in names:
        np.testing.assert_array_equal(read_array(ws.depth_map_path(n, "geometric")), geometric[n])
    run_mvs(MvsConfig(workspace=ws.root, backend="existing"))
    assert not (ws.stereo_dir / "planar_masks").exists()
