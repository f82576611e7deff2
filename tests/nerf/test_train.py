"""Training, checkpoints, errors, rendering and load_field on a tiny workspace."""

from __future__ import annotations

import json
from pathlib import Path
import shutil

import numpy as np
import pytest
import torch

from mvgnerf.data.arrays import read_array, write_array
from mvgnerf.data.images import read_image
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.nerf import METHODS, RenderConfig, TrainConfig, load_field, load_priors, run_render, run_train
from mvgnerf.nerf import train as train_mod
from mvgnerf.nerf.checkpoint import CHECKPOINT_NAME, read_checkpoint


def tiny(ws, **kw) -> TrainConfig:
    """A tiny fast-field run: small grid, few samples, seconds on a CPU."""
    base = dict(steps=6, batch_rays=256, target_samples=8192, max_batch_rays=512, samples=64, log2_table=12,
                eval_every=0, eval_views=0, eval_downscale=4, checkpoint_every=3,
                log_every=1, progress=False, threads=1)
    base.update(kw)
    return TrainConfig(ws, **base)


def test_load_priors_is_tolerant_of_missing_and_photometric_maps(scene_copy):
    ws = Workspace(scene_copy)
    p = load_priors(ws, "view_000.png", (48, 64))
    assert p.depth.shape == (48, 64) and p.normal.shape == (48, 64, 3) and p.confidence.shape == (48, 64)
    geo = ws.stereo_dir / "depth_maps" / "view_000.png.geometric.bin"
    geo.rename(geo.with_name("view_000.png.photometric.bin"))
    (ws.stereo_dir / "confidence_maps" / "view_000.png.bin").unlink()
    p = load_priors(ws, "view_000.png")
    assert p.depth is not None and p.confidence is None and "photometric" in p.sources["depth"]
    assert load_priors(ws, "missing.png").depth is None
    with pytest.raises(MvgnerfError, match="is 64x48 but the image is"):
        load_priors(ws, "view_001.png", (10, 10))


def test_load_priors_reads_smaller_maps_at_the_image_pixels(scene_copy):
    """Maps made at a smaller --max-image-size: each image pixel takes the map pixel under its centre."""
    from mvgnerf.data.arrays import resample_nearest

    ws = Workspace(scene_copy)
    rng = np.random.default_rng(0)
    depth = rng.uniform(1, 2, (24, 32)).astype(np.float32)
    normal = rng.normal(size=(24, 32, 3)).astype(np.float32)
    write_array(ws.stereo_dir / "depth_maps" / "view_000.png.geometric.bin", depth)
    write_array(ws.stereo_dir / "normal_maps" / "view_000.png.geometric.bin", normal)
    write_array(ws.stereo_dir / "confidence_maps" / "view_000.png.bin", rng.uniform(0, 1, (24, 32)).astype(np.float32))
    p = load_priors(ws, "view_000.png", (48, 64))
    assert p.depth.shape == (48, 64) and p.normal.shape == (48, 64, 3) and p.confidence.shape == (48, 64)
    assert np.array_equal(p.depth, resample_nearest(depth, 48, 64)) and np.array_equal(p.depth[1::2, 1::2], depth)
    assert np.array_equal(p.normal[::2, ::2], normal)
    write_array(ws.stereo_dir / "depth_maps" / "view_000.png.geometric.bin", np.ones((24, 24), np.float32))
    with pytest.raises(MvgnerfError, match="not that image resized"):
        load_priors(ws, "view_000.png", (48, 64))


def test_geometric_method_without_mvs_is_a_clear_error(scene_copy):
    shutil.rmtree(scene_copy / "stereo")
    with pytest.raises(MvgnerfError, match="needs MVS depth maps") as err:
        run_train(tiny(scene_copy, method="mvg-nerf"))
    assert "mvgnerf mvs" in err.value.hint
    shutil.rmtree(scene_copy / "nerf", ignore_errors=True)
    assert run_train(tiny(scene_copy, method="nerf", steps=2)) == 0  # colour only needs no MVS


