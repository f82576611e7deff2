"""Presets set the options left at their defaults; explicit options win."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import pytest

from mvgnerf import cli
from mvgnerf.nerf.train import TrainConfig, TrainOptions
from mvgnerf.compare import CompareConfig, mvs_backend_for, protocol_caption, train_config
from mvgnerf.demo import DemoConfig
from mvgnerf.presets import from_preset, parse


@dataclass
class _Cfg:
    PRESETS: ClassVar[dict] = {"p": {"a": 7, "b": "preset"}, "bad": {"nope": 1}}
    a: int = 1
    b: str = "x"
    preset: str = "default"


def test_from_preset_explicit_fields_win_even_at_their_default():
    assert from_preset(_Cfg, "p") == _Cfg(a=7, b="preset", preset="p")
    assert from_preset(_Cfg, "p", b="x") == _Cfg(a=7, b="x", preset="p")  # "x" is the class default: still wins
    assert from_preset(_Cfg, "default", a=3) == _Cfg(a=3)
    with pytest.raises(ValueError, match="unknown fields"):
        from_preset(_Cfg, "bad")
    with pytest.raises(ValueError, match="no preset"):
        from_preset(_Cfg, "nope")


@dataclass
class _Inner:
    x: int = 1
    y: str = "y"
    z: float = 0.5


@dataclass
class _Outer:
    PRESETS: ClassVar[dict] = {"p": {"inner": {"x": 7, "y": "preset"}, "a": 3}, "bad": {"inner": {"nope": 1}}}
    inner: _Inner = field(default_factory=lambda: _Inner(z=2.0))  # the class's own default of the nested config
    a: int = 1
    preset: str = "default"


def test_from_preset_merges_a_nested_config_field_by_field():
    # the preset's nested fields on top of the class's default of it
    assert from_preset(_Outer, "p") == _Outer(inner=_Inner(x=7, y="preset", z=2.0), a=3, preset="p")
    # a dict of nested fields wins over the preset's one by one, also at the class default ("y")
    assert from_preset(_Outer, "p", inner={"x": 9, "y": "y"}).inner == _Inner(x=9, y="y", z=2.0)
    assert from_preset(_Outer, "default", inner={"x": 9}).inner == _Inner(x=9, z=2.0)
    # an instance replaces the nested config whole
    assert from_preset(_Outer, "p", inner=_Inner()).inner == _Inner()
    with pytest.raises(ValueError, match=r"unknown fields \['inner.nope'\]"):
        from_preset(_Outer, "bad")


def test_cli_preset_supplies_defaults_and_explicit_options_win(monkeypatch, tmp_path):
    seen = {}

    def fake_run(config):
        seen["config"] = config
        return 0

    from mvgnerf.nerf import train

    monkeypatch.setattr(train, "run_train", fake_run)
    monkeypatch.setitem(cli.COMMANDS, "train", cli.Command("t", "mvgnerf.nerf.train:TrainConfig:run_train"))
    assert cli.main(["train", str(tmp_path), "--preset", "paper", "--field", "fast", "--steps", "9"]) == 0
    c = seen["config"]
    assert (c.preset, c.field, c.steps, c.batch_rays, c.lr) == ("paper", "fast", 9, 1024, 5e-4)
    assert cli.main(["train", "--preset=paper", str(tmp_path)]) == 0 and seen["config"].field == "vanilla"
    assert cli.main(["train", str(tmp_path)]) == 0 and seen["config"].field == "fast"
    assert cli.main(["train", "--preset", "paper"]) == 2  # the workspace is still required


# The paper's protocol, written from the paper (Orsingher et al. 2022, sections 3-4) and
# the vanilla NeRF it trains (Mildenhall et al. 2020, section 5.3 and appendix A), not
# from an output of this code.
PAPER = {
    "mlp": {"depth": 8, "width": 256, "skip_after": 4, "pos_freqs": 10, "dir_freqs": 4, "color_width": 128},
    "coarse_samples": 64, "fine_samples": 128, "batch_rays": 1024, "steps": 250_000,
    "lr": 5e-4, "lr_end": 5e-5, "lambda_geom": 0.1,
    "normals": "every sample",  # N̂ = Σ_i w_i n_i over the ray's samples
    "background": None,  # no background model: a ray that leaves its samples composites over black
    "tau": 50.0, "mesh_resolution": 256,
}


def test_train_paper_preset_is_the_papers_protocol():
    cfg = TrainConfig.from_preset("paper", workspace=Path("ws"))
    assert (cfg.field, cfg.batch_rays, cfg.steps, cfg.max_minutes) == ("vanilla", PAPER["batch_rays"], PAPER["steps"], 0.0)
    assert cfg.resolved_lr() == PAPER["lr"] and cfg.resolved_lr() * cfg.lr_final == pytest.approx(PAPER["lr_end"])
    assert cfg.lambda_geom == PAPER["lambda_geom"] and cfg.lambda_dist == 0.0 and cfg.lambda_free == 0.0
    m = cfg.model_config((1.0, 1.0, 1.0))
    assert (m.field, m.coarse_samples, m.fine_samples) == ("vanilla", PAPER["coarse_samples"], PAPER["fine_samples"])
    assert (m.normal_samples, m.normal_weight_min) == (0, 0.0)  # every sample, no weight floor
    # the field that is built: NeRF's MLP, and no background model (a fixed black, no parameters)
    from mvgnerf.nerf.model import RadianceModel

    model = RadianceModel(m)
    mlp = PAPER["mlp"]
    for net in (model.coarse, model.field):
        assert [(layer.in_features, layer.out_features) for layer in net.layers] == (
            [(3 * (1 + 2 * mlp["pos_freqs"]), mlp["width"])] + [(mlp["width"], mlp["width"])] * mlp["skip_after"]
            + [(mlp["width"] + 3 * (1 + 2 * mlp["pos_freqs"]), mlp["width"])]
            + [(mlp["width"], mlp["width"])] * (mlp["depth"] - mlp["skip_after"] - 2))
        assert net.color_hidden.in_features == mlp["width"] + 3 * (1 + 2 * mlp["dir_freqs"])
        assert net.color_hidden.out_features == mlp["color_width"]
    assert model.background.kind == "black" and not list(model.background.parameters())
    # on photos whose alpha was composited over white at import, the preset's colour is that white
    assert cfg.background == "composite"
    # an explicit option wins over the preset
    assert TrainConfig.from_preset("paper", workspace=Path("ws"), steps=100).steps == 100
    default = TrainConfig(workspace=Path("ws"))
    assert (default.field, default.lambda_geom, default.normal_points) == ("fast", 0.3, "heaviest")
    assert default.model_config((1.0, 1.0, 1.0)).normal_samples == 8


def test_paper_preset_background_is_the_photos_composite(tmp_path):
    """No background model: black, or white where the import composited the photos' alpha over white."""
    from mvgnerf.data.workspace import Workspace

    ws = Workspace(tmp_path / "ws")
    ws.root.mkdir()
    ws.record_stage("sfm", {}, {}, 0.0, alpha={"composited": True, "background": "white"})
    paper = TrainConfig.from_preset("paper", workspace=ws.root)
    assert ws.alpha_background() == "white" and paper.model_config((1.0, 1.0, 1.0)).background == "white"
    assert TrainConfig.from_preset("paper", workspace=tmp_path / "none").model_config((1, 1, 1)).background == "black"


