"""Readers of foreign pose formats against the sources' own camera models.

The reference projections here never go through the readers: they apply the raw
matrices of the files with numpy (and, for transforms.json, an OpenCV distortion
written out below and pycolmap's OPENCV camera).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mvgnerf.data.camera import Camera, View, look_at
from mvgnerf.data.colmap import read_model, write_model
from mvgnerf.data.readers import PosedImages, detect_formats, read_poses
from mvgnerf.data.readers.base import closest_rigid
from mvgnerf.data.readers.neus import decompose_projection
from mvgnerf.errors import MvgnerfError


def _data_dir() -> Path:
    env = os.environ.get("MVGNERF_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "data"


DATA = _data_dir()


def _dataset(name: str) -> Path:
    path = DATA / name
    if not path.is_dir():
        pytest.skip(f"real photo set {path} is absent (set MVGNERF_DATA to the shared data folder)")
    return path


def _opencv_distort(x: np.ndarray, y: np.ndarray, k1, k2, p1, p2, k3=0.0) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's distortion of normalised coordinates, written out independently of mvgnerf."""
    r2 = x**2 + y**2
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    return x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x**2), y * radial + p1 * (r2 + 2 * y**2) + 2 * p2 * x * y


def _inside(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    return (uv[:, 0] > 0) & (uv[:, 0] < width) & (uv[:, 1] > 0) & (uv[:, 1] < height)


# ------------------------------------------------------------------ projections


def test_fox_projection_matches_raw_transforms_json() -> None:
    import pycolmap

    root = _dataset("fox")
    raw = json.loads((root / "transforms.json").read_text())
    posed = read_poses(root)
    assert posed.format == "transforms.json" and len(posed.views) == len(raw["frames"]) == 67
    views = {v.name: v for v in posed.views}
    fx, fy, cx, cy = (raw[k] for k in ("fl_x", "fl_y", "cx", "cy"))
    dist = [raw[k] for k in ("k1", "k2", "p1", "p2")]
    w, h = int(raw["w"]), int(raw["h"])
    colmap_cam = pycolmap.Camera(model="OPENCV", width=w, height=h, params=[fx, fy, cx, cy, *dist])
    rng = np.random.default_rng(0)
    for frame in raw["frames"]:
        c2w_gl = np.array(frame["transform_matrix"])  # [4, 4] OpenGL: x right, y up, z back
        # points in front of the camera, inside its view: (a d, b d, -d) in OpenGL axes
        d = rng.uniform(0.5, 5.0, 200)
        a, b = rng.uniform(-0.35, 0.35, 200), rng.uniform(-0.6, 0.6, 200)
        X = (c2w_gl @ np.stack([a * d, b * d, -d, np.ones_like(d)]))[:3].T  # [N, 3]
        x_gl = (np.linalg.inv(c2w_gl) @ np.c_[X, np.ones(len(X))].T)[:3].T  # [N, 3]
        x_cv = x_gl * np.array([1.0, -1.0, -1.0])  # OpenCV: y down, z forward
        xd, yd = _opencv_distort(x_cv[:, 0] / x_cv[:, 2], x_cv[:, 1] / x_cv[:, 2], *dist)
        ref = np.stack([fx * xd + cx, fy * yd + cy], axis=1)  # [N, 2]
        assert _inside(ref, w, h).all()
        view = views[Path(frame["file_path"]).name]
        uv, z = view.project(X)
        np.testing.assert_allclose(z, d, rtol=1e-9)
        assert np.abs(uv - ref).max() < 1e-6
        assert np.abs(uv - colmap_cam.img_from_cam(x_cv)).max() < 1e-6
    assert all(p.is_file() and p.is_absolute() for p in posed.image_paths.values())


def test_dtu_projection_matches_world_mat() -> None:
    root = _dataset("dtu_scan24")
    npz = np.load(root / "cameras_sphere.npz")
    posed = read_poses(root)
    assert posed.format == "cameras_sphere.npz" and len(posed.views) == 49
    S = npz["scale_mat_0"]
    np.testing.assert_allclose(posed.normalization["center"], S[:3, 3])
    np.testing.assert_allclose(posed.normalization["radius"], S[0, 0], rtol=1e-6)
    assert len(posed.masks) == 49 and all(p.is_file() for p in posed.masks.values())
    rng = np.random.default_rng(1)
    X = rng.uniform(-0.3, 0.3, (500, 3)) @ S[:3, :3].T + S[:3, 3]  # inside the object's sphere
    for i, view in enumerate(posed.views):
        assert view.name == sorted(p.name for p in (root / "image").iterdir())[i]
        P = npz[f"world_mat_{i}"][:3, :4]
        hom = np.c_[X, np.ones(len(X))] @ P.T  # [N, 3]
        ref = hom[:, :2] / hom[:, 2:] + 0.5  # integer pixel centres -> COLMAP's
        inside = _inside(ref, view.camera.width, view.camera.height)
        assert inside.sum() > 100
        uv, z = view.project(X[inside])
        assert (z > 0).all()
        assert np.abs(uv - ref[inside]).max() < 1e-6
        K = view.camera.K
        assert K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1.0
        assert np.isclose(np.linalg.det(view.R), 1.0)
    assert any(v.camera.skew != 0.0 for v in posed.views)  # DTU's tiny skew is kept


def _temple_bbox(root: Path) -> tuple[np.ndarray, np.ndarray]:
    text = (root / "README.txt").read_text()
    boxes = [line.strip("() \t") for line in text.splitlines() if line.strip().startswith("(")]
    lo, hi = (np.array([float(x) for x in b.split()]) for b in boxes[:2])
    return lo, hi


def test_middlebury_projection_matches_par_file() -> None:
    root = _dataset("temple_ring")
    posed = read_poses(root)
    assert posed.format == "middlebury" and len(posed.views) == 47
    views = {v.name: v for v in posed.views}
    lo, hi = _temple_bbox(root)
    X = np.random.default_rng(2).uniform(lo, hi, (300, 3))  # [N, 3] inside the object's box
    lines = (root / "templeR_par.txt").read_text().split("\n")[1:]
    for line in filter(str.strip, lines):
        name, *vals = line.split()
        vals = np.array(vals, dtype=float)
        K, R, t = vals[:9].reshape(3, 3), vals[9:18].reshape(3, 3), vals[18:]
        hom = np.c_[X, np.ones(len(X))] @ (K @ np.c_[R, t]).T
        ref = hom[:, :2] / hom[:, 2:] + 0.5
        view = views[name]
        assert _inside(ref, view.camera.width, view.camera.height).all()
        uv, z = view.project(X)
        assert (z > 0).all()
        assert np.abs(uv - ref).max() < 1e-6


def test_decompose_projection_recovers_k_r_t_with_any_scale_and_sign() -> None:
    K = np.array([[800.0, 0.3, 320.0], [0.0, 790.0, 240.0], [0.0, 0.0, 1.0]])
    cam_from_world = look_at([1.0, 2.0, -3.0], [0.0, 0.0, 0.0], [0.0, -1.0, 0.0])
    for scale in (1.0, -3.7, 1e-3):
        K2, R2, t2 = decompose_projection(scale * K @ cam_from_world)
        np.testing.assert_allclose(K2, K, atol=1e-9)
        np.testing.assert_allclose(np.c_[R2, t2], cam_from_world, atol=1e-12)


def _neus_folder(root: Path, n_images: int, n_mats: int, n_masks: int = 0) -> tuple[np.ndarray, list[np.ndarray]]:
    K = np.array([[100.0, 0.02, 30.0], [0.0, 98.0, 20.0], [0.0, 0.0, 1.0]])
    poses = [look_at([np.cos(a) * 3, 0.5, np.sin(a) * 3], [0, 0, 0], [0, -1.0, 0]) for a in range(n_mats)]
    scale = np.diag([2.0, 2.0, 2.0, 1.0])
    scale[:3, 3] = [0.1, 0.2, 0.3]
    mats = {f"world_mat_{i}": np.vstack([-2.5 * K @ p, [0, 0, 0, 1]]) for i, p in enumerate(poses)}
    mats |= {f"scale_mat_{i}": scale for i in range(n_mats)}
    np.savez(root / "cameras_sphere.npz", **mats)
    for folder, n in (("image", n_images), ("mask", n_masks)):
        (root / folder).mkdir(exist_ok=True)
        for i in range(n):
            Image.new("RGB", (60, 40)).save(root / folder / f"{i:03d}.png")
    return K, poses


def test_neus_reader_on_a_synthetic_npz(tmp_path: Path) -> None:
    K, poses = _neus_folder(tmp_path, 3, 3, 3)
    posed = read_poses(tmp_path)
    assert [v.name for v in posed.views] == ["000.png", "001.png", "002.png"]
    np.testing.assert_allclose(posed.views[0].camera.K, K + [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]], atol=1e-9)
    for v, p in zip(posed.views, poses):
        np.testing.assert_allclose(v.cam_from_world, p, atol=1e-12)
    assert posed.normalization == {"center": [0.1, 0.2, 0.3], "radius": pytest.approx(2.0)}
    assert posed.masks["001.png"] == tmp_path / "mask" / "001.png"


