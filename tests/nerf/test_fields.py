"""Fields: encodings, the density clamp, central differences (each kernel op against its
reference is in test_ops.py; the occupancy grid in test_occupancy.py)."""

from __future__ import annotations

import math

import pytest
import torch

from mvgnerf.nerf import ops
from mvgnerf.nerf.fields import (
    FastField,
    VanillaField,
    hash_grid_resolutions,
    positional_encoding,
    spherical_harmonics,
)
from mvgnerf.nerf.ops.hash_mlp import MAX_LOG_SIGMA, hash_encode_torch

needs_kernel = pytest.mark.skipif(ops.load_kernel() is None, reason="C++ kernel unavailable (no compiler)")


def _small_field(color_layers=1, seed=0):
    torch.manual_seed(seed)
    f = FastField(bound=1.5, levels=6, log2_table=10, base_resolution=4, finest_resolution=64, color_layers=color_layers)
    with torch.no_grad():
        f.table.uniform_(-1, 1)  # large features so every path carries signal
    return f


def _points(n=700, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g) * 3.4 - 1.7, torch.randn(n, 3, generator=g)  # some outside the box


def test_hash_encoding_matches_a_naive_per_point_loop():
    T = 64
    res = hash_grid_resolutions(3, 2, 8)  # 2 -> dense (27 <= 64), 8 -> hashed
    table = torch.randn(3 * T, 2, dtype=torch.float64)
    x = torch.rand(20, 3, dtype=torch.float64)
    got = hash_encode_torch(x, table, res, T)
    for n in range(20):
        for level, r in enumerate(res):
            p = x[n] * r
            i0 = torch.clamp(torch.floor(p), 0, r - 1).long()
            f = p - i0
            acc = torch.zeros(2, dtype=torch.float64)
            for c in range(8):
                o = torch.tensor([(c >> k) & 1 for k in range(3)])
                ijk = (i0 + o).tolist()
                w = torch.prod(torch.where(o.bool(), f, 1 - f))
                if (r + 1) ** 3 <= T:
                    idx = ijk[0] + (r + 1) * (ijk[1] + (r + 1) * ijk[2])
                else:
                    idx = (ijk[0] ^ (ijk[1] * 2654435761) ^ (ijk[2] * 805459861)) % T
                acc += w * table[level * T + idx]
            assert torch.allclose(got[n, 2 * level : 2 * level + 2], acc)


@pytest.mark.parametrize("use_kernel", [True, False])
def test_density_has_no_gradient_on_its_clamp(use_kernel):
    """``σ = exp(min(g_0, 15))``: the gradient of ``Σ w σ`` with respect to the last
    layer's σ bias is ``Σ w σ`` over the samples below the clamp only (brute force from
    the torch trunk's ``g_0``), in the kernel and in torch, with part of the samples
    pushed onto the clamp."""
    if use_kernel and ops.load_kernel() is None:
        pytest.skip("C++ kernel unavailable (no compiler)")
    f = _small_field()
    x, d = _points()
    x = x.clamp(-1.45, 1.45)  # inside the box: every sample has a density
    with torch.no_grad():
        enc = hash_encode_torch(f._x01(x), f.table, f.resolutions, f.table_size)
        g0 = f.density_mlp(enc)[:, 0]
        s = g0.sort().values
        lo = 2 * len(s) // 5
        k = lo + int((s[lo + 1 : len(s) - lo] - s[lo : len(s) - lo - 1]).argmax())  # the widest gap near the median
        f.density_mlp[-1].bias[0] += MAX_LOG_SIGMA - 0.5 * (s[k] + s[k + 1])  # about half on the clamp, none near it
        g0 = f.density_mlp(enc)[:, 0]
    below = g0 < MAX_LOG_SIGMA
    assert 0.3 < below.float().mean() < 0.7
    w = torch.rand(len(x), generator=torch.Generator().manual_seed(3))
    f.use_kernel = use_kernel
    for fn in (lambda: f.density(x), lambda: f(x, d)[0]):
        f.zero_grad()
        sigma = fn()
        (w * sigma).sum().backward()
        assert torch.allclose(sigma, torch.exp(g0.clamp(max=MAX_LOG_SIGMA)), rtol=1e-4)
        want = (w * sigma.detach() * below).sum()
        got = f.density_mlp[-1].bias.grad[0]
        assert abs(got - want) <= 1e-4 * want, (got, want)


@needs_kernel
def test_fused_central_differences_match_the_generic_function():
    """FastField.density_gradient_fd (six points made in C++, one fused call) against
    rendering.density_gradient_fd on the field's density: gradient, mean density and
    every parameter gradient of a loss on both, with points near the box's faces
    (offsets leaving the box have zero density); and without gradients."""
    from mvgnerf.nerf.rendering import density_gradient_fd

    f = _small_field()
    x, _ = _points(400)
    x = x.clamp(-1.52, 1.52)  # some within h of a face, some just outside
    h = 0.03
    g = torch.Generator().manual_seed(9)
    wg, wm = torch.randn(len(x), 3, generator=g), torch.randn(len(x), generator=g)
    out = {}
    for fused in (True, False):
        f.zero_grad()
        grad, mean = f.density_gradient_fd(x, h) if fused else density_gradient_fd(f.density, x, h, return_density=True)
        ((grad * wg).sum() + (mean * wm).sum()).backward()
        out[fused] = (grad.detach(), mean.detach(), *[p.grad.clone() for p in (f.table, *f.density_mlp.parameters())])
    for a, b in zip(out[True], out[False]):
        assert (a - b).abs().max() <= 1e-4 * b.abs().max().clamp_min(1e-6)
    assert out[True][0].abs().max() > 0 and (out[True][1] == 0).any()  # some points fully outside
    with torch.no_grad():
        grad, mean = f.density_gradient_fd(x, h)
    assert torch.allclose(grad, out[True][0], rtol=1e-5, atol=1e-6) and torch.allclose(mean, out[True][1], rtol=1e-5, atol=1e-6)


