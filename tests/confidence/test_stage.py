"""`mvgnerf confidence` on workspaces whose depth maps we control: exact ground truth,
corrupted views, holes, missing maps, patch-match.cfg, the binary mode, and errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import tyro
from confidence_helpers import ground_rig, make_workspace, mvs_depth_path, plane_depth
from scipy.ndimage import maximum_filter, minimum_filter

from mvgnerf.confidence import (
    ConfidenceConfig,
    compute_confidence,
    confidence_from_error,
    confidence_path,
    pixel_errors,
    read_confidence,
    read_fused_points,
    run_confidence,
)
from mvgnerf.data.arrays import read_array, write_array
from mvgnerf.data.stereo import read_patch_match_cfg
from mvgnerf.data.camera import backproject_depth, compose_rigid, invert_rigid
from mvgnerf.data.images import read_image
from mvgnerf.data.ply import write_point_ply
from mvgnerf.errors import MvgnerfError


def run(ws, **kw):
    return compute_confidence(ConfidenceConfig(ws.root, device="cpu", **kw))


def views_by_name(ws):
    return {v.name: v for v in ws.views()}


def errors_by_hand(ws, ref, sources, k=4, min_valid=1):
    """e of one image with the pure functions, the sources given explicitly."""
    views = views_by_name(ws)

    def load(n):
        return torch.from_numpy(read_array(mvs_depth_path(ws, n)))

    K = {n: torch.tensor(views[n].camera.K, dtype=torch.float32) for n in [ref, *sources]}
    rel = {
        s: torch.tensor(compose_rigid(views[s].cam_from_world, invert_rigid(views[ref].cam_from_world)), dtype=torch.float32)
        for s in sources
    }
    return pixel_errors(load(ref), K[ref], [(load(s), K[s], rel[s]) for s in sources], k, min_valid)[0]


def world_points(view, depth):
    K, P = torch.tensor(view.camera.K), torch.tensor(view.cam_from_world)
    return backproject_depth(torch.tensor(depth, dtype=torch.float64), K, P).numpy()  # [H, W, 3]


# ---------------------------------------------------------------------- exact depth


def _near_discontinuity(D, rel=0.03):
    """3x3 neighbourhoods with a hole or a depth jump above `rel`."""
    big = np.where(D > 0, D, np.inf)
    return (maximum_filter(np.where(D > 0, D, 0), 3, mode="nearest") > (1 + rel) * D) | (
        minimum_filter(big, 3, mode="nearest") < (1 - rel) * D
    ) | (minimum_filter(D, 3, mode="nearest") <= 0)


def test_exact_depth_gives_confidence_one_where_a_source_sees_the_point(gt_ws):
    """With exact depth, e = 0 wherever a source sees the surface point; the reference for
    "sees" is ray casting against the scene mesh, independent of the depth maps. k = 1: on
    this 8-view ring most points are seen by fewer than 4 other views."""
    from mvgnerf.scenes.objects import object_preset
    from mvgnerf.scenes.render import SceneMesh
    from mvgnerf.scenes.synthetic import visible_in_views

    result = run(gt_ws, k=1)
    assert result["stats"]["images"] == 7 and result["skipped_images"] == []
    scene = SceneMesh(object_preset())
    views = views_by_name(gt_ws)
    train = gt_ws.split().train
    clean_hi, low_clean, n_low = [], 0, 0
    for ref in train:
        D = read_array(mvs_depth_path(gt_ws, ref))
        c = read_confidence(gt_ws, ref)
        assert c.shape == D.shape and c.dtype == np.float32
        assert np.all((c >= 0) & (c <= 1)) and np.all(c[D <= 0] == 0)
        X = world_points(views[ref], D)[D > 0]
        sources = [views[s] for s in train if s != ref]
        seen = visible_in_views(scene, X, sources)
        clean = np.zeros(len(X), dtype=bool)  # seen by a source, away from its edges and depth jumps
        for k, s in enumerate(sources):
            Ds = read_array(mvs_depth_path(gt_ws, s.name))
            uv, _ = s.project(X)
            inside = (uv[:, 0] >= 1) & (uv[:, 0] < Ds.shape[1] - 1) & (uv[:, 1] >= 1) & (uv[:, 1] < Ds.shape[0] - 1)
            i = np.clip(uv[:, 1].astype(int), 0, Ds.shape[0] - 1)
            j = np.clip(uv[:, 0].astype(int), 0, Ds.shape[1] - 1)
            clean |= seen[:, k] & inside & ~_near_discontinuity(Ds)[i, j]
        cv = c[D > 0]
        clean_hi.append(cv[clean] > 0.99)
        low_clean += int((clean & (cv < 0.5)).sum())
        n_low += int((cv < 0.5).sum())
    clean_hi = np.concatenate(clean_hi)
    assert len(clean_hi) > 15000
    assert clean_hi.mean() > 0.995
    # low confidence is (almost) only where no source cleanly sees the point: occlusions
    assert n_low > 50 and low_clean <= 0.02 * n_low


def test_exact_planar_views_give_confidence_one_with_k4(plane_ws):
    result = run(plane_ws)
    assert result["e_bar"] < 1e-6 and result["e_bar_used"] == 1e-4  # rounding only: the floor applies
    for v in plane_ws.views():
        c = read_confidence(plane_ws, v.name)
        assert (c > 0.999).mean() > 0.9
    # the paper's formula verbatim normalises rounding noise to O(1): c spreads over (0, 1]
    result = run(plane_ws, e_bar_floor=0.0, overwrite=True)
    c = read_confidence(plane_ws, "cam_0.jpg")
    assert result["e_bar_used"] == result["e_bar"] and (c[c > 0] < 0.9).mean() > 0.1


# ---------------------------------------------------------------------- normalisation


def test_e_bar_is_the_mean_over_every_valid_pixel_of_every_image(gt_ws):
    rng = np.random.default_rng(0)
    train = gt_ws.split().train
    for name in train:  # noise and holes, so that e is not trivially 0
        D = read_array(mvs_depth_path(gt_ws, name))
        D = np.where(D > 0, D * (1 + 0.003 * rng.standard_normal(D.shape)), 0)
        D[rng.random(D.shape) < 0.05] = 0
        write_array(mvs_depth_path(gt_ws, name), D)
    result = run(gt_ws)
    e = {ref: errors_by_hand(gt_ws, ref, [s for s in train if s != ref]) for ref in train}
    all_e = torch.cat([x[torch.isfinite(x)] for x in e.values()]).double()
    assert result["e_bar"] == pytest.approx(float(all_e.mean()), rel=1e-6)
    assert result["e_bar"] > 1e-2  # real errors: the floor does not apply
    assert result["stats"]["pixels_valid"] == all_e.numel()
    for ref in train:
        c = read_confidence(gt_ws, ref)
        assert np.allclose(c, confidence_from_error(e[ref], result["e_bar"]).numpy(), atol=1e-6)
        D = read_array(mvs_depth_path(gt_ws, ref))
        assert np.all(c[D == 0] == 0)  # the holes
    manifest = gt_ws.read_manifest()["stages"]["confidence"]
    assert manifest["e_bar"] == result["e_bar"] and manifest["outputs"] == {"confidence_maps": "stereo/confidence_maps"}
    assert manifest["config"]["k"] == 4 and manifest["stats"]["pixels_with_depth"] == sum(
        int((read_array(mvs_depth_path(gt_ws, n)) > 0).sum()) for n in train
    )


def test_a_view_with_offset_depth_gets_low_confidence(gt_ws):
    bad = gt_ws.split().train[2]
    D = read_array(mvs_depth_path(gt_ws, bad))
    write_array(mvs_depth_path(gt_ws, bad), D * 1.10)
    result = run(gt_ws, k=1)
    means = {n: p["mean_confidence"] for n, p in result["per_image"].items()}
    # ē is dominated by occlusion outliers (tens of px²), so only errors of several
    # pixels -- here ~7 px on a 45° baseline -- fall far below 1
    assert means[bad] < 0.3
    assert min(m for n, m in means.items() if n != bad) > 0.8


# ---------------------------------------------------------------------- sources, few views, missing depth


def _noisy_plane(tmp_path, sigma=0.002, seed=0):
    views = ground_rig(num=6)
    rng = np.random.default_rng(seed)
    depth = {}
    for v in views:
        d = plane_depth(v, [0, 0, 1], 0.0)
        depth[v.name] = d * (1 + sigma * rng.standard_normal(d.shape)).astype(np.float32)
    return make_workspace(tmp_path / "noisy", views, depth), [v.name for v in views]


def test_patch_match_cfg_chooses_the_sources(tmp_path):
    ws, names = _noisy_plane(tmp_path)
    write_array(mvs_depth_path(ws, names[5]), read_array(mvs_depth_path(ws, names[5])) * 1.05)  # a bad view
    (ws.stereo_dir / "patch-match.cfg").write_text(
        f"{names[0]}\n{names[1]}, {names[5]}, missing.jpg\n{names[1]}\n__auto__, 20\n{names[2]}\n{names[3]} {names[4]}\n"
    )
    assert read_patch_match_cfg(ws.stereo_dir / "patch-match.cfg") == {
        names[0]: [names[1], names[5], "missing.jpg"], names[1]: None, names[2]: [names[3], names[4]]
    }
    result = run(ws, k=4, min_valid=1)
    per = result["per_image"]
    assert per[names[0]]["sources"] == 2 and per[names[2]]["sources"] == 2  # missing.jpg has no depth map
    assert per[names[1]]["sources"] == 5 and per[names[3]]["sources"] == 5  # __auto__ / not listed: all others
    # fewer than k valid views, min_valid = 1: the mean of those available
    e0 = errors_by_hand(ws, names[0], [names[1], names[5]], k=2)
    c0 = read_confidence(ws, names[0])
    assert np.allclose(c0, confidence_from_error(e0, result["e_bar"]).numpy(), atol=1e-6)
    # names[0] must average in the bad view; names[3] has 5 sources and drops the worst
    assert per[names[0]]["mean_confidence"] < per[names[3]]["mean_confidence"] - 0.2


def test_min_valid_k_gives_zero_confidence_with_fewer_views(tmp_path):
    ws, names = _noisy_plane(tmp_path)
    (ws.stereo_dir / "patch-match.cfg").write_text(f"{names[0]}\n{names[1]}, {names[2]}\n")
    result = run(ws, k=4, min_valid=4)
    assert np.all(read_confidence(ws, names[0]) == 0)
    p0 = result["per_image"][names[0]]
    assert p0["pixels_valid"] == 0 and p0["pixels_too_few_views"] == p0["pixels_with_depth"] > 0
    c3 = read_confidence(ws, names[3])
    assert (c3 > 0).mean() > 0.5  # five sources: enough
    with pytest.raises(MvgnerfError, match="min-valid"):
        run(ws, k=4, min_valid=5, overwrite=True)


def test_holes_and_missing_depth_maps(gt_ws):
    train = gt_ws.split().train
    D = read_array(mvs_depth_path(gt_ws, train[0]))
    D[10:30, 20:60] = 0
    write_array(mvs_depth_path(gt_ws, train[0]), D)
    mvs_depth_path(gt_ws, train[1]).unlink()
    result = run(gt_ws, k=1)
    assert result["skipped_images"] == [train[1]] and train[1] not in result["per_image"]
    assert not confidence_path(gt_ws, train[1]).exists()
    assert all(s == 5 for s in (p["sources"] for p in result["per_image"].values()))
    assert np.all(read_confidence(gt_ws, train[0])[10:30, 20:60] == 0)
    with pytest.raises(MvgnerfError, match="no confidence map") as err:
        read_confidence(gt_ws, train[1])
    assert "mvgnerf confidence" in err.value.hint


def test_test_images_are_never_used(gt_ws):
    test = gt_ws.split().test[0]
    write_array(mvs_depth_path(gt_ws, test), read_array(gt_ws.gt_dir / "depth_maps" / f"{test}.bin"))
    result = run(gt_ws, k=1)
    assert test not in result["per_image"] and not confidence_path(gt_ws, test).exists()
    assert all(p["sources"] == 6 for p in result["per_image"].values())


def test_smaller_depth_maps_use_the_scaled_camera(tmp_path):
    views = ground_rig()
    depth = {v.name: plane_depth(v, [0, 0, 1], 0.0, shape=(24, 32)) for v in views}
    ws = make_workspace(tmp_path / "half", views, depth)
    result = run(ws)
    c = read_confidence(ws, views[0].name)
    assert c.shape == (24, 32) and result["e_bar"] < 1e-6 and (c > 0.999).mean() > 0.85


# ---------------------------------------------------------------------- binary mode


def _fused_from_gt(ws, keep=1 / 3, seed=0, drop_object=None):
    """A fused cloud: a random third of every training pixel's exact 3-D point."""
    rng = np.random.default_rng(seed)
    views = views_by_name(ws)
    pts = []
    for name in ws.split().train:
        D = read_array(ws.gt_dir / "depth_maps" / f"{name}.bin")
        m = (D > 0) & (rng.random(D.shape) < keep)
        if drop_object is not None:
            ids = np.round(read_image(ws.gt_dir / "object_ids" / f"{name[:-4]}.png")[..., 0] * 255)
            m &= ids != drop_object
        pts.append(world_points(views[name], D)[m])
    P = np.concatenate(pts)
    return P, {
        "x": P[:, 0].astype(np.float32), "y": P[:, 1].astype(np.float32), "z": P[:, 2].astype(np.float32),
        "nx": np.zeros(len(P), np.float32), "ny": np.zeros(len(P), np.float32), "nz": np.ones(len(P), np.float32),
        "red": np.full(len(P), 200, np.uint8), "green": np.full(len(P), 100, np.uint8), "blue": np.zeros(len(P), np.uint8),
    }  # COLMAP's fused.ply layout


