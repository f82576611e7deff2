"""The MVG-NeRF loss terms on hand-computed cases."""

from __future__ import annotations

import pytest
import torch

from mvgnerf.nerf.losses import METHODS, huber, mvg_losses, psnr, ray_confidence


def test_huber_matches_torch():
    x = torch.linspace(-1, 1, 41)
    ref = torch.nn.functional.huber_loss(x, torch.zeros_like(x), reduction="none", delta=0.3)
    assert torch.allclose(huber(x, 0.3), ref)


def _case():
    pred = {
        "rgb": torch.tensor([[0.5, 0.5, 0.5], [0.0, 0.0, 0.0]]),
        "depth": torch.tensor([2.0, 1.0]),
        "normal": torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]]),
    }
    batch = {
        "rgb": torch.tensor([[0.5, 0.5, 0.2], [0.0, 0.3, 0.0]]),
        "depth": torch.tensor([2.01, 1.5]),  # errors 0.01 (quadratic) and 0.5 (linear)
        "normal": torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.6, -0.8]]),
        "confidence": torch.tensor([1.0, 0.5]),
    }
    return pred, batch


def test_loss_values_by_hand():
    pred, batch = _case()
    d = 0.05
    out = mvg_losses(pred, batch, METHODS["mvg-nerf"], lambda_geom=0.1, delta_depth=d, delta_normal=0.1)
    rgb = (0.3**2 + 0.3**2) / 6
    depth = (1.0 * 0.5 * 0.01**2 + 0.5 * d * (0.5 - d / 2)) / 2
    normal = (0.0 + 0.5 * (0.1 * (0.6 - 0.05) + 0.1 * (0.2 - 0.05))) / 2  # both components beyond δ
    assert out["rgb"].item() == pytest.approx(rgb)
    assert out["depth"].item() == pytest.approx(depth)
    assert out["normal"].item() == pytest.approx(normal)
    assert out["total"].item() == pytest.approx(rgb + 0.1 * (depth + normal))
    assert psnr(out["rgb"]) == pytest.approx(-10 * torch.log10(torch.tensor(rgb)).item())


def test_methods_choose_their_terms_and_confidence():
    pred, batch = _case()
    assert set(mvg_losses(pred, batch, METHODS["nerf"])) == {"rgb", "total"}
    assert set(mvg_losses(pred, batch, METHODS["nerf-depth"])) == {"rgb", "depth", "total"}
    full = mvg_losses(pred, batch, METHODS["mvg-nerf"])
    noconf = mvg_losses(pred, batch, METHODS["mvg-nerf-noconf"])
    assert noconf["depth"] > full["depth"]  # c = 1 instead of 0.5 on the large error
    c = ray_confidence(METHODS["mvg-nerf-noconf"], torch.tensor([1.0, 0.0, float("nan")]), torch.tensor([0.2, 0.9, 0.9]))
    assert c.tolist() == [1.0, 0.0, 0.0]  # no prior, no weight


def test_rays_without_priors_contribute_nothing():
    pred, batch = _case()
    batch["depth"] = torch.zeros(2)
    out = mvg_losses(pred, batch, METHODS["mvg-nerf"])
    assert out["depth"].item() == 0.0 and out["normal"].item() == 0.0
    batch["depth"] = torch.tensor([2.01, 1.5])
    batch["normal"] = torch.zeros(2, 3)  # no normal estimate: no normal term
    assert mvg_losses(pred, batch, METHODS["mvg-nerf"])["normal"].item() == 0.0


def test_geometric_gradients_reach_depth_and_normals():
    pred, batch = _case()
    pred = {k: v.clone().requires_grad_(True) for k, v in pred.items()}
    mvg_losses(pred, batch, METHODS["mvg-nerf"])["total"].backward()
    assert pred["depth"].grad.abs().sum() > 0 and pred["normal"].grad.abs().sum() > 0
