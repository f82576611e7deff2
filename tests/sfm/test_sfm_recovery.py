"""The retry ladder and the principal-point decision, on a synthetic scene with exact cameras.

The first model is made to leave views out by mapping a subset of the photos (COLMAP's
``image_names``); the ladder must register the rest with accurate poses. Two partial
models sharing views must merge into one. The exact pinhole camera must keep its
principal point at the centre, since freeing it cannot lower the error enough.
"""

from __future__ import annotations

from pathlib import Path

import pycolmap
import pytest

from mvgnerf.data.colmap import read_model, views_from_reconstruction
from mvgnerf.data.workspace import Workspace
from mvgnerf.eval.poses import evaluate_poses
from mvgnerf.sfm import SfmConfig, run_sfm
from mvgnerf.sfm import colmap_steps as steps
from mvgnerf.sfm import recovery

NUM_VIEWS = 16


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from mvgnerf.scenes.synthetic import SceneConfig, generate_scene

    out = tmp_path_factory.mktemp("recovery") / "scene"
    ws = generate_scene(SceneConfig(output=out, num_views=NUM_VIEWS, num_gt_points=20_000, num_sparse_points=500))
    return ws


@pytest.fixture(scope="module")
def matched(scene, tmp_path_factory):
    """A database of the scene's photos: features and exhaustive matches, stage settings."""
    folder = tmp_path_factory.mktemp("recovery_db")
    config = SfmConfig(images=scene.images_dir, output=folder / "unused", seed=0)
    database = folder / "database.db"
    names = sorted(p.name for p in scene.images_dir.iterdir())
    steps.seed_colmap(0)
    steps.extract_features(config, database, scene.images_dir, names, single_camera=True)
    steps.match_features(config, database, "exhaustive")
    return config, database, names


def _map_subset(config, database, image_dir: Path, names: list[str], out: Path):
    options = steps.incremental_options(config)
    options.image_names = names
    out.mkdir(parents=True)
    return steps.largest_model(dict(pycolmap.incremental_mapping(database, image_dir, out, options)))[1]


def _rotation_errors(rec, scene) -> dict:
    reference = read_model(scene.gt_dir / "sparse")[0]
    return evaluate_poses(views_from_reconstruction(rec), reference)


def test_relaxed_retry_registers_the_views_the_first_model_left_out(scene, matched, tmp_path):
    config, database, names = matched
    partial = _map_subset(config, database, scene.images_dir, names[:8], tmp_path / "first")
    assert partial is not None and partial.num_reg_images() <= 8  # the first model leaves views out
    found = recovery.recover(config, database, scene.images_dir, names, True, "exhaustive", {0: partial},
                             tmp_path / "retries", log=lambda _: None)
    steps_taken = [r.step for r in found.retries]
    assert steps_taken[0] == "relaxed" and found.retries[0].kept
    assert found.retries[0].registered_before == partial.num_reg_images()
    assert steps_taken[-1] == "retriangulate"  # the grown model is re-triangulated and adjusted
    assert found.model.num_reg_images() == NUM_VIEWS
    assert found.model.num_points3D() > 500
    errors = _rotation_errors(found.model, scene)
    assert errors["num_registered"] == NUM_VIEWS
    assert errors["rotation_error_deg"]["median"] < 0.3 and errors["center_error"]["median"] < 0.01
    ids = steps.database_image_ids(found.database)  # the model's ids are those of the database it reports
    assert all(ids[im.name] == im.image_id for im in found.model.images.values() if im.has_pose)


def test_ladder_takes_no_step_when_every_matched_photo_is_registered(scene, matched, tmp_path):
    config, database, names = matched
    full = _map_subset(config, database, scene.images_dir, names, tmp_path / "first")
    assert full.num_reg_images() == NUM_VIEWS
    found = recovery.recover(config, database, scene.images_dir, names, True, "exhaustive", {0: full},
                             tmp_path / "retries", log=lambda _: None)
    assert found.retries == [] and found.model is full and found.others == []


def test_partial_models_sharing_views_merge_into_one_accurate_model(scene, matched, tmp_path):
    config, database, names = matched
    a = _map_subset(config, database, scene.images_dir, names[:10], tmp_path / "a")
    b = _map_subset(config, database, scene.images_dir, names[6:], tmp_path / "b")
    assert a.num_reg_images() == 10 and b.num_reg_images() == NUM_VIEWS - 6
    poses, cameras, added = recovery.merge_models(a, [b])
    assert added == NUM_VIEWS - 10 and set(poses) == set(names)
    merged = recovery.retriangulate(config, database, scene.images_dir, poses, cameras, tmp_path / "merged")
    assert merged.num_reg_images() == NUM_VIEWS and merged.num_points3D() > 500
    errors = _rotation_errors(merged, scene)
    assert errors["rotation_error_deg"]["max"] < 0.5 and errors["center_error"]["max"] < 0.02


def test_matched_photos_need_the_mappers_minimum_inliers():
    stats = {"a": {"best_inliers": 15}, "b": {"best_inliers": 14}, "c": {"best_inliers": 0}}
    assert recovery.matched_photos(stats, 15) == {"a"}


def test_principal_point_decision_keeps_only_a_clear_gain():
    limit = 64.0
    assert steps.principal_point_decision(1.0, 0.99, 10.0, limit)[0]  # 1 % lower: kept
    kept, why = steps.principal_point_decision(1.0, 1.02, 3.0, limit)  # raised the error
    assert not kept and "lowered the mean reprojection error by only -2.00 %" in why
    assert not steps.principal_point_decision(1.0, 0.9995, 3.0, limit)[0]  # 0.05 %: fitting noise
    assert not steps.principal_point_decision(1.0, 0.5, 80.0, limit)[0]  # drifted too far
    assert not steps.principal_point_decision(1.0, 0.5, 3.0, limit, failed="failure")[0]


def test_exact_pinhole_camera_keeps_its_principal_point_at_the_centre(scene, tmp_path):
    out = tmp_path / "ws"
    assert run_sfm(SfmConfig(images=scene.images_dir, output=out, poses="estimate", seed=0)) == 0
    reg = Workspace(out).stage("sfm")["registration"]
    pp = reg["principal_point"]
    assert pp["decision"] == "kept at the centre", pp
    errors = pp["mean_reprojection_error_px"]
    assert errors["refined"] > (1 - steps.MIN_PRINCIPAL_POINT_GAIN) * errors["fixed"]
    (cam,) = reg["cameras"]
    assert cam["params"][1:3] == [160.0, 120.0]  # exactly the centre of the 320x240 photos
    assert reg["retries"] == []


def test_no_model_at_all_is_explained_by_the_best_pair():
    stats = {"a": {"keypoints": 500, "verified_pairs": 1, "best_inliers": 40, "best_partner": "b"},
             "b": {"keypoints": 480, "verified_pairs": 1, "best_inliers": 40, "best_partner": "a"}}
    why = steps.unregistered_reason("a", stats, {}, 15, init_inliers=100)
    assert why.startswith("no model could be started") and "40 matches" in why and "100" in why
    assert "could not be estimated" in steps.unregistered_reason("a", stats, {}, 15)  # a model exists
