"""Undistortion to pinhole cameras and the workspace it writes.

The analytic cases use images that are *linear* in the source pixel coordinates:
bilinear interpolation reproduces a linear function exactly, so the undistorted value
at a target pixel must equal that function at the source position computed below by
hand (pinhole ray, OpenCV distortion written out, skewed ``K``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mvgnerf.data.camera import Camera, View, look_at
from mvgnerf.data.colmap import SparsePoints, read_model, write_model
from mvgnerf.data.images import read_image
from mvgnerf.data.readers import PosedImages, read_poses
from mvgnerf.data.undistort import (
    fit_size,
    output_names,
    resize_image,
    sample_image,
    scale_camera,
    undistort_image,
    undistort_points,
    undistort_to_workspace,
)
from mvgnerf.errors import MvgnerfError


def _data_dir() -> Path:
    env = os.environ.get("MVGNERF_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "data"


def _dataset(name: str) -> Path:
    path = _data_dir() / name
    if not path.is_dir():
        pytest.skip(f"real photo set {path} is absent (set MVGNERF_DATA to the shared data folder)")
    return path


def _linear_image(width: int, height: int, a=(0.01, -0.02, 0.5), b=(0.003, 0.004, 0.1)) -> np.ndarray:
    """``[H, W, 2]`` float64 whose channels are linear in the pixel centres ``(u, v)``."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.stack([a[0] * u + a[1] * v + a[2], b[0] * u + b[1] * v + b[2]], axis=-1)


def _linear(uv: np.ndarray, a=(0.01, -0.02, 0.5), b=(0.003, 0.004, 0.1)) -> np.ndarray:
    u, v = uv[..., 0], uv[..., 1]
    return np.stack([a[0] * u + a[1] * v + a[2], b[0] * u + b[1] * v + b[2]], axis=-1)


DISTORTED = Camera(
    64,
    48,
    np.array([[60.0, 0.8, 31.0], [0.0, 58.0, 25.0], [0.0, 0.0, 1.0]]),
    np.array([-0.12, 0.03, 0.002, -0.001, 0.005]),
)


# ---------------------------------------------------------------------- images


def test_pinhole_camera_gives_back_the_identical_image() -> None:
    image = np.random.default_rng(0).random((48, 64, 3), dtype=np.float32)
    cam = Camera.pinhole(64, 48, 60.0, 58.0, 31.0, 25.0)
    out, target = undistort_image(image, cam)
    assert np.array_equal(out, image) and out.dtype == np.float32
    assert target.is_pinhole and np.array_equal(target.K, cam.K)
    # the resampling itself is exact at pixel centres (COLMAP <-> grid_sample convention)
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    assert np.array_equal(sample_image(image, np.stack([u, v], axis=-1)), image)


def test_distorted_skewed_camera_maps_back_analytically() -> None:
    src = _linear_image(64, 48)  # [H, W, 2]
    out, target = undistort_image(src, DISTORTED)
    assert target.is_pinhole and (target.fx, target.fy, target.cx, target.cy) == (60.0, 58.0, 31.0, 25.0)
    # by hand: target pixel centre -> ray -> OpenCV distortion -> skewed K
    k1, k2, p1, p2, k3 = DISTORTED.dist
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    x, y = (u - 31.0) / 60.0, (v - 25.0) / 58.0
    r2 = x**2 + y**2
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x**2)
    yd = y * radial + p1 * (r2 + 2 * y**2) + 2 * p2 * x * y
    us, vs = 60.0 * xd + 0.8 * yd + 31.0, 58.0 * yd + 25.0
    inner = (us > 0.5) & (us < 63.5) & (vs > 0.5) & (vs < 47.5)  # inside the hull of pixel centres
    assert inner.mean() > 0.8
    expected = _linear(np.stack([us, vs], axis=-1))
    assert np.abs(out[inner] - expected[inner]).max() < 1e-9
    outside = (us < 0) | (us > 64) | (vs < 0) | (vs > 48)
    assert np.all(out[outside] == 0)


def test_samples_outside_the_source_are_black() -> None:
    cam = Camera(32, 32, np.array([[20.0, 0, 16], [0, 20.0, 16], [0, 0, 1]]), np.array([0.5, 0, 0, 0]))
    out, _ = undistort_image(np.ones((32, 32, 3), np.float32), cam)  # pincushion: corners leave the image
    assert out[0, 0].max() == 0 and out[16, 16].min() == 1