def test_each_method_reads_the_confidence_maps_of_its_own_mode(scene_copy):
    """The binary ablation reads `mvgnerf confidence --mode binary`'s maps, never the continuous ones."""
    from mvgnerf.nerf.train import require_priors

    ws = Workspace(scene_copy)
    assert METHODS["mvg-nerf-binary"].priors == ("depth", "normal", "confidence")
    assert METHODS["mvg-nerf-noconf"].confidence_mode is None and METHODS["nerf"].priors == ()
    require_priors(ws, tiny(scene_copy, method="mvg-nerf"))  # the reprojection maps are there
    with pytest.raises(MvgnerfError, match="needs binary confidence maps") as err:
        require_priors(ws, tiny(scene_copy, method="mvg-nerf-binary"))
    assert "--mode binary" in err.value.hint
    shutil.copytree(ws.confidence_dir("reprojection"), ws.confidence_dir("binary"))
    name = ws.split().train[0]
    binary = (read_array(ws.confidence_map_path(name)) <= 0.5).astype(np.float32)  # unlike the continuous map
    write_array(ws.confidence_map_path(name, "binary"), binary)
    require_priors(ws, tiny(scene_copy, method="mvg-nerf-binary"))
    size = read_array(ws.depth_map_path(name, "geometric")).shape
    assert np.array_equal(load_priors(ws, name, size, "binary").confidence, binary)
    assert not np.array_equal(load_priors(ws, name, size).confidence, binary)


def test_training_decreases_the_loss_and_records_the_stage(scene_copy):
    cfg = tiny(scene_copy, method="mvg-nerf", steps=20, lr=2e-2)
    assert run_train(cfg) == 0
    log = [json.loads(line) for line in (scene_copy / "nerf" / "mvg-nerf-fast" / "log.jsonl").read_text().splitlines()]
    steps = [e for e in log if "total" in e]
    first = np.mean([e["total"] for e in steps[:5]])
    last = np.mean([e["total"] for e in steps[-5:]])
    assert last < 0.8 * first
    assert all(k in steps[0] for k in ("rgb", "depth", "normal", "total"))
    # the paper's terms by default (no distortion term), weighted by the default lambda_geom
    assert cfg.lambda_dist == 0 and all("distortion" not in e for e in steps) and cfg.lambda_geom == 0.3
    e = steps[-1]
    assert abs(e["total"] - (e["rgb"] + 0.3 * (e["depth"] + e["normal"]))) < 1e-5 + 1e-3 * e["total"]
    entry = Workspace(scene_copy).stage("train")
    assert entry["latest"] == "mvg-nerf-fast" and entry["runs"]["mvg-nerf-fast"]["steps"] == 20


def test_field_box_follows_the_scene_box(scene_copy):
    """The field's box is ``bound`` times the scene box's half-extents on each axis (the
    object scene's box is flat: z half the others), holds every ground-truth surface
    point, and a checkpoint without a stored extent still loads as the cube."""
    from mvgnerf.data.normalization import Normalization
    from mvgnerf.nerf.checkpoint import build_model, model_config_from
    from mvgnerf.nerf.fields import box
    from mvgnerf.nerf.model import RadianceModel
    from mvgnerf.nerf.train import MIN_EXTENT, scene_extent

    assert run_train(tiny(scene_copy, steps=1, bound=1.5)) == 0
    state = read_checkpoint(scene_copy / "nerf" / "mvg-nerf-fast" / CHECKPOINT_NAME)
    norm = Workspace(scene_copy).normalization()
    half = (norm.box_max - norm.box_min) / 2 * norm.scale
    assert abs(half.max() - 1) < 1e-9 and half.min() < 0.8  # flat: the test means something
    model = build_model(state, "cpu")
    assert torch.allclose(model.aabb, box((1.5 * half).tolist()), atol=1e-6)
    import trimesh

    pts = norm.nerf_from_world_points(np.asarray(trimesh.load(scene_copy / "gt" / "points.ply").vertices))
    ground = np.abs(pts[:, 2] - pts[:, 2].min()) < 1e-6
    inside = np.all(np.abs(pts) <= model.aabb[1].numpy() + 1e-6, axis=1)
    assert inside[~ground].all()  # every object point (the ground plane may reach past it)
    del state["model_config"]["extent"]  # an older checkpoint: the cube
    assert torch.allclose(RadianceModel(model_config_from(state["model_config"])).aabb, box(1.5))
    flat = Normalization.from_box(np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 0.1]))
    assert scene_extent(flat) == (1.0, 1.0, MIN_EXTENT)


