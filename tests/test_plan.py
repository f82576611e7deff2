"""The plan of `run` / `compare`: estimates measured on this machine, and their printing."""

from __future__ import annotations

import math

from mvgnerf.data.workspace import Workspace
import numpy as np
import torch

from mvgnerf.plan import (Estimate, estimate_mvs, estimate_nerf, estimate_tsdf, format_actuals, format_plan,
                          trained_like)


def test_plan_text_sums_what_is_estimated_and_says_what_is_not():
    est = [Estimate("mvs", 90.0, "a"), Estimate("train", 600.0, "b"), Estimate("colmap-poisson", None, "c")]
    text = format_plan(est)
    assert "mvs" in text and "1.5 min" in text and "10.0 min" in text
    assert "total" in text and "11.5 min" in text and "(+ stages not estimated)" in text
    actual = format_actuals(est, {"mvs": 45.0, "train": 612.0})
    assert "mvs 1.5 min -> 45 s x0.50" in " ".join(actual.split()) and "10.2 min" in actual


def test_estimates_come_from_this_workspace_and_the_budget(small_scene):
    from mvgnerf.mvs import MvsConfig
    from mvgnerf.nerf import TrainConfig

    scene, _ = small_scene
    ws = Workspace(scene.root)
    big = estimate_mvs(ws, MvsConfig(workspace=ws.root, max_image_size=96), confidence=True)
    small = estimate_mvs(ws, MvsConfig(workspace=ws.root, max_image_size=48), confidence=True)
    assert [e.stage for e in big] == ["mvs", "confidence"]
    assert all(e.seconds > 0 and math.isfinite(e.seconds) for e in big + small)
    assert f"{len(ws.split().train)} images at 96x72" in big[0].basis and "at 48x36" in small[0].basis
    assert big[0].seconds > small[0].seconds  # four times the pixels
    from mvgnerf import plan

    assert plan._preview_seconds(ws, ws.split().train[0], 96, 72) > 0
    real = plan._preview_seconds
    try:  # run writes one preview per training image: a second each here
        plan._preview_seconds = lambda *a: 1.0
        with_previews = estimate_mvs(ws, MvsConfig(workspace=ws.root, max_image_size=96), True, confidence_previews=True)
    finally:
        plan._preview_seconds = real
    n = len(ws.split().train)
    assert n <= with_previews[1].seconds < n + 1 and "1000 ms a preview at 96x72" in with_previews[1].basis
    train = TrainConfig(ws.root, max_minutes=2.5)
    parts = {e.stage: e for e in estimate_nerf(ws, train, render_views=3, mesh_resolution=64)}
    assert parts["train"].seconds == 150.0 and parts["render"].seconds > 0 and parts["mesh"].seconds > 0
    steps_only = {e.stage: e for e in estimate_nerf(ws, TrainConfig(ws.root, max_minutes=0.0, steps=500), 3, 64)}
    assert steps_only["train"].seconds is None and "500 steps" in steps_only["train"].basis


def test_columns_line_up_with_long_stage_names():
    est = [Estimate("mvg-nerf+renders", 19.0, "a"), Estimate("colmap-poisson", None, "b"), Estimate("mvs", 3600.0, "c")]
    lines = format_plan(est, compile_seconds=40.0, calibration_seconds=2.0).splitlines()
    rows = lines[1:4]
    assert len({len(line) - len(e.basis) for line, e in zip(rows, est)}) == 1, rows  # the bases start in one column
    assert len({line.index(e.stage) for line, e in zip(rows, est)}) == 1
    assert "kernels ready in 40.0 s (compiled: once per machine); calibrated in 2.0 s" in lines[-1]
    actual = format_actuals(est, {"mvg-nerf+renders": 38.0, "mvs": 1800.0}).splitlines()
    assert len({line.index("->") for line in actual[1:]}) == 1 and "x2.00" in actual[1] and "x0.50" in actual[2]


def _dilated_reference(cells: set[tuple[int, int, int]], n: int) -> np.ndarray:
    """Brute force: a cell is kept when a point's cell is at most one step away on every axis."""
    out = np.zeros((n, n, n), bool)
    for i, j, k in cells:
        out[max(i - 1, 0): i + 2, max(j - 1, 0): j + 2, max(k - 1, 0): k + 2] = True
    return out.reshape(-1)


def test_trained_like_holds_the_cells_by_the_sfm_points_and_stops_rays_there(small_scene):
    from mvgnerf.nerf import TrainConfig
    from mvgnerf.nerf.data import view_rays
    from mvgnerf.nerf.model import RadianceModel
    from mvgnerf.nerf.train import scene_extent

    scene, _ = small_scene
    ws = Workspace(scene.root)
    cfg = TrainConfig(ws.root).model_config(scene_extent(ws.normalization()))
    model = RadianceModel(cfg).eval()
    vr = view_rays(ws.views()[0], ws.normalization(), False)
    o, d = vr.rays()
    with torch.no_grad():
        fog = model.render_rays(o, d)
    model = trained_like(model, ws)
    occ = model.occupancy
    x = torch.from_numpy(ws.normalization().nerf_from_world_points(ws.model()[1].xyz)).float()
    idx = occ.cell_index(x[((x >= occ.aabb[0]) & (x <= occ.aabb[1])).all(-1)])
    n = occ.resolution
    cells = {(int(i) // (n * n), int(i) // n % n, int(i) % n) for i in idx}
    assert np.array_equal(occ.binary.numpy(), _dilated_reference(cells, n))
    assert 0 < occ.binary.float().mean() < 0.2
    with torch.no_grad():
        out = model.render_rays(o, d)
    hit = out["opacity"] > 0.5
    assert 0.1 < hit.float().mean() < 0.9  # the object, not the whole view
    assert out["opacity"][hit].mean() > 0.95  # opaque where met, as a trained surface
    assert int(out["num_samples"]) < 0.2 * int(fog["num_samples"])  # a fog samples the whole box


def test_tsdf_estimate_scales_with_views_and_voxels(small_scene):
    scene, _ = small_scene
    ws = Workspace(scene.root)
    a, b, c = estimate_tsdf(ws, 4, 64), estimate_tsdf(ws, 40, 64), estimate_tsdf(ws, 4, 128)
    assert all(e.stage == "tsdf" and e.seconds > 0 for e in (a, b, c))
    assert b.seconds > 3 * a.seconds and c.seconds > 4 * a.seconds
