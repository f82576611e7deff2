"""The occupancy grid: following the density, its EMA update, and the cells the MVS priors hold."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mvgnerf.nerf.occupancy import OccupancyGrid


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


