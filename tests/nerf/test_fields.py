"""Fields: encodings, the density clamp, central differences, occupancy (each kernel op against
its reference is in test_ops.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mvgnerf.nerf import ops
from mvgnerf.nerf.fields import (
    FastField,
    OccupancyGrid,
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


def test_occupancy_grid_follows_the_density():
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    grid = OccupancyGrid(aabb, resolution=16)

    def ball(x):
        return torch.where(x.norm(dim=-1) < 0.5, 10.0, 0.0)

    for _ in range(3):
        grid.update(ball, threshold=1.0, warmup=True)
    assert grid.query(torch.tensor([[0.0, 0.0, 0.0]])).item()
    assert not grid.query(torch.tensor([[0.9, 0.9, 0.9]])).item()
    assert not grid.query(torch.tensor([[2.0, 0.0, 0.0]])).item()  # outside the box
    occupied = grid.binary.float().mean().item()
    assert 0.0 < occupied < 4 / 3 * 3.1416 * 0.6**3 / 8
    # a narrow camera on the +x axis sees the middle of the box, not its corners
    from mvgnerf.data.camera import look_at

    cam = torch.tensor(look_at([3.0, 0, 0], [0.0, 0, 0], [0, 0, 1.0]), dtype=torch.float32)[None]
    K = torch.tensor([[[40.0, 0, 8], [0, 40.0, 8], [0, 0, 1]]])
    grid.mark_unseen(K, cam, torch.tensor([[16, 16]]))
    assert grid.occs[grid.cell_index(torch.tensor([[0.95, 0.95, 0.95]]))].item() == -1.0
    assert grid.occs[grid.cell_index(torch.tensor([[0.0, 0.0, 0.0]]))].item() > 0
    assert grid.query(torch.tensor([[0.0, 0.0, 0.0]])).item()



def test_occupancy_update_is_a_max_ema_over_the_visited_cells():
    """Against a per-cell loop over the points the update evaluated: each visited
    cell is evaluated once; unvisited and unseen cells keep their value."""
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    grid = OccupancyGrid(aabb, resolution=8)
    g = torch.Generator().manual_seed(0)
    grid.occs.uniform_(0.0, 5.0, generator=g)
    grid.occs[:40] = -1.0
    grid.binary = grid.occs > 2.0
    before = grid.occs.clone()
    seen = []

    def field(x):
        seen.append(x.clone())
        return (x * 7).sin().abs().sum(-1) * 3

    grid.update(field, threshold=10.0, decay=0.5, generator=g, fraction=0.5)
    x = torch.cat(seen)
    cells = grid.cell_index(x)
    ref = before.clone()
    visited = set()
    for c, v in zip(cells.tolist(), field(x).tolist()):
        assert c not in visited
        ref[c] = max(before[c].item() * 0.5, v)
        visited.add(c)
    assert len(visited) > 100 and min(visited) >= 40
    assert torch.allclose(grid.occs, ref, atol=1e-6)
    mean = ref[ref >= 0].mean()
    assert torch.equal(grid.binary, (ref > mean) & (ref >= 0))


def _ball_views(eyes, radius, size=96, f=80.0):
    """Exact z-depth maps ``[V, H, W]`` of a ball of ``radius`` at the origin (0: the ray
    misses it) seen from ``eyes``, with ``K [V, 3, 3]`` and ``cam_from_world [V, 3, 4]``."""
    from mvgnerf.data.camera import look_at

    K = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]], dtype=torch.float64)
    v, u = torch.meshgrid(torch.arange(size, dtype=torch.float64) + 0.5, torch.arange(size, dtype=torch.float64) + 0.5,
                          indexing="ij")
    d_cam = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(K).T  # [H, W, 3], z = 1
    cams, depths = [], []
    for eye in eyes:
        cam = torch.tensor(look_at(eye, [0.0, 0, 0], [0, 0, 1.0]))
        R, t = cam[:, :3], cam[:, 3]
        o = -R.T @ t
        d = d_cam @ R  # world directions (rows: R^T d_cam)
        a, b, c = (d * d).sum(-1), 2 * (d @ o), o @ o - radius**2
        disc = b * b - 4 * a * c
        hit = (-b - disc.clamp_min(0).sqrt()) / (2 * a)
        depths.append(torch.where(disc > 0, hit, torch.zeros_like(hit)))
        cams.append(cam)
    V = len(eyes)
    return K.float().expand(V, 3, 3), torch.stack(cams).float(), torch.stack(depths).float()


def test_free_from_priors_carves_only_what_two_confident_views_see_through():
    """A ball of radius 0.8 seen by two cameras: no free cell reaches into the ball (a
    cell's centre farther than radius + its half-diagonal), the cells on the first
    camera's axis between it and the ball are free, and they are not with one view of
    the two unsure there, nor when three views must agree."""
    grid = OccupancyGrid(torch.tensor([[-2.0] * 3, [2.0] * 3]), resolution=16)
    K, cams, depth = _ball_views([[3.0, 0, 0], [3.0, 0.4, 0.3]], 0.8)
    conf = torch.ones_like(depth)
    n = grid.free_from_priors(K, cams, depth, conf, min_views=2)
    centres = grid.cell_centers(torch.nonzero(grid.prior_free).flatten())
    half_diag = 0.5 * 3**0.5 * 4.0 / 16
    assert n == len(centres) > 0
    assert (centres.norm(dim=-1) > 0.8 + half_diag).all()
    on_axis = grid.cell_index(torch.tensor([[1.6, 0.1, 0.1], [1.9, 0.1, 0.1]]))
    assert grid.prior_free[on_axis].all()
    behind = grid.cell_index(torch.tensor([[-1.1, 0.1, 0.1], [0.1, 0.1, 0.1]]))
    assert not grid.prior_free[behind].any()
    assert grid.free_from_priors(K, cams, depth, conf, min_views=3) == 0
    unsure = conf.clone()
    unsure[1] = 0.2
    grid.free_from_priors(K, cams, depth, unsure, min_views=2)
    assert not grid.prior_free[on_axis].any()
    assert grid.free_from_priors(K, cams, depth, unsure, min_views=1) >= n  # the sure view alone


def test_update_holds_prior_free_cells_empty():
    """With ``hold_free`` a prior-free cell stays unoccupied however dense; its value is
    still updated, so without the hold it is occupied again."""
    grid = OccupancyGrid(torch.tensor([[-1.0] * 3, [1.0] * 3]), resolution=8)
    grid.prior_free[: 8**3 // 2] = True
    dense = lambda x: torch.full((x.shape[0],), 100.0)  # noqa: E731
    grid.update(dense, threshold=1.0, warmup=True, hold_free=True)
    assert not grid.binary[: 8**3 // 2].any() and grid.binary[8**3 // 2 :].all()
    assert (grid.occs == 100.0).all()
    grid.update(dense, threshold=1.0, warmup=True)
    assert grid.binary.all()


def test_hold_from_priors_holds_the_cells_of_the_surface_two_confident_views_see():
    """A ball of radius 0.8 seen by two cameras: every held cell lies on the sphere (its
    centre within half a diagonal of radius 0.8), each cell a brute-force back-projection
    of both views' pixels puts a point in is held, one view alone holds nothing at
    min_views 2, and an unsure view holds nothing."""
    grid = OccupancyGrid(torch.tensor([[-2.0] * 3, [2.0] * 3]), resolution=16)
    eyes = [[3.0, 0, 0], [3.0, 0.4, 0.3]]
    K, cams, depth = _ball_views(eyes, 0.8)
    conf = torch.ones_like(depth)
    n = grid.hold_from_priors(K, cams, depth, conf, min_views=2)
    held = torch.nonzero(grid.prior_held).flatten()
    half_diag = 0.5 * 3**0.5 * 4.0 / 16
    assert n == len(held) > 10
    assert ((grid.cell_centers(held).norm(dim=-1) - 0.8).abs() <= half_diag + 1e-5).all()
    # brute force: every pixel with a depth, one at a time, through the inverse pose
    counts = {}
    for v in range(2):
        seen = set()
        Kv, cam = K[v].double().numpy(), cams[v].double().numpy()
        world_from_cam = np.linalg.inv(np.vstack([cam, [0, 0, 0, 1]]))
        for j, i in zip(*np.nonzero(depth[v].numpy() > 0)):
            z = float(depth[v, j, i])
            x_cam = z * np.linalg.solve(Kv, [i + 0.5, j + 0.5, 1.0])
            x = (world_from_cam @ np.append(x_cam, 1.0))[:3]
            seen.add(int(grid.cell_index(torch.tensor(x, dtype=torch.float32))))
        for c in seen:
            counts[c] = counts.get(c, 0) + 1
    both = sorted(c for c, k in counts.items() if k == 2)
    assert len(both) > 0.9 * n  # the float32 path may put a point on the other side of a face
    assert grid.prior_held[torch.tensor(both)].float().mean() > 0.98
    assert grid.hold_from_priors(K[:1], cams[:1], depth[:1], conf[:1], min_views=2) == 0
    assert grid.hold_from_priors(K[:1], cams[:1], depth[:1], conf[:1], min_views=1) > 0
    unsure = conf.clone()
    unsure[1] = 0.2
    assert grid.hold_from_priors(K, cams, depth, unsure, min_views=2) == 0


def test_update_holds_prior_held_cells_occupied():
    """With ``hold_occupied`` a held cell stays occupied where the density is zero;
    without the hold the same update empties it."""
    grid = OccupancyGrid(torch.tensor([[-1.0] * 3, [1.0] * 3]), resolution=8)
    grid.prior_held[:10] = True
    empty = lambda x: torch.zeros(x.shape[0])  # noqa: E731
    grid.update(empty, threshold=1.0, warmup=True, hold_occupied=True)
    assert grid.binary[:10].all() and not grid.binary[10:].any()
    grid.update(empty, threshold=1.0, warmup=True)
    assert not grid.binary.any()


def _random_grid(resolution: int, seed: int) -> OccupancyGrid:
    grid = OccupancyGrid(torch.tensor([[-1.0, -2.0, -1.0], [1.0, 2.0, 3.0]]), resolution=resolution)
    g = torch.Generator().manual_seed(seed)
    grid.occs.uniform_(0.0, 6.0, generator=g)
    grid.occs[torch.rand(resolution**3, generator=g) < 0.2] = -1.0  # unseen
    grid.binary = grid.occs > 2.5
    return grid


@pytest.mark.parametrize("thr,skip_above", [(2.0, 1.5), (0.2, 16.0)])
def test_occupancy_update_skips_cells_that_stay_occupied(thr, skip_above):
    """A visited cell whose decayed value is above skip_above x the threshold is not
    evaluated and only decays (it is occupied whatever its density); the rest follow
    the max-EMA. Checked cell by cell against the values before, with the per-cell visit
    rates of draws with replacement."""
    grid = _random_grid(16, 0)
    before, occupied_before = grid.occs.clone(), grid.binary.clone()
    seen = []

    def field(x):
        seen.append(x.clone())
        return (x * 5).sin().abs().sum(-1) * 2

    decay, level = 0.8, skip_above * thr
    grid.update(field, threshold=thr, decay=decay, generator=torch.Generator().manual_seed(1), fraction=0.25,
                skip_above=skip_above)
    x = torch.cat(seen)
    evaluated = grid.cell_index(x)
    assert len(set(evaluated.tolist())) == len(evaluated)
    assert torch.all(before[evaluated] >= 0) and torch.all(before[evaluated] * decay <= level)
    assert torch.all(grid.occs[evaluated] == torch.maximum(before[evaluated] * decay, field(x)))
    rest = torch.ones_like(grid.binary)
    rest[evaluated] = False
    changed = rest & (grid.occs != before)
    skipped = changed & (before * decay > level)
    assert torch.equal(changed, skipped)  # any other visited cell was evaluated
    assert skipped.sum() > 100 and len(evaluated) > 100
    assert torch.allclose(grid.occs[skipped], before[skipped] * decay) and torch.all(grid.binary[skipped])
    assert torch.all(grid.occs[before < 0] == -1) and not grid.binary[before < 0].any()
    # visit rates: 1 - exp(-1/4) of all seen cells, more of the occupied ones
    visited = changed.clone()
    visited[evaluated] = True
    free = (before >= 0) & ~occupied_before & (before * decay <= level)
    rate_free = visited[free].float().mean().item()
    assert abs(rate_free - (1 - math.exp(-0.25))) < 0.03
    n_occ, m = int(occupied_before.sum()), int(16**3 * 0.25)
    p_occ = 1 - math.exp(-m / n_occ)
    rate_occ = visited[occupied_before & (before >= 0)].float().mean().item()
    expected = 1 - (1 - (1 - math.exp(-0.25))) * (1 - p_occ)
    assert abs(rate_occ - expected) < 0.03
    mean = grid.occs[grid.occs >= 0].double().mean().item()
    assert torch.equal(grid.binary, (grid.occs > min(mean, thr)) & (grid.occs >= 0))


