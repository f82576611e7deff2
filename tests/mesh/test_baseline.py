"""The classical baseline (COLMAP fusion + Poisson) on exact ground-truth maps."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from mvgnerf.data.arrays import read_array, write_array
from mvgnerf.data.colmap import SparsePoints, write_model
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.eval.geometry import evaluate_geometry, load_ground_truth, load_mesh, sample_surface
from mvgnerf.eval.region import BoxRegion
from mvgnerf.mesh import BaselineConfig, run_baseline
from mvgnerf.mesh.baseline import fuse, fusion_names, stage_fusion_workspace


def copy_gt_maps_to_stereo(ws: Workspace) -> None:
    """What `mvgnerf mvs` will write, made from the exact maps: COLMAP's names and cfgs."""
    names = [v.name for v in ws.views()]
    for name in names:
        write_array(ws.stereo_dir / "depth_maps" / f"{name}.geometric.bin", read_array(ws.gt_dir / "depth_maps" / f"{name}.bin"))
        write_array(ws.stereo_dir / "normal_maps" / f"{name}.geometric.bin", read_array(ws.gt_dir / "normal_maps" / f"{name}.bin"))
    (ws.stereo_dir / "patch-match.cfg").write_text("".join(f"{n}\n__auto__, 20\n" for n in names))
    (ws.stereo_dir / "fusion.cfg").write_text("".join(f"{n}\n" for n in names))


@pytest.fixture(scope="module")
def scene_copy(small_scene, tmp_path_factory) -> Workspace:
    ws, _ = small_scene
    root = tmp_path_factory.mktemp("baseline") / "ws"
    shutil.copytree(ws.root, root)
    copied = Workspace(root)
    copy_gt_maps_to_stereo(copied)
    return copied


@pytest.fixture(scope="module")
def baseline(scene_copy) -> Workspace:
    # one thread: Poisson's OpenMP threads spin under CPU contention (2 s alone, 30 s shared)
    assert run_baseline(BaselineConfig(scene_copy.root, num_threads=1)) == 0
    return scene_copy


def distances_to_gt_mesh(ws: Workspace, points: np.ndarray) -> np.ndarray:
    gt = trimesh.load(ws.gt_dir / "mesh.ply", force="mesh", process=False)
    return trimesh.proximity.closest_point(gt, points)[1]