def test_binary_mode_marks_pixels_that_agree_with_the_fused_cloud(gt_ws):
    train = gt_ws.split().train
    _, props = _fused_from_gt(gt_ws)
    write_point_ply(gt_ws.stereo_dir / "fused.ply", props)
    bad = train[3]
    write_array(mvs_depth_path(gt_ws, bad), read_array(mvs_depth_path(gt_ws, bad)) * 1.05)
    result = run(gt_ws, mode="binary")
    assert result["e_bar"] is None and result["stats"]["fused_points"] == len(props["x"])
    # each mode has its folder and its manifest record: the binary maps never stand in for the reprojection ones
    assert result["outputs"]["confidence_maps"] == "stereo/confidence_maps_binary"
    assert gt_ws.stage("confidence-binary") is not None and gt_ws.stage("confidence") is None
    with pytest.raises(MvgnerfError, match="no confidence map"):
        read_confidence(gt_ws, train[0])
    for name in train:
        c = read_confidence(gt_ws, name, "binary")
        D = read_array(mvs_depth_path(gt_ws, name))
        assert set(np.unique(c)) <= {0.0, 1.0} and np.all(c[D <= 0] == 0)
        marked = c[D > 0].mean()
        # the bad view keeps a few pixels on steep slopes, where a neighbour within the
        # 1-pixel radius is 5 % deeper than the pixel the point falls in
        assert marked < 0.15 if name == bad else marked > 0.9, (name, marked)


