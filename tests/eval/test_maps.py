"""Depth and normal map errors against analytic perturbations of a ground truth."""

import numpy as np
import pytest

from mvgnerf.eval.maps import map_errors, pool_map_errors


def _rotate_x(n: np.ndarray, deg: float) -> np.ndarray:
    a = np.radians(deg)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    return n @ R.T


def test_scaled_depth_and_rotated_normals_give_their_analytic_errors():
    gt = np.full((4, 5), 2.0)
    gt[0, 0] = 0.0  # no surface there
    pred = gt * 1.02
    pred[1, 1] = 0.0  # no estimate there
    n_gt = np.zeros((4, 5, 3))
    n_gt[..., 2] = -1.0
    r = pool_map_errors([map_errors(pred, gt, _rotate_x(n_gt, 10.0), n_gt)])
    assert r["depth_mae"] == pytest.approx(0.04)
    assert r["depth_rel_median"] == pytest.approx(0.02)
    assert r["depth_within_1pct"] == 0.0
    assert r["normal_deg"] == pytest.approx(10.0)
    assert r["coverage"] == pytest.approx(18 / 19)


def test_pooling_weighs_pixels_not_views():
    a = map_errors(np.full((1, 3), 1.1), np.ones((1, 3)))  # 3 pixels, error 0.1
    b = map_errors(np.full((1, 1), 1.4), np.ones((1, 1)))  # 1 pixel, error 0.4
    r = pool_map_errors([a, b])
    assert r["depth_mae"] == pytest.approx((3 * 0.1 + 0.4) / 4)
    assert r["normal_deg"] is None


def test_nothing_valid_gives_none_not_nan():
    r = pool_map_errors([map_errors(np.zeros((2, 2)), np.ones((2, 2)))])
    assert r["depth_mae"] is None and r["coverage"] == 0.0


def test_maps_of_different_sizes_are_refused():
    with pytest.raises(ValueError):
        map_errors(np.ones((2, 2)), np.ones((2, 3)))
