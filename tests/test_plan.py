"""The plan of `run` / `compare`: estimates measured on this machine, and their printing."""

from __future__ import annotations

import math

from mvgnerf.data.workspace import Workspace
from mvgnerf.plan import Estimate, estimate_mvs, estimate_nerf, format_actuals, format_plan


def test_plan_text_sums_what_is_estimated_and_says_what_is_not():
    est = [Estimate("mvs", 90.0, "a"), Estimate("train", 600.0, "b"), Estimate("colmap-poisson", None, "c")]
    text = format_plan(est)
    assert "mvs" in text and "1.5 min" in text and "10.0 min" in text
    assert "total" in text and "11.5 min" in text and "(+ stages not estimated)" in text
    actual = format_actuals(est, {"mvs": 45.0, "train": 612.0})
    assert "1.5 min -> 45 s" in actual and "10.2 min" in actual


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
    train = TrainConfig(ws.root, max_minutes=2.5)
    parts = {e.stage: e for e in estimate_nerf(ws, train, render_views=3, mesh_resolution=64)}
    assert parts["train"].seconds == 150.0 and parts["render"].seconds > 0 and parts["mesh"].seconds > 0
    steps_only = {e.stage: e for e in estimate_nerf(ws, TrainConfig(ws.root, max_minutes=0.0, steps=500), 3, 64)}
    assert steps_only["train"].seconds is None and "500 steps" in steps_only["train"].basis
