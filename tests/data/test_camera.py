import numpy as np
import pytest
import torch

from mvgnerf.data.camera import (
    Camera,
    View,
    backproject_depth,
    compose_rigid,
    generate_rays,
    invert_rigid,
    look_at,
    pixel_centers,
    project_points,
    rays_from_pixels,
    transform_points,
)


def random_pose(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return np.concatenate([q, rng.normal(size=(3, 1))], axis=1)


def test_pixel_centers_follow_colmap_convention():
    uv = pixel_centers(2, 3)
    assert uv.shape == (2, 3, 2)
    assert torch.equal(uv[0, 0], torch.tensor([0.5, 0.5]))
    assert torch.equal(uv[1, 2], torch.tensor([2.5, 1.5]))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rays_reproject_to_their_pixel_with_t_as_z_depth(dtype):
    rng = np.random.default_rng(0)
    pose = random_pose(rng)
    K = torch.tensor([[300.0, 0.0, 161.0], [0.0, 310.0, 119.0], [0.0, 0.0, 1.0]], dtype=dtype)
    P = torch.tensor(pose, dtype=dtype)
    o, d = generate_rays(K, P, 24, 32)
    assert o.dtype == dtype and o.shape == (24, 32, 3)
    t = torch.rand(24, 32, dtype=dtype) * 5 + 0.5
    x = o + d * t[..., None]
    uv, z = project_points(x, K, P)
    tol = 1e-3 if dtype == torch.float32 else 1e-9
    assert torch.allclose(uv, pixel_centers(24, 32, dtype=dtype), atol=tol)
    assert torch.allclose(z, t, rtol=tol)


def test_generate_rays_matches_per_pixel_brute_force():
    rng = np.random.default_rng(1)
    pose = random_pose(rng)
    K = np.array([[200.0, 0.0, 50.0], [0.0, 180.0, 40.0], [0.0, 0.0, 1.0]])
    o, d = generate_rays(torch.tensor(K), torch.tensor(pose), 5, 7)
    R, t = pose[:, :3], pose[:, 3]
    for i in range(5):
        for j in range(7):
            d_ref = R.T @ np.linalg.inv(K) @ np.array([j + 0.5, i + 0.5, 1.0])
            assert np.allclose(d[i, j].numpy(), d_ref, atol=1e-12)
            assert np.allclose(o[i, j].numpy(), -R.T @ t, atol=1e-12)


def test_rays_with_skew_invert_camera_projection():
    cam = Camera(64, 48, np.array([[100.0, 0.7, 30.0], [0.0, 90.0, 25.0], [0.0, 0.0, 1.0]]))
    uv = torch.tensor([[3.5, 4.5], [60.2, 40.1], [32.0, 24.0]], dtype=torch.float64)
    o, d = rays_from_pixels(uv, torch.tensor(cam.K), torch.tensor(np.eye(3, 4)))
    assert np.allclose(cam.project(d.numpy()), uv.numpy(), atol=1e-12)


def test_backproject_depth_gives_points_at_that_depth():
    rng = np.random.default_rng(2)
    pose = random_pose(rng)
    K = torch.tensor([[50.0, 0.0, 8.0], [0.0, 50.0, 6.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    depth = torch.rand(12, 16, dtype=torch.float64) + 1
    x = backproject_depth(depth, K, torch.tensor(pose))
    x_cam = transform_points(pose, x.reshape(-1, 3).numpy())
    assert np.allclose(x_cam[:, 2], depth.numpy().ravel())


def test_rigid_helpers_and_look_at():
    rng = np.random.default_rng(3)
    a, b = random_pose(rng), random_pose(rng)
    x = rng.normal(size=(10, 3))
    assert np.allclose(transform_points(compose_rigid(a, b), x), transform_points(a, transform_points(b, x)))
    assert np.allclose(transform_points(invert_rigid(a), transform_points(a, x)), x)
    eye, target = np.array([3.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0])
    P = look_at(eye, target, np.array([0.0, 0.0, 1.0]))
    view = View("a.png", Camera.pinhole(10, 10, 5, 5, 5, 5), P)
    assert np.allclose(view.center, eye)
    assert np.isclose(np.linalg.det(P[:, :3]), 1.0)
    # the target projects to the principal point, and world-up points up in the image (-v)
    uv, z = view.project(np.array([target, target + [0, 0, 0.1]]))
    assert np.allclose(uv[0], [5, 5]) and z[0] > 0
    assert uv[1, 1] < uv[0, 1]


def test_distortion_matches_pycolmap_opencv_model():
    cam = Camera(640, 480, np.array([[500.0, 0, 321.0], [0, 505.0, 239.0], [0, 0, 1]]), [0.05, -0.08, 0.001, -0.0005])
    pc = cam.to_pycolmap()
    assert pc.model.name == "OPENCV"
    x = np.random.default_rng(4).uniform([-0.5, -0.4, 1.0], [0.5, 0.4, 3.0], size=(50, 3))
    ref = np.asarray(pc.img_from_cam(x))
    assert np.allclose(cam.project(x), ref, atol=1e-9)
    back = Camera.from_pycolmap(pc)
    assert np.array_equal(back.K, cam.K) and np.array_equal(back.dist, cam.dist)


def test_camera_with_k3_and_pinhole_roundtrip_through_pycolmap():
    cam = Camera(100, 80, np.array([[90.0, 0, 50], [0, 91.0, 40], [0, 0, 1]]), [0.01, 0.02, 0.0, 0.0, 0.003])
    pc = cam.to_pycolmap()
    assert pc.model.name == "FULL_OPENCV"
    x = np.random.default_rng(5).uniform([-0.4, -0.4, 1.0], [0.4, 0.4, 2.0], size=(20, 3))
    assert np.allclose(cam.project(x), np.asarray(pc.img_from_cam(x)), atol=1e-9)
    pin = cam.as_pinhole()
    assert pin.is_pinhole and pin.to_pycolmap().model.name == "PINHOLE"


def test_skewed_camera_refuses_pycolmap():
    from mvgnerf.errors import MvgnerfError

    cam = Camera(10, 10, np.array([[10.0, 0.1, 5], [0, 10, 5], [0, 0, 1]]))
    with pytest.raises(MvgnerfError, match="skew"):
        cam.to_pycolmap()


def test_capped_size_rounds_as_colmap_and_keeps_small_images():
    from mvgnerf.data.camera import capped_size

    assert capped_size(800, 600, 640) == (640, 480)
    assert capped_size(1600, 1200, 640) == (640, 480)
    assert capped_size(1080, 1920, 640) == (360, 640)
    assert capped_size(333, 250, 100) == (100, 75)  # 75.07 rounds down
    assert capped_size(1280, 853, 640) == (640, 427)  # 426.5: halves away from zero, as std::round
    assert capped_size(1920, 1080, 1000) == (1000, 563)  # 562.5 in float32, as COLMAP computes it
    assert capped_size(320, 240, 640) == (320, 240)  # never enlarged
    assert capped_size(320, 240, 0) == (320, 240)  # 0: no cap


def test_resized_camera_sees_each_point_at_the_scaled_pixel():
    """A point at pixel (u, v) of the image is at (u sx, v sy) of the resized image: the
    corner-origin convention makes the pixel footprints nest exactly."""
    from mvgnerf.data.camera import resized_view
    from mvgnerf.errors import MvgnerfError

    cam = Camera.pinhole(800, 600, 700.0, 710.0, 401.3, 298.2)
    view = View("a.png", cam, look_at(np.array([0.0, -3.0, 1.0]), np.zeros(3), np.array([0.0, 0.0, 1.0])))
    small = resized_view(view, 200)
    assert (small.camera.width, small.camera.height) == (200, 150)
    pts = np.random.default_rng(0).uniform(-1, 1, (50, 3))
    uv, z = view.project(pts)
    uv_s, z_s = small.project(pts)
    assert np.allclose(uv_s, uv * [200 / 800, 150 / 600]) and np.allclose(z_s, z)
    # the centre of small pixel (0, 0) is the centre of the 4x4 block of big pixels it covers
    assert np.allclose(uv_s, uv / 4) and resized_view(view, 800) is view
    with pytest.raises(MvgnerfError, match="pinhole"):
        Camera(800, 600, cam.K, [0.1, 0, 0, 0]).resized(400, 300)