def test_smooth_pattern_on_rays_survives_undistortion() -> None:
    """A pattern painted on the rays, seen by the distorted camera, comes back pinhole."""

    def pattern(x: np.ndarray, y: np.ndarray) -> np.ndarray:  # of normalised ray coordinates
        return 0.5 + 0.25 * np.sin(6 * x) * np.cos(5 * y)

    cam = Camera(160, 120, np.array([[150.0, 1.5, 79.0], [0, 148.0, 61.0], [0, 0, 1]]), DISTORTED.dist)
    u, v = np.meshgrid(np.arange(160) + 0.5, np.arange(120) + 0.5)
    uv = np.stack([u, v], axis=-1).reshape(-1, 2)
    # rays of the source pixels: undistort to the pinhole camera, then K^-1
    pin = undistort_points(uv, cam)
    src = pattern((pin[:, 0] - 79.0) / 150.0, (pin[:, 1] - 61.0) / 148.0).reshape(120, 160, 1)
    out, target = undistort_image(src, cam)
    expected = pattern((u - 79.0) / 150.0, (v - 61.0) / 148.0)
    inner = np.zeros_like(expected, bool)
    inner[8:-8, 8:-8] = True
    assert np.abs(out[..., 0] - expected)[inner].max() < 2e-3  # bilinear error of a smooth pattern


def test_undistort_points_agrees_with_pycolmap() -> None:
    import pycolmap

    K = np.array([[1375.5, 0, 554.6], [0, 1374.5, 965.3], [0, 0, 1]])
    cam = Camera(1080, 1920, K, np.array([0.0578, -0.0805, -0.00098, 0.00016]))
    ref = pycolmap.Camera(model="OPENCV", width=1080, height=1920, params=[1375.5, 1374.5, 554.6, 965.3, *cam.dist[:4]])
    uv = np.random.default_rng(3).uniform([0, 0], [1080, 1920], (500, 2))
    xy = ref.cam_from_img(uv)  # [N, 2] normalised
    expected = xy * [1375.5, 1374.5] + [554.6, 965.3]
    assert np.abs(undistort_points(uv, cam) - expected).max() < 1e-6
    x = np.c_[xy, np.ones(len(xy))]
    assert np.abs(undistort_points(cam.project(x), cam) - cam.as_pinhole().project(x)).max() < 1e-9


def test_resize_scales_k_with_the_colmap_convention() -> None:
    assert fit_size(800, 600, 200) == (200, 150)
    assert fit_size(801, 600, 200) == (200, 150)
    assert fit_size(100, 60, 200) == (100, 60)  # never upscaled
    cam = Camera.pinhole(801, 600, 700.0, 710.0, 400.3, 299.1)
    small = scale_camera(cam, 200, 150)
    x = np.random.default_rng(4).uniform(-0.5, 0.5, (50, 3)) + [0, 0, 3]
    sx, sy = 200 / 801, 150 / 600
    np.testing.assert_allclose(small.project(x), cam.project(x) * [sx, sy], rtol=1e-12)
    # an exact 2x downscale of a linear image keeps it linear in the scaled pixel coordinates
    src = _linear_image(64, 48)
    out, half = resize_image(src, Camera.pinhole(64, 48, 60.0, 60.0, 32.0, 24.0), 32, 24)
    assert (half.fx, half.cx, half.cy) == (30.0, 16.0, 12.0)
    u, v = np.meshgrid(np.arange(32) + 0.5, np.arange(24) + 0.5)
    expected = _linear(np.stack([2 * u, 2 * v], axis=-1))
    np.testing.assert_allclose(out[2:-2, 2:-2], expected[2:-2, 2:-2], atol=1e-9)


def test_output_names_stay_unique() -> None:
    assert output_names(["a.jpg", "b.png"], [True, False]) == ["a.png", "b.png"]
    assert output_names(["a.jpg", "a.png"], [True, False]) == ["a.jpg.png", "a.png"]
    assert output_names(["a.jpg", "a.jpeg"], [True, True]) == ["a.jpg.png", "a.jpeg.png"]
    assert output_names(["x/a.JPG"], [False]) == ["x/a.JPG"]


# ------------------------------------------------------------------- workspace


