"""Presets set the options left at their defaults; explicit options win."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import pytest

from mvgnerf import cli
from mvgnerf.nerf.train import TrainConfig
from mvgnerf.pipeline import CompareConfig, mvs_backend_for, protocol_caption
from mvgnerf.presets import from_preset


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


def test_train_paper_preset_is_the_papers_protocol():
    cfg = TrainConfig.from_preset("paper", workspace=Path("ws"))
    assert (cfg.field, cfg.batch_rays, cfg.steps, cfg.max_minutes) == ("vanilla", 1024, 250_000, 0.0)
    assert cfg.resolved_lr() == 5e-4 and cfg.resolved_lr() * cfg.lr_final == pytest.approx(5e-5)
    assert cfg.lambda_geom == 0.1 and cfg.lambda_dist == 0.0 and cfg.normal_points == "all"
    m = cfg.model_config((1.0, 1.0, 1.0))
    assert (m.field, m.coarse_samples, m.fine_samples, m.normal_samples) == ("vanilla", 64, 128, 0)
    # an explicit option wins over the preset
    assert TrainConfig.from_preset("paper", workspace=Path("ws"), steps=100).steps == 100
    default = TrainConfig(workspace=Path("ws"))
    assert (default.field, default.lambda_geom, default.normal_points) == ("fast", 0.3, "heaviest")
    assert default.model_config((1.0, 1.0, 1.0)).normal_samples == 8


def test_compare_paper_preset_and_its_caption():
    cfg = CompareConfig.from_preset("paper", workspace=Path("ws"))
    assert (cfg.field, cfg.train_minutes, cfg.steps, cfg.threshold, cfg.mesh_resolution) == ("vanilla", 0.0, 250_000, 50.0, 256)
    import pycolmap

    backend = mvs_backend_for(cfg)
    assert backend == ("colmap" if getattr(pycolmap, "has_cuda", False) else "builtin")
    assert mvs_backend_for(CompareConfig(workspace=Path("ws"))) == "builtin"
    text = protocol_caption(cfg, {"backend": "builtin", "config": {"max_src": 6}})
    assert text.startswith("Protocol: the paper's (--preset paper)") and "250,000 steps" in text
    assert "builtin PatchMatch (at most 6 sources), not COLMAP's" in text and "tau = 50.0 on 256^3" in text
    assert "lambda_geom 0.1, as in the paper; normals over every sample" in text
    default = protocol_caption(CompareConfig(workspace=Path("ws")), {"backend": "colmap"})
    assert default.startswith("Protocol: mvgnerf's defaults, beyond the paper") and "2.5 min" in default
    assert "COLMAP's PatchMatch (as in the paper)" in default
    assert "lambda_geom 0.3, the paper: 0.1; normals at each ray's 8 heaviest samples (beyond the paper)" in default
    explicit = protocol_caption(CompareConfig(workspace=Path("ws"), lambda_geom=0.1, normal_points="all"), None)
    assert "lambda_geom 0.1, as in the paper; normals over every sample" in explicit


def test_the_rank_entry_point_parses_presets_like_the_cli(tmp_path):
    from mvgnerf.presets import parse

    c = parse(TrainConfig, [str(tmp_path), "--preset", "paper", "--steps", "7"], "python -m mvgnerf.nerf.train")
    assert (c.preset, c.field, c.batch_rays, c.steps) == ("paper", "vanilla", 1024, 7)