def test_compare_paper_preset_and_its_caption():
    cfg = CompareConfig.from_preset("paper", workspace=Path("ws"))
    assert ((cfg.train.field, cfg.train.max_minutes, cfg.train.steps, cfg.threshold, cfg.mesh_resolution)
            == ("vanilla", 0.0, 250_000, 50.0, 256))
    import pycolmap

    backend = mvs_backend_for(cfg)
    assert backend == ("colmap" if getattr(pycolmap, "has_cuda", False) else "builtin")
    assert mvs_backend_for(CompareConfig(workspace=Path("ws"))) == "builtin"
    from mvgnerf.mvs import MvsConfig

    builtin = {"backend": "builtin", "config": MvsConfig(workspace=Path("ws")).to_dict()}
    text = protocol_caption(cfg, builtin)
    assert text.startswith("Protocol: the paper's (--preset paper)") and "250,000 steps" in text
    assert "tau = 50.0 on 256^3" in text and "lambda_geom 0.1, as in the paper; normals over every sample" in text
    # the builtin PatchMatch is named, with every setting that is not COLMAP's default
    assert "builtin PatchMatch, not COLMAP's" in text and "as in the paper)" not in text.split("MVS priors")[1]
    for differs in ("maps of at most 480 px (COLMAP: full size)", "at most 6 sources (COLMAP: 20)",
                    "sigma_color 0.1 (COLMAP: 0.2)", "window_step 2 (COLMAP: 1)", "num_iterations 2 (COLMAP: 5)",
                    "planar fill of textureless holes (COLMAP: none)"):
        assert differs in text
    assert "background: none (black, NeRF's composite)" in text  # no background model, for every method
    colmap = {"backend": "colmap", "config": MvsConfig(workspace=Path("ws"), backend="colmap",
                                                       colmap_defaults=True).to_dict()}
    assert "MVS priors from COLMAP's PatchMatch at its defaults (as in the paper)" in protocol_caption(cfg, colmap)
    mapped = {"backend": "colmap", "config": MvsConfig(workspace=Path("ws"), backend="colmap").to_dict()}
    default = protocol_caption(CompareConfig(workspace=Path("ws")), mapped)
    assert default.startswith("Protocol: mvgnerf's defaults, beyond the paper") and "2.5 min" in default
    assert "COLMAP's PatchMatch, not at its defaults: maps of at most 480 px" in default
    assert "lambda_geom 0.3, the paper: 0.1; normals at each ray's 8 heaviest samples (beyond the paper)" in default
    assert ("background by method: nerf an MLP of the direction, nerf-depth learned equirectangular textures, "
            "mvg-nerf learned equirectangular textures") in default
    explicit = protocol_caption(CompareConfig(workspace=Path("ws")).with_train(lambda_geom=0.1, normal_points="all"), None)
    assert "lambda_geom 0.1, as in the paper; normals over every sample" in explicit


