"""The paper's configuration trained: `mvgnerf train --preset paper --method mvg-nerf`.

The vanilla 8x256 field with 64 + 128 samples, the normals of every sample, λ_geom 0.1
and no background model, on the tiny scene (32 rays a step instead of 1,024, for time).
References written here from the paper's equations, not from the code under test:

* ``L = L_rgb + L_rgb,coarse + λ (mean_r c Huber(D - D̂) + mean_r c Σ_k Huber(N_k - N̂_k))``
  with ``c`` the confidence where the MVS depth exists (and, for the normal term, where
  the normal map has one), Huber from ``torch.nn.functional.huber_loss``;
* ``D̂ = Σ_i w_i t_i`` and ``N̂ = R Σ_i w_i n_i`` over every sample of the ray, with
  ``n = -∇σ / |∇σ|`` by central differences of the field's density;
* the trainer's gradient is that loss's gradient, and each term reaches only the
  parameters it depends on: the geometric terms the fine field's density MLP, never
  its colour branch nor the coarse field (whose weights only place the fine samples);
* the normal term's gradient against a central finite difference in float64.
"""

from __future__ import annotations

import json
import shutil

import pytest
import torch
import torch.nn.functional as F

from mvgnerf.nerf.train import TrainConfig, _Run, run_train

BATCH = 32


def paper_config(ws, **kw) -> TrainConfig:
    return TrainConfig.from_preset("paper", workspace=ws, method="mvg-nerf", batch_rays=BATCH, eval_views=0,
                                   progress=False, **kw)


def prepared(tiny_scene, ws) -> _Run:
    """The trainer's state, its field given density: at initialisation NeRF's density is
    zero nearly everywhere (ReLU of a negative output), and so is every normal."""
    shutil.copytree(tiny_scene, ws)
    run = _Run(paper_config(ws, steps=3))
    run.prepare()
    with torch.no_grad():
        for field in (run.model.coarse, run.model.field):
            field.sigma_head.bias.fill_(2.0)
    return run


@pytest.fixture(scope="module")
def paper_run(tiny_scene, tmp_path_factory):
    return prepared(tiny_scene, tmp_path_factory.mktemp("paper") / "ws")


def render_with_samples(model, batch, generator, normal_rays):
    """``model.render_rays`` as the trainer calls it, with the fine samples (ray, t, w)
    the normals were summed over."""
    seen = {}
    normals = model._normals

    def spy(field, o, d, ray, t, w, *args, **kw):
        seen.update(field=field, o=o, d=d, ray=ray, t=t, w=w)
        return normals(field, o, d, ray, t, w, *args, **kw)

    model._normals = spy
    try:
        out = model.render_rays(batch["origins"], batch["directions"], train=True, generator=generator, normals=True,
                                normal_rays=normal_rays, R_cam=batch["R_cam"])
    finally:
        del model._normals
    return out, seen


def draw(run, state):
    """The trainer's batch and render for the ray stream at ``state``."""
    run.ray_generator.set_state(state)
    idx = torch.randint(0, len(run.bank), (run.batch_rays,), device=run.device, generator=run.ray_generator)
    batch = run.bank.batch(idx)
    has = torch.isfinite(batch["depth"]) & (batch["depth"] > 0)
    c = torch.where(has, batch["confidence"].nan_to_num(0.0).clamp(0, 1), torch.zeros_like(batch["depth"]))
    cn = c * (batch["normal"].norm(dim=-1) > 0.5)
    out, seen = render_with_samples(run.model, batch, run.ray_generator, cn > 0)
    return batch, c, cn, out, seen


def reference_terms(run, batch, c, cn, out) -> dict[str, torch.Tensor]:
    cfg = run.config
    rgb = ((out["rgb"] - batch["rgb"]) ** 2).sum(-1).mean()
    rgb_coarse = ((out["rgb_coarse"] - batch["rgb"]) ** 2).sum(-1).mean()
    depth = (c * F.huber_loss(out["depth"], batch["depth"].nan_to_num(0.0), reduction="none",
                              delta=cfg.huber_delta_depth)).mean()
    normal = (cn * F.huber_loss(out["normal"], batch["normal"], reduction="none",
                                delta=cfg.huber_delta_normal).sum(-1)).mean()
    return {"rgb": rgb, "rgb_coarse": rgb_coarse, "depth": depth, "normal": normal,
            "total": rgb + rgb_coarse + 0.1 * (depth + normal)}


