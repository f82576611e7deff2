"""RGBA captures with known poses: `mvgnerf sfm DIR --poses known` composites the alpha
over the chosen background, keeps it as masks/NAME.png, and keeps a nerf-synthetic
capture's own train/test split. References: a numpy alpha blend in float64 of the
PNGs' own bytes, and the split as the json files list it."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mvgnerf.data.camera import look_at
from mvgnerf.data.readers import read_poses
from mvgnerf.data.workspace import Workspace
from mvgnerf.sfm import SfmConfig
from mvgnerf.sfm.pipeline import build_estimated, build_known

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
W, H = 32, 24


def _c2w_gl(eye) -> list:
    """OpenGL camera-to-world of a camera at ``eye`` looking at the origin (world z up)."""
    cfw = np.eye(4)
    cfw[:3] = look_at(np.asarray(eye, dtype=float), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    return (np.linalg.inv(cfw) @ GL_TO_CV).tolist()


def _rgba(seed: int) -> np.ndarray:
    """uint8 ``[H, W, 4]``: random colours, alpha 0 on the left third, 255 on the right
    third, every level in between in the middle."""
    g = np.random.default_rng(seed)
    a = np.empty((H, W), np.uint8)
    a[:, : W // 3] = 0
    a[:, 2 * W // 3 :] = 255
    a[:, W // 3 : 2 * W // 3] = g.integers(0, 256, (H, 2 * W // 3 - W // 3))
    return np.dstack([g.integers(0, 256, (H, W, 3)), a]).astype(np.uint8)


def _capture(root: Path, with_val: bool = True) -> dict[str, list[str]]:
    """A nerf-synthetic style capture: train/r_{0,1,2}, test/r_{0,1} (the same basenames),
    val/r_0; RGBA PNGs. Returns each json's file paths."""
    files: dict[str, list[str]] = {}
    k = 0
    for subset, n in (("train", 3), ("test", 2), ("val", 1 if with_val else 0)):
        if not n:
            continue
        (root / subset).mkdir(parents=True)
        frames = []
        for i in range(n):
            Image.fromarray(_rgba(k)).save(root / subset / f"r_{i}.png")
            angle = 2 * np.pi * k / 6
            frames.append({"file_path": f"./{subset}/r_{i}",
                           "transform_matrix": _c2w_gl([4 * np.cos(angle), 4 * np.sin(angle), 1.0])})
            k += 1
        (root / f"transforms_{subset}.json").write_text(json.dumps({"camera_angle_x": 0.69, "frames": frames}))
        files[subset] = [f["file_path"] for f in frames]
    return files


def _blend(rgba: np.ndarray, background: float) -> np.ndarray:
    """Brute-force straight-alpha blend of uint8 RGBA, in float64, as uint8."""
    a = rgba[..., 3:4].astype(np.float64) / 255.0
    c = rgba[..., :3].astype(np.float64) / 255.0
    return np.round((a * c + (1.0 - a) * background) * 255.0).astype(np.int64)


def _import(src: Path, out: Path, **kw) -> Workspace:
    build_known(SfmConfig(images=src, output=out, poses="known", triangulate=False, **kw))
    return Workspace(out)


def _workspace_name(file_path: str) -> str:
    return file_path.removeprefix("./").replace("/", "_") + ".png"


@pytest.mark.parametrize("option, background", [("auto", 1.0), ("white", 1.0), ("black", 0.0)])
def test_rgba_capture_is_composited_masked_and_keeps_its_split(tmp_path, option, background):
    src = tmp_path / "capture"
    files = _capture(src)
    ws = _import(src, tmp_path / "ws", alpha_background=option)

    split = ws.split()
    assert set(split.train) == {_workspace_name(f) for f in files["train"]}
    assert set(split.test) == {_workspace_name(f) for f in files["test"]}
    assert "transforms_train.json" in split.source and "transforms_val.json left out" in split.source
    names = sorted(v.name for v in ws.views())
    assert names == sorted(split.train + split.test)  # val is not imported

    for name in names:
        subset, stem = name.split("_", 1)
        with Image.open(src / subset / stem) as im:
            rgba = np.asarray(im)
        with Image.open(ws.images_dir / name) as im:
            assert im.mode == "RGB"
            got = np.asarray(im).astype(np.int64)
        # float32 against float64 may round a level apart at exact halves
        assert np.abs(got - _blend(rgba, background)).max() <= 1, name
        assert (got != _blend(rgba, background)).mean() < 0.01
        with Image.open(ws.mask_path(name)) as im:
            mask = np.asarray(im)
        assert set(np.unique(mask)) <= {0, 255}
        assert np.array_equal(mask == 255, rgba[..., 3] > 127), name  # alpha > 0.5

    colour = "white" if background == 1.0 else "black"
    entry = ws.stage("sfm")
    assert entry["alpha"] == {"option": option, "background": colour, "composited": 5, "masks": 5,
                              "foreground": "alpha > 0.5"}
    assert entry["outputs"]["masks"] == "masks"
    assert ws.alpha_background() == colour