# `train_config(ws, "mvg-nerf", CompareConfig(workspace=ws)).to_dict()` as it was when
# CompareConfig copied the training options one by one (before they were nested in
# CompareConfig.train): what every NeRF variant of `mvgnerf compare` trains with
COMPARE_TRAIN_BEFORE = {
    "workspace": "ws", "preset": "default", "method": "mvg-nerf", "field": "fast", "run_name": "mvg-nerf",
    "steps": 1000000, "max_minutes": 2.5, "clock": "wall", "batch_rays": 4096, "target_samples": 32768,
    "max_batch_rays": 16384, "lr": 0.0, "lr_final": 0.1, "lambda_geom": 0.3, "lambda_dist": 0.0,
    "huber_delta_depth": 0.05, "huber_delta_normal": 0.1, "normals": "finite-difference", "normal_step": 0.01,
    "normal_points": "heaviest", "bound": 2.0, "background": "learned", "samples": 256, "log2_table": 15,
    "occ_update_every": 16, "occ_update_fraction": 0.25, "eval_every": 1000, "eval_views": 2, "eval_downscale": 2,
    "checkpoint_every": 1000, "checkpoint_minutes": 2.0, "log_every": 50, "seed": 0, "resume": False,
    "overwrite": True, "device": "auto", "threads": 0, "progress": True, "nproc": 1,
}
# options added since, whose defaults leave these methods' training as it was (off, or mvg-sdf's only)
COMPARE_TRAIN_BEFORE |= {"occ_prior_steps": 0, "lambda_eikonal": 0.001, "sdf_beta": 0.01, "lambda_free": 0.0,
                         "free_margin": 0.03}