def test_the_run_is_the_papers(paper_run):
    m = paper_run.model_cfg
    assert (m.field, m.coarse_samples, m.fine_samples, m.normal_samples, m.background) == ("vanilla", 64, 128, 0, "black")
    assert paper_run.config.lambda_geom == 0.1 and paper_run.method.name == "mvg-nerf"
    assert not list(paper_run.model.background.parameters())


def test_depth_and_normals_are_weighted_sums_over_every_sample(paper_run):
    """D̂ = Σ w t and N̂ = R Σ w n over all the ray's samples, n from central differences."""
    run = paper_run
    batch, c, cn, out, seen = draw(run, run.ray_generator.get_state())
    ray, t, w, o, d = seen["ray"], seen["t"].detach(), seen["w"].detach(), seen["o"], seen["d"]
    R = batch["origins"].shape[0]
    assert ray.numel() == R * (64 + 128)  # every sample, none left out by weight
    depth = torch.zeros(R).index_add(0, ray, w * t)
    torch.testing.assert_close(out["depth"].detach(), depth, rtol=1e-5, atol=1e-6)
    h = run.model_cfg.normal_step
    with torch.no_grad():
        x = o[ray] + t[:, None] * d[ray]
        plus = [seen["field"].density(x + h * e) for e in torch.eye(3)]
        minus = [seen["field"].density(x - h * e) for e in torch.eye(3)]
        grad = torch.stack([(a - b) / (2 * h) for a, b in zip(plus, minus)], dim=-1)
        sigma = torch.stack(plus + minus).mean(0)
        # the normal is undefined where the density is flat: |∇ log σ| at most 0.01 per unit
        defined = grad.norm(dim=-1) > run.model_cfg.normal_min_log_gradient * sigma
        n = torch.where(defined[:, None], -grad / grad.norm(dim=-1, keepdim=True).clamp_min(1e-12), 0.0)
        keep = (cn > 0)[ray] & defined
        world = torch.zeros(R, 3).index_add(0, ray[keep], w[keep, None] * n[keep])
        camera = torch.einsum("rij,rj->ri", batch["R_cam"], world)
    assert keep.sum() > R  # a real sum: many samples per ray
    torch.testing.assert_close(out["normal"].detach(), camera, rtol=1e-3, atol=1e-4)


def test_the_trainers_gradient_is_the_papers_loss_and_each_term_reaches_its_parameters(paper_run, monkeypatch):
    run, model = paper_run, paper_run.model
    params = dict(model.named_parameters())
    before = {k: p.detach().clone() for k, p in params.items()}
    state = run.ray_generator.get_state()
    grads = {}
    step = run.optimizer.step

    def record_then_step(*a, **kw):
        grads.update({k: p.grad.clone() for k, p in params.items() if p.grad is not None})
        return step(*a, **kw)

    monkeypatch.setattr(run.optimizer, "step", record_then_step)
    logged = run.train_step()
    assert all(not torch.equal(before[k], p.detach()) for k, p in params.items() if k in grads)  # the step moved them
    with torch.no_grad():
        for k, p in params.items():
            p.copy_(before[k])
    batch, c, cn, out, _ = draw(run, state)
    ref = reference_terms(run, batch, c, cn, out)
    for key in ("rgb", "rgb_coarse", "depth", "normal", "total"):
        assert logged[key] == pytest.approx(ref[key].item(), rel=1e-5), key
    assert ref["depth"] > 0 and ref["normal"] > 0 and c.gt(0).sum() >= 4  # rays with priors in the batch
    names = list(params)
    total = torch.autograd.grad(ref["total"], [params[k] for k in names], retain_graph=True, allow_unused=True)
    assert set(grads) == {k for k, g in zip(names, total) if g is not None}
    for k, g in zip(names, total):
        if g is not None:
            # float32 sums in another order: relative to the largest entry of the tensor
            torch.testing.assert_close(grads[k], g, rtol=1e-4, atol=1e-5 * float(g.abs().max()), msg=lambda m: k + m)
    # which parameters each term moves
    fine_density = [k for k in names if k.startswith("field.") and k.split(".")[1] in ("layers", "sigma_head")]
    fine_colour = [k for k in names if k.startswith("field.") and k.split(".")[1] in ("feature", "color_hidden", "color_head")]
    coarse = [k for k in names if k.startswith("coarse.")]
    assert fine_density and fine_colour and coarse and set(fine_density + fine_colour + coarse) == set(names)

    def norm_of(term, keys):
        g = torch.autograd.grad(ref[term], [params[k] for k in keys], retain_graph=True, allow_unused=True)
        return sum(float(x.abs().sum()) for x in g if x is not None)

    for term in ("depth", "normal"):
        assert norm_of(term, fine_density) > 0, term
        assert norm_of(term, fine_colour) == 0 and norm_of(term, coarse) == 0, term
    assert norm_of("rgb", fine_density) > 0 and norm_of("rgb", fine_colour) > 0 and norm_of("rgb", coarse) == 0
    assert norm_of("rgb_coarse", coarse) > 0


