import numpy as np
import pytest

from mvgnerf.data.images import resize_image


def test_resize_image_averages_each_footprint():
    rgb = np.random.default_rng(0).random((6, 8, 3)).astype(np.float32)
    out = resize_image(rgb, 4, 3)
    assert out.shape == (3, 4, 3) and out.dtype == np.float32
    assert np.allclose(out, rgb.reshape(3, 2, 4, 2, 3).mean(axis=(1, 3)), atol=1e-6)
    grey = rgb[..., 0]
    assert np.allclose(resize_image(grey, 2, 2), grey.reshape(2, 3, 2, 4).mean(axis=(1, 3)), atol=1e-6)
    assert resize_image(rgb, 8, 6) is rgb


@pytest.mark.parametrize("size", [(5, 3), (7, 4)])
def test_resize_image_keeps_a_constant_and_the_mean(size):
    rgb = np.full((9, 13, 3), 0.25, np.float32)
    assert np.allclose(resize_image(rgb, *size), 0.25, atol=1e-6)
    ramp = np.tile(np.linspace(0, 1, 13, dtype=np.float32), (9, 1))
    assert abs(resize_image(ramp, *size).mean() - ramp.mean()) < 0.02
