"""Presets set the options left at their defaults; explicit options win."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from mvgnerf.nerf.train import TrainConfig
from mvgnerf.pipeline import CompareConfig, mvs_backend_for, protocol_caption
from mvgnerf.presets import apply_preset


@dataclass
class _Cfg:
    a: int = 1
    b: str = "x"
    c: float = 0.5


def test_apply_preset_sets_defaults_only():
    got = apply_preset(_Cfg(b="mine"), {"a": 7, "b": "preset", "c": 2.0})
    assert got == _Cfg(a=7, b="mine", c=2.0)
    with pytest.raises(ValueError, match="unknown fields"):
        apply_preset(_Cfg(), {"nope": 1})


def test_train_paper_preset_is_the_papers_protocol():
    cfg = TrainConfig(workspace=Path("ws"), preset="paper").resolved()
    assert (cfg.field, cfg.batch_rays, cfg.steps, cfg.max_minutes) == ("vanilla", 1024, 250_000, 0.0)
    assert cfg.resolved_lr() == 5e-4 and cfg.resolved_lr() * cfg.lr_final == pytest.approx(5e-5)
    assert cfg.lambda_geom == 0.1 and cfg.lambda_dist == 0.0 and cfg.normal_points == "all"
    m = cfg.model_config((1.0, 1.0, 1.0))
    assert (m.field, m.coarse_samples, m.fine_samples, m.normal_samples) == ("vanilla", 64, 128, 0)
    # an explicit option wins over the preset
    assert TrainConfig(workspace=Path("ws"), preset="paper", steps=100).resolved().steps == 100
    assert TrainConfig(workspace=Path("ws")).resolved().field == "fast"


def test_compare_paper_preset_and_its_caption():
    cfg = CompareConfig(workspace=Path("ws"), preset="paper").resolved()
    assert (cfg.field, cfg.train_minutes, cfg.steps, cfg.threshold, cfg.mesh_resolution) == ("vanilla", 0.0, 250_000, 50.0, 256)
    import pycolmap

    backend = mvs_backend_for(cfg)
    assert backend == ("colmap" if getattr(pycolmap, "has_cuda", False) else "builtin")
    assert mvs_backend_for(CompareConfig(workspace=Path("ws"))) == "builtin"
    text = protocol_caption(cfg, {"backend": "builtin", "config": {"max_src": 6}})
    assert text.startswith("Protocol: the paper's (--preset paper)") and "250,000 steps" in text
    assert "builtin PatchMatch (at most 6 sources), not COLMAP's" in text and "tau = 50.0 on 256^3" in text
    default = protocol_caption(CompareConfig(workspace=Path("ws")), {"backend": "colmap"})
    assert default.startswith("Protocol: mvgnerf's defaults, beyond the paper") and "2.5 min" in default
    assert "COLMAP's PatchMatch (as in the paper)" in default and "normals over every sample" in default
