"""``mvgnerf mvs`` on a small synthetic workspace: layout, manifest, resume, accuracy, errors."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from mvgnerf.data.arrays import read_array, write_array
from mvgnerf.data.colmap import SparsePoints, write_model
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.mvs import MvsConfig, register_existing, run_mvs
from mvgnerf.data.device import resolve_device
from mvgnerf.mvs.metrics import depth_metrics, load_ground_truth, summarize
from mvgnerf.data.stereo import read_patch_match_cfg



def _copy(ws: Workspace, dst) -> Workspace:
    shutil.copytree(ws.root, dst, ignore=shutil.ignore_patterns("stereo"))
    return Workspace(dst)


def test_writes_colmap_layout_for_training_images_only(mvs_done):
    ws = mvs_done
    split = ws.split()
    views = {v.name: v for v in ws.views()}
    for name in split.train:
        cam = views[name].camera
        for kind in ("photometric", "geometric"):
            assert read_array(ws.depth_map_path(name, kind)).shape == (cam.height, cam.width)
            assert read_array(ws.normal_map_path(name, kind)).shape == (cam.height, cam.width, 3)
        assert (ws.stereo_dir / "previews" / f"{name}.png").exists()
    for name in split.test:
        assert not ws.depth_map_path(name, "photometric").exists()
    cfg = read_patch_match_cfg(ws.stereo_dir / "patch-match.cfg")
    assert sorted(cfg) == sorted(split.train)
    assert not set(split.test) & {s for srcs in cfg.values() for s in srcs}
    assert all(1 <= len(srcs) <= 4 and ref not in srcs for ref, srcs in cfg.items())
    assert (ws.stereo_dir / "fusion.cfg").read_text().split() == sorted(split.train)


def test_records_the_stage(mvs_done):
    entry = mvs_done.stage("mvs")
    assert entry["config"]["max_src"] == 4 and entry["kind"] == "geometric" and entry["backend"] == "builtin"
    assert set(entry["timings"]) >= {"photometric", "geometric"}
    per = entry["per_image"]
    assert sorted(per) == sorted(mvs_done.split().train)
    one = next(iter(per.values()))
    assert one["depth_range"][0] < one["depth_range"][1] and one["sources"]
    assert 0 < one["geometric"]["valid_fraction"] <= 1 and one["photometric"]["seconds"] > 0


def test_maps_are_accurate_against_ground_truth(mvs_done):
    ws = mvs_done
    per = []
    for name in ws.split().train:
        depth = read_array(ws.depth_map_path(name, "geometric"))
        normal = read_array(ws.normal_map_path(name, "geometric"))
        per.append(depth_metrics(depth, normal, *load_ground_truth(ws, name)))
        valid = depth > 0
        assert np.allclose(np.linalg.norm(normal[valid], axis=-1), 1.0, atol=1e-4)
        assert (normal[~valid] == 0).all()
    s = summarize(per)
    # loose: 12 views of 128x96 (30 degrees apart); the benchmark checks the real targets
    assert s["within_1pct"] > 0.8, s
    assert s["median_normal_deg"] < 10.0, s
    assert s["completeness_textured"] > 0.4, s


def test_normals_face_the_camera(mvs_done):
    ws = mvs_done
    view = next(v for v in ws.views() if v.name in ws.split().train)
    normal = read_array(ws.normal_map_path(view.name, "geometric"))
    H, W = normal.shape[:2]
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(view.camera.K).T
    valid = np.linalg.norm(normal, axis=-1) > 0
    assert ((normal * rays).sum(-1)[valid] < 0).all()


def test_resume_skips_finished_images_and_overwrite_recomputes(mvs_done, tmp_path, quick):
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(mvs_done.root, ws.root)
    train = sorted(ws.split().train)
    redo = train[0]
    ws.depth_map_path(redo, "photometric").unlink()  # as if interrupted before this image finished
    old_geometric = ws.depth_map_path(redo, "geometric").stat().st_mtime_ns
    before = {n: ws.depth_map_path(n, "geometric").stat().st_mtime_ns for n in train[1:]}
    run_mvs(MvsConfig(workspace=ws.root, **quick))
    assert ws.depth_map_path(redo, "photometric").exists()
    assert ws.depth_map_path(redo, "geometric").stat().st_mtime_ns > old_geometric  # follows its new input
    assert {n: ws.depth_map_path(n, "geometric").stat().st_mtime_ns for n in train[1:]} == before
    per = ws.stage("mvs")["per_image"]
    assert per[train[1]]["photometric"]["resumed"] and per[train[1]]["geometric"]["resumed"]
    assert "seconds" in per[redo]["photometric"] and "seconds" in per[redo]["geometric"]
    run_mvs(MvsConfig(workspace=ws.root, overwrite=True, geometric=False, **quick))
    assert all(ws.depth_map_path(n, "photometric").stat().st_mtime_ns > before[train[1]] for n in train[1:])
    assert ws.stage("mvs")["kind"] == "photometric"


# --------------------------------------------------------------------------- bad input


def test_workspace_without_sfm_is_a_clear_error(tmp_path, mvs_scene):
    with pytest.raises(MvgnerfError, match="does not exist"):
        run_mvs(MvsConfig(workspace=tmp_path / "missing"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(MvgnerfError, match="no manifest.json") as exc:
        run_mvs(MvsConfig(workspace=tmp_path / "empty"))
    assert "sfm" in exc.value.hint
    ws = _copy(mvs_scene, tmp_path / "nosparse")
    shutil.rmtree(ws.sparse_dir)
    with pytest.raises(MvgnerfError, match="no sparse/ model") as exc:
        run_mvs(MvsConfig(workspace=ws.root))
    assert "mvgnerf sfm" in exc.value.hint


def test_model_without_points_or_with_an_isolated_image(tmp_path, mvs_scene, quick):
    views, points = mvs_scene.model()
    ws = _copy(mvs_scene, tmp_path / "nopoints")
    write_model(ws.sparse_dir, views, SparsePoints(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), []))
    with pytest.raises(MvgnerfError, match="no 3-D points"):
        run_mvs(MvsConfig(workspace=ws.root))
    # one training image loses every observation: it has nothing to match against
    ws = _copy(mvs_scene, tmp_path / "isolated")
    lonely = ws.split().train[0]
    li = [v.name for v in views].index(lonely)
    tracks = [[o for o in tr if o[0] != li] for tr in points.tracks]
    keep = [k for k, tr in enumerate(tracks) if len(tr) >= 2]
    write_model(ws.sparse_dir, views,
                SparsePoints(points.xyz[keep], points.rgb[keep], [tracks[k] for k in keep]))
    with pytest.raises(MvgnerfError, match="no source view") as exc:
        run_mvs(MvsConfig(workspace=ws.root, **quick))
    assert lonely in str(exc.value)


def test_bad_depth_range_and_device(tmp_path, mvs_scene, quick):
    ws = _copy(mvs_scene, tmp_path / "ws")
    with pytest.raises(MvgnerfError, match="depth range"):
        run_mvs(MvsConfig(workspace=ws.root, depth_min=5.0, depth_max=1.0, **quick))
    with pytest.raises(MvgnerfError, match="unknown torch device"):
        resolve_device("tpu:7")
    assert resolve_device("cpu").type == "cpu"


def test_colmap_backend_needs_cuda(tmp_path, mvs_scene):
    import pycolmap

    if pycolmap.has_cuda:
        pytest.skip("this pycolmap has CUDA")
    ws = _copy(mvs_scene, tmp_path / "ws")
    with pytest.raises(MvgnerfError, match="CUDA") as exc:
        run_mvs(MvsConfig(workspace=ws.root, backend="colmap"))
    assert "--backend builtin" in exc.value.hint


def _capture_patch_match(monkeypatch) -> dict:
    """COLMAP's PatchMatch replaced by a stand-in that records what it was given, then stops
    the stage (the maps are another test's: the CUDA machine's check)."""
    import pycolmap

    seen = {}

    class Captured(Exception):
        pass

    def patch_match_stereo(path, options=None, **kw):
        seen.update(options=options, cfg=(Path(path) / "stereo" / "patch-match.cfg").read_text(), kw=kw)
        raise Captured

    monkeypatch.setattr(pycolmap, "has_cuda", True, raising=False)
    monkeypatch.setattr(pycolmap, "patch_match_stereo", patch_match_stereo)
    seen["error"] = Captured
    return seen


@pytest.mark.parametrize("defaults", [True, False])
def test_colmap_backend_at_colmap_defaults_or_with_our_settings(tmp_path, mvs_scene, monkeypatch, defaults):
    """--colmap-defaults hands COLMAP its own PatchMatchOptions() and `__auto__, 20`
    sources (the paper's protocol); without it our settings are mapped onto COLMAP's."""
    import pycolmap

    from mvgnerf.mvs import PatchMatchOptions, colmap_differences

    ws = _copy(mvs_scene, tmp_path / "ws")
    seen = _capture_patch_match(monkeypatch)
    cfg = MvsConfig(workspace=ws.root, backend="colmap", colmap_defaults=defaults, max_image_size=64,
                    patchmatch=PatchMatchOptions(window_step=2, sigma_color=0.1, num_iterations=2))
    with pytest.raises(seen["error"]):
        run_mvs(cfg)
    got, ref = seen["options"], pycolmap.PatchMatchOptions()
    fields = ("max_image_size", "window_radius", "window_step", "sigma_color", "num_iterations", "geom_consistency",
              "geom_consistency_regularizer", "filter_min_num_consistent", "filter_geom_consistency_max_cost",
              "depth_min", "depth_max", "num_samples", "filter_min_triangulation_angle")
    train = sorted(ws.split().train)
    if defaults:
        assert all(getattr(got, f) == getattr(ref, f) for f in fields)
        assert seen["cfg"].split("\n")[1::2][: len(train)] == ["__auto__, 20"] * len(train)
        assert colmap_differences(cfg.to_dict()) == []
    else:
        assert (got.max_image_size, got.window_step, got.num_iterations) == (64, 2, 2)
        assert got.sigma_color == pytest.approx(0.1)
        assert "__auto__" not in seen["cfg"]  # the sources our view selection chose
        assert colmap_differences(cfg.to_dict()) == [
            "maps of at most 64 px (COLMAP: full size)", "window_step 2 (COLMAP: 1)", "sigma_color 0.1 (COLMAP: 0.2)",
            "num_iterations 2 (COLMAP: 5)"]


def test_colmap_differences_of_the_builtin_backend():
    """Every builtin setting with a COLMAP counterpart is compared with pycolmap's own default."""
    from dataclasses import replace

    from mvgnerf.mvs import PatchMatchOptions, colmap_differences
    from mvgnerf.mvs.planar import PlanarOptions

    same = PatchMatchOptions(window_step=1, sigma_color=0.2, num_iterations=5, filter_min_angle_deg=3.0)
    cfg = MvsConfig(workspace=Path("ws"), max_image_size=0, max_src=20, patchmatch=same,
                    planar=PlanarOptions(enable=False))
    assert colmap_differences(cfg.to_dict()) == ["its own matching cost, view selection and propagation"]
    cfg = replace(cfg, planar=PlanarOptions(enable=True), patchmatch=replace(same, geom_weight=0.5))
    assert colmap_differences(cfg.to_dict())[1:] == [
        "geom_weight 0.5 (COLMAP: 0.3)", "planar fill of textureless holes (COLMAP: none)"]


def test_cli_exit_codes(tmp_path, mvs_scene, monkeypatch, capsys):
    """Wired as mvgnerf.mvs:MvsConfig:run_mvs: user errors exit with 2 and print the hint."""
    from mvgnerf import cli

    monkeypatch.setitem(cli.COMMANDS, "mvs", cli.Command("PatchMatch MVS.", "mvgnerf.mvs:MvsConfig:run_mvs"))
    (tmp_path / "empty").mkdir()
    assert cli.main(["mvs", str(tmp_path / "empty")]) == 2
    assert "hint:" in capsys.readouterr().err
    import pycolmap

    if not pycolmap.has_cuda:
        ws = _copy(mvs_scene, tmp_path / "ws")
        assert cli.main(["mvs", str(ws.root), "--backend", "colmap"]) == 2
        assert "CUDA" in capsys.readouterr().err


def test_every_option_has_one_line_help():
    import dataclasses
    import inspect

    source = inspect.getsource(MvsConfig)
    for f in dataclasses.fields(MvsConfig):
        line = next(ln for ln in source.splitlines() if ln.strip().startswith(f"{f.name}:"))
        nxt = source.splitlines()[source.splitlines().index(line) + 1].strip()
        assert nxt.startswith('"""') and nxt.endswith('"""') and len(nxt) > 10, f.name


# --------------------------------------------------------------------------- existing maps


def test_existing_backend_registers_colmap_maps(tmp_path, mvs_scene):
    ws = _copy(mvs_scene, tmp_path / "ws")
    train = sorted(ws.split().train)
    for name in train:
        write_array(ws.depth_map_path(name, "geometric"), read_array(ws.gt_dir / "depth_maps" / f"{name}.bin"))
        write_array(ws.normal_map_path(name, "geometric"), read_array(ws.gt_dir / "normal_maps" / f"{name}.bin"))
    assert run_mvs(MvsConfig(workspace=ws.root, backend="existing")) == 0
    entry = ws.stage("mvs")
    assert entry["backend"] == "existing" and entry["kind"] == "geometric"
    assert entry["per_image"][train[0]]["geometric"]["valid_fraction"] > 0.3
    # a map of the wrong size
    write_array(ws.depth_map_path(train[1], "geometric"), np.ones((10, 10), np.float32))
    with pytest.raises(MvgnerfError, match="its image is"):
        register_existing(ws, train)
    # a missing map
    ws.depth_map_path(train[1], "geometric").unlink()
    with pytest.raises(MvgnerfError, match="lacks depth or normal maps"):
        register_existing(ws, train)


@pytest.mark.device
def test_builtin_backend_on_the_device_is_accurate(tmp_path, mvs_scene, quick, device):
    """The builtin PatchMatch on ``--device`` (its torch path off the CPU), scored
    against the scene's exact depth and normals."""
    ws = _copy(mvs_scene, tmp_path / "ws")
    assert run_mvs(MvsConfig(workspace=ws.root, device=str(device), **quick)) == 0
    per = [depth_metrics(read_array(ws.depth_map_path(n, "geometric")), read_array(ws.normal_map_path(n, "geometric")),
                         *load_ground_truth(ws, n)) for n in ws.split().train]
    s = summarize(per)
    assert s["within_1pct"] > 0.8 and s["median_normal_deg"] < 10.0, s


def test_max_image_size_gives_smaller_maps_that_are_accurate(tmp_path, mvs_scene, quick):
    """--max-image-size 84 on 112x84 images: 84x63 maps with the resized cameras, scored
    against the exact depth at their own pixel centres; the manifest records the size."""
    ws = _copy(mvs_scene, tmp_path / "ws")
    assert run_mvs(MvsConfig(workspace=ws.root, max_image_size=84, previews=True, **quick)) == 0
    entry = ws.stage("mvs")
    assert entry["config"]["max_image_size"] == 84
    assert entry["image_size"] == {"max_image_size": 84, "map_sizes": [[84, 63]], "image_sizes": [[112, 84]]}
    per = []
    for name in ws.split().train:
        depth = read_array(ws.depth_map_path(name, "geometric"))
        assert depth.shape == (63, 84) and read_array(ws.normal_map_path(name, "photometric")).shape == (63, 84, 3)
        per.append(depth_metrics(depth, read_array(ws.normal_map_path(name, "geometric")),
                                 *load_ground_truth(ws, name, depth.shape)))
    s = summarize(per)
    assert s["within_1pct"] > 0.7 and s["median_normal_deg"] < 12.0, s
    from PIL import Image

    with Image.open(ws.stereo_dir / "previews" / f"{ws.split().train[0]}.png") as im:
        assert im.height == 63
    # COLMAP's maps at a smaller max_image_size register too; a size of another aspect does not
    assert register_existing(ws, sorted(ws.split().train))["image_size"]["map_sizes"] == [[84, 63]]
    # a resumed run at another size recomputes the maps instead of mixing sizes
    assert run_mvs(MvsConfig(workspace=ws.root, max_image_size=56, **quick)) == 0
    assert {read_array(ws.depth_map_path(n, k)).shape for n in ws.split().train for k in ("photometric", "geometric")} \
        == {(42, 56)}