def test_binary_mode_leaves_unfused_objects_out(gt_ws):
    objects = gt_ws.read_manifest()["scene"]["objects"]
    box = int(next(k for k, o in objects.items() if o["name"] == "plain_box"))
    _, props = _fused_from_gt(gt_ws, drop_object=box)
    write_point_ply(gt_ws.stereo_dir / "fused.ply", props)
    run(gt_ws, mode="binary", binary_radius=0, binary_depth_tol=0.005)
    on_box, off_box = [], []
    for name in gt_ws.split().train:
        c = read_confidence(gt_ws, name, "binary")
        ids = np.round(read_image(gt_ws.gt_dir / "object_ids" / f"{name[:-4]}.png")[..., 0] * 255)
        D = read_array(mvs_depth_path(gt_ws, name))
        on_box.append(c[(ids == box) & (D > 0)])
        off_box.append(c[(ids != box) & (ids > 0) & (D > 0)])
    on_box, off_box = np.concatenate(on_box), np.concatenate(off_box)
    assert len(on_box) > 300 and on_box.mean() < 0.05
    assert off_box.mean() > 0.6  # radius 0: only the pixel each point falls in


def test_fused_ply_ascii_is_read_too(tmp_path):
    P = np.array([[0.5, -1.0, 2.0], [1.25, 0.0, 3.5]])
    path = tmp_path / "fused.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
        "0.5 -1 2 7\n1.25 0 3.5 9\n"
    )
    assert np.allclose(read_fused_points(path), P)


