"""Colour panels: the colour maps' anchors and orderings, and figure layout."""

import numpy as np

from mvgnerf.data.preview import compose, confidence_panel, depth_panel, normal_panel, turbo


def test_turbo_runs_from_dark_through_blue_to_dark_red():
    lo, blue, hi = turbo(np.array([0.0, 0.15, 1.0]))
    assert lo.max() < 0.2 and hi.sum() < 1.0  # both ends dark
    assert blue[2] > 0.8 and blue[2] > blue[0] and blue[2] > blue[1]
    assert hi[0] > hi[1] and hi[0] > hi[2]  # red end


def test_depth_panel_near_is_red_far_is_blue_and_missing_is_black():
    depth = np.array([[1.0, 2.0, 3.0, 0.0]])  # inverse depth maps them to 1, 1/3, 1/9
    p = depth_panel(depth, lo=1.0, hi=4.0)
    assert p[0, 0, 0] > p[0, 0, 2]  # nearest: red
    assert p[0, 2, 2] > p[0, 2, 0]  # far: blue
    np.testing.assert_array_equal(p[0, 3], 0.0)


def test_normal_panel_camera_facing_normal_is_blue():
    n = np.zeros((1, 2, 3))
    n[0, 0] = (0.0, 0.0, -1.0)  # towards the camera (OpenCV: camera looks along +z)
    p = normal_panel(n)
    np.testing.assert_allclose(p[0, 0], (0.5, 0.5, 1.0))
    np.testing.assert_array_equal(p[0, 1], 0.0)


def test_confidence_panel_is_grey_and_clipped():
    p = confidence_panel(np.array([[0.0, 0.25, 1.5, np.nan]]))
    np.testing.assert_allclose(p[0, :, 0], (0.0, 0.25, 1.0, 0.0))
    np.testing.assert_array_equal(p[..., 0], p[..., 2])


def test_compose_puts_panels_side_by_side_with_gaps():
    a, b = np.zeros((3, 2, 3)), np.ones((3, 5))
    out = compose([a, b], gap=4)
    assert out.shape == (3, 2 + 4 + 5, 3)
    np.testing.assert_array_equal(out[:, 2:6], 1.0)
