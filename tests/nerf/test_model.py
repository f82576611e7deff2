"""The radiance model's fast sampler against per-ray brute-force references."""

from __future__ import annotations

import math

import pytest
import torch

from mvgnerf.nerf.model import ModelConfig, RadianceModel
from mvgnerf.nerf.ops.march import march_torch
from mvgnerf.nerf.rendering import ray_aabb, sample_intervals, stratified_samples


def _rays(n: int, gen: torch.Generator):
    o = torch.tensor([0.0, 0.0, -3.5]) + 0.3 * torch.randn(n, 3, generator=gen)
    d = torch.cat([0.35 * torch.randn(n, 2, generator=gen), torch.ones(n, 1)], dim=-1)
    return o, d


def _ball(x: torch.Tensor) -> torch.Tensor:  # [N, 3] -> [N]: a soft ball with a wavy shell
    r = x.norm(dim=-1)
    return 40.0 * torch.sigmoid((0.8 - r) * 30.0) * (1.2 + (5 * x).sin().prod(-1))


@pytest.mark.parametrize("round_width", [1, 16, 1000])
def test_early_stop_rounds_keep_exactly_the_samples_of_a_full_pass(round_width):
    """Samples kept = occupied samples whose transmittance ``T_i`` (brute force, a
    product over the ray's earlier occupied samples) exceeds ``early_stop``."""
    cfg = ModelConfig(field="fast", bound=1.5, levels=2, log2_table=8, finest_resolution=32, hidden=8,
                      samples=96, early_stop=1e-3, early_stop_round=round_width)
    model = RadianceModel(cfg)
    aabb = model.aabb
    calls = []

    def density(x01):  # the march evaluates points of the box as x01
        calls.append(x01.shape[0])
        return _ball(aabb[0] + x01 * (aabb[1] - aabb[0]))

    gen = torch.Generator().manual_seed(0)
    o, d = _rays(64, gen)
    near, far, _ = ray_aabb(o, d, aabb, cfg.near_min)
    t = stratified_samples(near, far, cfg.samples, torch.rand(64, cfg.samples, generator=gen))
    model.occupancy.binary = torch.rand(model.occupancy.binary.shape, generator=gen) > 0.3
    mask = model.occupancy.query(o[:, None, :] + t[..., None] * d[:, None, :]) & (far > near)[:, None]
    starts, ends = sample_intervals(t, near, far)
    delta = (ends - starts) * d.norm(dim=-1, keepdim=True)
    kept = march_torch(o, d, t, near, far, model.occupancy.binary, aabb, density, cfg.early_stop, round_width)
    keep = torch.zeros(mask.numel(), dtype=torch.bool)
    keep[kept.idx] = True
    keep = keep.view(mask.shape)
    assert torch.equal(kept.delta, delta[keep])

    x01 = ((o[:, None, :] + t[..., None] * d[:, None, :] - aabb[0]) / (aabb[1] - aabb[0])).clamp(0, 1)
    x = aabb[0] + x01 * (aabb[1] - aabb[0])
    checked = 0
    for r in range(64):
        trans = 1.0
        for i in range(cfg.samples):
            if not mask[r, i]:
                continue
            if abs(trans - cfg.early_stop) > 1e-6:  # not on the threshold within rounding
                assert bool(keep[r, i]) == (trans > cfg.early_stop), (r, i, trans)
                checked += 1
            trans *= math.exp(-_ball(x[r, i][None]).item() * delta[r, i].item())
    assert checked > 0.9 * int(mask.sum())
    assert keep.any() and (~keep & mask).any()  # some rays hit the ball and stop early
    if round_width < 1000:  # rounds evaluate fewer densities than one pass over every occupied sample
        assert sum(calls) < int(mask.sum())
    else:
        assert sum(calls) == int(mask.sum())