def test_neus_reader_rejects_mismatched_counts(tmp_path: Path) -> None:
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
    _neus_folder(tmp_path / "a", 3, 2)
    with pytest.raises(MvgnerfError, match="2 world_mat_i but .* 3 images"):
        read_poses(tmp_path / "a")
    _neus_folder(tmp_path / "b", 2, 2, 1)
    with pytest.raises(MvgnerfError, match="1 masks"):
        read_poses(tmp_path / "b")


@pytest.mark.parametrize(
    "text, match",
    [
        ("2\na.png 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 0 0 1\n", "says 2 images but 1"),
        ("1\na.png 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 0 0\n", "21 numbers"),
        ("1\na.png 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 x 0 0 1\n", "line 2"),
        ("1\nb.png 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 0 0 1\n", "b.png does not exist"),
        ("1\na.png 1 0 0 0 1 0 0 0 1 2 0 0 0 1 0 0 0 1 0 0 1\n", "orthonormal"),
    ],
)
def test_malformed_middlebury_file_names_the_line(tmp_path: Path, text: str, match: str) -> None:
    Image.new("RGB", (8, 6)).save(tmp_path / "a.png")
    (tmp_path / "x_par.txt").write_text(text)
    with pytest.raises(MvgnerfError, match=match) as err:
        read_poses(tmp_path)
    assert "x_par.txt" in str(err.value)


