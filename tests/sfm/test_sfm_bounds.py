"""Scene bounds on synthetic captures with known answers."""

from __future__ import annotations

import numpy as np

from mvgnerf.data.camera import Camera, View, look_at
from mvgnerf.sfm.bounds import axes_convergence, camera_axes, estimate_bounds

CAM = Camera.pinhole(320, 240, 300.0, 300.0, 160.0, 120.0)


def _ring(n: int = 24, radius: float = 4.0, height: float = 1.5) -> list[View]:
    views = []
    for i, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False)):
        eye = np.array([radius * np.cos(a), radius * np.sin(a), height])
        views.append(View(f"{i:03d}.png", CAM, look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0]))))
    return views


def _forward(n: int = 12) -> list[View]:
    rng = np.random.default_rng(1)
    views = []
    for i in range(n):
        eye = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), 0.0])
        target = eye + np.array([0.0, 0.0, 10.0])
        views.append(View(f"{i:03d}.png", CAM, look_at(eye, target, np.array([0.0, -1.0, 0.0]))))
    return views


def _inside(norm, xyz: np.ndarray) -> np.ndarray:
    return np.all((xyz >= norm.box_min) & (xyz <= norm.box_max), axis=1)


def test_axes_meeting_point_is_exact():
    views = _ring()
    centers, axes = camera_axes(views)
    point, spread = axes_convergence(centers, axes)
    np.testing.assert_allclose(point, 0.0, atol=1e-9)
    assert spread > 0.1


def test_object_capture_box_holds_the_object_not_the_room():
    rng = np.random.default_rng(0)
    obj = rng.uniform(-0.5, 0.5, (2000, 3))  # the object, 1 unit across
    walls = rng.uniform(-1, 1, (300, 3)) * 3 + np.array([0, 0, 0])  # clutter around
    walls = walls[np.linalg.norm(walls, axis=1) > 2.0] * 4.0  # far outside the camera ring (r = 4.3)
    bounds = estimate_bounds(_ring(), np.concatenate([obj, walls]))
    assert bounds.capture == "object"
    assert _inside(bounds.normalization, obj).mean() > 0.97
    assert _inside(bounds.normalization, walls).mean() < 0.05
    size = bounds.normalization.box_max - bounds.normalization.box_min
    assert np.all(size < 1.6)


def test_forward_capture_box_drops_far_background():
    rng = np.random.default_rng(0)
    scene = np.column_stack([rng.uniform(-1, 1, 3000), rng.uniform(-0.7, 0.7, 3000), rng.uniform(2.0, 4.0, 3000)])
    sky = np.column_stack([rng.uniform(-200, 200, 500), rng.uniform(-150, 150, 500), rng.uniform(400, 600, 500)])
    bounds = estimate_bounds(_forward(), np.concatenate([scene, sky]))
    assert bounds.capture == "forward"
    assert _inside(bounds.normalization, scene).mean() > 0.95
    assert not _inside(bounds.normalization, sky).any()
    assert bounds.normalization.box_max[2] < 10


def test_sphere_hint_is_cut_to_the_points_inside_it():
    rng = np.random.default_rng(0)
    obj = rng.uniform(-0.5, 0.5, (2000, 3))  # the object, 1 unit across, in a generous sphere of radius 2
    far = rng.uniform(-1, 1, (300, 3)) + np.array([0.0, 0.0, 3.5])  # points outside the sphere: not used
    hint = {"center": [0.0, 0.0, 0.0], "radius": 2.0}
    bounds = estimate_bounds(_ring(), np.concatenate([obj, far]), hint)
    norm = bounds.normalization
    assert _inside(norm, obj).mean() > 0.97 and not _inside(norm, far).any()
    # the points' percentile box (1-99 %: 0.98 units, +10 % each side): 1.18 a side, inside the sphere's 4
    np.testing.assert_allclose(norm.box_max - norm.box_min, 0.98 * 1.2, atol=0.01)
    assert bounds.method.startswith("percentiles") and "sphere" in bounds.method
    # points off to one side of the sphere: their box is cut to the sphere's
    side = rng.uniform(-0.5, 0.5, (2000, 3)) * np.array([1.0, 1.0, 0.2]) + np.array([1.8, 0.0, 0.0])
    cut = estimate_bounds(_ring(), side[np.linalg.norm(side, axis=1) <= 2.0], hint).normalization
    assert cut.box_max[0] == 2.0 and cut.box_min[0] > 1.0


def test_sphere_hint_without_points_inside_is_the_box():
    hint = {"center": [1.0, 2.0, 3.0], "radius": 0.5}
    bounds = estimate_bounds(_ring(), np.zeros((100, 3)), hint)
    np.testing.assert_allclose(bounds.normalization.box_min, [0.5, 1.5, 2.5])
    np.testing.assert_allclose(bounds.normalization.center, [1.0, 2.0, 3.0])
    assert bounds.method.startswith("sphere")


def test_without_points_object_box_is_centred_on_the_meeting_point():
    bounds = estimate_bounds(_ring(), None)
    np.testing.assert_allclose(bounds.normalization.center, 0.0, atol=1e-9)
    half = (bounds.normalization.box_max - bounds.normalization.box_min) / 2
    np.testing.assert_allclose(half, np.hypot(4.0, 1.5) * 160 / 300)  # r tan(half fov): fills the image