# changed on purpose since: the background is the method's (`auto`: envmap with an MVS depth
# term, the MLP for rgb-only nerf)
COMPARE_TRAIN_BEFORE["background"] = "auto"
# and the trainer evaluates no test view: the comparison renders them itself at full resolution
COMPARE_TRAIN_BEFORE["eval_views"] = 0
# and the occupancy grid holds the cells of confident MVS points occupied (methods with priors only)
COMPARE_TRAIN_BEFORE["occ_hold_steps"] = 100_000_000
# `--preset paper`: every NeRF at `mvgnerf train --preset paper` (checked against the paper
# in test_train_paper_preset_is_the_papers_protocol), but for the comparison's own settings
PAPER_COMPARE_TRAIN = {**TrainConfig.from_preset("paper", workspace=Path("ws"), overwrite=True, eval_views=0).to_dict(),
                      "method": "mvg-nerf", "run_name": "mvg-nerf"}


@pytest.mark.parametrize("method", ["nerf", "nerf-depth", "mvg-nerf"])
def test_compare_trains_each_method_as_before_the_options_were_nested(method):
    ws = Path("ws")
    want = {"method": method, "run_name": method}
    assert train_config(ws, method, CompareConfig(workspace=ws)).to_dict() == {**COMPARE_TRAIN_BEFORE, **want}
    paper = CompareConfig.from_preset("paper", workspace=ws)
    assert train_config(ws, method, paper).to_dict() == {**PAPER_COMPARE_TRAIN, **want}
    # the command line gives the same
    assert train_config(ws, method, parse(CompareConfig, ["ws"], "mvgnerf compare")) == train_config(
        ws, method, CompareConfig(workspace=ws))
    assert train_config(ws, method, parse(CompareConfig, ["ws", "--preset", "paper"], "mvgnerf compare")) == \
        train_config(ws, method, paper)
    # the demo: the comparison's defaults but for its budget
    for quick, minutes in ((False, 2.0), (True, 1.0 / 3.0)):
        demo = train_config(ws, method, DemoConfig(quick=quick).compare_config(ws)).to_dict()
        assert demo == {**COMPARE_TRAIN_BEFORE, **want, "max_minutes": minutes}


def test_compare_preset_paper_with_nested_train_options(monkeypatch, tmp_path):
    """`mvgnerf compare WS --train.steps 7 --preset paper`: the paper's settings but the steps given."""
    seen = {}

    def fake_run(config):
        seen["config"] = config
        return 0

    import mvgnerf.compare

    monkeypatch.setattr(mvgnerf.compare, "run_compare", fake_run)
    assert cli.main(["compare", str(tmp_path), "--train.steps", "7", "--preset", "paper"]) == 0
    c = seen["config"]
    t = train_config(tmp_path, "mvg-nerf", c).to_dict()
    assert t == {**PAPER_COMPARE_TRAIN, "workspace": str(tmp_path), "steps": 7}
    assert (c.preset, c.threshold, c.mesh_resolution) == ("paper", 50.0, 256)
    # explicit values win over the preset, also ones equal to the class default
    assert cli.main(["compare", str(tmp_path), "--preset=paper", "--train.field", "fast", "--train.max-minutes", "2.5",
                     "--train.steps", "1000000", "--train.lambda-geom", "0.3", "--threshold", "50.0"]) == 0
    c = seen["config"]
    assert (c.train.field, c.train.max_minutes, c.train.steps, c.train.lambda_geom) == ("fast", 2.5, 1_000_000, 0.3)
    assert (c.train.batch_rays, c.train.lr, c.train.normal_points) == (1024, 5e-4, "all")  # the rest: the paper's
    assert cli.main(["compare", str(tmp_path), "--train.steps", "7"]) == 0
    assert seen["config"].train == TrainOptions(steps=7, max_minutes=2.5, eval_views=0)  # the comparison's own defaults
    assert cli.main(["compare", "--preset", "paper"]) == 2  # the workspace is still required
    # library code: a dict of training options merges with the preset's too
    lib = CompareConfig.from_preset("paper", workspace=tmp_path, train={"steps": 7})
    assert train_config(tmp_path, "mvg-nerf", lib).to_dict() == {**PAPER_COMPARE_TRAIN, "workspace": str(tmp_path), "steps": 7}