def test_packed_fast_path_renders_like_dense_compositing():
    """``render_rays`` (packed samples) against a dense reference: the field at every
    kept sample, zeros elsewhere, composited with the dense functions."""
    from mvgnerf.nerf.rendering import composite_rgb, render_depth, render_weights

    cfg = ModelConfig(field="fast", bound=1.5, levels=4, log2_table=10, finest_resolution=64, hidden=16, samples=64,
                      early_stop=1e-3)
    torch.manual_seed(0)
    model = RadianceModel(cfg)
    with torch.no_grad():
        model.field.table.uniform_(-3.0, 3.0)
        model.field.density_mlp[-1].bias[0] = 2.0
        model.occupancy.binary = torch.rand(model.occupancy.binary.shape) > 0.3
    gen = torch.Generator().manual_seed(1)
    o, d = _rays(100, gen)
    near, far, _ = ray_aabb(o, d, model.aabb, cfg.near_min)
    t = stratified_samples(near, far, cfg.samples)
    starts, ends = sample_intervals(t, near, far)
    deltas = (ends - starts) * d.norm(dim=-1, keepdim=True)
    with torch.no_grad():
        x = o[:, None, :] + t[..., None] * d[:, None, :]
        kept = march_torch(o, d, t, near, far, model.occupancy.binary, model.aabb, model.field.density_evaluator(),
                           cfg.early_stop, cfg.early_stop_round)
        mask = torch.zeros(t.numel(), dtype=torch.bool)
        mask[kept.idx] = True
        mask = mask.view(t.shape)
        s, c = model.field(x.reshape(-1, 3), d[:, None, :].expand(-1, cfg.samples, 3).reshape(-1, 3))
    assert mask.any() and (mask.sum(-1) == 0).any()  # rays with and without samples
    sigma = torch.where(mask, s.reshape(mask.shape), 0.0)
    rgb = c.reshape(*mask.shape, 3) * mask[..., None]
    w, _ = render_weights(sigma, deltas)
    bg = model.background(d)
    # with gradients (training: packed early stop with the kernel) and without (inference)
    for grad in (True, False):
        with torch.set_grad_enabled(grad):
            out = model.render_rays(o, d)  # bin centres: deterministic
        assert torch.allclose(out["rgb"], composite_rgb(w, rgb, bg), atol=1e-5)
        assert torch.allclose(out["depth"], render_depth(w, t), atol=1e-4)
        assert torch.allclose(out["opacity"], w.sum(-1), atol=1e-5)
        assert abs(int(out["num_samples"]) - int(mask.sum())) <= 2  # ties at the threshold may differ
    # the weight in front of a depth: all of it beyond far, none before near, the dense sum between
    z = torch.where(torch.arange(100) % 3 == 0, far + 1.0, torch.where(torch.arange(100) % 3 == 1, near * 0.5,
                                                                       0.5 * (near + far)))
    out = model.render_rays(o, d, free_depth=z)
    ref = (w * (t < z[:, None])).sum(-1)
    assert torch.allclose(out["free_mass"], ref, atol=1e-5)
    assert torch.allclose(out["free_mass"][::3], out["opacity"][::3], atol=1e-6)
    assert (out["free_mass"][1::3] == 0).all() and ref[2::3].sum() > 0


def test_free_mass_of_the_vanilla_field_is_the_dense_sum():
    cfg = ModelConfig(field="vanilla", coarse_samples=16, fine_samples=16)
    torch.manual_seed(0)
    model = RadianceModel(cfg)
    o, d = _rays(20, torch.Generator().manual_seed(2))
    near, far, _ = ray_aabb(o, d, model.aabb, cfg.near_min)
    with torch.no_grad():
        for f in (model.coarse, model.field):
            f.sigma_head.bias.fill_(2.0)  # some density everywhere
        full = model.render_rays(o, d, free_depth=far + 1.0)
        none = model.render_rays(o, d, free_depth=torch.zeros(20))
    assert full["opacity"].min() > 0.01  # something to count
    assert torch.allclose(full["free_mass"], full["opacity"], atol=1e-6) and (none["free_mass"] == 0).all()