def test_binary_mode_without_fused_cloud_says_run_fusion(gt_ws):
    with pytest.raises(MvgnerfError, match="fused.ply") as err:
        run(gt_ws, mode="binary")
    assert "mvgnerf mvs" in err.value.hint and "fusion" in err.value.hint
    assert not (gt_ws.stereo_dir / "confidence_maps").exists()


# ---------------------------------------------------------------------- user errors, CLI


def test_clear_errors_without_mvs_depth_maps(small_scene, tmp_path):
    ws, _ = small_scene
    with pytest.raises(MvgnerfError, match="no MVS depth maps") as err:
        compute_confidence(ConfidenceConfig(ws.root))
    assert "mvgnerf mvs" in err.value.hint
    with pytest.raises(MvgnerfError, match="not an mvgnerf workspace"):
        compute_confidence(ConfidenceConfig(tmp_path / "nothing"))


def test_depth_kind_auto_detection_and_errors(gt_ws):
    for name in gt_ws.split().train:
        p = mvs_depth_path(gt_ws, name)
        p.rename(mvs_depth_path(gt_ws, name, "photometric"))
    with pytest.raises(MvgnerfError, match="no geometric depth maps") as err:
        run(gt_ws, depth_kind="geometric")
    assert "photometric" in err.value.hint
    assert run(gt_ws, k=1)["depth_kind"] == "photometric"
    assert gt_ws.read_manifest()["stages"]["confidence"]["depth_kind"] == "photometric"


