"""Source-view selection, the COLMAP config files and depth ranges."""

import numpy as np
import pytest

from mvgnerf.data.camera import Camera, View, look_at
from mvgnerf.data.colmap import SparsePoints
from mvgnerf.data.normalization import Normalization
from mvgnerf.data.stereo import read_patch_match_cfg, write_stereo_configs
from mvgnerf.errors import MvgnerfError
from mvgnerf.mvs.views import (
    angle_weight,
    depth_range,
    scale_weight,
    select_sources,
)

CAM = Camera.pinhole(64, 48, 50.0, 50.0, 32.0, 24.0)
TARGET = np.array([0.0, 0.0, 5.0])


def _view(name, eye, camera=CAM):
    return View(name, camera, look_at(np.asarray(eye, dtype=float), TARGET, np.array([0.0, -1.0, 0.0])))


def _points(views, n=40, seed=0, seen_by=None):
    rng = np.random.default_rng(seed)
    xyz = TARGET + rng.normal(0, 0.3, (n, 3))
    seen_by = range(len(views)) if seen_by is None else seen_by
    tracks = []
    for x in xyz:
        tr = []
        for i in seen_by:
            uv, _ = views[i].project(x[None])
            tr.append((i, float(uv[0, 0]), float(uv[0, 1])))
        tracks.append(tr)
    return SparsePoints(xyz, np.zeros((n, 3), np.uint8), tracks)


def _eye(deg, dist=5.0):
    a = np.radians(deg)
    return TARGET + dist * np.array([np.sin(a), 0.0, -np.cos(a)])


def test_angle_and_scale_weights():
    assert angle_weight(5.0) == pytest.approx(1.0)
    assert angle_weight(15.0) == pytest.approx(np.exp(-0.5))
    assert angle_weight(1.0) < 1e-3  # tiny baselines are penalised hard
    assert scale_weight(1.3) == 1.0 and scale_weight(0.5) == pytest.approx(0.25)
    assert scale_weight(3.2) == pytest.approx(0.25)


def test_sources_prefer_a_few_degrees_and_skip_test_views():
    views = [
        _view("ref.png", _eye(0)),
        _view("tiny.png", _eye(0.3)),  # nearly the same viewpoint
        _view("good.png", _eye(7)),
        _view("wide.png", _eye(30)),
        _view("test.png", _eye(-6)),  # as good as 'good' but held out
        _view("far.png", _eye(8, dist=15.0)),  # a good angle, 3x lower resolution
    ]
    points = _points(views)
    train = ["ref.png", "tiny.png", "good.png", "wide.png", "far.png"]
    choice = select_sources(views, points, train, max_src=3)["ref.png"]
    assert "test.png" not in choice.sources
    assert choice.sources[0] == "good.png"
    assert choice.sources.index("far.png") > 0  # the resolution penalty ranks it below 'good'
    assert "tiny.png" not in choice.sources or choice.sources[-1] == "tiny.png"
    assert len(choice.sources) == 3
    assert set(select_sources(views, points, train, 8)) == set(train)  # every training image, no test image


def test_isolated_image_is_a_clear_error():
    views = [_view("a.png", _eye(0)), _view("b.png", _eye(8)), _view("c.png", _eye(-8))]
    points = _points(views, seen_by=[0, 1])  # c shares no point with anyone
    with pytest.raises(MvgnerfError, match="no source view") as exc:
        select_sources(views, points, ["a.png", "b.png", "c.png"], 4)
    assert "c.png" in str(exc.value) and exc.value.hint


def test_stereo_configs_are_what_colmap_parses(tmp_path):
    views = [_view(f"v{i}.png", _eye(8 * i)) for i in range(4)]
    choices = select_sources(views, _points(views), [v.name for v in views], 2)
    write_stereo_configs(tmp_path, {n: list(c.sources) for n, c in choices.items()})  # as `mvgnerf mvs` writes it
    text = (tmp_path / "patch-match.cfg").read_text().splitlines()
    assert text[0] == "v0.png" and text[1] == ", ".join(choices["v0.png"].sources)  # COLMAP splits on ","
    assert read_patch_match_cfg(tmp_path / "patch-match.cfg") == {k: list(c.sources) for k, c in choices.items()}
    assert (tmp_path / "fusion.cfg").read_text().split() == [f"v{i}.png" for i in range(4)]


def test_depth_range_from_points_box_or_error():
    view = _view("ref.png", _eye(0))
    pts = TARGET + np.random.default_rng(0).normal(0, 0.2, (100, 3))
    lo, hi, how = depth_range(view, pts, pts, None)
    z = view.project(pts)[1]
    assert how == "observed sparse points"
    assert lo == pytest.approx(0.75 * np.percentile(z, 1)) and hi == pytest.approx(1.25 * np.percentile(z, 99))
    # no observed points, but some in the frustum
    lo2, hi2, how2 = depth_range(view, np.zeros((0, 3)), pts, None)
    assert how2 == "sparse points in the frustum" and lo2 == pytest.approx(lo)
    # no points at all: the normalisation box
    box = Normalization.from_box(TARGET - 1.0, TARGET + 1.0)
    lo3, hi3, how3 = depth_range(view, np.zeros((0, 3)), np.zeros((0, 3)), box)
    assert how3 == "normalisation box" and lo3 == pytest.approx(4.0) and hi3 == pytest.approx(6.0)
    # nothing to go by, or a box behind the camera
    with pytest.raises(MvgnerfError, match="cannot derive a depth range"):
        depth_range(view, np.zeros((0, 3)), np.zeros((0, 3)), None)
    behind = Normalization.from_box(-TARGET - 1.0, -TARGET + 1.0)
    with pytest.raises(MvgnerfError, match="cannot derive a depth range"):
        depth_range(view, np.zeros((0, 3)), np.zeros((0, 3)), behind)