@needs_kernel
def test_fused_six_densities_match_the_generic_points():
    """FastField.fd_densities (kernel) against Field.fd_densities (the field's density at
    x ± h e_k built in torch), values and parameter gradients, near the box's faces."""
    from mvgnerf.nerf.fields import Field

    f = _small_field()
    x, _ = _points(300)
    x = x.clamp(-1.52, 1.52)
    w = torch.randn(len(x), 6, generator=torch.Generator().manual_seed(4))
    out = {}
    for fused in (True, False):
        f.zero_grad()
        sig = f.fd_densities(x, 0.03) if fused else Field.fd_densities(f, x, 0.03)
        (sig * w).sum().backward()
        out[fused] = (sig.detach(), f.table.grad.clone())
    for a, b in zip(out[True], out[False]):
        assert (a - b).abs().max() <= 1e-4 * b.abs().max().clamp_min(1e-6)
    assert (out[True][0] == 0).any() and out[True][0].max() > 0


@needs_kernel
def test_fused_kernel_is_deterministic():
    f = _small_field()
    x, d = _points()
    grads = []
    for _ in range(2):
        f.zero_grad()
        s, c = f(x, d)
        (s.sum() + c.sum()).backward()
        grads.append(f.table.grad.clone())
    assert torch.equal(grads[0], grads[1])


def test_autograd_normals_use_the_twice_differentiable_torch_path():
    f = _small_field()
    x, _ = _points(50)
    x = x.clamp(-1.4, 1.4).requires_grad_(True)
    assert not f.kernel_active(x)
    s = f.density(x)
    (g,) = torch.autograd.grad(s.sum(), x, create_graph=True)
    g.sum().backward()
    assert f.table.grad is not None and torch.isfinite(f.table.grad).all()


def _direction(el, az, r=2.5):
    return r * torch.stack([el.cos() * az.cos(), el.cos() * az.sin(), el.sin()], dim=-1)


def test_envmap_lookup_hits_texel_centres_wraps_azimuth_and_clamps_at_poles():
    from mvgnerf.nerf.fields import envmap_lookup

    H, W = 4, 8
    tex = torch.randn(H, W, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    i, j = torch.arange(H).repeat_interleave(W), torch.arange(W).repeat(H)
    el = -math.pi / 2 + (i.double() + 0.5) * math.pi / H
    az = -math.pi + (j.double() + 0.5) * 2 * math.pi / W
    assert torch.allclose(envmap_lookup(_direction(el, az), tex), tex[i, j], atol=1e-9)
    # on the seam (azimuth +-pi), half way between the last and the first column
    el0 = -math.pi / 2 + 2.5 * math.pi / H
    seam = _direction(torch.tensor([el0, el0], dtype=torch.float64), torch.tensor([math.pi, -math.pi], dtype=torch.float64))
    want = 0.5 * (tex[2, W - 1] + tex[2, 0])
    assert torch.allclose(envmap_lookup(seam, tex), want.expand(2, -1), atol=1e-9)
    # a quarter of a texel off a centre in azimuth: linear interpolation
    q = _direction(torch.tensor([el0], dtype=torch.float64), torch.tensor([-math.pi + 1.75 * 2 * math.pi / W], dtype=torch.float64))
    assert torch.allclose(envmap_lookup(q, tex)[0], 0.75 * tex[2, 1] + 0.25 * tex[2, 2], atol=1e-9)
    # straight up: the top row, interpolated in azimuth only
    up = envmap_lookup(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), tex)[0]
    assert torch.allclose(up, 0.5 * (tex[H - 1, 3] + tex[H - 1, 4]), atol=1e-9)


def test_envmap_background_fits_a_sharp_sky():
    """The envmap background learns a sky with sharp bands (the built-in scenes' kind)
    that the SH-based MLP background cannot: after the same Adam steps its error is
    far lower."""
    from mvgnerf.nerf.fields import Background

    g = torch.Generator().manual_seed(1)
    d = torch.randn(4000, 3, generator=g)
    u = d / d.norm(dim=-1, keepdim=True)
    az = torch.atan2(u[:, 1], u[:, 0])
    bands = (torch.sin(6 * az) * torch.cos(9 * u[:, 2]) > 0).float()
    target = torch.stack([0.2 + 0.6 * bands, 0.5 + 0.3 * u[:, 2], 0.8 - 0.5 * bands], dim=-1)
    err = {}
    for kind in ("learned", "envmap"):
        torch.manual_seed(0)
        bg = Background(kind)
        opt = torch.optim.Adam(bg.parameters(), lr=1e-2)
        for _ in range(200):
            opt.zero_grad()
            loss = ((bg(d) - target) ** 2).mean()
            loss.backward()
            opt.step()
        err[kind] = loss.item()
    assert err["envmap"] < 0.25 * err["learned"], err


def test_encodings_and_vanilla_field_shapes():
    x = torch.rand(7, 3)
    assert positional_encoding(x, 10).shape == (7, 63)
    sh = spherical_harmonics(torch.randn(100, 3))
    assert sh.shape == (100, 16) and torch.allclose(sh[:, 0], torch.full((100,), 0.28209479177387814))
    v = VanillaField(bound=2.0, width=32)
    sigma, rgb = v(x, torch.randn(7, 3))
    assert sigma.shape == (7,) and rgb.shape == (7, 3) and torch.all(sigma >= 0)
    assert v.density(torch.tensor([[3.0, 0, 0]])).item() == 0.0  # outside the box