def test_fused_points_lie_on_the_surface(baseline):
    fused = trimesh.load(baseline.root / "baseline" / "fused.ply").vertices
    entry = baseline.stage("baseline")
    assert len(fused) == entry["counts"]["fused_points"] > 1000
    assert entry["counts"]["views"] == len(baseline.split().train)  # test views are not fused
    d = distances_to_gt_mesh(baseline, fused[:: max(1, len(fused) // 1500)])
    assert np.median(d) < 1e-5 and np.quantile(d, 0.95) < 1e-3  # exact maps fuse exactly
    norm = baseline.normalization()
    assert np.all((fused >= norm.box_min - 1e-6) & (fused <= norm.box_max + 1e-6))
    assert (baseline.root / "baseline" / "fused.ply.vis").is_file()
    assert not any(p.name.startswith(".") for p in (baseline.root / "baseline").iterdir())  # staging removed


def test_poisson_mesh_is_near_perfect_where_seen(baseline):
    mesh = load_mesh(baseline.root / "baseline" / "mesh.ply")
    norm = baseline.normalization()
    region = BoxRegion(norm.box_min, norm.box_max)
    assert np.all(mesh.vertices >= norm.box_min - 1e-9) and np.all(mesh.vertices <= norm.box_max + 1e-9)
    # exact distances of mesh samples to the GT surface: the mesh is where the surface is
    d = distances_to_gt_mesh(baseline, sample_surface(mesh, 1500, seed=0).points)
    assert np.mean(d) < 0.003 and np.quantile(d, 0.95) < 0.008
    # against the scene's "laser scan" (GT points seen by a camera): 8 views of 96x72 leave
    # much of it seen by fewer than the 3 views fusion asks for, hence the modest recall
    scan, _ = load_ground_truth(baseline.gt_dir / "points.ply")
    res = evaluate_geometry(mesh, scan, region, tau=0.02, num_samples=50_000)
    assert res["precision"] > 0.85 and res["recall"] > 0.25 and res["normal_consistency"] > 0.8


def test_gt_maps_mode_and_pixel_convention(scene_copy, tmp_path):
    names = fusion_names(scene_copy, "train")
    box = (scene_copy.normalization().box_min, scene_copy.normalization().box_max)
    counts, offsets = {}, {}
    for maps, centers in (("gt", "mvgnerf"), ("geometric", "mvgnerf"), ("geometric", "colmap")):
        stage = tmp_path / f"{maps}-{centers}"
        stage_fusion_workspace(scene_copy, names, maps, stage, move_centers=centers == "mvgnerf")
        out = tmp_path / f"{maps}-{centers}.ply"
        # one thread: with several, the fusion order (and so the clustering) varies between runs
        counts[maps, centers] = fuse(stage, out, "geometric", BaselineConfig(scene_copy.root, num_threads=1), box)
        pts = trimesh.load(out).vertices
        offsets[maps, centers] = np.median(distances_to_gt_mesh(scene_copy, pts[:: max(1, len(pts) // 500)]))
    assert counts["gt", "mvgnerf"] == counts["geometric", "mvgnerf"]  # the same maps either way
    # COLMAP's dense code puts pixel centres at integers: maps made at +0.5 land half a pixel
    # off their rays unless the principal point is moved (0.5 px ~ 0.017 units here)
    assert offsets["geometric", "mvgnerf"] < 1e-5 < 1e-3 < offsets["geometric", "colmap"]


def test_bad_inputs(scene_copy, tmp_path):
    bare = Workspace(tmp_path / "bare")
    shutil.copytree(scene_copy.root, bare.root, ignore=shutil.ignore_patterns("stereo", "baseline"))
    with pytest.raises(MvgnerfError, match="missing fusion inputs") as err:
        run_baseline(BaselineConfig(bare.root))
    assert "mvgnerf mvs" in err.value.hint
    with pytest.raises(MvgnerfError, match="empty mesh"):
        run_baseline(BaselineConfig(bare.root, maps="gt", poisson_depth=7, poisson_trim=30.0, num_threads=1))
    assert not (bare.root / "baseline").exists()  # nothing half-written
    views = bare.views()
    write_model(bare.sparse_dir, views, SparsePoints(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), []))
    with pytest.raises(MvgnerfError, match="no 3-D points"):
        run_baseline(BaselineConfig(bare.root, maps="gt"))
    with pytest.raises(MvgnerfError, match="not an mvgnerf workspace"):
        run_baseline(BaselineConfig(Path(tmp_path / "nowhere")))


def test_a_handful_of_fused_points_is_a_clear_error_not_a_crash(scene_copy, tmp_path):
    """pycolmap's Poisson trimmer crashes the process on a cloud of a few points; the
    stage stops before it with a message. Maps with depth in one 3x3 patch per view fuse
    to at most a few points."""
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(scene_copy.root, ws.root, ignore=shutil.ignore_patterns("baseline"))
    for path in (ws.stereo_dir / "depth_maps").glob("*.geometric.bin"):
        depth = read_array(path)
        keep = np.zeros_like(depth, dtype=bool)
        keep[30:33, 40:43] = True
        write_array(path, np.where(keep, depth, 0.0).astype(np.float32))
    with pytest.raises(MvgnerfError, match="too few for Poisson meshing"):
        run_baseline(BaselineConfig(ws.root, num_threads=1))
    assert not (ws.root / "baseline").exists()


def test_colmaps_log_goes_to_the_workspace_not_the_terminal(scene_copy, tmp_path, capfd):
    """Fusion and Poisson log through glog: by default into WS/logs/colmap-baseline.*,
    not the terminal (their 'Fusing image' lines were half of what the demo printed)."""
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(scene_copy.root, ws.root, ignore=shutil.ignore_patterns("baseline", "logs"))
    capfd.readouterr()
    assert run_baseline(BaselineConfig(ws.root, num_threads=1)) == 0
    out = capfd.readouterr()
    assert "fusion.cc" not in out.err + out.out and "Fusing image" not in out.err + out.out
    logs = list((ws.root / "logs").glob("colmap-baseline.*"))
    assert logs and any("Fusing image" in p.read_text() for p in logs)
