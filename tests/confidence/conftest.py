"""Fixtures for the confidence stage: workspaces whose "MVS" depth maps we control."""

from __future__ import annotations

import shutil

import pytest
import torch

from confidence_helpers import ground_rig, make_workspace, mvs_depth_path, plane_depth

from mvgnerf.data.arrays import read_array, write_array
from mvgnerf.data.workspace import Workspace


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Small tensors on a shared machine: one intra-op thread is much faster than several."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def gt_ws(small_scene, tmp_path) -> Workspace:
    """A copy of the small scene (8 views, 96x72) whose training images have their exact
    ground-truth depth as MVS geometric depth maps."""
    src, _ = small_scene
    dst = tmp_path / "ws"
    shutil.copytree(src.root, dst, ignore=shutil.ignore_patterns("images", "mesh.ply"))
    ws = Workspace(dst)
    for name in ws.split().train:
        write_array(mvs_depth_path(ws, name), read_array(ws.gt_dir / "depth_maps" / f"{name}.bin"))
    return ws


@pytest.fixture
def plane_ws(tmp_path) -> Workspace:
    """Five cameras over the exact plane z = 0: every pixel is seen by every other view."""
    views = ground_rig()
    return make_workspace(tmp_path / "plane", views, {v.name: plane_depth(v, [0, 0, 1], 0.0) for v in views})