def test_the_normal_terms_gradient_against_a_finite_difference(tiny_scene, tmp_path):
    run = prepared(tiny_scene, tmp_path / "ws")
    model = run.model.double()
    run.bank = type(run.bank)(*(getattr(run.bank, f).double() if getattr(run.bank, f).is_floating_point()
                                else getattr(run.bank, f) for f in run.bank.__dataclass_fields__))
    state = run.ray_generator.get_state()
    # along the density head's weights: through the trunk the ReLU kinks, seen through a
    # difference quotient of densities 0.01 apart, make finite differences noisy
    keys = [k for k, _ in model.named_parameters() if k.startswith("field.sigma_head")]
    params = dict(model.named_parameters())
    gen = torch.Generator().manual_seed(3)
    v = {k: torch.randn(params[k].shape, generator=gen, dtype=torch.float64) for k in keys}

    def normal_term():
        batch, c, cn, out, _ = draw(run, state)
        return reference_terms(run, batch, c, cn, out)["normal"]

    loss = normal_term()
    g = torch.autograd.grad(loss, [params[k] for k in keys])
    analytic = sum(float((gi * v[k]).sum()) for gi, k in zip(g, keys))
    eps = 1e-6
    values = []
    for sign in (1, -1):  # evaluated with gradients on: rendering without them skips the lightest samples
        with torch.no_grad():
            for k in keys:
                params[k].add_(sign * eps * v[k])
        values.append(normal_term().item())
        with torch.no_grad():
            for k in keys:
                params[k].sub_(sign * eps * v[k])
    numeric = (values[0] - values[1]) / (2 * eps)
    assert abs(analytic) > 1e-6
    assert numeric == pytest.approx(analytic, rel=1e-6)


def test_train_preset_paper_runs_and_logs_every_term(tiny_scene, tmp_path):
    ws = tmp_path / "ws"
    shutil.copytree(tiny_scene, ws)
    assert run_train(paper_config(ws, steps=2, run_name="paper", log_every=1)) == 0
    run_dir = ws / "nerf" / "paper"
    saved = json.loads((run_dir / "config.json").read_text())
    train, model = saved["train"], saved["model"]
    assert (train["field"], train["lambda_geom"], train["normal_points"], train["preset"]) == ("vanilla", 0.1, "all", "paper")
    assert (model["background"], model["normal_samples"]) == ("black", 0)
    steps = [e for e in map(json.loads, (run_dir / "log.jsonl").read_text().splitlines()) if "total" in e]
    assert [e["step"] for e in steps] == [1, 2]
    for e in steps:
        assert all(e[k] > 0 for k in ("rgb", "rgb_coarse", "depth", "normal"))
        assert e["total"] == pytest.approx(e["rgb"] + e["rgb_coarse"] + 0.1 * (e["depth"] + e["normal"]), rel=1e-4)
