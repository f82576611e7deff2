import numpy as np

from mvgnerf.data.camera import Camera, View, invert_rigid
from mvgnerf.data.normalization import Normalization


def test_box_maps_into_unit_cube_and_back():
    n = Normalization.from_box(np.array([-1.0, 2.0, 0.0]), np.array([3.0, 4.0, 1.0]))
    corners = np.array([[-1.0, 2.0, 0.0], [3.0, 4.0, 1.0]])
    x = n.nerf_from_world_points(corners)
    assert np.allclose(x, [[-1, -0.5, -0.25], [1, 0.5, 0.25]])
    assert np.allclose(n.world_from_nerf_points(x), corners)
    h = np.c_[corners, np.ones(2)] @ n.matrix.T
    assert np.allclose(h[:, :3], x)
    assert Normalization.from_dict(n.to_dict()).to_dict() == n.to_dict()


def test_cam_from_nerf_projects_like_cam_from_world_with_scaled_depth():
    rng = np.random.default_rng(0)
    n = Normalization.from_box(np.array([-2.0, -2, -2]), np.array([6.0, 2, 2]))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    pose = np.c_[q, [0.3, -0.2, 9.0]]
    cam = Camera.pinhole(100, 100, 80, 80, 50, 50)
    x = rng.normal(size=(20, 3))
    uv_w, z_w = View("a", cam, pose).project(x)
    uv_n, z_n = View("a", cam, n.cam_from_nerf(pose)).project(n.nerf_from_world_points(x))
    assert np.allclose(uv_w, uv_n)
    assert np.allclose(z_n, n.scale * z_w)
    # the camera centre maps like any point
    assert np.allclose(invert_rigid(n.cam_from_nerf(pose))[:, 3], n.nerf_from_world_points(View("a", cam, pose).center))


def test_from_points_ignores_outliers():
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform(-1, 1, size=(10000, 3)), [[1000.0, 1000.0, 1000.0]] * 5])
    n = Normalization.from_points(pts, margin=0.0)
    assert np.all(n.box_max < 1.01) and np.all(n.box_min > -1.01)
