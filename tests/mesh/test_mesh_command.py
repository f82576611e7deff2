"""``mvgnerf mesh`` with a stand-in for the nerf stage's ``load_field``."""

from __future__ import annotations

import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
import tyro

from mvgnerf.data.camera import Camera, View, look_at
from mvgnerf.data.colmap import SparsePoints, write_model
from mvgnerf.data.normalization import Normalization
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.mesh import MeshConfig, run_mesh

# world: a ball of radius 1.5 at (2, -1, 4) inside the box [0, 4] x [-3, 1] x [2, 6] (scale 1/2)
NORM = Normalization.from_box(np.array([0.0, -3.0, 2.0]), np.array([4.0, 1.0, 6.0]))
CENTER, RADIUS = np.array([2.0, -1.0, 4.0]), 1.5


class BallField:
    """An analytic trained field: density in the NeRF frame, colour = (0.5 + x_nerf) clamped."""

    def __init__(self, device: torch.device) -> None:
        self.c = torch.as_tensor(NORM.nerf_from_world_points(CENTER), dtype=torch.float32, device=device)
        self.r = RADIUS * NORM.scale

    def density(self, x: torch.Tensor) -> torch.Tensor:
        return (50.0 + 400.0 * (self.r - (x - self.c).norm(dim=-1))).clamp_min(0.0)

    def forward(self, x: torch.Tensor, d: torch.Tensor):
        return self.density(x), torch.full_like(x, 0.25)


@pytest.fixture
def ws(tmp_path) -> Workspace:
    ws = Workspace(tmp_path / "ws")
    cam = Camera.pinhole(64, 48, 60.0, 60.0, 32.0, 24.0)
    views = []
    for k in range(6):
        a = 2 * np.pi * k / 6
        eye = CENTER + 6.0 * np.array([np.cos(a), np.sin(a), 0.4])
        views.append(View(f"v{k}.png", cam, look_at(eye, CENTER, np.array([0.0, 0.0, 1.0]))))
    write_model(ws.sparse_dir, views, SparsePoints(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), []))
    ws.update(normalization=NORM.to_dict())
    return ws


@pytest.fixture
def fake_nerf(monkeypatch):
    """Install a ``mvgnerf.nerf`` module whose ``load_field`` returns :class:`BallField`."""
    calls = []
    module = types.ModuleType("mvgnerf.nerf")

    def load_field(path, device):
        calls.append((Path(path), device))
        return BallField(device), NORM, {"kind": "analytic"}

    module.load_field = load_field
    monkeypatch.setitem(sys.modules, "mvgnerf.nerf", module)
    return calls


def test_without_a_trained_run_says_train_first(ws):
    with pytest.raises(MvgnerfError, match="no finished NeRF run") as err:
        run_mesh(MeshConfig(ws.root, device="cpu"))
    assert "mvgnerf train" in err.value.hint


def test_mesh_in_world_units_with_colours(ws, fake_nerf, capsys):
    assert run_mesh(MeshConfig(ws.root, resolution=48, device="cpu", chunk=5000)) == 0
    assert fake_nerf == [(ws.root, torch.device("cpu"))]
    mesh = trimesh.load(ws.root / "mesh" / "nerf.ply", process=False)
    radii = np.linalg.norm(mesh.vertices - CENTER, axis=1)
    assert np.abs(radii - RADIUS).max() < 0.01
    assert np.all(mesh.visual.vertex_colors[:, :3] == 64)  # 0.25 * 255 rounded
    entry = ws.stage("mesh")
    assert entry["threshold"] == 50.0 and entry["outputs"] == {"mesh": "mesh/nerf.ply"}
    assert entry["counts"]["faces"] == len(mesh.faces)
    assert "wrote" in capsys.readouterr().out


def test_run_names_resolve_under_nerf(ws, fake_nerf):
    (ws.root / "nerf" / "mvg-fast").mkdir(parents=True)
    run_mesh(MeshConfig(ws.root, run="mvg-fast", resolution=24, device="cpu", color=False))
    assert fake_nerf[-1][0] == ws.root / "nerf" / "mvg-fast"
    assert (ws.root / "mesh" / "mvg-fast.ply").is_file()


def test_auto_threshold_from_the_workspace_cameras(ws, fake_nerf, tmp_path):
    out = tmp_path / "auto.ply"
    run_mesh(MeshConfig(ws.root, resolution=32, threshold="auto", device="cpu", color=False, auto_rays=256, output=out))
    entry = json.loads(ws.manifest_path.read_text())["stages"]["mesh"]
    # sigma ramps up from 0 at |x - c| = r + 1/8 (NeRF units) with slope 400: a ray through
    # the centre is half opaque where 400 s^2 / 2 = ln 2, at sigma = sqrt(800 ln 2) = 23.5;
    # rays hitting the ball off-centre cross the ramp obliquely and reach it at lower sigma
    assert 0.7 * 23.55 < entry["threshold"] <= 23.6
    assert entry["threshold_auto"]["rays_crossing"] > 0
    assert trimesh.load(out, process=False).visual.kind is None  # no colours asked for


