"""pycolmap's stereo fusion on our maps: the fused points lie on the ground-truth surface."""

import shutil

import numpy as np
import pytest
import trimesh

from mvgnerf.data.arrays import read_array, write_array
from mvgnerf.data.ply import read_point_ply
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.mvs import MvsConfig, fuse, run_mvs



def _distances(ws: Workspace, path) -> np.ndarray:
    pts = read_point_ply(path)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], 1)
    mesh = trimesh.load(ws.gt_dir / "mesh.ply", force="mesh")
    _, dist, _ = trimesh.proximity.closest_point(mesh, xyz)
    return dist


def test_fusion_of_exact_maps_lies_on_the_mesh(tmp_path, mvs_scene):
    """Exact GT maps as COLMAP's geometric maps: validates names, array format and cfg files."""
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(mvs_scene.root, ws.root, ignore=shutil.ignore_patterns("stereo"))
    with pytest.raises(MvgnerfError, match="fusion.cfg"):
        fuse(ws)
    train = sorted(ws.split().train)
    (ws.stereo_dir).mkdir()
    (ws.stereo_dir / "fusion.cfg").write_text("".join(f"{n}\n" for n in train))
    for name in train:
        write_array(ws.depth_map_path(name, "geometric"), read_array(ws.gt_dir / "depth_maps" / f"{name}.bin"))
        write_array(ws.normal_map_path(name, "geometric"), read_array(ws.gt_dir / "normal_maps" / f"{name}.bin"))
    path = fuse(ws)
    assert path == ws.stereo_dir / "fused.ply"
    # the visibility file sits beside the final cloud, and no temporary file is left behind
    assert (ws.stereo_dir / "fused.ply.vis").is_file()
    assert not [p.name for p in ws.stereo_dir.iterdir() if p.name.startswith(".")]
    dist = _distances(ws, path)
    assert len(dist) > 1000
    assert np.median(dist) < 0.001 and np.mean(dist < 0.01) > 0.98  # half a pixel off would be ~0.008


def test_fusion_of_our_maps_lies_near_the_mesh(tmp_path, mvs_done, quick):
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(mvs_done.root, ws.root)
    # through the CLI's --fuse: every map exists, so MVS resumes and only fuses
    run_mvs(MvsConfig(workspace=ws.root, fuse=True, **quick))
    assert ws.stage("mvs")["outputs"]["fused"] == "stereo/fused.ply"
    dist = _distances(ws, ws.stereo_dir / "fused.ply")
    assert len(dist) > 500
    # the scene is about 2 units across; pixels there are ~0.03 units
    assert np.median(dist) < 0.02 and np.mean(dist < 0.05) > 0.85


def test_fusion_of_exact_half_size_maps_lies_on_the_mesh(tmp_path, mvs_scene):
    """Maps at half the image size (--max-image-size): exact maps of the resized cameras
    are the ground truth of the same scene rendered at half size, and COLMAP's fusion
    must lift them through our pixel centres (half a map pixel off would be ~0.008)."""
    from mvgnerf.scenes.synthetic import SceneConfig, generate_scene

    cfg = SceneConfig(output=tmp_path / "half", num_views=12, width=56, height=42, num_gt_points=2000,
                      num_sparse_points=200, supersample=2)
    half = generate_scene(cfg)
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(mvs_scene.root, ws.root, ignore=shutil.ignore_patterns("stereo"))
    views, half_views = {v.name: v for v in ws.views()}, {v.name: v for v in half.views()}
    train = sorted(ws.split().train)
    assert np.allclose(views[train[0]].camera.resized(56, 42).K, half_views[train[0]].camera.K)
    ws.stereo_dir.mkdir()
    (ws.stereo_dir / "fusion.cfg").write_text("".join(f"{n}\n" for n in train))
    for name in train:
        write_array(ws.depth_map_path(name, "geometric"), read_array(half.gt_dir / "depth_maps" / f"{name}.bin"))
        write_array(ws.normal_map_path(name, "geometric"), read_array(half.gt_dir / "normal_maps" / f"{name}.bin"))
    dist = _distances(ws, fuse(ws))
    assert len(dist) > 250
    assert np.median(dist) < 0.002 and np.mean(dist < 0.01) > 0.95
