"""End-to-end SfM on the 11 kermit photos (plus one corrupt JPEG) at 320 px."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import tyro
from PIL import Image
from sfm_helpers import KERMIT_SIZE, leftovers

from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.sfm import SfmConfig, run_sfm
from mvgnerf.sfm import colmap_steps as steps


def _stage(ws: Path) -> dict:
    return Workspace(ws).stage("sfm")


def test_registers_most_photos_and_reports_the_rest(kermit_ws):
    reg = _stage(kermit_ws)["registration"]
    assert reg["photos"] == 12 and reg["readable"] == 11
    assert reg["registered"] >= 8  # 9 of 11 at 320 px with seed 0; all 11 at full size
    assert reg["registered"] + len(reg["unregistered"]) == 11
    assert all(isinstance(why, str) and why for why in reg["unregistered"].values())
    assert reg["required"] == 6  # ceil(0.5 * 11)
    assert reg["mean_reprojection_error_px"] < 1.5


def test_corrupt_jpeg_is_skipped_with_a_reason(kermit_ws):
    reg = _stage(kermit_ws)["registration"]
    assert list(reg["skipped_unreadable"]) == ["broken.jpg"]
    assert "truncated" in reg["skipped_unreadable"]["broken.jpg"]
    assert not (kermit_ws / "images" / "broken.jpg").exists()


def test_workspace_opens_in_pycolmap_with_pinhole_cameras(kermit_ws):
    rec = pycolmap.Reconstruction(str(kermit_ws / "sparse"))
    reg = _stage(kermit_ws)["registration"]
    assert rec.num_reg_images() == reg["registered"]
    assert rec.num_points3D() > 100
    assert {cam.model.name for cam in rec.cameras.values()} == {"PINHOLE"}
    for image in rec.images.values():
        cam = rec.cameras[image.camera_id]
        with Image.open(kermit_ws / "images" / image.name) as im:
            assert im.size == (cam.width, cam.height)
        assert max(cam.width, cam.height) <= KERMIT_SIZE
    names = {im.name for im in rec.images.values()}
    assert names == {p.name for p in (kermit_ws / "images").iterdir()}


def test_principal_point_decision_follows_the_reprojection_error(kermit_ws):
    reg = _stage(kermit_ws)["registration"]
    pp = reg["principal_point"]
    errors = pp["mean_reprojection_error_px"]
    gain = 1 - errors["refined"] / errors["fixed"]
    should_refine = gain >= steps.MIN_PRINCIPAL_POINT_GAIN and pp["shift_px"] <= steps.MAX_PRINCIPAL_POINT_SHIFT * 640
    assert pp["decision"] == ("refined" if should_refine else "kept at the centre"), pp
    assert not should_refine and abs(gain) < 0.001  # kermit's lens is centred: measured 0.03 % (sfm-vs-plain)
    (cam,) = reg["cameras"]
    assert cam["model"] == "SIMPLE_RADIAL" and (cam["width"], cam["height"]) == (640, 480)
    f, cx, cy, _ = cam["params"]
    assert [cx, cy] == (pytest.approx(pp["refined"]) if should_refine else [320.0, 240.0])
    assert 300 < f < 1500
    assert reg["mean_reprojection_error_px"] == pytest.approx(errors["refined" if should_refine else "fixed"], rel=1e-6)


def test_stereo_folder_is_colmaps_layout(kermit_ws):
    names = sorted(p.name for p in (kermit_ws / "images").iterdir())
    pm = (kermit_ws / "stereo" / "patch-match.cfg").read_text().split("\n")
    assert sorted(pm[0:-1:2]) == names and all(line == "__auto__, 20" for line in pm[1:-1:2])
    assert sorted((kermit_ws / "stereo" / "fusion.cfg").read_text().split()) == names
    for sub in ("depth_maps", "normal_maps"):
        assert (kermit_ws / "stereo" / sub).is_dir()
    assert not list(kermit_ws.glob("run-colmap-*.sh"))


def test_split_is_seeded_90_10_over_registered_names(kermit_ws):
    ws = Workspace(kermit_ws)
    split = ws.split()
    names = {v.name for v in ws.views()}
    assert set(split.train) | set(split.test) == names
    assert not set(split.train) & set(split.test)
    assert len(split.test) == max(1, round(0.1 * len(names)))
    assert split.seed == 0 and split.test_fraction == 0.1


def test_bounds_hold_the_sparse_points(kermit_ws):
    ws = Workspace(kermit_ws)
    norm = ws.normalization()
    _, points = ws.model()
    inside = np.all((points.xyz >= norm.box_min) & (points.xyz <= norm.box_max), axis=1)
    assert inside.mean() > 0.9
    nerf = norm.nerf_from_world_points(points.xyz[inside])
    assert np.abs(nerf).max() <= 1.0 + 1e-9
    bounds = _stage(kermit_ws)["bounds"]
    assert bounds["capture"] == "object" and bounds["fraction_of_points_inside"] > 0.9


def test_manifest_records_steps_and_no_scratch_is_left(kermit_ws):
    entry = _stage(kermit_ws)
    assert set(entry["timings"]) == {"features", "matching", "mapping", "undistortion"}
    assert entry["config"]["max_image_size"] == KERMIT_SIZE and entry["poses"] == "estimated"
    assert entry["outputs"] == {"images": "images", "sparse": "sparse", "stereo": "stereo"}
    assert sorted(p.name for p in kermit_ws.iterdir()) == ["images", "logs", "manifest.json", "sparse", "stereo"]
    # COLMAP's own log lines went to the workspace's logs/, not to the terminal
    logs = list((kermit_ws / "logs").glob("colmap-sfm.*"))
    assert logs and any("mvgnerf: end of the sfm stage's COLMAP log" in p.read_text(errors="replace") for p in logs)
    assert leftovers(kermit_ws.parent) == []
    json.loads((kermit_ws / "manifest.json").read_text())


def test_existing_workspace_needs_overwrite(kermit_ws, kermit_photos):
    before = (kermit_ws / "manifest.json").read_text()
    with pytest.raises(MvgnerfError, match="already exists"):
        run_sfm(SfmConfig(images=kermit_photos, output=kermit_ws))
    assert (kermit_ws / "manifest.json").read_text() == before


def test_cli_config_parses_and_documents_every_field(capsys):
    config = tyro.cli(SfmConfig, args=["photos", "-o", "ws", "--matcher", "sequential", "--no-single-camera"])
    assert config.images == Path("photos") and config.output == Path("ws")
    assert config.matcher == "sequential" and not config.single_camera
    with pytest.raises(SystemExit):
        tyro.cli(SfmConfig, args=["--help"])
    text = capsys.readouterr().out
    for phrase in ("Folder of photos", "Workspace folder", "vocabulary tree", "principal point", "Fraction of"):
        assert phrase in text


def test_every_config_field_has_a_docstring():
    import ast
    import inspect

    import mvgnerf.sfm.config as module

    tree = ast.parse(inspect.getsource(module))
    (cls,) = [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "SfmConfig"]
    body = cls.body
    fields = [(i, n.target.id) for i, n in enumerate(body) if isinstance(n, ast.AnnAssign)]
    assert len(fields) >= 20
    for i, name in fields:
        doc = body[i + 1] if i + 1 < len(body) else None
        assert isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant), f"{name} has no docstring"
        assert isinstance(doc.value.value, str) and doc.value.value.strip()


def test_global_mapper_registers_kermit_and_keeps_the_database(kermit_photos, tmp_path):
    out = tmp_path / "ws"
    config = SfmConfig(images=kermit_photos, output=out, max_image_size=KERMIT_SIZE, mapper="global",
                       keep_database=True)
    assert run_sfm(config) == 0
    entry = _stage(out)
    assert entry["registration"]["registered"] >= 8
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert rec.num_reg_images() == entry["registration"]["registered"] and rec.num_points3D() > 100
    assert entry["outputs"]["database"] == "sfm/database.db" and (out / "sfm" / "database.db").is_file()
    raw = pycolmap.Reconstruction(str(out / "sfm" / "model"))
    assert raw.num_reg_images() == rec.num_reg_images()
    assert {c.model.name for c in raw.cameras.values()} == {"SIMPLE_RADIAL"}
    assert not (out / ".sfm-scratch").exists()
