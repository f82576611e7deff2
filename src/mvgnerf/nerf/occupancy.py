"""The fast field's occupancy grid: a binary grid of cells that may hold density (EMA of
the field's density, as in instant-ngp / nerfacc), used to skip empty space, and the
cells the MVS priors hold free or occupied."""

from __future__ import annotations

import math

import torch
from torch import nn

from mvgnerf.data.camera import backproject_depth
from mvgnerf.nerf.draws import new_seed
from mvgnerf.nerf.ops.occupancy import (
    cell_index,
    cell_points,
    occupancy_finish,
    occupancy_mask,
    occupancy_query_torch,
    occupancy_select,
)


def project_cells(
    x: torch.Tensor,  # [C, 3] NeRF-frame points
    K: torch.Tensor,  # [3, 3]
    cam_from_nerf: torch.Tensor,  # [3, 4]
    width: int,
    height: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:  # inside [C], z [C], u [C], w [C]
    """Camera z-depth and pixel coordinates (COLMAP's: pixel ``i`` covers ``[i, i + 1)``) of
    ``x``, and whether it lies in front of the camera and inside the image."""
    xc = x @ cam_from_nerf[:, :3].T + cam_from_nerf[:, 3]
    uvw = xc @ K.T
    z = uvw[:, 2]
    u, w = uvw[:, 0] / z.clamp_min(1e-9), uvw[:, 1] / z.clamp_min(1e-9)
    return (z > 0) & (u >= 0) & (u < width) & (w >= 0) & (w < height), z, u, w


class OccupancyGrid(nn.Module):
    """Cells of the field's box that may hold density (nerfacc's ``OccGridEstimator``).

    ``occs`` keeps an exponential moving maximum of the density sampled in each cell;
    a cell is occupied when it exceeds ``min(mean, threshold)``. Cells seen by no
    training camera are fixed at -1 (never occupied) so nothing grows there.
    """

    def __init__(self, aabb: torch.Tensor, resolution: int = 128) -> None:
        super().__init__()
        self.resolution = resolution
        self.register_buffer("aabb", aabb.clone())
        self.register_buffer("occs", torch.zeros(resolution**3))
        self.register_buffer("binary", torch.ones(resolution**3, dtype=torch.bool))
        # cells the MVS priors see through (free_from_priors); recomputed by every run, not saved
        self.register_buffer("prior_free", torch.zeros(resolution**3, dtype=torch.bool), persistent=False)
        # cells confident MVS points of several views fall in (hold_from_priors); the same
        self.register_buffer("prior_held", torch.zeros(resolution**3, dtype=torch.bool), persistent=False)

    def cell_centers(self, idx: torch.Tensor, jitter: torch.Tensor | None = None) -> torch.Tensor:
        return cell_points(idx, self.resolution, self.aabb, jitter)

    def cell_index(self, x: torch.Tensor) -> torch.Tensor:
        return cell_index(x, self.resolution, self.aabb)

    def query(self, x: torch.Tensor) -> torch.Tensor:  # [..., 3] -> [...] bool
        return occupancy_query_torch(x, self.binary, self.aabb)

    def query_rays(
        self,
        origins: torch.Tensor,  # [R, 3]
        directions: torch.Tensor,  # [R, 3]
        t: torch.Tensor,  # [R, S]
    ) -> torch.Tensor:  # [R, S] bool
        """``query(o + t d)`` without the ``[R, S, 3]`` points where the kernel runs."""
        return occupancy_mask(origins, directions, t, self.binary, self.aabb)

    @torch.no_grad()
    def mark_unseen(self, K: torch.Tensor, cams_from_nerf: torch.Tensor, sizes: torch.Tensor,
                    chunk: int = 1 << 18) -> None:
        """Fix cells whose centre no camera sees at -1 (never occupied).

        ``K [V, 3, 3]``, ``cams_from_nerf [V, 3, 4]``, ``sizes [V, 2]`` (width, height).
        """
        n = self.resolution**3
        for start in range(0, n, chunk):
            idx = torch.arange(start, min(start + chunk, n), device=self.occs.device)
            x = self.cell_centers(idx)  # [C, 3]
            unseen = torch.arange(len(idx), device=x.device)  # each view projects only the cells none saw yet
            for v in range(cams_from_nerf.shape[0]):
                if unseen.numel() == 0:
                    break
                hit = project_cells(x[unseen], K[v], cams_from_nerf[v], int(sizes[v, 0]), int(sizes[v, 1]))[0]
                unseen = unseen[~hit]
            self.occs[idx[unseen]] = -1.0
        self.binary &= self.occs >= 0

    @torch.no_grad()
    def free_from_priors(
        self,
        K: torch.Tensor,  # [V, 3, 3]
        cams_from_nerf: torch.Tensor,  # [V, 3, 4]
        depth: torch.Tensor,  # [V, H, W] NeRF-frame z-depth, 0 = no prior
        confidence: torch.Tensor,  # [V, H, W] in [0, 1]
        min_confidence: float = 0.5,
        min_views: int = 2,
        margin: float = 0.02,
        window: int = 5,
        chunk: int = 1 << 18,
    ) -> int:
        """Set ``prior_free``: the cells that confident MVS depth sees through; returns their number.

        View ``v`` *carves* a cell when its centre projects into the image at camera
        depth ``z > 0`` and ``z + m < D_min``, where ``D_min`` is the smallest depth in a
        ``window`` x ``window`` pixel neighbourhood whose pixels all have a depth and
        confidence ``>= min_confidence`` (one unsure pixel: no carving there), and
        ``m = margin D_min`` plus the cell's diagonal. A cell is free when at least
        ``min_views`` views carve it, so one view's confidently wrong depth removes
        nothing. Cells seen by no view (``occs < 0``) are left alone.
        """
        V, H, W = depth.shape
        ok = (depth > 0) & (confidence >= min_confidence)
        pad = window // 2
        big = torch.finfo(depth.dtype).max
        # min-pool of the depth with unsure pixels as 0 (-max-pool of the negation), then 0 -> no carving
        masked = torch.where(ok, depth, torch.zeros_like(depth))
        d_min = -torch.nn.functional.max_pool2d(-masked[:, None], window, 1, pad)[:, 0]  # [V, H, W]
        all_ok = -torch.nn.functional.max_pool2d(-ok[:, None].to(depth.dtype), window, 1, pad)[:, 0] > 0.5
        d_min = torch.where(all_ok, d_min, torch.full_like(d_min, -big))
        diag = float(((self.aabb[1] - self.aabb[0]) / self.resolution).norm())
        n = self.resolution**3
        free = torch.zeros(n, dtype=torch.bool, device=self.occs.device)
        for start in range(0, n, chunk):
            idx = torch.arange(start, min(start + chunk, n), device=self.occs.device)
            x = self.cell_centers(idx)  # [C, 3]
            count = torch.zeros(len(idx), dtype=torch.int32, device=x.device)
            for v in range(V):
                inside, z, u, w = project_cells(x, K[v], cams_from_nerf[v], W, H)
                dm = d_min[v][w.long().clamp(0, H - 1), u.long().clamp(0, W - 1)]
                count += (inside & (z + margin * dm + diag < dm)).to(torch.int32)
            free[idx] = count >= min_views
        free &= self.occs >= 0
        self.prior_free = free
        return int(free.sum())

    @torch.no_grad()
    def hold_from_priors(
        self,
        K: torch.Tensor,  # [V, 3, 3]
        cams_from_nerf: torch.Tensor,  # [V, 3, 4]
        depth: torch.Tensor,  # [V, H, W] NeRF-frame z-depth, 0 = no prior
        confidence: torch.Tensor,  # [V, H, W] in [0, 1]
        min_confidence: float = 0.5,
        min_views: int = 2,
    ) -> int:
        """Set ``prior_held``: the cells holding a confident MVS point of at least
        ``min_views`` views; returns their number.

        Each view's pixels with depth ``z > 0`` and confidence ``>= min_confidence`` are
        lifted to NeRF points (:func:`~mvgnerf.data.camera.backproject_depth`); a cell
        counts each view once. Held cells stay
        occupied (:meth:`update`), so a structure thinner than a cell, which the EMA of a
        random point per cell misses while its density is still low, keeps its samples.
        """
        V = depth.shape[0]
        n = self.resolution**3
        count = torch.zeros(n, dtype=torch.int32, device=self.occs.device)
        for v in range(V):
            ok = (depth[v] > 0) & (confidence[v] >= min_confidence)
            if not ok.any():
                continue
            x = backproject_depth(depth[v], K[v], cams_from_nerf[v])[ok]  # [P, 3]
            inside = ((x >= self.aabb[0]) & (x <= self.aabb[1])).all(dim=-1)
            cells = torch.unique(self.cell_index(x[inside]))
            count[cells] += 1
        held = (count >= min_views) & (self.occs >= 0)
        self.prior_held = held
        return int(held.sum())

    def visit_thresholds(self, fraction: float, warmup: bool) -> tuple[int, int]:
        """24-bit thresholds of the per-cell draws that pick the visited cells: all
        during warm-up (grids up to 64^3); else each cell with the probability of being
        among ``n * fraction`` draws with replacement, ``1 - exp(-fraction)``, and each
        occupied cell also with that of being among as many draws from the occupied
        cells (all of them when they are fewer)."""
        n = self.resolution**3
        if warmup and n <= 1 << 18:
            return 1 << 24, 1 << 24
        m = max(int(n * fraction), 1)
        n_occ = int(self.binary.sum())
        p_occ = 1.0 if n_occ <= m else 1.0 - math.exp(-m / n_occ)
        return int((1.0 - math.exp(-fraction)) * (1 << 24)), int(p_occ * (1 << 24))

    @torch.no_grad()
    def update(self, density_fn, threshold: float, decay: float = 0.95, warmup: bool = False,
               generator: torch.Generator | None = None, chunk: int = 1 << 18, fraction: float = 0.25,
               skip_above: float = 16.0, hold_free: bool = False, hold_occupied: bool = False) -> None:
        """One EMA update ``occ <- max(decay * occ, σ(x))`` of the visited cells
        (:meth:`visit_thresholds`), each at a random point inside the cell; then a cell is
        occupied when its value exceeds ``min(mean over seen cells, threshold)``.

        A visited cell with ``decay * occ > skip_above * threshold`` only decays, without
        an evaluation: it stays occupied whatever its density, and its value can fall
        below the threshold only after ``log(skip_above) / -log(decay)`` more visits (54
        at the defaults), all of them evaluated, any one of which that finds density
        restores it, as the full update would. (Skipping every cell above the threshold
        pruned cells that hold density in a small part of their volume on a single
        unlucky point.) Mid-training this skips the unseen insides of things, a large
        share of the occupied cells. The draws are :mod:`~mvgnerf.nerf.draws` of the cell
        index, so the C++ kernel (CPU) and the torch path pick the same cells. With
        ``hold_free`` the cells of ``prior_free`` stay unoccupied whatever their value
        (their values are still updated); with ``hold_occupied`` those of ``prior_held``
        stay occupied."""
        p_uniform, p_occupied = self.visit_thresholds(fraction, warmup)
        seed = new_seed(generator, self.occs.device)
        idx, x = occupancy_select(self.occs, self.binary, self.aabb, p_uniform, p_occupied, seed, decay,
                                  skip_above * threshold)
        new = torch.cat([density_fn(x[s : s + chunk]) for s in range(0, len(idx), chunk)]) if len(idx) else x[:, 0]
        self.binary = occupancy_finish(self.occs, idx, new, threshold)
        if hold_free:
            self.binary &= ~self.prior_free
        if hold_occupied:
            self.binary |= self.prior_held