def test_checkpoint_loads_weights_only_and_resume_continues(scene_copy):
    assert run_train(tiny(scene_copy, steps=4)) == 0
    path = scene_copy / "nerf" / "mvg-nerf-fast" / CHECKPOINT_NAME
    state = torch.load(path, weights_only=True)
    assert state["step"] == 4 and state["method"] == "mvg-nerf" and state["field"] == "fast"
    assert state["train_config"]["steps"] == 4
    with pytest.raises(MvgnerfError, match="already exists"):
        run_train(tiny(scene_copy, steps=4))
    assert run_train(tiny(scene_copy, steps=7, resume=True)) == 0
    assert read_checkpoint(path)["step"] == 7


def test_resume_is_exact(scene_copy):
    """4 + 3 resumed steps give the same weights as 7 steps in one go (constant lr, as
    the schedule follows --steps)."""
    assert run_train(tiny(scene_copy, steps=7, run_name="straight", checkpoint_every=0, lr_final=1.0)) == 0
    assert run_train(tiny(scene_copy, steps=4, run_name="split", checkpoint_every=0, lr_final=1.0)) == 0
    assert run_train(tiny(scene_copy, steps=7, run_name="split", resume=True, lr_final=1.0)) == 0
    a = read_checkpoint(scene_copy / "nerf" / "straight" / CHECKPOINT_NAME)["model"]
    b = read_checkpoint(scene_copy / "nerf" / "split" / CHECKPOINT_NAME)["model"]
    for k in a:
        assert torch.allclose(a[k].float(), b[k].float(), atol=1e-6), k


def test_resume_with_another_method_or_field_is_refused(scene_copy):
    assert run_train(tiny(scene_copy, steps=2, run_name="r")) == 0
    with pytest.raises(MvgnerfError, match="cannot resume: .* is a mvg-nerf/fast run"):
        run_train(tiny(scene_copy, steps=4, run_name="r", method="nerf", resume=True))
    with pytest.raises(MvgnerfError, match="cannot resume"):
        run_train(tiny(scene_copy, steps=4, run_name="r", field="vanilla", resume=True))


def test_nan_loss_stops_with_a_message_and_a_checkpoint(scene_copy, monkeypatch):
    real = train_mod.mvg_losses
    calls = {"n": 0}

    def poisoned(*args, **kwargs):
        out = real(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 3:
            out["total"] = out["total"] * float("nan")
        return out

    monkeypatch.setattr(train_mod, "mvg_losses", poisoned)
    with pytest.raises(MvgnerfError, match="diverged at step 2") as err:
        run_train(tiny(scene_copy, steps=6, checkpoint_every=0))
    assert "--lr" in err.value.hint
    state = read_checkpoint(scene_copy / "nerf" / "mvg-nerf-fast" / CHECKPOINT_NAME)
    assert state["step"] == 2
    assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), "overflow"])
