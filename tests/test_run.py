"""``mvgnerf run`` end to end on a small scene: the stages in order, resume, and what it passes on."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mvgnerf.data.arrays import read_array
from mvgnerf.data.images import read_image
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError



def test_run_chains_the_stages_on_photos_with_known_poses_and_resumes(small_scene, tmp_path, capsys):
    from mvgnerf.run import ORBIT_FRAMES, RunConfig, run_all

    scene_ws, _ = small_scene
    out = tmp_path / "run"
    cfg = RunConfig(images=scene_ws.root, output=out, train_minutes=0.0, steps=160, mesh_resolution=32,
                    max_image_size=64, render_downscale=2)
    assert run_all(cfg) == 0
    ws = Workspace(out)
    # the plan, before the long work: every later stage with a measured estimate
    text = capsys.readouterr().out
    plan = text[text.index("plan (estimated on this machine):"): text.index("[2/6] mvs")]
    for stage in ("mvs", "confidence", "render", "mesh"):
        line = next(ln for ln in plan.splitlines() if ln.strip().startswith(stage))
        assert " s " in line or " min " in line, line
    assert "no time budget: 160 steps" in plan and "time per stage (estimated -> actual):" in text
    recorded = ws.stage("run")
    assert set(recorded["stage_seconds"]) == {"sfm", "mvs", "confidence", "train", "render", "mesh"}
    assert {e["stage"] for e in recorded["estimates"]} >= {"mvs", "confidence", "render", "mesh"}
    # the size budget reached MVS, and the NeRF still trains on the full photos
    assert ws.stage("mvs")["image_size"]["map_sizes"] == [[64, 48]]
    # the report: the figures, the scores of the held-out views (checked against the PNGs) and the timings
    page = (out / "report.html").read_text()
    for title in ("Cameras and sparse points", "MVS priors of training views", "Held-out views", "An orbit"):
        assert f"<h3>{title}</h3>" in page, title
    test = ws.split().test[0]
    render = out / "nerf" / "mvg-nerf" / "renders" / "test" / f"{test.rsplit('.', 1)[0]}_rgb.png"
    pred, photo = read_image(render).astype(np.float64), read_image(ws.images_dir / test).astype(np.float64)
    assert pred.shape[:2] == (photo.shape[0] // 2, photo.shape[1] // 2)  # --render-downscale 2
    photo = photo[: 2 * pred.shape[0], : 2 * pred.shape[1]].reshape(pred.shape[0], 2, pred.shape[1], 2, 3).mean((1, 3))
    mse = float(np.mean((pred - photo) ** 2))
    assert f"<td>{10 * np.log10(1 / mse):.2f}</td>" in page
    assert len(list((out / "nerf" / "mvg-nerf" / "renders" / "path").glob("frame_*_rgb.png"))) == ORBIT_FRAMES
    assert "<td>mvs</td>" in page and ws.stage("mesh")["outputs"]["mesh"] in page and 'id="viewer"' in page
    for stage in ("sfm", "mvs", "confidence", "train", "render", "mesh"):
        assert ws.stage(stage) is not None, stage
    mesh = out / ws.stage("mesh")["outputs"]["mesh"]
    assert mesh.is_file() and len(list((out / "stereo" / "previews").glob("*.png"))) == len(ws.split().train)
    before = mesh.stat().st_mtime_ns
    assert run_all(cfg) == 0  # every stage is done: nothing is redone
    assert mesh.stat().st_mtime_ns == before
    # the other mesh: a rerun renders the training views and fuses them, keeping the rest
    other = replace(cfg, mesh_from="density" if cfg.mesh_from == "renders" else "renders")
    train_before = ws.stage("train")["seconds"]
    assert run_all(other) == 0
    assert ws.stage("train")["seconds"] == train_before and ws.stage("mesh")["config"]["source"] == other.mesh_from
    if other.mesh_from == "renders":
        assert ws.stage("mesh")["outputs"]["mesh"] == "mesh/mvg-nerf-renders.ply" and ws.stage("mesh")["views"] == len(ws.split().train)
        assert len(list((out / "nerf" / "mvg-nerf" / "renders" / "train").glob("*_depth.bin"))) == len(ws.split().train)
    assert (out / ws.stage("mesh")["outputs"]["mesh"]).is_file()
    with pytest.raises(MvgnerfError, match="--render-downscale"):
        run_all(replace(cfg, render_downscale=0))


def test_run_makes_the_confidence_maps_its_method_reads(small_scene, tmp_path):
    """--method mvg-nerf-binary: fusion, then binary confidence maps, which it trains on."""
    from mvgnerf.run import RunConfig, run_all

    scene_ws, _ = small_scene
    out = tmp_path / "run"
    cfg = RunConfig(images=scene_ws.root, output=out, method="mvg-nerf-binary", train_minutes=0.0, steps=160,
                    mesh_resolution=16, max_image_size=48)
    assert run_all(cfg) == 0
    ws = Workspace(out)
    assert ws.stage("confidence-binary") is not None and ws.stage("confidence") is None
    assert (ws.stereo_dir / "fused.ply").is_file()
    c = np.concatenate([read_array(ws.confidence_map_path(n, "binary")).ravel() for n in ws.split().train])
    assert set(np.unique(c)) <= {0.0, 1.0}


def test_run_passes_seed_threads_and_clock_to_its_stages(tmp_path):
    from mvgnerf.run import RunConfig, run_stage_configs

    cfg = RunConfig(images=tmp_path / "photos", output=tmp_path / "ws", seed=7, threads=1, clock="process",
                    train_minutes=3.0, max_image_size=320, background="white")
    sfm, mvs, train = run_stage_configs(cfg, cfg.output)
    assert (sfm.seed, mvs.seed, train.seed) == (7, 7, 7)
    assert train.background == "white" and run_stage_configs(RunConfig(images=cfg.images), cfg.output)[2].background == "auto"
    assert (train.threads, train.clock, train.max_minutes) == (1, "process", 3.0)
    assert mvs.max_image_size == 320 and sfm.images == cfg.images
