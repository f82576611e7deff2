import numpy as np
import pycolmap
import pytest

from mvgnerf.data.camera import Camera, View, look_at
from mvgnerf.data.colmap import SparsePoints, read_model, write_model
from mvgnerf.errors import MvgnerfError


def make_views():
    cam = Camera.pinhole(64, 48, 60.0, 61.0, 32.0, 24.0)
    other = Camera(64, 48, np.array([[55.0, 0, 31.5], [0, 55.0, 24.5], [0, 0, 1]]), [0.01, -0.02, 0.001, 0.0])
    views = []
    for k in range(4):
        eye = np.array([3 * np.cos(k), 3 * np.sin(k), 1.0])
        views.append(View(f"v{k}.png", cam if k < 3 else other, look_at(eye, np.zeros(3), np.array([0, 0, 1.0]))))
    return views


@pytest.mark.parametrize("text", [False, True])
def test_model_roundtrip_keeps_cameras_poses_and_tracks(tmp_path, text):
    views = make_views()
    xyz = np.random.default_rng(0).uniform(-0.5, 0.5, size=(20, 3))
    tracks = []
    for p in xyz:
        obs = []
        for vi, v in enumerate(views[:3]):
            uv, _ = v.project(p[None])
            obs.append((vi, float(uv[0, 0]), float(uv[0, 1])))
        tracks.append(obs)
    pts = SparsePoints(xyz, np.full((20, 3), 7, np.uint8), tracks)
    write_model(tmp_path / "m", views, pts, text=text)
    rec = pycolmap.Reconstruction(str(tmp_path / "m"))
    assert rec.num_cameras() == 2 and rec.num_reg_images() == 4 and rec.num_points3D() == 20
    back, pts2 = read_model(tmp_path / "m")
    tol = 1e-12 if not text else 1e-9  # text stores 17 significant digits
    for a, b in zip(views, back):
        assert a.name == b.name
        assert np.allclose(a.camera.K, b.camera.K, atol=tol) and np.allclose(a.camera.dist, b.camera.dist, atol=tol)
        assert np.allclose(a.cam_from_world, b.cam_from_world, atol=tol)
    assert np.allclose(np.sort(pts2.xyz, axis=0), np.sort(xyz, axis=0), atol=tol)
    assert all(len(t) == 3 for t in pts2.tracks)
    # observations still project from their 3-D point
    for p, track in zip(pts2.xyz, pts2.tracks):
        for vi, u, v in track:
            uv, _ = back[vi].project(p[None])
            assert np.allclose(uv[0], [u, v], atol=1e-6)


def test_missing_model_is_a_clear_error(tmp_path):
    with pytest.raises(MvgnerfError, match="holds no COLMAP model"):
        read_model(tmp_path)


def test_colmap_dense_pixels_shift_principal_point_and_tracks():
    from mvgnerf.data.colmap import to_colmap_dense_pixels

    views = make_views()
    p = np.array([[0.1, -0.2, 0.3]])
    uv, _ = views[3].project(p)
    pts = SparsePoints(p, np.zeros((1, 3), np.uint8), [[(3, float(uv[0, 0]), float(uv[0, 1]))]])
    moved, moved_pts = to_colmap_dense_pixels(views, pts)
    # COLMAP's dense pixel (col, row) is our (col + 0.5, row + 0.5)
    uv_moved, _ = moved[3].project(p)
    assert np.allclose(uv_moved, uv - 0.5)
    assert np.allclose(moved_pts.tracks[0][0][1:], uv[0] - 0.5)
    assert np.array_equal(moved[3].camera.dist, views[3].camera.dist)


def test_colmap_dense_pixels_of_smaller_maps_are_half_a_map_pixel_off():
    """COLMAP scales the moved K to the map's size (fusion.cc); the ray through its map
    pixel (col, row) must be ours through (col + 0.5, row + 0.5) of the resized camera."""
    from mvgnerf.data.colmap import to_colmap_dense_pixels

    views = make_views()[:3]
    sizes = {views[1].name: (16, 12)}  # a quarter of 64x48
    moved, _ = to_colmap_dense_pixels(views, None, sizes)
    s = np.diag([16 / 64, 12 / 48, 1.0])
    colmap_K = s @ moved[1].camera.K  # what COLMAP computes for the map
    ours = views[1].camera.resized(16, 12).K
    for col, row in [(0, 0), (3, 7), (15, 11)]:
        assert np.allclose(np.linalg.solve(colmap_K, [col, row, 1.0]), np.linalg.solve(ours, [col + 0.5, row + 0.5, 1.0]))
    assert np.allclose(moved[0].camera.K, to_colmap_dense_pixels(views)[0][0].camera.K)  # full-size maps: -0.5 px
