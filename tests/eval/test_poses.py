"""Pose evaluation: Umeyama against a known similarity, errors against known perturbations."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tyro
from scipy.spatial.transform import Rotation

from mvgnerf.data.camera import Camera, View, look_at
from mvgnerf.data.colmap import write_model
from mvgnerf.errors import MvgnerfError
from mvgnerf.eval.poses import (
    EvalPosesConfig,
    evaluate_poses,
    rotation_angle_deg,
    run_eval_poses,
    scene_size,
    umeyama,
)

CAM = Camera.pinhole(64, 48, 60.0, 60.0, 32.0, 24.0)


def _ring(n: int = 12, radius: float = 2.0, ext: str = ".png") -> list[View]:
    views = []
    for i, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False)):
        eye = np.array([radius * np.cos(a), radius * np.sin(a), 0.5 + 0.2 * np.sin(3 * a)])
        views.append(View(f"{i:06d}{ext}", CAM, look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0]))))
    return views


def _similar_world(views: list[View], s: float, R: np.ndarray, t: np.ndarray) -> list[View]:
    """The same cameras in a world ``x' = s R x + t`` (camera frames scaled by ``s``)."""
    out = []
    for v in views:
        R_new = v.R @ R.T
        t_new = s * v.t - R_new @ t
        out.append(View(v.name, v.camera, np.concatenate([R_new, t_new[:, None]], axis=1)))
    return out


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    R = Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix()
    s, t = 2.5, np.array([1.0, -4.0, 0.5])
    dst = s * src @ R.T + t
    s_est, R_est, t_est = umeyama(src, dst)
    assert s_est == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(t_est, t, atol=1e-12)
    assert np.linalg.det(R_est) == pytest.approx(1.0)


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(10, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # a mirror image: the best proper rotation is not a mirror
    _, R, _ = umeyama(src, dst)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_umeyama_needs_three_points():
    with pytest.raises(ValueError):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))


def test_scene_size_is_the_diameter_of_the_centres():
    a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = np.column_stack([2.0 * np.cos(a), 2.0 * np.sin(a), np.zeros(8)])  # [8, 3], opposite pairs
    assert scene_size(ring) == pytest.approx(4.0)
    assert scene_size(ring[:1]) == 0.0


def test_identical_up_to_similarity_has_zero_error():
    ref = _ring()
    est = _similar_world(ref, 0.3, Rotation.from_rotvec([1.0, 0.2, -0.4]).as_matrix(), np.array([5.0, 1.0, -2.0]))
    r = evaluate_poses(est, ref)
    assert r["num_registered"] == r["num_reference"] == 12 and r["matched_by"] == "name"
    assert r["rotation_error_deg"]["max"] < 1e-6
    assert r["center_error"]["max"] < 1e-9
    assert r["alignment"]["scale"] == pytest.approx(1 / 0.3)


def test_known_perturbations_are_measured():
    ref = _ring()
    est = list(ref)
    bad = est[3]
    R_err = Rotation.from_rotvec(np.radians(2.0) * np.array([0.0, 1.0, 0.0])).as_matrix()
    center = bad.center  # rotate the camera about its centre: the centre stays put
    R_new = R_err @ bad.R
    est[3] = View(bad.name, bad.camera, np.concatenate([R_new, (-R_new @ center)[:, None]], axis=1))
    est = est[:-1]  # one camera not registered
    r = evaluate_poses(est, ref)
    assert r["num_registered"] == 11 and r["unregistered"] == [ref[-1].name]
    assert r["rotation_error_deg"]["max"] == pytest.approx(2.0, abs=1e-6)
    assert r["rotation_error_deg"]["median"] < 1e-6
    assert r["center_error"]["max"] < 1e-9
    worst = max(r["per_image"], key=lambda p: p["rotation_error_deg"])
    assert worst["name"] == bad.name


def test_centre_error_is_a_fraction_of_the_scene_size():
    ref = _ring(n=12, radius=2.0)
    est = list(ref)
    shifted = est[0].center + np.array([0.0, 0.0, 0.4])  # 10 % of the 4-unit diameter
    est[0] = View(est[0].name, CAM, np.concatenate([est[0].R, (-est[0].R @ shifted)[:, None]], axis=1))
    r = evaluate_poses(est, ref)
    assert 0.05 < r["center_error"]["max"] < 0.11  # least squares spreads a little of it over the others
    assert r["center_error_world"]["max"] == pytest.approx(r["center_error"]["max"] * r["scene_size"])


def test_matching_by_stem_then_by_sorted_order():
    ref = _ring(ext=".png")
    assert evaluate_poses(_ring(ext=".jpg"), ref)["matched_by"] == "stem"
    renamed = [View(f"frame_{i:02d}.jpg", v.camera, v.cam_from_world) for i, v in enumerate(ref)]
    r = evaluate_poses(renamed, ref)
    assert r["matched_by"] == "sorted order" and r["rotation_error_deg"]["max"] < 1e-6


def test_too_few_matches_is_a_clear_error():
    ref = _ring()
    other = [View(f"x{i}.png", v.camera, v.cam_from_world) for i, v in enumerate(ref[:2])]
    with pytest.raises(MvgnerfError, match="at least 3"):
        evaluate_poses(other, ref)


def test_run_eval_poses_writes_json_and_prints_a_table(tmp_path, capsys):
    ref = _ring()
    write_model(tmp_path / "ref" / "sparse", ref)
    est = _similar_world(ref, 2.0, np.eye(3), np.array([1.0, 0.0, 0.0]))
    write_model(tmp_path / "ws" / "sparse", est[:-2])
    config = tyro.cli(EvalPosesConfig, args=[str(tmp_path / "ws"), "--reference", str(tmp_path / "ref" / "sparse")])
    assert run_eval_poses(config) == 0
    report = json.loads((tmp_path / "ws" / "eval" / "poses.json").read_text())
    assert report["num_registered"] == 10 and report["num_reference"] == 12
    assert report["rotation_error_deg"]["median"] < 1e-6
    out = capsys.readouterr().out
    assert "rotation error median" in out and "10 / 12" in out
    assert [p.name for p in (tmp_path / "ws" / "eval").iterdir()] == ["poses.json"]


def test_rotation_angle():
    assert rotation_angle_deg(Rotation.from_rotvec([0.0, 0.0, np.radians(30)]).as_matrix()) == pytest.approx(30.0)
    assert rotation_angle_deg(np.eye(3)) == 0.0
