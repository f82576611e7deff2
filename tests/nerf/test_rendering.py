"""Rendering functions against analytic or brute-force references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mvgnerf.nerf.ops.composite import composite_packed
from mvgnerf.nerf.ops.normals import top_weights, top_weights_torch
from mvgnerf.nerf.ops.sampling import stratified
from mvgnerf.nerf.rendering import (
    accumulate,
    accumulate_packed,
    composite_rgb,
    distortion_packed,
    density_gradient_autograd,
    density_gradient_fd,
    eikonal_residual,
    fd_log_gradient,
    flat_density,
    free_mass,
    median_depth,
    median_depth_packed,
    normals_from_gradient,
    ray_aabb,
    render_depth,
    render_weights,
    render_weights_packed,
    rotate_to_camera,
    sample_intervals,
    sample_pdf,
    stratified_samples,
)


def _render_density(density_fn, o, d, near, far, n=2048):
    t = stratified_samples(near, far, n)
    starts, ends = sample_intervals(t, near, far)
    x = o[:, None, :] + t[..., None] * d[:, None, :]
    sigma = density_fn(x.reshape(-1, 3)).reshape(t.shape)
    w, trans = render_weights(sigma, (ends - starts) * d.norm(dim=-1, keepdim=True))
    return t, w, trans


def test_stratified_samples_one_per_bin_and_intervals_partition():
    near, far = torch.tensor([1.0, 2.0]), torch.tensor([3.0, 6.0])
    u = torch.rand(2, 8, generator=torch.Generator().manual_seed(0))
    t = stratified_samples(near, far, 8, u)  # [2, 8]
    width = ((far - near) / 8)[:, None]
    k = ((t - near[:, None]) / width).floor()
    assert torch.equal(k, torch.arange(8.0).expand(2, 8))
    centres = stratified_samples(near, far, 8)
    assert torch.allclose(centres[0, :2], torch.tensor([1.125, 1.375]))
    starts, ends = sample_intervals(t, near, far)
    assert torch.allclose(starts[:, 0], near) and torch.allclose(ends[:, -1], far)
    assert torch.allclose(starts[:, 1:], ends[:, :-1])
    assert torch.all((starts <= t) & (t <= ends))
    assert torch.allclose((ends - starts).sum(-1), far - near)


def test_weights_match_a_product_of_transmittances_and_sum_at_most_one():
    g = torch.Generator().manual_seed(1)
    sigma = torch.rand(5, 40, generator=g) * 3
    deltas = torch.rand(5, 40, generator=g) * 0.1
    w, trans = render_weights(sigma, deltas)
    alpha = 1 - torch.exp(-sigma * deltas)
    ref_T = torch.cumprod(torch.cat([torch.ones(5, 1), 1 - alpha[:, :-1]], -1), -1)
    assert torch.allclose(trans, ref_T, atol=1e-6)
    assert torch.allclose(w, ref_T * alpha, atol=1e-6)
    assert torch.all(w >= 0) and torch.all(w.sum(-1) <= 1 + 1e-6)
    # the opacity is 1 - exp(-total optical thickness)
    assert torch.allclose(accumulate(w), 1 - torch.exp(-(sigma * deltas).sum(-1)), atol=1e-6)


def test_packed_weights_and_sums_match_a_per_ray_loop():
    """Packed rays of different lengths (one empty, one opaque with huge thickness before
    others) against a float64 product of transmittances on each ray alone."""
    g = torch.Generator().manual_seed(3)
    lengths = [5, 0, 12, 1, 30, 7]
    sigma = [torch.rand(n, generator=g) * 4 for n in lengths]
    sigma[2][3] = 1e6  # an opaque ray early in the pack
    deltas = [torch.rand(n, generator=g) * 0.1 for n in lengths]
    vals = [torch.rand(n, 3, generator=g) for n in lengths]
    t = [torch.sort(torch.rand(n, generator=g))[0] for n in lengths]
    ray = torch.cat([torch.full((n,), r, dtype=torch.long) for r, n in enumerate(lengths)])
    R = len(lengths)
    w, trans = render_weights_packed(torch.cat(sigma), torch.cat(deltas), ray, R)
    rgb = accumulate_packed(w, torch.cat(vals), ray, R)
    depth = accumulate_packed(w, torch.cat(t), ray, R)
    opacity = accumulate_packed(w, None, ray, R)
    start = 0
    for r, n in enumerate(lengths):
        if n == 0:
            assert opacity[r] == 0 and torch.all(rgb[r] == 0)
            continue
        alpha = 1 - torch.exp(-sigma[r].double() * deltas[r].double())
        t_ref = torch.cumprod(torch.cat([torch.ones(1, dtype=torch.float64), 1 - alpha[:-1]]), 0)
        w_ref = (t_ref * alpha).float()[None]
        assert torch.allclose(w[start : start + n], w_ref[0], atol=1e-6, rtol=1e-5)
        assert torch.allclose(trans[start : start + n], t_ref.float(), atol=1e-6, rtol=1e-5)
        assert torch.allclose(rgb[r], accumulate(w_ref, vals[r][None])[0], atol=1e-6)
        assert torch.allclose(depth[r], accumulate(w_ref, t[r][None])[0], atol=1e-6)
        assert torch.allclose(opacity[r], w_ref.sum(), atol=1e-6)
        start += n
    assert trans[ray == 4][0] == 1.0  # rays after the opaque one start at full transmittance


def test_drawn_stratified_samples_stay_in_their_bins():
    """One sample per bin, uniform within it, and a new seed moves every sample (the
    kernel against its reference: test_ops.py)."""
    g = torch.Generator().manual_seed(2)
    near = torch.rand(300, generator=g) * 2
    far = near + torch.rand(300, generator=g) * 5
    near[7] = far[7]  # an empty interval
    S = 64
    t = stratified(near, far, S, seed=99)
    width = ((far - near) / S)[:, None]
    u = (t - near[:, None] - torch.arange(S) * width) / width.clamp_min(1e-12)
    ok = far > near
    assert torch.all(u[ok] > -1e-4) and torch.all(u[ok] < 1 + 1e-4)
    assert abs(u[ok].mean().item() - 0.5) < 0.01 and abs(u[ok].var().item() - 1 / 12) < 0.005
    assert torch.all(t[7] == near[7])
    other = stratified(near, far, S, seed=100)
    assert (other[ok] != t[ok]).float().mean() > 0.99


def test_top_weights_match_a_per_ray_loop():
    """Each ray's k heaviest samples above the minimum, heaviest first, on the rays in
    use: the op and its sort-based reference against a loop over the rays."""
    g = torch.Generator().manual_seed(11)
    lengths = torch.randint(0, 25, (300,), generator=g)
    lengths[:3] = torch.tensor([0, 1, 40])
    R = len(lengths)
    ray = torch.repeat_interleave(torch.arange(R), lengths)
    w = torch.rand(len(ray), generator=g) ** 3
    w[5] = 0.01  # exactly the minimum: left out
    use = torch.rand(R, generator=g) < 0.8
    for k, u in ((8, use), (3, None)):
        ref = []
        for r in range(R):
            if u is not None and not u[r]:
                continue
            members = [i for i in torch.nonzero(ray == r).flatten().tolist() if w[i] > 0.01]
            ref += sorted(members, key=lambda i: -w[i].item())[:k]
        got = [top_weights(w, ray, R, k, 0.01, u).tolist(), top_weights_torch(w, ray, R, k, 0.01, u).tolist()]
        assert len(ref) > 500 and all(x == ref for x in got)


def test_fused_packed_compositing_matches_the_torch_functions_and_their_gradients():
    """composite_packed (the C++ kernel on the CPU) against render_weights_packed +
    accumulate_packed: outputs, and the gradients of a loss on all four outputs
    (weights included, as the normals use them) w.r.t. density and colour, with an
    opaque sample, empty rays, and outputs left unused."""
    from mvgnerf.nerf import ops

    if ops.load_kernel() is None:
        pytest.skip("the C++ kernel does not build here")
    g = torch.Generator().manual_seed(4)
    lengths = [5, 0, 12, 1, 30, 7, 0, 40]
    R = len(lengths)
    ray = torch.cat([torch.full((n,), r, dtype=torch.long) for r, n in enumerate(lengths)])
    N = ray.numel()
    sigma0 = torch.rand(N, generator=g) * 20
    sigma0[20] = 1e4  # an opaque sample
    rgb0 = torch.rand(N, 3, generator=g)
    deltas = torch.rand(N, generator=g) * 0.1
    t = torch.rand(N, generator=g) * 3
    coef = [torch.randn(*shape, generator=g) for shape in ((R, 3), (R,), (R,), (N,))]
    outs, grads = [], []
    for fused in (True, False):
        sigma, rgb = sigma0.clone().requires_grad_(), rgb0.clone().requires_grad_()
        if fused:
            res = composite_packed(sigma, rgb, deltas, t, ray, R)
        else:
            w, _ = render_weights_packed(sigma, deltas, ray, R)
            res = (accumulate_packed(w, rgb, ray, R), accumulate_packed(w, t, ray, R), accumulate_packed(w, None, ray, R), w)
        sum(((r * c).sum() for r, c in zip(res, coef))).backward()
        outs.append(res)
        grads.append((sigma.grad, rgb.grad))
    for a, b in zip(*outs):
        assert torch.allclose(a, b, atol=1e-6, rtol=1e-5)
    for a, b in zip(*grads):
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-4)
    assert grads[0][0].abs().max() > 1e-2  # the check is not vacuous
    # only some outputs used: the others' gradients are zero, not missing
    sigma = sigma0.clone().requires_grad_()
    composite_packed(sigma, rgb0, deltas, t, ray, R)[1].sum().backward()
    w, _ = render_weights_packed(sigma0.clone().requires_grad_(), deltas, ray, R)
    ref = sigma0.clone().requires_grad_()
    accumulate_packed(render_weights_packed(ref, deltas, ray, R)[0], t, ray, R).sum().backward()
    assert torch.allclose(sigma.grad, ref.grad, atol=1e-5, rtol=1e-4)


def test_composite_with_background():
    w = torch.tensor([[0.25, 0.25]])
    rgb = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]])
    out = composite_rgb(w, rgb, torch.tensor([0.0, 0.0, 1.0]))
    assert torch.allclose(out, torch.tensor([[0.25, 0.25, 0.5]]))


def test_median_depth_is_the_first_sample_past_half_the_weight_dense_and_packed():
    """Against a per-ray loop over the running sum; rays of different lengths, one empty,
    one that never reaches 0.5 (its median is 0) and one that crosses it exactly."""
    g = torch.Generator().manual_seed(5)
    lengths = [6, 0, 9, 3, 20]
    w = [torch.rand(n, generator=g) / n * 1.6 for n in lengths]
    w[3] = torch.tensor([0.1, 0.1, 0.1])  # never half opaque
    w[0] = torch.tensor([0.25, 0.25, 0.2, 0.1, 0.1, 0.1])  # reaches 0.5 at its second sample
    t = [torch.sort(torch.rand(n, generator=g) * 3)[0] for n in lengths]
    ray = torch.cat([torch.full((n,), r, dtype=torch.long) for r, n in enumerate(lengths)])
    packed = median_depth_packed(torch.cat(w), torch.cat(t), ray, len(lengths))
    for r, n in enumerate(lengths):
        ref, acc = 0.0, 0.0
        for i in range(n):
            acc += float(w[r][i])
            if acc >= 0.5:
                ref = float(t[r][i])
                break
        assert float(packed[r]) == pytest.approx(ref, abs=1e-6), r
        if n:
            assert float(median_depth(w[r][None], t[r][None])[0]) == pytest.approx(ref, abs=1e-6), r
    assert float(packed[0]) == pytest.approx(float(t[0][1])) and packed[1] == 0 and packed[3] == 0


def test_median_depth_keeps_a_half_transparent_thin_surface_where_the_mean_does_not():
    """A thin sheet that takes 60 % of the light in front of a wall: the expected depth
    lies between them, the median on the sheet (why `render --depth median` for TSDF)."""
    d, o = torch.tensor([[0.0, 0.0, 1.0]]), torch.zeros(1, 3)

    def sheet_and_wall(x):
        sheet = (x[:, 2] > 1.0) & (x[:, 2] < 1.01)  # optical thickness 0.916: 60 % absorbed
        return torch.where(sheet, 91.6, torch.where(x[:, 2] > 3.0, 5000.0, 0.0))

    t, w, _ = _render_density(sheet_and_wall, o, d, torch.full((1,), 0.5), torch.full((1,), 4.0), n=8192)
    assert float(median_depth(w, t)[0]) == pytest.approx(1.0, abs=0.02)
    assert float(render_depth(w, t, normalize=True)[0]) == pytest.approx(0.6 * 1.005 + 0.4 * 3.0, abs=0.03)


def test_density_slab_renders_its_z_depth_on_tilted_rays():
    # camera at the origin looking down +z; directions have camera z = 1 (the convention)
    z0 = 2.0
    d = torch.tensor([[0.0, 0.0, 1.0], [0.3, -0.2, 1.0], [-0.5, 0.4, 1.0]])
    o = torch.zeros(3, 3)

    def slab(x):  # opaque slab from z0 to z0 + 0.5
        return torch.where((x[:, 2] > z0) & (x[:, 2] < z0 + 0.5), 2000.0, 0.0)

    t, w, _ = _render_density(slab, o, d, torch.full((3,), 0.5), torch.full((3,), 4.0), n=4096)
    depth = render_depth(w, t)
    assert torch.allclose(accumulate(w), torch.ones(3), atol=1e-4)
    # z-depth, not the distance along the ray: the same for every ray
    assert torch.allclose(depth, torch.full((3,), z0), atol=2e-3)


def test_ray_aabb():
    o = torch.tensor([[-3.0, 0.0, 0.0], [-3.0, 5.0, 0.0], [0.0, 0.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    aabb = torch.tensor([[-1.0, -1, -1], [1.0, 1, 1]])
    near, far, hit = ray_aabb(o, d, aabb, near_min=0.1)
    assert hit.tolist() == [True, False, True]
    assert torch.allclose(near[[0, 2]], torch.tensor([2.0, 0.1])) and torch.allclose(far[[0, 2]], torch.tensor([4.0, 1.0]))
    assert near[1] == far[1]


def _brute_force_pdf(bins, weights, u, eps=1e-5):
    out = np.zeros_like(u)
    for r in range(bins.shape[0]):
        w = weights[r] + eps
        cdf = np.concatenate([[0.0], np.cumsum(w / w.sum())])
        for j, uj in enumerate(u[r]):
            i = 0
            while i < len(w) - 1 and cdf[i + 1] <= uj:
                i += 1
            frac = (uj - cdf[i]) / (cdf[i + 1] - cdf[i])
            out[r, j] = bins[r, i] + frac * (bins[r, i + 1] - bins[r, i])
    return out


def test_sample_pdf_matches_a_brute_force_inverse_cdf():
    g = torch.Generator().manual_seed(2)
    bins = torch.sort(torch.rand(4, 11, generator=g) * 5, -1)[0].double()
    weights = torch.rand(4, 10, generator=g).double()
    weights[1, 3:7] = 0.0  # empty bins are skipped
    u = torch.sort(torch.rand(4, 32, generator=g).double(), -1)[0]
    got = sample_pdf(bins, weights, 32, u)
    ref = _brute_force_pdf(bins.numpy(), weights.numpy(), u.numpy())
    assert np.allclose(got.numpy(), ref, atol=1e-9)
    assert torch.all(got[:, 1:] >= got[:, :-1])  # sorted u -> sorted samples


def test_sample_pdf_histogram_follows_the_weights():
    bins = torch.linspace(0, 1, 5)[None]
    weights = torch.tensor([[1.0, 0.0, 3.0, 0.0]])
    t = sample_pdf(bins, weights, 4000)  # deterministic evenly spaced u
    counts = torch.histc(t, bins=4, min=0, max=1)
    assert abs(counts[0].item() / 4000 - 0.25) < 0.01 and abs(counts[2].item() / 4000 - 0.75) < 0.01


def _sphere(center, radius, eps=0.02, peak=100.0):
    def density(x):
        r = (x - center).norm(dim=-1)
        return peak * torch.sigmoid((radius - r) / eps)

    return density


def test_sphere_density_gradient_gives_analytic_outward_normals():
    center, radius = torch.tensor([0.1, -0.2, 0.3]), 0.5
    fn = _sphere(center, radius)
    g = torch.Generator().manual_seed(3)
    dirs = torch.nn.functional.normalize(torch.randn(50, 3, generator=g), dim=-1)
    x = center + dirs * (radius + 0.01 * torch.randn(50, 1, generator=g))
    for grad in (density_gradient_fd(fn, x, h=1e-3), density_gradient_autograd(fn, x)):
        n = normals_from_gradient(grad)
        assert torch.allclose(n, dirs, atol=2e-3)


def test_rendered_sphere_normals_in_camera_frame_face_the_camera():
    # a camera at -3 z looking at a unit sphere at the origin, rotated about y
    center, radius = torch.zeros(3), 1.0
    fn = _sphere(center, radius, eps=0.003, peak=1000.0)
    a = math.radians(30.0)
    R = torch.tensor([[math.cos(a), 0, -math.sin(a)], [0, 1.0, 0], [math.sin(a), 0, math.cos(a)]])  # cam_from_world
    cam_center = -R.T @ torch.tensor([0.0, 0.0, 3.0])  # t = (0, 0, 3)
    d_cam = torch.tensor([[0.0, 0.0, 1.0], [0.1, 0.05, 1.0], [-0.15, 0.1, 1.0]])
    d = d_cam @ R  # world directions with camera z = 1
    o = cam_center.expand(3, 3)
    near, far, _ = ray_aabb(o, d, torch.tensor([[-1.5] * 3, [1.5] * 3]))
    t, w, _ = _render_density(fn, o, d, near, far, n=4096)
    x = o[:, None, :] + t[..., None] * d[:, None, :]
    n = normals_from_gradient(density_gradient_fd(fn, x.reshape(-1, 3), 1e-3)).reshape(*t.shape, 3)
    N = rotate_to_camera((w[..., None] * n).sum(1), R)
    # analytic: the first hit of each ray with the sphere
    b = (o * d).sum(-1)
    dd = (d * d).sum(-1)
    t_hit = (-b - torch.sqrt(b * b - dd * ((o * o).sum(-1) - radius**2))) / dd
    n_ref = rotate_to_camera((o + t_hit[:, None] * d) / radius, R)
    assert torch.allclose(render_depth(w, t), t_hit, atol=0.01)
    assert torch.allclose(torch.nn.functional.normalize(N, dim=-1), n_ref, atol=0.02)
    assert torch.all((N * d_cam).sum(-1) < 0)  # faces the camera, as MVS normals


def test_flat_density_flags_saturated_and_flat_points_only():
    """A ball whose inside sits at a clamp (as the fast field's density) inside a smooth falloff: the
    six offsets of an inside point are equal, its gradient is zero and it is flagged;
    points on the falloff, where |grad log sigma| = 20 per unit, are kept."""

    def fn(x):
        return torch.exp((20.0 * (1.0 - x.norm(dim=-1))).clamp(max=15.0))

    inside = torch.tensor([[0.0, 0.0, 0.0], [0.1, -0.1, 0.05]])
    shell = torch.tensor([[0.0, 0.0, 0.9], [0.6, 0.6, 0.0], [-0.95, 0.0, 0.1]])
    x = torch.cat([inside, shell])
    grad, dens = density_gradient_fd(fn, x, 1e-2, return_density=True)
    ref = torch.stack([fn(torch.cat([x + e, x - e])).reshape(2, -1) for e in torch.eye(3) * 1e-2]).mean(dim=(0, 1))
    assert torch.allclose(dens, ref, rtol=1e-6)
    flat = flat_density(grad, dens, 1.0)
    assert flat.tolist() == [True, True, False, False, False]
    assert torch.all(grad[:2] == 0)
    # the log-gradient is 20 on the falloff: a threshold above it flags those too
    assert flat_density(grad, dens, 25.0).all()


def test_packed_distortion_matches_the_double_sum_and_prefers_one_surface():
    g = torch.Generator().manual_seed(5)
    lengths = [6, 0, 15, 1, 9]
    R = len(lengths)
    ray = torch.cat([torch.full((n,), r, dtype=torch.long) for r, n in enumerate(lengths)])
    w = torch.rand(ray.numel(), generator=g) * 0.3
    s = torch.cat([torch.sort(torch.rand(n, generator=g) * 4)[0] for n in lengths])
    delta = torch.rand(ray.numel(), generator=g) * 0.2
    loss = distortion_packed(w, s, delta, ray, R)
    start = 0
    for r, n in enumerate(lengths):
        wi, si, di = w[start : start + n].double(), s[start : start + n].double(), delta[start : start + n].double()
        ref = (wi[:, None] * wi[None, :] * (si[:, None] - si[None, :]).abs()).sum() + (wi * wi * di).sum() / 3
        assert torch.allclose(loss[r].double(), ref, rtol=1e-5, atol=1e-7), (r, loss[r], ref)
        start += n
    assert loss[1] == 0
    # the same total weight: one surface, or split between a floater and the surface
    s2 = torch.tensor([1.0, 3.0])
    one = distortion_packed(torch.tensor([0.0, 0.9]), s2, torch.full((2,), 0.05), torch.zeros(2, dtype=torch.long), 1)
    two = distortion_packed(torch.tensor([0.45, 0.45]), s2, torch.full((2,), 0.05), torch.zeros(2, dtype=torch.long), 1)
    assert two > 10 * one


def test_free_mass_is_one_minus_the_transmittance_in_front_of_the_depth():
    """Dense samples of a slab from z = 2: the weight in front of z sums to 1 - T(z) (to
    the sample in which z falls), packed as a per-ray loop, and 0 in front of the slab."""
    o = torch.zeros(3, 3)
    d = torch.tensor([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0], [0.0, -0.2, 1.0]])
    near, far = torch.full((3,), 0.5), torch.full((3,), 4.0)
    t, w, trans = _render_density(lambda x: 3.0 * (x[:, 2] > 2.0), o, d, near, far, n=4096)
    R, S = t.shape
    ray = torch.arange(R).repeat_interleave(S)
    z = torch.tensor([1.5, 2.5, 3.0])
    m = free_mass(w.reshape(-1), t.reshape(-1), ray, z)
    sigma_len = 3.0 * (z - 2.0).clamp_min(0) * d.norm(dim=-1)  # optical depth to z
    assert torch.allclose(m, 1 - torch.exp(-sigma_len), atol=5e-3), (m, 1 - torch.exp(-sigma_len))
    assert m[0].item() == 0.0
    g = torch.Generator().manual_seed(3)
    lengths = [4, 0, 7]
    ray = torch.cat([torch.full((n,), r, dtype=torch.long) for r, n in enumerate(lengths)])
    wp = torch.rand(ray.numel(), generator=g) * 0.2
    tp = torch.cat([torch.sort(torch.rand(n, generator=g) * 3)[0] for n in lengths])
    z = torch.tensor([1.0, 2.0, 1.7])
    got = free_mass(wp, tp, ray, z)
    start = 0
    for r, n in enumerate(lengths):
        ref = sum(float(wp[i]) for i in range(start, start + n) if float(tp[i]) < float(z[r]))
        assert got[r].item() == pytest.approx(ref, abs=1e-6)
        start += n


@pytest.mark.device
def test_packed_rendering_on_the_device_matches_dense_compositing(device):
    """The packed functions (torch paths off the CPU) against dense compositing of the
    same samples, with gradients, on ``--device``."""
    g = torch.Generator().manual_seed(11)
    R, S = 7, 13
    sigma = (torch.rand(R, S, generator=g) * 4.0).requires_grad_(True)
    rgb = torch.rand(R, S, 3, generator=g)
    deltas = torch.rand(R, S, generator=g) * 0.2 + 0.01
    t = torch.cumsum(deltas, dim=-1)
    w_ref, _ = render_weights(sigma, deltas)
    c_ref = (w_ref[..., None] * rgb).sum(1)
    (c_ref.sum() + render_depth(w_ref, t).sum()).backward()
    grad_ref = sigma.grad.clone()
    ray = torch.arange(R).repeat_interleave(S).to(device)
    sig_d = sigma.detach().reshape(-1).to(device).requires_grad_(True)
    col, depth, opacity, w = composite_packed(sig_d, rgb.reshape(-1, 3).to(device), deltas.reshape(-1).to(device),
                                              t.reshape(-1).to(device), ray, R)
    (col.sum() + depth.sum()).backward()
    assert col.device.type == device.type
    assert torch.allclose(col.cpu(), c_ref.detach(), atol=1e-5)
    assert torch.allclose(depth.cpu(), render_depth(w_ref, t).detach(), atol=1e-5)
    assert torch.allclose(opacity.cpu(), w_ref.sum(-1).detach(), atol=1e-5)
    assert torch.allclose(sig_d.grad.cpu().reshape(R, S), grad_ref, atol=1e-4)


def test_log_gradient_is_exact_for_an_exponential_density_and_the_eikonal_is_zero_at_one_over_beta():
    """σ = exp(a · x + b): central differences of log σ give a exactly, those of σ
    divided by σ are off by sinh(h a_k) / (h a_k); the eikonal residual of
    s = -β (log σ + log 2β) vanishes where |a| = 1/β and is (β|a| - 1)² elsewhere."""
    beta, h = 0.02, 0.01
    a = torch.tensor([30.0, -40.0, 0.0])  # |a| = 50 = 1 / beta
    fn = lambda x: torch.exp(x @ a + 0.3)  # noqa: E731
    x = torch.rand(64, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float32) * 0.1
    eye = torch.eye(3) * h
    sig6 = fn((x[:, None, :] + torch.cat([eye, -eye])[None]).reshape(-1, 3)).view(-1, 6)
    lg, valid = fd_log_gradient(sig6, h)
    assert valid.all() and torch.allclose(lg, a.expand_as(lg), atol=2e-3)
    naive = density_gradient_fd(fn, x, h) / fn(x)[:, None]
    assert naive[:, 0].mean() == pytest.approx(float(torch.sinh(torch.tensor(h * 30.0)) / h), rel=1e-3)
    assert eikonal_residual(lg, beta).max() < 1e-5
    assert eikonal_residual(2 * lg, beta).mean().item() == pytest.approx(1.0, rel=1e-3)  # (2 - 1)^2
    sig6[0, 4] = 0.0  # an offset outside the box
    assert not fd_log_gradient(sig6, h)[1][0] and fd_log_gradient(sig6, h, ceiling=1e-9)[1].sum() == 0