def test_dtu_workspace_opens_in_pycolmap(tmp_path: Path) -> None:
    import pycolmap

    posed = read_poses(_dataset("dtu_scan24"))
    subset = PosedImages(posed.views[:3], posed.image_paths, posed.format)
    views = undistort_to_workspace(subset, tmp_path / "ws", max_image_size=200)
    rec = pycolmap.Reconstruction(str(tmp_path / "ws" / "sparse"))
    assert len(rec.images) == 3
    for image in rec.images.values():
        cam = rec.cameras[image.camera_id]
        assert cam.model.name == "PINHOLE"
        with Image.open(tmp_path / "ws" / "images" / image.name) as im:
            assert im.size == (cam.width, cam.height) == (200, 150)
    back, _ = read_model(tmp_path / "ws" / "sparse")
    assert sorted(v.name for v in back) == sorted(v.name for v in views)
    for old, new in zip(subset.views, views):
        assert new.name == old.name  # DTU's names are .png already
        np.testing.assert_allclose([new.camera.fx, new.camera.cx], [old.camera.fx / 4, old.camera.cx / 4], rtol=1e-12)
        # the image content is the source's, downscaled 4x (the skew is ~1e-4 px)
        src = read_image(posed.image_paths[old.name]).reshape(150, 4, 200, 4, 3).mean(axis=(1, 3))
        assert np.abs(read_image(tmp_path / "ws" / "images" / new.name) - src).mean() < 0.02
    assert not [p for p in (tmp_path / "ws").iterdir() if p.name.startswith(".")]  # no temp dirs left


def test_pinhole_images_are_copied_as_they_are(tmp_path: Path) -> None:
    posed = read_poses(_dataset("temple_ring"))
    subset = PosedImages(posed.views[:2], posed.image_paths, posed.format)
    views = undistort_to_workspace(subset, tmp_path)
    for old, new in zip(subset.views, views):
        assert new.name == old.name
        assert (tmp_path / "images" / new.name).read_bytes() == posed.image_paths[old.name].read_bytes()
        np.testing.assert_array_equal(new.camera.K, old.camera.K)
        np.testing.assert_allclose(new.cam_from_world, old.cam_from_world, atol=1e-12)


def _small_colmap_scene(root: Path) -> tuple[list[View], SparsePoints]:
    """Three distorted 64x48 cameras, images and points observed exactly."""
    cam = Camera(64, 48, np.array([[60.0, 0, 31.0], [0, 58.0, 25.0], [0, 0, 1]]), DISTORTED.dist[:4])
    views = [View(f"v{i}.jpg", cam, look_at([i - 1.0, 0.0, -4.0], [0, 0, 0], [0, -1.0, 0])) for i in range(3)]
    (root / "images").mkdir(parents=True)
    for v in views:
        gray = (_linear_image(64, 48)[..., 0] * 100).astype(np.uint8)
        Image.fromarray(gray).convert("RGB").save(root / "images" / v.name)
    xyz = np.random.default_rng(5).uniform(-0.5, 0.5, (20, 3))
    tracks = [[(i, *v.project(p[None])[0][0]) for i, v in enumerate(views)] for p in xyz]
    points = SparsePoints(xyz, np.full((20, 3), 128, np.uint8), tracks)
    write_model(root / "sparse" / "0", views, points)
    return views, points


def test_colmap_input_keeps_points_in_the_undistorted_cameras(tmp_path: Path) -> None:
    _small_colmap_scene(tmp_path / "src")
    posed = read_poses(tmp_path / "src")
    assert posed.format == "colmap" and posed.points is not None
    views = undistort_to_workspace(posed, tmp_path / "ws")
    assert [v.name for v in views] == ["v0.png", "v1.png", "v2.png"]
    back, points = read_model(tmp_path / "ws" / "sparse")
    assert len(points.xyz) == 20
    for k, track in enumerate(points.tracks):
        for vi, u, v in track:
            uv, _ = back[vi].project(points.xyz[k][None])
            assert np.abs(uv[0] - [u, v]).max() < 1e-6  # moved observations = pinhole projections


def test_failed_write_leaves_the_previous_workspace(tmp_path: Path) -> None:
    _small_colmap_scene(tmp_path / "src")
    posed = read_poses(tmp_path / "src")
    undistort_to_workspace(posed, tmp_path / "ws")
    before = sorted(p.name for p in (tmp_path / "ws" / "images").iterdir())
    broken = PosedImages(posed.views, {**posed.image_paths, "v2.jpg": tmp_path / "gone.jpg"}, posed.format)
    with pytest.raises(MvgnerfError, match="gone.jpg"):
        undistort_to_workspace(broken, tmp_path / "ws", max_image_size=32)
    assert sorted(p.name for p in (tmp_path / "ws" / "images").iterdir()) == before
    assert sorted(p.name for p in (tmp_path / "ws").iterdir()) == ["images", "sparse"]


def test_image_of_the_wrong_size_is_an_error(tmp_path: Path) -> None:
    Image.new("RGB", (10, 10)).save(tmp_path / "a.png")
    view = View("a.png", DISTORTED, np.eye(3, 4))
    with pytest.raises(MvgnerfError, match="a.png is 10x10"):
        undistort_to_workspace(PosedImages([view], {"a.png": tmp_path / "a.png"}, "test"), tmp_path / "ws")