def test_existing_maps_need_overwrite_and_stay_intact_on_failure(gt_ws):
    run(gt_ws, k=1)
    before = read_confidence(gt_ws, gt_ws.split().train[0])
    with pytest.raises(MvgnerfError, match="already exists") as err:
        run(gt_ws, k=1)
    assert "--overwrite" in err.value.hint
    with pytest.raises(MvgnerfError, match="fused.ply"):  # fails after the checks: old maps kept
        run(gt_ws, mode="binary", overwrite=True)
    assert np.array_equal(read_confidence(gt_ws, gt_ws.split().train[0]), before)
    run(gt_ws, k=2, overwrite=True)
    assert gt_ws.read_manifest()["stages"]["confidence"]["config"]["k"] == 2


def test_malformed_patch_match_cfg(gt_ws):
    (gt_ws.stereo_dir / "patch-match.cfg").write_text("view_000.png\n")
    with pytest.raises(MvgnerfError, match="pairs of lines"):
        run(gt_ws)


def test_cli_config_help_and_parsing(capsys, gt_ws):
    with pytest.raises(SystemExit) as exit_:
        tyro.cli(ConfidenceConfig, args=["--help"], prog="mvgnerf confidence")
    assert exit_.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for flag in ("--mode", "--k", "--min-valid", "--depth-kind", "--sampling", "--e-bar-floor",
                 "--binary-depth-tol", "--binary-radius", "--overwrite", "--device"):
        assert flag in text
    for phrase in ("forward-backward reprojection error", "mean of those available", "stereo/fused.ply",
                   "inverse depth", "stereo/confidence_maps/NAME.bin"):
        assert phrase in text, phrase
    config = tyro.cli(ConfidenceConfig, args=[str(gt_ws.root), "--k", "1", "--min-valid", "1", "--device", "cpu"])
    assert run_confidence(config) == 0
    out = capsys.readouterr().out
    assert "wrote 7 confidence maps" in out and "ē" in out
    entry = json.loads(gt_ws.manifest_path.read_text())["stages"]["confidence"]
    assert entry["config"]["workspace"] == str(gt_ws.root) and math.isfinite(entry["e_bar"])
