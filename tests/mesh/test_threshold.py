"""``--threshold auto``: the density where camera rays become half opaque."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mvgnerf.errors import MvgnerfError
from mvgnerf.mesh import auto_threshold, extract_mesh
from mvgnerf.mesh.threshold import ray_box_intersection

BOX = (-np.ones(3), np.ones(3))


def rays_at_center(count: int = 64, distance: float = 3.0, seed: int = 0):
    """Rays from random points on a sphere of radius ``distance``, aimed at the origin."""
    d = np.random.default_rng(seed).normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origins = torch.as_tensor(distance * d, dtype=torch.float32)
    return origins, -origins * 0.5  # any length: directions are normalised inside


def test_ray_box_intersection():
    o = torch.tensor([[-3.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-3.0, 5.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    near, far, hit = ray_box_intersection(o, d, -torch.ones(3), torch.ones(3))
    assert hit.tolist() == [True, True, False]
    assert near[:2].tolist() == [2.0, 0.0] and far[:2].tolist() == [4.0, 1.0]


def test_step_gives_its_height():
    height, r = 300.0, 0.5
    density = lambda x: torch.where(x.norm(dim=-1) < r, height, 0.0)  # noqa: E731
    info = auto_threshold(density, *rays_at_center(), *BOX, num_samples=512)
    assert info["threshold"] == pytest.approx(height)
    assert info["rays_crossing"] == info["rays"] == 64


def test_ramp_gives_the_half_opacity_level():
    # sigma = k (r - |x|) inside: from the surface, optical depth k s^2 / 2 = ln 2 at
    # s* = sqrt(2 ln 2 / k), where sigma = k s* = sqrt(2 k ln 2)
    k, r = 2000.0, 0.5
    density = lambda x: (k * (r - x.norm(dim=-1))).clamp_min(0.0)  # noqa: E731
    info = auto_threshold(density, *rays_at_center(), *BOX, num_samples=1024)
    expected = math.sqrt(2 * k * math.log(2))
    assert info["threshold"] == pytest.approx(expected, rel=0.02)
    # and the mesh at that level is the sphere of the rendered (median) depth
    v, _ = extract_mesh(density, *BOX, resolution=64, threshold=info["threshold"])
    s_star = math.sqrt(2 * math.log(2) / k)
    assert np.abs(np.linalg.norm(v, axis=1) - (r - s_star)).max() < 2e-3


def test_missing_rays_are_ignored_and_empty_is_an_error():
    density = lambda x: torch.where(x.norm(dim=-1) < 0.3, 100.0, 0.0)  # noqa: E731
    o, d = rays_at_center(32)
    miss_o = torch.tensor([[-3.0, 0.9, 0.9]]).repeat(16, 1)  # passes the box corner, far from the ball
    miss_d = torch.tensor([[1.0, 0.0, 0.0]]).repeat(16, 1)
    info = auto_threshold(density, torch.cat([o, miss_o]), torch.cat([d, miss_d]), *BOX)
    assert info["rays"] == 48 and info["rays_crossing"] == 32
    assert info["threshold"] == pytest.approx(100.0)
    with pytest.raises(MvgnerfError, match="half opaque"):
        auto_threshold(lambda x: torch.zeros(x.shape[0]), o, d, *BOX)