def test_random_split_on_request_and_opaque_photos_are_copied(tmp_path):
    """--split random ignores the files' split; an RGB photo keeps its bytes and gets no mask."""
    src = tmp_path / "capture"
    _capture(src, with_val=False)
    rgb = np.random.default_rng(9).integers(0, 256, (H, W, 3)).astype(np.uint8)
    Image.fromarray(rgb).save(src / "train" / "r_1.png")  # no alpha
    ws = _import(src, tmp_path / "ws", split="random", test_fraction=0.4)
    split = ws.split()
    assert split.source is None and len(split.test) == 2 and len(split.train) == 3
    assert (ws.images_dir / "train_r_1.png").read_bytes() == (src / "train" / "r_1.png").read_bytes()
    assert not ws.mask_path("train_r_1.png").exists() and ws.mask_path("train_r_0.png").exists()
    assert ws.stage("sfm")["alpha"]["composited"] == 4


def test_estimated_poses_see_the_composite_photos(tmp_path, monkeypatch):
    """Without poses the photos are composited before COLMAP sees them (black by default)."""
    from mvgnerf.sfm import pipeline

    src = tmp_path / "photos"
    src.mkdir()
    for i in range(3):
        Image.fromarray(_rgba(i)).save(src / f"{i}.png")
    seen = {}

    def stop(config, database, folder, names, single):  # the first COLMAP step
        seen.update({n: np.asarray(Image.open(folder / n)) for n in names})
        raise RuntimeError("stop")

    monkeypatch.setattr(pipeline.steps, "extract_features", stop)
    with pytest.raises(RuntimeError, match="stop"):
        build_estimated(SfmConfig(images=src, output=tmp_path / "ws", poses="estimate"))
    for i in range(3):
        assert seen[f"{i}.png"].shape == (H, W, 3)
        with Image.open(src / f"{i}.png") as im:
            assert np.abs(seen[f"{i}.png"].astype(np.int64) - _blend(np.asarray(im), 0.0)).max() <= 1
    assert not (tmp_path / "ws").exists()  # the failed run left nothing


def _lego() -> Path:
    env = os.environ.get("MVGNERF_DATA")
    path = (Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "data") / "lego"
    if not (path / "transforms_train.json").is_file():
        pytest.skip(f"lego not found at {path} (set MVGNERF_DATA to the shared data folder)")
    return path


def test_lego_reads_with_its_split():
    posed = read_poses(_lego())
    assert posed.format == "transforms.json" and len(posed.views) == 125
    assert len(posed.split.train) == 100 and len(posed.split.test) == 25
    assert "train_r_0.png" in posed.split.train and "test_r_0.png" in posed.split.test


def test_lego_views_import_over_white_with_their_alpha(tmp_path):
    """A few lego views (their json entries, pointing at the shared files): the composite
    and the masks against the PNGs' own alpha."""
    lego = _lego()
    src = tmp_path / "lego"
    src.mkdir()
    for subset, n in (("train", 3), ("test", 2)):
        data = json.loads((lego / f"transforms_{subset}.json").read_text())
        frames = [{**f, "file_path": str(lego / f["file_path"])} for f in data["frames"][:n]]
        (src / f"transforms_{subset}.json").write_text(json.dumps({**data, "frames": frames}))
    ws = _import(src, tmp_path / "ws")
    assert ws.alpha_background() == "white" and len(ws.split().test) == 2
    for name in ws.split().train[:1] + ws.split().test[:1]:
        subset, stem = name.split("_", 1)
        with Image.open(lego / subset / stem) as im:
            rgba = np.asarray(im)
        got = np.asarray(Image.open(ws.images_dir / name)).astype(np.int64)
        assert np.abs(got - _blend(rgba, 1.0)).max() <= 1
        assert got[0, 0].tolist() == [255, 255, 255]  # the transparent corner is white
        mask = np.asarray(Image.open(ws.mask_path(name))) == 255
        assert np.array_equal(mask, rgba[..., 3] > 127) and 0.05 < mask.mean() < 0.6