def test_bad_inputs(ws, fake_nerf, tmp_path):
    with pytest.raises(MvgnerfError, match="not an mvgnerf workspace"):
        run_mesh(MeshConfig(tmp_path / "nowhere", device="cpu"))
    with pytest.raises(MvgnerfError, match="threshold"):
        run_mesh(MeshConfig(ws.root, threshold=-1.0, device="cpu"))
    with pytest.raises(MvgnerfError, match="empty"):
        run_mesh(MeshConfig(ws.root, threshold=1e6, resolution=16, device="cpu"))
    with pytest.raises(MvgnerfError, match="run"):
        run_mesh(MeshConfig(ws.root, run="missing", device="cpu"))
    with pytest.raises(MvgnerfError, match="device"):
        run_mesh(MeshConfig(ws.root, device="nonsense"))


def test_config_parses_threshold_auto_or_number():
    assert tyro.cli(MeshConfig, args=["ws", "--threshold", "auto"]).threshold == "auto"
    cfg = tyro.cli(MeshConfig, args=["ws", "--threshold", "12.5", "--resolution", "512", "--largest-component"])
    assert cfg.threshold == 12.5 and cfg.resolution == 512 and cfg.largest_component


def _ball_depth(view: View) -> np.ndarray:
    """Exact z-depth of the ball at every pixel centre of ``view`` (0 where the ray misses)."""
    cam, cw = view.camera, view.cam_from_world
    R, t = cw[:, :3], cw[:, 3]
    c = -R.T @ t
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    K = cam.K
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ R  # camera z = 1
    oc = c - CENTER
    a, b, cc = (d * d).sum(-1), 2 * (d @ oc), oc @ oc - RADIUS**2
    disc = b * b - 4 * a * cc
    return np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)


def test_mesh_from_depth_renders_is_the_ball(ws, fake_nerf):
    """--from renders: the exact depth renders of the training views (as `mvgnerf render
    --views train` writes them) fuse into the ball, within a voxel; a missing render is a
    clear error naming the render command."""
    from mvgnerf.data.arrays import write_array
    from mvgnerf.data.workspace import render_path
    views = ws.views()
    ws.update(split={"train": [v.name for v in views[:5]], "test": [views[5].name], "seed": 0, "test_fraction": 0.2})
    run_dir = ws.run_dir("ball")
    run_dir.mkdir(parents=True)
    with pytest.raises(MvgnerfError, match="5 are missing") as err:
        run_mesh(MeshConfig(ws.root, source="renders", run=str(run_dir), device="cpu"))
    assert "mvgnerf render" in err.value.hint and "--views train" in err.value.hint
    big = Camera.pinhole(256, 192, 240.0, 240.0, 128.0, 96.0)  # renders at 4x the photos: the cameras follow
    for v in views[:5]:
        write_array(render_path(run_dir, "train", Path(v.name).stem, "depth.bin"), _ball_depth(View(v.name, big, v.cam_from_world)))
    assert run_mesh(MeshConfig(ws.root, source="renders", run=str(run_dir), resolution=96, device="cpu")) == 0
    mesh = trimesh.load(ws.root / "mesh" / "ball-renders.ply", process=False)
    voxel = float((NORM.box_max - NORM.box_min).max()) / 96
    r = np.linalg.norm(mesh.vertices - CENTER, axis=1)
    assert len(mesh.faces) > 1000 and np.abs(r - RADIUS).max() < voxel
    assert Workspace(ws.root).stage("mesh")["views"] == 5


class LaplaceBallField(BallField):
    """The ball as an mvg-sdf field: VolSDF's density exp(-s / beta) / (2 beta) of its signed distance."""

    beta = 0.05

    def density(self, x: torch.Tensor) -> torch.Tensor:
        s = (x - self.c).norm(dim=-1) - self.r
        return torch.exp((-s / self.beta).clamp(max=15.0)) / (2 * self.beta)


def test_from_sdf_marches_the_signed_distance_at_zero(ws, monkeypatch):
    """``--from sdf`` on an analytic SDF field: the mesh lies on the ball (world units)
    within a tenth of a voxel, named RUN-sdf.ply, with beta in the manifest; a run whose
    model has no beta (not mvg-sdf) is refused with a hint."""
    meta = {"run_name": "sdf-run", "method": "mvg-sdf", "model_config": {"eikonal_beta": LaplaceBallField.beta}}
    module = types.ModuleType("mvgnerf.nerf")
    module.load_field = lambda path, device: (LaplaceBallField(device), NORM, dict(meta))
    monkeypatch.setitem(sys.modules, "mvgnerf.nerf", module)
    assert run_mesh(MeshConfig(ws.root, source="sdf", resolution=48, device="cpu", color=False)) == 0
    mesh = trimesh.load(ws.root / "mesh" / "sdf-run-sdf.ply", process=False)
    voxel = 4.0 / 47  # the scene box's side over the grid's intervals, world units
    assert np.abs(np.linalg.norm(mesh.vertices - CENTER, axis=1) - RADIUS).max() < 0.1 * voxel
    entry = ws.stage("mesh")
    assert entry["source"] == "sdf" and entry["sdf_beta"] == 0.05 and entry["density_level"] == pytest.approx(10.0)
    meta.update(method="mvg-nerf", model_config={"eikonal_beta": 0.0})
    with pytest.raises(MvgnerfError, match="no signed distance") as err:
        run_mesh(MeshConfig(ws.root, source="sdf", resolution=24, device="cpu", color=False))
    assert "mvg-sdf" in err.value.hint