def test_non_finite_gradient_stops_with_a_checkpoint(scene_copy, monkeypatch, bad):
    """A NaN or inf in one element of one gradient (the loss still finite) stops the run
    before the optimiser step; finite gradients whose sum overflows do not."""
    real = train_mod.make_optimizer
    calls = {"n": 0}

    def hooked(model, *args, **kwargs):
        def hook(g):
            calls["n"] += 1
            if calls["n"] != 3:
                return g
            g = g.clone()
            if bad == "overflow":
                g[:2] = 3e38  # finite, but their sum is inf
            else:
                g.view(-1)[7] = bad
            return g

        model.field.table.register_hook(hook)
        return real(model, *args, **kwargs)

    monkeypatch.setattr(train_mod, "make_optimizer", hooked)
    if bad == "overflow":
        assert run_train(tiny(scene_copy, steps=4, checkpoint_every=0)) == 0
        assert calls["n"] >= 4
        return
    with pytest.raises(MvgnerfError, match="diverged at step 2: a gradient is not finite"):
        run_train(tiny(scene_copy, steps=6, checkpoint_every=0))
    state = read_checkpoint(scene_copy / "nerf" / "mvg-nerf-fast" / CHECKPOINT_NAME)
    assert state["step"] == 2
    assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())


def test_ctrl_c_saves_a_checkpoint(scene_copy, monkeypatch):
    real = train_mod._Run.train_step
    calls = {"n": 0}

    def interrupted(self):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(self)

    monkeypatch.setattr(train_mod._Run, "train_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_train(tiny(scene_copy, steps=6, checkpoint_every=0))
    assert read_checkpoint(scene_copy / "nerf" / "mvg-nerf-fast" / CHECKPOINT_NAME)["step"] == 2


@pytest.mark.parametrize("method, option, term, rest", [
    ("nerf", {"lambda_dist": 0.002}, "distortion", lambda e: e["rgb"]),
    ("nerf-depth", {"lambda_free": 0.5}, "free", lambda e: e["rgb"] + 0.3 * e["depth"]),
])
def test_loss_options_add_their_weighted_term(scene_copy, method, option, term, rest):
    assert run_train(tiny(scene_copy, method=method, steps=3, **option)) == 0
    log = [json.loads(line) for line in (scene_copy / "nerf" / f"{method}-fast" / "log.jsonl").read_text().splitlines()]
    steps = [e for e in log if "total" in e]
    assert len(steps) == 3 and all(e[term] > 0 for e in steps)
    weight = next(iter(option.values()))
    for e in steps:
        assert abs(e["total"] - (rest(e) + weight * e[term])) < 1e-6 + 1e-4 * e["total"]


def test_vanilla_field_trains_a_few_steps(scene_copy):
    cfg = tiny(scene_copy, field="vanilla", method="nerf-depth", steps=2, batch_rays=8, lambda_dist=0.002)
    assert run_train(cfg) == 0
    log = [json.loads(line) for line in (scene_copy / "nerf" / "nerf-depth-vanilla" / "log.jsonl").read_text().splitlines()]
    assert all("distortion" not in e for e in log if "total" in e)  # the fast field's option only
    field, norm, meta = load_field(scene_copy / "nerf" / "nerf-depth-vanilla")
    assert meta["field"] == "vanilla" and field.density(torch.zeros(4, 3)).shape == (4,)


def test_load_field_and_render(scene_copy):
    assert run_train(tiny(scene_copy, steps=3, eval_every=2, eval_views=1)) == 0
    field, norm, meta = load_field(scene_copy)  # the workspace's latest run
    assert meta["method"] == "mvg-nerf" and meta["run_name"] == "mvg-nerf-fast"
    x = torch.tensor(norm.nerf_from_world_points(np.zeros((5, 3))), dtype=torch.float32)
    with torch.no_grad():
        assert field.density(x).shape == (5,)
    assert run_render(RenderConfig(scene_copy, path_frames=2, downscale=2)) == 0
    out = scene_copy / "nerf" / "mvg-nerf-fast" / "renders"
    test_name = Workspace(scene_copy).split().test[0].rsplit(".", 1)[0]
    for suffix in ("rgb.png", "depth.png", "normal.png", "depth.bin", "normal.bin"):
        assert (out / "test" / f"{test_name}_{suffix}").exists()
    assert read_array(out / "test" / f"{test_name}_depth.bin").shape == (24, 32)
    assert (out / "path" / "frame_0001_rgb.png").exists()
    assert "mean_psnr" in json.loads((out / "test" / "metrics.json").read_text())
    # without normals: the same colour and depth, and zero normals
    rgb, depth = read_image(out / "test" / f"{test_name}_rgb.png"), read_array(out / "test" / f"{test_name}_depth.bin")
    assert run_render(RenderConfig(scene_copy, downscale=2, normals=False)) == 0
    assert np.array_equal(read_image(out / "test" / f"{test_name}_rgb.png"), rgb)
    assert np.allclose(read_array(out / "test" / f"{test_name}_depth.bin"), depth, atol=1e-5)
    assert not read_array(out / "test" / f"{test_name}_normal.bin").any()
    # median depth: the same colour; a depth on exactly the pixels that are more than half opaque
    assert run_render(RenderConfig(scene_copy, downscale=2, normals=False, depth="median")) == 0
    assert np.array_equal(read_image(out / "test" / f"{test_name}_rgb.png"), rgb)
    median = read_array(out / "test" / f"{test_name}_depth.bin")
    assert np.array_equal(median > 0, depth > 0) and (depth > 0).any()
    assert Workspace(scene_copy).stage("render")["config"]["depth"] == "median"


@pytest.mark.device
@pytest.mark.parametrize("field", ["fast", "vanilla"])
def test_training_and_rendering_run_on_the_device(scene_copy, device, field):
    """Both fields train with every loss term and render on ``--device`` (the torch paths
    off the CPU): the loss is finite, the weights stay on the device, renders are written."""
    kw = {"batch_rays": 64} if field == "vanilla" else {}
    assert run_train(tiny(scene_copy, field=field, steps=4, device=str(device), **kw)) == 0
    run_dir = scene_copy / "nerf" / f"mvg-nerf-{field}"
    log = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    steps = [e for e in log if "total" in e]
    # the field's normals are not the priors' yet: a normal term that is 0 was not computed
    assert len(steps) == 4 and all(np.isfinite(e["total"]) and e["normal"] > 0 and e["depth"] > 0 for e in steps)
    field_obj, _, _ = load_field(run_dir, device=str(device))
    assert next(field_obj.parameters()).device.type == device.type
    assert run_render(RenderConfig(scene_copy, run=f"mvg-nerf-{field}", downscale=4, device=str(device))) == 0
    normal_maps = sorted((run_dir / "renders" / "test").glob("*_normal.bin"))
    assert normal_maps
    for path in normal_maps:  # N̂ = Σ w n: at most unit length
        length = np.linalg.norm(read_array(path), axis=-1)
        assert np.isfinite(length).all() and length.max() <= 1.0 + 1e-3
        # and not left zero where the field has density (4 steps leave the vanilla MLP's at its
        # initial zero nearly everywhere: test_paper_config checks its normals)
        assert field == "vanilla" or (length > 0.1).mean() > 0.05


def test_configs_parse_like_the_cli():
    """`mvgnerf train WS --method mvg-nerf --field fast` and `mvgnerf render WS` (tyro, as cli.py does)."""
    import dataclasses

    import tyro

    cfg = tyro.cli(TrainConfig, args=["ws", "--method", "mvg-nerf", "--field", "fast", "--steps", "10"])
    assert cfg.method == "mvg-nerf" and cfg.field == "fast" and str(cfg.workspace) == "ws" and cfg.steps == 10
    assert tyro.cli(RenderConfig, args=["ws", "--path-frames", "3"]).path_frames == 3
    import ast
    import inspect

    for cls in (TrainConfig, RenderConfig):  # every field has a one-line docstring, in the class that declares it
        documented = set()
        for base in cls.__mro__:
            if "__dataclass_fields__" not in vars(base):
                continue
            body = ast.parse(inspect.getsource(base)).body[0].body
            documented |= {
                stmt.target.id
                for stmt, nxt in zip(body, body[1:])
                if isinstance(stmt, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and "\n" not in nxt.value.value.strip()
            }
        assert documented == {f.name for f in dataclasses.fields(cls)}, cls


def test_train_config_splits_into_shared_options_and_the_run():
    """TrainConfig = TrainTarget (workspace first, positional) + TrainOptions (what a
    comparison shares) + the run's own fields; its model defaults are ModelConfig's."""
    import dataclasses
    from pathlib import Path

    from mvgnerf.nerf.model import ModelConfig
    from mvgnerf.nerf.train import TrainOptions, TrainTarget

    names = [f.name for f in dataclasses.fields(TrainConfig)]
    target = [f.name for f in dataclasses.fields(TrainTarget)]
    options = [f.name for f in dataclasses.fields(TrainOptions)]
    assert names[: len(target)] == target == ["workspace", "preset", "method", "run_name"]
    assert names[len(target): len(target) + len(options)] == options
    assert set(names) - set(target) - set(options) == {"resume", "overwrite", "device", "nproc"}
    cfg = TrainConfig(Path("ws"), steps=3)  # positional workspace, as before the split
    assert cfg.workspace == Path("ws") and cfg.steps == 3
    # one place for every default: the model's come from ModelConfig
    assert cfg.model_config((1.0, 1.0, 1.0)) == ModelConfig()
    # auto background: the textures with an MVS depth term, the MLP for rgb-only nerf; an explicit choice stays
    assert ModelConfig().background == "envmap"
    box = (1.0, 1.0, 1.0)
    for method, want in (("nerf", "learned"), ("nerf-depth", "envmap"), ("mvg-nerf", "envmap"), ("mvg-sdf", "envmap")):
        assert TrainConfig(Path("ws"), method=method).model_config(box).background == want, method
        assert TrainConfig(Path("ws"), method=method, background="white").model_config(box).background == "white"
    # the paper's NeRF has no background model: black where the photos had no alpha
    assert TrainConfig.from_preset("paper", workspace=Path("ws"), method="mvg-nerf").model_config(box).background == "black"
    opts = TrainOptions(steps=9, lambda_geom=0.1)
    run = TrainConfig.from_options(opts, workspace=Path("ws"), method="nerf", steps=10)
    assert (run.method, run.lambda_geom, run.steps) == ("nerf", 0.1, 10)  # the fields given win over the options


def test_time_based_checkpoints_survive_a_kill(scene_copy):
    """Checkpoints every --checkpoint-minutes of wall time, whatever --checkpoint-every:
    a training run killed with SIGKILL leaves a recent checkpoint that --resume continues."""
    import signal
    import subprocess
    import sys
    import time

    ckpt = scene_copy / "nerf" / "mvg-nerf-fast" / CHECKPOINT_NAME
    args = ["--steps", "100000", "--batch-rays", "256", "--target-samples", "8192", "--max-batch-rays", "512",
            "--samples", "64", "--log2-table", "12", "--eval-every", "0", "--eval-views", "0",
            "--checkpoint-every", "0", "--checkpoint-minutes", "0.01", "--no-progress", "--threads", "1"]
    proc = subprocess.Popen([sys.executable, "-m", "mvgnerf", "train", str(scene_copy), *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and not (ckpt.exists() and read_checkpoint(ckpt)["step"] >= 3):
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    step = read_checkpoint(ckpt)["step"]
    assert step >= 3, proc.stderr.read()[-2000:]
    cfg = tiny(scene_copy, steps=step + 2, resume=True, checkpoint_every=0)
    assert run_train(cfg) == 0 and read_checkpoint(ckpt)["step"] == step + 2


def test_occupancy_prior_frees_cells_in_front_of_the_exact_surface_and_holds_them(scene_copy):
    """With exact priors (the GT maps, confidence 1) the cells the prior frees hold no
    ground-truth surface point; while the hold lasts none of them is occupied; methods
    without priors free nothing."""
    from mvgnerf.data.ply import read_point_ply

    run = train_mod._Run(tiny(scene_copy, method="mvg-nerf", occ_prior_steps=4, steps=6))
    run.prepare()
    grid = run.model.occupancy
    assert run.bank_stats["occ_prior_free_cells"] == int(grid.prior_free.sum()) > 0
    pts = read_point_ply(scene_copy / "gt" / "points.ply")
    x = torch.tensor(run.norm.nerf_from_world_points(np.stack([pts["x"], pts["y"], pts["z"]], 1)), dtype=torch.float32)
    inside = ((x >= grid.aabb[0]) & (x <= grid.aabb[1])).all(-1)
    assert inside.sum() > 100
    assert not grid.prior_free[grid.cell_index(x[inside])].any()
    for _ in range(4):
        run.train_step()
        run.step += 1
        assert not (grid.binary & grid.prior_free).any()
    plain = train_mod._Run(tiny(scene_copy, method="nerf", occ_prior_steps=4))
    plain.prepare()
    assert not plain.model.occupancy.prior_free.any() and "occ_prior_free_cells" not in plain.bank_stats


def test_occupancy_hold_keeps_the_cells_of_the_exact_surface_occupied(scene_copy):
    """With exact priors (the GT maps, confidence 1) every held cell touches the scene's
    exact surface (its centre within half a cell diagonal of the GT mesh), they stay
    occupied while the hold lasts, and methods without priors hold nothing."""
    import trimesh

    run = train_mod._Run(tiny(scene_copy, method="mvg-nerf", occ_hold_steps=4, steps=6))
    run.prepare()
    grid = run.model.occupancy
    held = torch.nonzero(grid.prior_held).flatten()
    assert run.bank_stats["occ_held_cells"] == len(held) > 100
    mesh = trimesh.load(scene_copy / "gt" / "mesh.ply", force="mesh")
    centres = run.norm.world_from_nerf_points(grid.cell_centers(held).double().numpy())
    _, dist, _ = trimesh.proximity.closest_point(mesh, centres)
    half_diag = 0.5 * float(((grid.aabb[1] - grid.aabb[0]) / grid.resolution).norm()) / run.norm.scale
    assert (dist <= half_diag * 1.01).all()
    for _ in range(4):
        run.train_step()
        run.step += 1
        assert grid.binary[held].all()
    plain = train_mod._Run(tiny(scene_copy, method="nerf", occ_hold_steps=4))
    plain.prepare()
    assert not plain.model.occupancy.prior_held.any() and "occ_held_cells" not in plain.bank_stats


def test_mvg_sdf_trains_with_the_eikonal_term(scene_copy):
    """mvg-sdf: the model reads β, every logged step has the eikonal term, the total is
    the sum of the weighted terms, and the eikonal term falls when it dominates."""
    cfg = tiny(scene_copy, method="mvg-sdf", steps=30, lr=2e-2, lambda_eikonal=1.0, sdf_beta=0.2)
    assert run_train(cfg) == 0
    run_dir = scene_copy / "nerf" / "mvg-sdf-fast"
    state = read_checkpoint(run_dir / CHECKPOINT_NAME)
    assert state["model_config"]["eikonal_beta"] == 0.2
    steps = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    steps = [e for e in steps if "total" in e]
    assert all("eikonal" in e and e["eikonal"] > 0 for e in steps)
    e = steps[-1]
    want = e["rgb"] + 0.3 * (e["depth"] + e["normal"]) + 1.0 * e["eikonal"]
    assert abs(e["total"] - want) < 1e-5 + 1e-3 * e["total"]
    assert np.mean([e["eikonal"] for e in steps[-5:]]) < 0.5 * np.mean([e["eikonal"] for e in steps[:5]])


def test_auto_background_is_the_colour_the_import_composited_alpha_over(tmp_path):
    """A workspace whose photos had alpha (Blender captures): auto renders over that colour for every method."""
    ws = Workspace(tmp_path / "ws")
    ws.root.mkdir()
    box = (1.0, 1.0, 1.0)
    ws.record_stage("sfm", {}, {}, 1.0, alpha={"background": "white", "composited": 0})
    assert TrainConfig(ws.root, method="mvg-nerf").model_config(box).background == "envmap"  # nothing composited
    for colour in ("white", "black"):
        ws.record_stage("sfm", {}, {}, 1.0, alpha={"background": colour, "composited": 3})
        for method in ("nerf", "mvg-nerf"):
            assert TrainConfig(ws.root, method=method).model_config(box).background == colour, (colour, method)
        assert TrainConfig(ws.root, method="nerf", background="learned").model_config(box).background == "learned"


def test_steps_auto_ends_on_the_budget_or_at_5000():
    """--steps 0 (auto): 5000 without --max-minutes, no step limit with it; a number bounds either."""
    ws = Path("ws")
    assert TrainConfig(ws).resolved_steps() == 5000
    assert TrainConfig(ws, max_minutes=5.0).resolved_steps() > 10**9
    assert TrainConfig(ws, max_minutes=5.0, steps=300).resolved_steps() == 300
    assert TrainConfig(ws, steps=7).resolved_steps() == 7
    with pytest.raises(MvgnerfError, match="--steps must be 0"):
        TrainConfig(ws, steps=-1).resolved_steps()


def test_the_budget_holds_the_evaluations_checkpoints_and_set_up(scene_copy, monkeypatch):
    """Each evaluation and checkpoint takes a known 0.3 s more than it would: the stage
    still ends within 5 % of --max-minutes (before, it ran the budget of steps plus them)."""
    import time

    evaluate, save = train_mod._Run.evaluate, train_mod._Run.save
    calls = {"eval": 0, "save": 0}

    def slow_eval(self):
        calls["eval"] += 1
        time.sleep(0.3)
        return evaluate(self)

    def slow_save(self, gather=True):
        calls["save"] += 1
        time.sleep(0.3)
        return save(self, gather)

    monkeypatch.setattr(train_mod._Run, "evaluate", slow_eval)
    monkeypatch.setattr(train_mod._Run, "save", slow_save)
    budget = 10.0
    t = time.perf_counter()
    run_train(tiny(scene_copy, steps=0, max_minutes=budget / 60, eval_every=60, eval_views=1, checkpoint_every=60))
    wall = time.perf_counter() - t
    assert calls["eval"] >= 3 and calls["save"] >= 3  # the periodic ones and the final ones
    assert abs(wall - budget) < 0.05 * budget, wall
    last = json.loads((scene_copy / "nerf" / "mvg-nerf-fast" / "log.jsonl").read_text().splitlines()[-1])
    assert last["final"] and budget - 0.6 < last["time"] <= budget * 1.05  # the logged time: the stage's


def test_priors_outside_the_foreground_mask_are_dropped(scene_copy):
    """masks/NAME.png (an RGBA import's alpha): background pixels get no depth, normal or
    confidence; the foreground keeps the maps as they are."""
    from mvgnerf.data.images import write_png

    ws = Workspace(scene_copy)
    before = load_priors(ws, "view_000.png", (48, 64))
    mask = np.zeros((48, 64), bool)
    mask[:, 20:] = True
    ws.masks_dir.mkdir()
    write_png(ws.mask_path("view_000.png"), mask)
    after = load_priors(ws, "view_000.png", (48, 64))
    assert before.depth[:, :20].max() > 0  # there was something to drop
    assert np.all(after.depth[:, :20] == 0) and np.all(after.normal[:, :20] == 0) and np.all(after.confidence[:, :20] == 0)
    assert np.array_equal(after.depth[:, 20:], before.depth[:, 20:])
    assert np.array_equal(after.normal[:, 20:], before.normal[:, 20:])
    assert np.array_equal(after.confidence[:, 20:], before.confidence[:, 20:])
    assert after.sources["mask"] == "masks/view_000.png.png"
    assert load_priors(ws, "view_001.png", (48, 64)).depth[:, :20].max() > 0  # no mask: untouched
