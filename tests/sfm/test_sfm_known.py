"""Known poses: `mvgnerf sfm FOLDER` where FOLDER holds poses writes the same workspace
without re-estimating them (optionally triangulating sparse points)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image

from mvgnerf.data.camera import View
from mvgnerf.data.workspace import Workspace
from mvgnerf.sfm import SfmConfig, run_sfm
from mvgnerf.sfm.pipeline import resolve_poses


def _poses(ws: Path) -> dict[str, View]:
    return {v.name: v for v in Workspace(ws).views()}


def _write_par_file(folder: Path, views: list[View]) -> None:
    """A Middlebury ``*_par.txt`` of ``views`` (integer pixel centres: cx, cy - 0.5)."""
    lines = [str(len(views))]
    for v in views:
        K = v.camera.K.copy()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        numbers = np.concatenate([K.ravel(), v.R.ravel(), v.t])
        lines.append(v.name + " " + " ".join(f"{x:.17g}" for x in numbers))
    (folder / "kermit_par.txt").write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def par_folder(kermit_ws, tmp_path_factory) -> Path:
    """Photos with known poses (the kermit workspace's) and no sparse points."""
    folder = tmp_path_factory.mktemp("par")
    views = Workspace(kermit_ws).views()
    for v in views:
        (folder / v.name).symlink_to(kermit_ws / "images" / v.name)
    _write_par_file(folder, views)
    return folder


def test_auto_detects_poses(kermit_ws, kermit_photos, par_folder):
    assert resolve_poses(SfmConfig(images=kermit_photos, output=Path("x"))) == "estimate"
    assert resolve_poses(SfmConfig(images=kermit_ws, output=Path("x"))) == "known"
    assert resolve_poses(SfmConfig(images=par_folder, output=Path("x"))) == "known"
    assert resolve_poses(SfmConfig(images=par_folder, output=Path("x"), poses="estimate")) == "estimate"


def test_colmap_model_is_imported_unchanged(kermit_ws, tmp_path):
    out = tmp_path / "ws"
    assert run_sfm(SfmConfig(images=kermit_ws, output=out)) == 0
    before, after = _poses(kermit_ws), _poses(out)
    assert before.keys() == after.keys()
    for name, v in before.items():
        np.testing.assert_allclose(after[name].cam_from_world, v.cam_from_world, atol=1e-12)
        np.testing.assert_allclose(after[name].camera.K, v.camera.K, atol=1e-9)
        assert (out / "images" / name).read_bytes() == (kermit_ws / "images" / name).read_bytes()
    assert len(Workspace(out).model()[1].xyz) == len(Workspace(kermit_ws).model()[1].xyz)
    entry = Workspace(out).stage("sfm")
    assert entry["poses"] == "known (colmap)" and set(entry["timings"]) == {"import"}
    assert (out / "stereo" / "patch-match.cfg").read_text().count("__auto__, 20") == len(before)
    assert set(Workspace(out).split().train) | set(Workspace(out).split().test) == set(before)


def test_par_file_with_triangulation(kermit_ws, par_folder, tmp_path):
    out = tmp_path / "ws"
    assert run_sfm(SfmConfig(images=par_folder, output=out, keep_database=True)) == 0
    before, after = _poses(kermit_ws), _poses(out)
    assert before.keys() == after.keys()
    for name, v in before.items():
        np.testing.assert_allclose(after[name].cam_from_world, v.cam_from_world, atol=1e-9)
        np.testing.assert_allclose(after[name].camera.K, v.camera.K, atol=1e-6)
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert {c.model.name for c in rec.cameras.values()} == {"PINHOLE"}
    assert rec.num_points3D() > 50
    assert rec.compute_mean_reprojection_error() < 1.5
    for image in rec.images.values():
        with Image.open(out / "images" / image.name) as im:
            assert im.size == (rec.cameras[image.camera_id].width, rec.cameras[image.camera_id].height)
    entry = Workspace(out).stage("sfm")
    assert entry["poses"] == "known (middlebury)" and set(entry["timings"]) == {"import", "triangulation"}
    assert entry["registration"]["triangulated_points"] == rec.num_points3D()
    assert (out / "sfm" / "database.db").is_file()
    assert entry["bounds"]["fraction_of_points_inside"] > 0.9


def test_par_file_without_triangulation(par_folder, tmp_path, capsys):
    out = tmp_path / "ws"
    assert run_sfm(SfmConfig(images=par_folder, output=out, triangulate=False)) == 0
    assert pycolmap.Reconstruction(str(out / "sparse")).num_points3D() == 0
    assert "no sparse points" in capsys.readouterr().err
    entry = Workspace(out).stage("sfm")
    assert entry["bounds"]["method"].startswith("cameras only")
    norm = Workspace(out).normalization()
    assert np.all(norm.box_max > norm.box_min)
    assert sorted(p.name for p in out.iterdir()) == ["images", "manifest.json", "sparse", "stereo"]
