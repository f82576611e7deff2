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
    rgb = (0.3**2 + 0.3**2) / 2  # summed over channels, averaged over the two rays
    depth = (1.0 * 0.5 * 0.01**2 + 0.5 * d * (0.5 - d / 2)) / 2
    normal = (0.0 + 0.5 * (0.1 * (0.6 - 0.05) + 0.1 * (0.2 - 0.05))) / 2  # both components beyond δ
    assert out["rgb"].item() == pytest.approx(rgb)
    assert out["depth"].item() == pytest.approx(depth)
    assert out["normal"].item() == pytest.approx(normal)
    assert out["total"].item() == pytest.approx(rgb + 0.1 * (depth + normal))
    assert out["mse"].item() == pytest.approx(rgb / 3)
    assert psnr(out["mse"]) == pytest.approx(-10 * torch.log10(torch.tensor(rgb / 3)).item())


def _paper_sums(pred, batch, lambda_geom, d_depth, d_normal):
    """The paper's loss as written, term by term, with explicit loops over rays:
    ``Σ_r ||C - Ĉ||²``, ``Σ_r c Huber(D - D̂)``, ``Σ_r c Σ_k Huber(N_k - N̂_k)``."""
    def hub(x, d):
        return 0.5 * x * x if abs(x) <= d else d * (abs(x) - 0.5 * d)

    rgb = depth = normal = 0.0
    for r in range(len(batch["rgb"])):
        rgb += sum((float(pred["rgb"][r, k]) - float(batch["rgb"][r, k])) ** 2 for k in range(3))
        c = float(batch["confidence"][r])
        depth += c * hub(float(batch["depth"][r]) - float(pred["depth"][r]), d_depth)
        normal += c * sum(hub(float(batch["normal"][r, k]) - float(pred["normal"][r, k]), d_normal) for k in range(3))
    return rgb, lambda_geom * (depth + normal)


def test_term_ratio_is_the_papers():
    """λ_geom weighs geometry against colour as in the paper's sums: the ratio of the
    weighted geometric terms to the colour term is the paper's, on a hand-made batch
    and on the same rays repeated (the means do not depend on the batch size)."""
    pred, batch = _case()
    for reps in (1, 5):
        p = {k: v.repeat(reps, *([1] * (v.dim() - 1))) for k, v in pred.items()}
        b = {k: v.repeat(reps, *([1] * (v.dim() - 1))) for k, v in batch.items()}
        out = mvg_losses(p, b, METHODS["mvg-nerf"], lambda_geom=0.1, delta_depth=0.05, delta_normal=0.1)
        rgb, geom = _paper_sums(p, b, 0.1, 0.05, 0.1)
        ratio = (out["total"] - out["rgb"]).item() / out["rgb"].item()
        assert ratio == pytest.approx(geom / rgb, rel=1e-5)
        assert out["rgb"].item() == pytest.approx(rgb / (2 * reps), rel=1e-6)


def test_methods_choose_their_terms_and_confidence():
    pred, batch = _case()
    assert set(mvg_losses(pred, batch, METHODS["nerf"])) == {"rgb", "mse", "total"}
    assert set(mvg_losses(pred, batch, METHODS["nerf-depth"])) == {"rgb", "mse", "depth", "total"}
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


def test_mvg_sdf_adds_the_weighted_eikonal_term_to_mvg_nerfs():
    pred, batch = _case()
    base = mvg_losses(pred, batch, METHODS["mvg-nerf"], lambda_geom=0.1)
    pred["eikonal"] = torch.tensor(0.7)
    sdf = mvg_losses(pred, batch, METHODS["mvg-sdf"], lambda_geom=0.1, lambda_eikonal=0.05)
    assert sdf["eikonal"].item() == pytest.approx(0.7)
    assert sdf["total"].item() == pytest.approx(base["total"].item() + 0.05 * 0.7)
    assert "eikonal" not in mvg_losses(pred, batch, METHODS["mvg-nerf"], lambda_eikonal=0.05)
    assert METHODS["mvg-sdf"].priors == METHODS["mvg-nerf"].priors


def test_free_space_term_weighs_the_mass_in_front_by_confidence():
    pred, batch = _case()
    base = mvg_losses(pred, batch, METHODS["mvg-nerf"], lambda_geom=0.1)
    pred["free_mass"] = torch.tensor([0.4, 0.2])
    out = mvg_losses(pred, batch, METHODS["mvg-nerf"], lambda_geom=0.1, lambda_free=0.5)
    free = (1.0 * 0.4 + 0.5 * 0.2) / 2  # c = 1 and 0.5
    assert out["free"].item() == pytest.approx(free)
    assert out["total"].item() == pytest.approx(base["total"].item() + 0.5 * free)
    assert "free" not in mvg_losses(pred, batch, METHODS["nerf"], lambda_free=0.5)  # no depth prior
    assert "free" not in mvg_losses(pred, batch, METHODS["mvg-nerf"])  # off
    batch["depth"] = torch.tensor([0.0, 1.5])  # no prior on the first ray: no weight
    assert mvg_losses(pred, batch, METHODS["mvg-nerf"], lambda_free=0.5)["free"].item() == pytest.approx(0.5 * 0.2 / 2)
