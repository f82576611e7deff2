"""Fixtures of the NeRF tests: a tiny synthetic workspace and priors made from its ground truth."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mvgnerf.data.arrays import read_array, write_array


def write_gt_priors(ws_root: Path, confidence: float = 1.0) -> None:
    """Copy the exact ground-truth maps into stereo/ as if MVS had produced them
    (test-only priors, never to be reported as MVS results)."""
    gt = ws_root / "gt"
    for path in sorted((gt / "depth_maps").glob("*.bin")):
        name = path.name[: -len(".bin")]
        depth = read_array(path)
        write_array(ws_root / "stereo" / "depth_maps" / f"{name}.geometric.bin", depth)
        write_array(ws_root / "stereo" / "normal_maps" / f"{name}.geometric.bin", read_array(gt / "normal_maps" / path.name))
        write_array(ws_root / "stereo" / "confidence_maps" / f"{name}.bin", np.where(depth > 0, confidence, 0.0))


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    """The object preset at 64x48, 6 views (5 train / 1 test), with GT-derived priors."""
    from mvgnerf.scenes.synthetic import SceneConfig, generate_scene

    out = tmp_path_factory.mktemp("nerf") / "ws"
    cfg = SceneConfig(output=out, num_views=6, width=64, height=48, supersample=1, num_gt_points=2000,
                      num_sparse_points=200, test_fraction=0.2)
    generate_scene(cfg)
    write_gt_priors(out)
    return out


@pytest.fixture
def scene_copy(tiny_scene, tmp_path) -> Path:
    """A private copy of the tiny workspace (tests that train write into it)."""
    dst = tmp_path / "ws"
    shutil.copytree(tiny_scene, dst)
    return dst