# ------------------------------------------------------------ COLMAP round trip


@pytest.mark.parametrize("text", [False, True], ids=["binary", "text"])
@pytest.mark.parametrize("dataset", ["fox", "temple_ring", "dtu_scan24"])
def test_colmap_round_trip_keeps_cameras(tmp_path: Path, dataset: str, text: bool) -> None:
    views = read_poses(_dataset(dataset)).views
    if dataset == "dtu_scan24":  # COLMAP has no skew: store the pinhole part
        views = [View(v.name, v.camera.as_pinhole(), v.cam_from_world) for v in views]
    # COLMAP stores unit quaternions: fox's json rotations are orthonormal to 1e-6 only
    rigid = [View(v.name, v.camera, closest_rigid(v.cam_from_world)) for v in views]
    tol = 2e-6 if dataset == "fox" else 1e-12
    assert max(np.abs(r.cam_from_world - v.cam_from_world).max() for r, v in zip(rigid, views)) < tol
    views = rigid
    write_model(tmp_path / "sparse", views, text=text)
    back, _ = read_model(tmp_path / "sparse")
    assert sorted(v.name for v in back) == sorted(v.name for v in views)
    by_name = {v.name: v for v in views}
    for v in back:
        ref = by_name[v.name]
        assert (v.camera.width, v.camera.height) == (ref.camera.width, ref.camera.height)
        np.testing.assert_allclose(v.camera.K, ref.camera.K, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(v.camera.dist, ref.camera.dist, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(v.cam_from_world, ref.cam_from_world, atol=1e-12)


def test_read_poses_finds_a_colmap_model(tmp_path: Path) -> None:
    cam = Camera(40, 30, np.array([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]]), np.array([0.01, -0.002, 0, 0]))
    views = [View(f"im{i}.png", cam, look_at([i, 0.0, -5.0], [0.0, 0.0, 0.0], [0.0, -1.0, 0.0])) for i in range(3)]
    (tmp_path / "images").mkdir()
    for v in views:
        Image.new("RGB", (40, 30)).save(tmp_path / "images" / v.name)
    write_model(tmp_path / "sparse" / "0", views)
    assert detect_formats(tmp_path) == ["colmap"]
    posed = read_poses(tmp_path)
    assert posed.format == "colmap" and [v.name for v in posed.views] == [v.name for v in views]
    for got, ref in zip(posed.views, views):
        np.testing.assert_array_equal(got.camera.K, ref.camera.K)
        np.testing.assert_array_equal(got.camera.dist, ref.camera.dist)
        np.testing.assert_allclose(got.cam_from_world, ref.cam_from_world, atol=1e-12)
    assert posed.image_paths["im2.png"] == (tmp_path / "images" / "im2.png").resolve()
    (tmp_path / "images" / "im2.png").unlink()
    with pytest.raises(MvgnerfError, match="images of the COLMAP model"):
        read_poses(tmp_path)


def test_read_poses_names_what_it_looked_for(tmp_path: Path) -> None:
    with pytest.raises(MvgnerfError) as err:
        read_poses(tmp_path)
    msg = str(err.value) + str(err.value.hint)
    assert str(tmp_path) in msg
    for what in ("sparse/0", "transforms.json", "cameras_sphere.npz", "_par.txt"):
        assert what in msg
    with pytest.raises(MvgnerfError, match="unknown pose format"):
        read_poses(tmp_path, format="blender")


# ------------------------------------------------------- transforms.json edge cases


def _write_json(folder: Path, data, name: str = "transforms.json") -> Path:
    path = folder / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def _frame(file_path: str, **extra) -> dict:
    return {"file_path": file_path, "transform_matrix": np.eye(4).tolist(), **extra}


def test_nerf_synthetic_style_paths_without_extension(tmp_path: Path) -> None:
    (tmp_path / "train").mkdir()
    for i in range(2):
        Image.new("RGBA", (20, 10)).save(tmp_path / "train" / f"r_{i}.png")
    angle = 0.69
    path = _write_json(tmp_path, {"camera_angle_x": angle, "frames": [_frame(f"./train/r_{i}") for i in range(2)]})
    posed = read_poses(path)  # a file works as well as its folder
    assert [v.name for v in posed.views] == ["r_0.png", "r_1.png"]
    cam = posed.views[0].camera
    f = 0.5 * 20 / np.tan(0.5 * angle)
    np.testing.assert_allclose(cam.K, [[f, 0, 10], [0, f, 5], [0, 0, 1]])
    # OpenGL identity pose: the camera looks down world -z, with world y up
    np.testing.assert_allclose(posed.views[0].cam_from_world, np.diag([1.0, -1.0, -1.0, 0.0])[:3])


def test_per_frame_intrinsics_override_global_ones(tmp_path: Path) -> None:
    Image.new("RGB", (8, 6)).save(tmp_path / "a.jpg")
    Image.new("RGB", (8, 6)).save(tmp_path / "b.jpg")
    frames = [_frame("a.jpg"), _frame("b.jpg", fl_x=20.0, fl_y=21.0, cx=3.0, cy=2.5, k1=0.1, k3=0.01)]
    posed = read_poses(_write_json(tmp_path, {"fl_x": 10.0, "w": 8, "h": 6, "frames": frames}))
    a, b = (v.camera for v in posed.views)
    np.testing.assert_allclose([a.fx, a.fy, a.cx, a.cy], [10, 10, 4, 3])
    np.testing.assert_allclose([b.fx, b.fy, b.cx, b.cy], [20, 21, 3, 2.5])
    np.testing.assert_allclose(b.dist, [0.1, 0, 0, 0, 0.01])


@pytest.mark.parametrize(
    "content, match",
    [
        ('{"frames": [', "not valid JSON"),
        ({"fl_x": 10.0}, "no 'frames'"),
        ({"fl_x": 10.0, "frames": [_frame("missing.png")]}, "missing.png.*does not exist"),
        ({"fl_x": 10.0, "frames": [{"file_path": "ok.png"}]}, "transform_matrix"),
        ({"frames": [_frame("ok.png")]}, "focal length"),
        ({"fl_x": 10.0, "frames": [_frame("ok.png", transform_matrix=[[1, 2], [3, 4]])]}, "4x4"),
        ({"fl_x": 10.0, "camera_model": "OPENCV_FISHEYE", "frames": [_frame("ok.png")]}, "not supported"),
        ({"fl_x": 10.0, "frames": [_frame("ok.png", transform_matrix=(2 * np.eye(4)).tolist())]}, "orthonormal"),
    ],
    ids=["invalid-json", "no-frames", "missing-image", "no-pose", "no-focal", "bad-matrix", "fisheye", "scaled"],
)
def test_malformed_transforms_json_names_the_file(tmp_path: Path, content, match: str) -> None:
    Image.new("RGB", (8, 6)).save(tmp_path / "ok.png")
    path = _write_json(tmp_path, content)
    with pytest.raises(MvgnerfError, match=match) as err:
        read_poses(tmp_path)
    assert str(path) in str(err.value)


def test_posed_images_rejects_duplicate_names() -> None:
    cam = Camera.pinhole(4, 3, 5.0, 5.0, 2.0, 1.5)
    v = View("a.png", cam, np.eye(3, 4))
    with pytest.raises(MvgnerfError, match="not unique"):
        PosedImages([v, v], {"a.png": Path("/a.png")}, "test")
