"""Rays and camera paths of the NeRF stage (:mod:`mvgnerf.nerf.data`)."""

from __future__ import annotations

import numpy as np
import pytest

from mvgnerf.data.camera import Camera, View, look_at
from mvgnerf.data.normalization import Normalization
from mvgnerf.nerf.data import orbit_path


@pytest.mark.parametrize("span_deg, full", [(60.0, False), (200.0, False), (360.0, True)])
def test_orbit_stays_within_the_arc_the_cameras_span(span_deg, full):
    """Cameras on an arc of ``span_deg`` (360: all around): the orbit's azimuths cover that
    arc and nothing outside it, at the cameras' distance."""
    n = 12
    phis = np.radians(30 + span_deg * np.arange(n) / (n if full else n - 1))
    eyes = np.stack([4 * np.cos(phis), 4 * np.sin(phis), np.full(n, 1.0)], 1)
    cam = Camera.pinhole(64, 48, 60.0, 60.0, 32.0, 24.0)
    views = [View(f"{k}.png", cam, look_at(e, np.zeros(3), np.array([0, 0, 1.0]))) for k, e in enumerate(eyes)]
    norm = Normalization(center=np.zeros(3), scale=1.0, box_min=-np.ones(3), box_max=np.ones(3))
    poses = orbit_path(views, norm, 9)
    centers = np.stack([-p[:, :3].T @ p[:, 3] for p in poses])
    assert np.allclose(np.linalg.norm(centers[:, :2], axis=1), np.linalg.norm(eyes[0, :2]), rtol=0.02)
    az = np.degrees(np.arctan2(centers[:, 1], centers[:, 0])) % 360
    if full:
        assert np.ptp(np.sort(az)) > 300
    else:
        assert np.all((az >= 30 - 1) & (az <= 30 + span_deg + 1)), az
        assert np.ptp(az) > span_deg - 2


def test_view_maps_puts_each_views_rays_back_in_its_pixels():
    import torch

    from mvgnerf.nerf.data import view_maps

    a = torch.arange(6.0).reshape(2, 3)  # view 0: 2x3
    b = torch.arange(4.0).reshape(2, 2) + 10  # view 1: 2x2
    values = torch.cat([a.reshape(-1), b.reshape(-1)])
    view = torch.tensor([0] * 6 + [1] * 4)
    maps = view_maps(values, view, [(2, 3), (2, 2)])
    assert maps.shape == (2, 2, 3)
    assert torch.equal(maps[0], a) and torch.equal(maps[1, :, :2], b) and (maps[1, :, 2] == 0).all()