def test_normals_leave_out_saturated_points_and_keep_their_gradient_bounded():
    """Inside an opaque region the density is flat (here at a clamp) while its
    parameters still move it by amounts that vary in space (as a hash grid's): central
    differences give grad sigma = 0, the normal's Jacobian there is 1/sqrt(eps), and the
    product made long runs diverge. The normal leaves such points out (no contribution,
    no gradient); a point on the slope counts. Without the guard (threshold -1) the
    gradient explodes."""
    a = torch.nn.Parameter(torch.tensor(0.0))

    def density(x):  # log-density 30 (1 - |x|) clamped at 15 (flat for |x| < 0.5), plus a x_0 (0 at a = 0)
        return torch.exp((30.0 * (1.0 - x.norm(dim=-1))).clamp(max=15.0) + a * x[:, 0])

    o = torch.tensor([[0.1, -0.1, -1.0], [0.0, 0.0, -1.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    t = torch.tensor([[1.05], [0.05]])  # ray 0 inside the flat core, ray 1 at z = -0.95 on the slope
    grads = {}
    for threshold in (1.0, -1.0):
        cfg = ModelConfig(field="fast", bound=1.5, levels=2, log2_table=8, finest_resolution=32, hidden=8,
                          samples=16, normal_min_log_gradient=threshold)
        model = RadianceModel(cfg)
        model.field.density = density
        model.field.use_kernel = False  # the generic central differences, through density
        a.grad = None
        weights = torch.ones(2, 1, requires_grad=True)
        normal = model._normals(model.field, o, d, torch.arange(2), t.reshape(-1), weights.reshape(-1), 2, None, None)
        (normal * torch.tensor([0.3, -0.2, 0.5])).sum().backward()
        grads[threshold] = a.grad.abs().item()
        if threshold > 0:
            assert torch.all(normal[0] == 0) and weights.grad[0, 0] == 0
            assert torch.allclose(normal[1], torch.tensor([0.0, 0.0, -1.0]), atol=1e-4)  # outward, towards -z
    assert grads[1.0] < 1.0
    assert grads[-1.0] > 1e6


def _slope_model_and_samples(seed: int, w_max: float, **normal_cfg):
    """A model whose density is a slope along x (every point has the normal -e_x), the
    points its central differences visit, and packed samples of 5 rays (one empty)."""
    cfg = ModelConfig(field="fast", bound=1.5, levels=2, log2_table=8, finest_resolution=32, hidden=8, samples=16,
                      **normal_cfg)
    model = RadianceModel(cfg)
    seen = []

    def density(x):
        seen.append(x.detach().clone())
        return torch.exp(2.0 * x[:, 0])

    model.field.density = density
    model.field.use_kernel = False  # the generic central differences, through density
    g = torch.Generator().manual_seed(seed)
    lengths = [5, 0, 2, 9, 4]
    ray = torch.cat([torch.full((n,), r, dtype=torch.long) for r, n in enumerate(lengths)])
    t = torch.rand(ray.numel(), generator=g) + 1.0
    w = torch.rand(ray.numel(), generator=g) * w_max
    return model, seen, ray, t, w


def test_normals_use_each_rays_heaviest_samples_above_the_minimum():
    """The packed selection against a per-ray loop: the ``normal_samples`` largest
    weights above ``normal_weight_min``, on the rays that need normals."""
    model, seen, ray, t, w = _slope_model_and_samples(7, 0.3, normal_samples=3, normal_weight_min=0.05)
    w[3] = 0.05  # exactly the minimum: left out
    need = torch.tensor([True, True, True, True, False])
    o, d = torch.zeros(5, 3), torch.tensor([[0.0, 0.0, 1.0]]).expand(5, 3)
    normal = model._normals(model.field, o, d, ray, t, w, 5, need, None)
    expected = set()
    for r in range(5):
        members = [i for i in range(ray.numel()) if ray[i] == r and w[i] > 0.05 and need[r]]
        expected |= set(sorted(members, key=lambda i: -w[i].item())[:3])
    used = {round(v, 5) for v in seen[0][: len(seen[0]) // 6, 2].tolist()}  # the +h e_x offsets keep z = t
    assert used == {round(t[i].item(), 5) for i in expected}
    assert torch.all(normal[4] == 0) and torch.all(normal[1] == 0)
    n_ref = torch.tensor([-1.0, 0.0, 0.0])  # -grad sigma / |grad sigma|
    for r in (0, 2, 3):
        w_sum = sum(w[i].item() for i in expected if ray[i] == r)
        assert torch.allclose(normal[r], w_sum * n_ref, atol=1e-4)


def test_normals_over_every_sample():
    """The paper's N̂ = Σ w n (``--normal-points all``): every packed sample of the rays
    that need normals enters the sum (against a per-ray loop), whatever its weight."""
    # weights all below the heaviest mode's minimum
    model, seen, ray, t, w = _slope_model_and_samples(3, 1e-3, normal_samples=0, normal_weight_min=0.0)
    need = torch.tensor([True, True, False, True, True])
    o, d = torch.zeros(5, 3), torch.tensor([[0.0, 0.0, 1.0]]).expand(5, 3)
    normal = model._normals(model.field, o, d, ray, t, w, 5, need, None)
    expected = [i for i in range(ray.numel()) if need[ray[i]]]
    assert len(seen[0]) == 6 * len(expected)
    n_ref = torch.tensor([-1.0, 0.0, 0.0])
    for r in range(5):
        w_sum = sum(w[i].item() for i in expected if ray[i] == r)
        assert torch.allclose(normal[r], w_sum * n_ref, atol=1e-6)
    assert torch.all(normal[2] == 0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["kernel", "reference"])
def test_a_chunk_with_no_kept_sample_renders_the_background(dtype):
    """Rays through an all-empty occupancy grid, and rays beside the box, keep no sample:
    colour = the background, depth, opacity and normal 0, with and without gradients
    (float64 takes the pure-torch ops); chunks that keep nothing between chunks that do
    render as one call over all the rays."""
    cfg = ModelConfig(field="fast", bound=1.5, levels=2, log2_table=8, finest_resolution=32, hidden=8, samples=32)
    torch.manual_seed(0)
    model = RadianceModel(cfg).to(dtype)
    gen = torch.Generator().manual_seed(1)
    o, d = _rays(40, gen)
    o, d = o.to(dtype), d.to(dtype)
    o[20:] += torch.tensor([0.0, 9.0, 0.0], dtype=dtype)  # beside the box
    model.occupancy.binary = torch.zeros_like(model.occupancy.binary)

    def check(out, bg):
        assert out["num_samples"] == 0
        assert torch.equal(out["rgb"].detach(), bg)
        for key in ("depth", "opacity", "depth_median", "normal"):
            if key in out:
                assert not out[key].detach().any(), key

    from mvgnerf.nerf.fields import spherical_harmonics

    with torch.no_grad():
        bg = model.background(d, spherical_harmonics(d))
        check(model.render_rays(o, d, normals=True, median=True), bg)
        check(model.render_rays(o, d, normals=False), bg)
    out = model.render_rays(o, d, train=True, normals=True, distortion=True, free_depth=torch.ones(40, dtype=dtype))
    check(out, bg)
    (out["rgb"].sum() + out["normal"].sum() + out["distortion"].sum() + out["free_mass"].sum()).backward()

    model.occupancy.binary = torch.ones_like(model.occupancy.binary)  # the first 20 rays keep samples
    whole = model.render_chunked(o, d, chunk=40, normals=True, median=True)
    parts = model.render_chunked(o, d, chunk=10, normals=True, median=True)  # chunks 3 and 4 keep nothing
    for key in ("rgb", "depth", "opacity", "depth_median", "normal"):
        torch.testing.assert_close(parts[key], whole[key], rtol=1e-5, atol=1e-6)
    assert torch.equal(parts["rgb"][20:], bg[20:])
