"""`mvgnerf confidence --previews`: image | depth | normal | confidence per image (Fig. 5)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from confidence_helpers import ground_rig, make_workspace, mvs_depth_path, plane_depth
from PIL import Image

from mvgnerf.confidence import ConfidenceConfig, compute_confidence, read_confidence
from mvgnerf.data.arrays import read_array, write_array
from mvgnerf.data.images import write_png
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError

GAP = 4  # compose()'s default


def panels(path, w):
    """The preview as uint8 and its four panels (each [H, w, 3])."""
    a = np.asarray(Image.open(path).convert("RGB"))
    return a, [a[:, k * (w + GAP): k * (w + GAP) + w] for k in range(4)]


@pytest.fixture
def scene_ws(small_scene, tmp_path) -> Workspace:
    """The small scene with its images; exact depth and normals as MVS maps, one view
    pushed 3 % away (so confidences spread over (0, 1)) and a hole in another."""
    src, _ = small_scene
    dst = tmp_path / "ws"
    shutil.copytree(src.root, dst, ignore=shutil.ignore_patterns("mesh.ply"))
    ws = Workspace(dst)
    train = ws.split().train
    for k, name in enumerate(train):
        d = read_array(ws.gt_dir / "depth_maps" / f"{name}.bin")
        if k == 1:
            d = d * 1.03
        if k == 2:
            d[10:30, 20:50] = 0
        write_array(mvs_depth_path(ws, name), d)
        write_array(ws.stereo_dir / "normal_maps" / f"{name}.geometric.bin",
                    read_array(ws.gt_dir / "normal_maps" / f"{name}.bin"))
    return ws


def test_previews_have_four_panels_and_the_confidence_in_grey(scene_ws):
    result = compute_confidence(ConfidenceConfig(scene_ws.root, device="cpu", k=1, previews=True))
    assert result["outputs"]["previews"] == "stereo/previews"
    entry = json.loads(scene_ws.manifest_path.read_text())["stages"]["confidence"]
    assert entry["outputs"] == {"confidence_maps": "stereo/confidence_maps", "previews": "stereo/previews"}
    train = scene_ws.split().train
    spread = []
    for name in train:
        path = scene_ws.stereo_dir / "previews" / f"{name}.png"
        assert path.exists()
        depth = read_array(mvs_depth_path(scene_ws, name))
        c = read_confidence(scene_ws, name)
        H, W = depth.shape
        a, (rgb, _, _, conf) = panels(path, W)
        assert a.shape == (H, 4 * W + 3 * GAP, 3)
        assert (a[:, W:W + GAP] == 255).all()  # the white gaps
        src = np.asarray(Image.open(scene_ws.images_dir / name).convert("RGB"))
        assert np.array_equal(rgb, src)
        has = depth > 0
        assert (conf[..., 0] == conf[..., 1]).all() and (conf[..., 0] == conf[..., 2]).all()  # grey
        assert np.array_equal(conf[..., 0][has], np.round(c[has].astype(np.float64) * 255).astype(np.uint8))
        assert (conf[~has] == 0).all()  # no estimate: black
        spread.append(c[has])
    spread = np.concatenate(spread)
    assert spread.min() < 0.5 < spread.max()  # the check above is not only on c = 1
    assert (scene_ws.stereo_dir / "previews" / f"{train[2]}.png").exists()  # the image with a hole


def test_no_previews_unless_asked(scene_ws):
    result = compute_confidence(ConfidenceConfig(scene_ws.root, device="cpu", k=1))
    assert "previews" not in result["outputs"]
    assert not (scene_ws.stereo_dir / "previews").exists()


def test_smaller_depth_maps_give_previews_at_their_size_without_normals(tmp_path):
    views = ground_rig()
    H, W = 24, 32  # half of the 64x48 images
    ws = make_workspace(tmp_path / "plane", views, {v.name: plane_depth(v, [0, 0, 1], 0.0, (H, W)) for v in views})
    rng = np.random.default_rng(0)
    for v in views:
        write_png(ws.images_dir / v.name, rng.random((v.camera.height, v.camera.width, 3)))
    compute_confidence(ConfidenceConfig(ws.root, device="cpu", previews=True))
    for v in views:
        a, (_, depth, normal, conf) = panels(ws.stereo_dir / "previews" / f"{v.name}.png", W)
        assert a.shape == (H, 4 * W + 3 * GAP, 3)
        assert depth.any() and not normal.any()  # no normal maps: a black panel
        c = read_confidence(ws, v.name)
        assert np.array_equal(conf[..., 0], np.round(c.astype(np.float64) * 255).astype(np.uint8))


def test_missing_images_fail_before_any_map_is_written(scene_ws):
    train = scene_ws.split().train
    (scene_ws.images_dir / train[0]).unlink()
    with pytest.raises(MvgnerfError, match="--previews needs the images"):
        compute_confidence(ConfidenceConfig(scene_ws.root, device="cpu", k=1, previews=True))
    assert not (scene_ws.stereo_dir / "confidence_maps").exists()
