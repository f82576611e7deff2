"""A radiance model: field(s), background, sampler, and ``render_rays``.

``render_rays`` takes NeRF-frame rays whose directions have camera-frame z = 1 (see
:mod:`mvgnerf.nerf.rendering`) and returns ``rgb [R, 3]``, ``depth [R]`` (z-depth,
NeRF units), ``opacity [R]``, optionally ``normal [R, 3]`` (camera frame) and, for the
vanilla field, ``rgb_coarse``.

The field's box is centred on the scene box (the normalisation's, largest half-size 1)
and ``bound`` times its half-size on each axis (a half-size below a quarter of the
largest counts as a quarter): a cube around a flat scene left empty air next to the
cameras, where floaters grew that only the held-out views saw (benchmarks/RESULTS.md,
`nerf-floaters`).

Samplers:

* ``vanilla``: 64 stratified samples through the coarse network, then 128 samples by
  inverse-CDF of the coarse weights; the fine network renders the sorted union (192).
* ``fast``: ``samples`` stratified candidates in the field's box (in training jittered
  by :mod:`~mvgnerf.nerf.draws`, drawn in C++ on the CPU), of which only those in
  occupied cells of the :class:`~mvgnerf.nerf.occupancy.OccupancyGrid` are evaluated.
  A density-only pass without gradients, front to back in rounds of
  ``early_stop_round`` samples per ray, first drops samples where the transmittance
  is below ``early_stop`` (the ray is already opaque); the rest are evaluated and
  composited packed (:func:`~mvgnerf.nerf.rendering.render_weights_packed`), so the
  cost follows the samples kept, not ``samples`` per ray. On the CPU one C++ pass does
  the occupancy test, intervals and early stop (:mod:`mvgnerf.nerf.ops.march`), and in
  training the kept samples reuse its density activations. (Extra samples around the
  MVS depth, NerfingMVS-style, were tried and removed: on the object scene they cost
  throughput and made the normals worse, benchmarks/RESULTS.md,
  `nerf-geometry-gt-nerf-mvg-nerf`, `nerf-geometry-gt-nerf-depth-mvg-nerf-noguided`.)

Normals ``n = -∇σ/|∇σ|`` and ``N̂ = Σ w n`` (packed samples for both fields):

* ``normal_samples = 0`` (``--normal-points all``, the paper's): over every sample the
  renderer keeps, as the paper integrates over all of them;
* ``normal_samples = k > 0`` (``--normal-points heaviest``, the default, beyond the
  paper; it measured far better at a CPU budget): over each
  ray's ``k`` samples of largest (detached) weight above ``normal_weight_min``
  (:func:`~mvgnerf.nerf.ops.normals.top_weights`); once the density concentrates at
  surfaces they carry nearly all the weight, at a bounded cost of ``6 k`` density
  evaluations per ray for the central differences.

Rendering without gradients (test views, figures) leaves out samples of weight below
``render_normal_weight_min`` (1e-4): each would change ``N̂`` by less than its weight,
and their central differences were most of the cost of a rendered view.

Either way, points where the normal is undefined are left out of the sum: a flat or
saturated density (``∇σ = 0``, :func:`~mvgnerf.nerf.rendering.flat_density`), where its
loss gradient grew without bound and made long runs diverge.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass

import torch
from torch import nn

from mvgnerf.nerf.draws import new_seed
from mvgnerf.nerf.fields import Background, FastField, VanillaField, spherical_harmonics
from mvgnerf.nerf.occupancy import OccupancyGrid
from mvgnerf.nerf.ops.composite import composite_packed
from mvgnerf.nerf.ops.hash_mlp import MAX_LOG_SIGMA
from mvgnerf.nerf.ops.march import SAVE_ALL, SAVE_LAST, march
from mvgnerf.nerf.ops.normals import top_weights
from mvgnerf.nerf.ops.sampling import stratified
from mvgnerf.nerf.rendering import (
    composite_rgb,
    distortion_packed,
    density_gradient_autograd,
    eikonal_residual,
    fd_gradient,
    fd_log_gradient,
    flat_density,
    free_mass,
    median_depth,
    median_depth_packed,
    normals_from_gradient,
    ray_aabb,
    render_depth,
    render_weights,
    rotate_to_camera,
    sample_intervals,
    sample_pdf,
    stratified_samples,
)


_FAST = inspect.signature(FastField).parameters


@dataclass
class ModelConfig:
    """Architecture and sampler settings stored in every checkpoint."""

    field: str = "fast"
    bound: float = 2.0
    # the scene box's half-extents (NeRF units, the largest 1): the field's box is
    # bound x extent on each axis; (1, 1, 1) in checkpoints from before it was stored
    extent: tuple[float, float, float] = (1.0, 1.0, 1.0)
    background: str = "envmap"
    near_min: float = 0.05
    # vanilla
    coarse_samples: int = 64
    fine_samples: int = 128
    # fast (the architecture's defaults are FastField's, written once there)
    levels: int = _FAST["levels"].default
    log2_table: int = _FAST["log2_table"].default
    finest_resolution: int = _FAST["finest_resolution"].default
    hidden: int = _FAST["hidden"].default
    color_layers: int = _FAST["color_layers"].default
    samples: int = 256
    occ_resolution: int = 128
    occ_threshold: float = 0.01
    early_stop: float = 1e-4
    early_stop_round: int = 16  # occupied samples per ray per round (constant: 15% fewer evaluated than doubling)
    # normals
    normals: str = "finite-difference"
    normal_step: float = 0.01
    # 0: every kept sample (the paper's); k > 0: each ray's k heaviest above normal_weight_min,
    # where 1e-2 gave 28% fewer points than 1e-3 for |ΔN̂| ≈ 0.01 (benchmarks/RESULTS.md, `nerf-normal-samples`);
    # set from TrainConfig.normal_points
    normal_samples: int = 8
    normal_weight_min: float = 1e-2
    render_normal_weight_min: float = 1e-4  # without gradients only (rendering)
    normal_min_log_gradient: float = 0.01
    # > 0 (mvg-sdf): the log-density read as a signed distance of VolSDF's Laplace density
    # with this beta; render_rays then returns the eikonal term at the normal points
    eikonal_beta: float = 0.0


NORMAL_BLOCK = 1 << 16  # normal points per block when rendering without gradients


class RadianceModel(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        if cfg.field == "vanilla":
            self.coarse = VanillaField(self.half_size)
            self.field = VanillaField(self.half_size)
            self.occupancy = None
        elif cfg.field == "fast":
            self.coarse = None
            self.field = FastField(
                self.half_size, levels=cfg.levels, log2_table=cfg.log2_table, finest_resolution=cfg.finest_resolution,
                hidden=cfg.hidden, color_layers=cfg.color_layers,
            )
            self.occupancy = OccupancyGrid(self.field.aabb, cfg.occ_resolution)
        else:
            raise ValueError(f"unknown field {cfg.field!r}")
        self.background = Background(cfg.background)

    @property
    def half_size(self) -> list[float]:
        """Half-size of the field's box per axis: ``bound`` times the scene box's extent."""
        return [self.cfg.bound * float(e) for e in self.cfg.extent]

    @property
    def aabb(self) -> torch.Tensor:
        return self.field.aabb

    @property
    def render_step(self) -> float:
        """Nominal Euclidean sample spacing of the fast sampler (the diagonal of the cube of
        half-size ``bound`` / samples)."""
        return 2.0 * self.cfg.bound * 3**0.5 / self.cfg.samples

    def occupancy_threshold(self) -> float:
        """Density above which a cell counts as occupied: ``σ δ > occ_threshold``."""
        return self.cfg.occ_threshold / self.render_step

    # ------------------------------------------------------------ samplers
    def _eval_dense(self, field, o, d, t):
        """``σ [R, S]``, ``rgb [R, S, 3]`` of ``field`` at every sample of ``t [R, S]``."""
        R, S = t.shape
        x = o[:, None, :] + t[..., None] * d[:, None, :]  # [R, S, 3]
        s, c = field(x.reshape(-1, 3), d[:, None, :].expand(R, S, 3).reshape(-1, 3))
        return s.reshape(R, S), c.reshape(R, S, 3)

    def _march(self, o, d, t, near, far, save: bool | int):
        """The fast sampler after the candidates ``t [R, S]``
        (:func:`~mvgnerf.nerf.ops.march.march` on the field's density)."""
        return march(o, d, t, near, far, self.occupancy.binary, self.aabb, self.field.density_evaluator(),
                     self.cfg.early_stop, self.cfg.early_stop_round, save)

    def _normals(self, field, o, d, ray, t, weights, num_rays, normal_rays, R_cam, out=None):
        """``N̂ = R Σ w n`` ``[R, 3]`` over the packed samples (``ray``, ``t``, ``weights``,
        ``[N]`` each) of the rays with ``normal_rays``: all of them, or each ray's
        ``normal_samples`` heaviest (module doc), leaving out points of flat or
        saturated density, where ``n`` is undefined. With ``eikonal_beta > 0`` and
        gradients on, ``out["eikonal"]`` is the mean eikonal residual of the implied
        signed distance at the same points (:func:`~mvgnerf.nerf.rendering.eikonal_residual`)."""
        cfg = self.cfg
        if cfg.normal_samples > 0:
            idx = top_weights(weights.detach(), ray, num_rays, cfg.normal_samples, cfg.normal_weight_min,
                              normal_rays)
        else:
            w_min = cfg.normal_weight_min if torch.is_grad_enabled() else max(cfg.normal_weight_min,
                                                                               cfg.render_normal_weight_min)
            keep = weights.detach() > w_min if w_min > 0 else None
            if normal_rays is not None:
                keep = normal_rays[ray] if keep is None else keep & normal_rays[ray]
            idx = torch.arange(ray.shape[0], device=ray.device) if keep is None else torch.nonzero(keep).flatten()
        r = ray[idx]
        pts = o[r] + t[idx, None] * d[r]
        # without gradients (rendering) in blocks: every sample's six offsets through the
        # vanilla MLP would not fit in memory at once
        n = max(pts.shape[0], 1)  # one call even without points
        block = n if torch.is_grad_enabled() else NORMAL_BLOCK
        eikonal = cfg.eikonal_beta > 0 and torch.is_grad_enabled() and out is not None
        if eikonal:  # one block: training
            grad, dens, log_grad, valid = self._log_density_gradient(field, pts)
            res = eikonal_residual(log_grad[valid], cfg.eikonal_beta)
            out["eikonal"] = res.mean() if res.numel() else res.sum()
        else:
            parts = [self._density_gradient(field, pts[s : s + block]) for s in range(0, n, block)]
            grad = torch.cat([g for g, _ in parts]) if len(parts) > 1 else parts[0][0]
            dens = torch.cat([v for _, v in parts]) if len(parts) > 1 else parts[0][1]
        ok = ~flat_density(grad, dens, cfg.normal_min_log_gradient)
        idx, r, grad = idx[ok], r[ok], grad[ok]
        n = normals_from_gradient(grad)  # [M, 3]
        normal = torch.zeros(num_rays, 3, device=t.device, dtype=t.dtype).index_add(0, r, weights[idx, None] * n)
        return rotate_to_camera(normal, R_cam) if R_cam is not None else normal

    def _log_density_gradient(self, field, pts):
        """``∇σ``, ``σ``, ``∇ log σ`` and where the last is valid, at ``pts [M, 3]``, from one
        set of six densities (central differences) or by autograd (``∇σ / σ``)."""
        ceiling = math.exp(MAX_LOG_SIGMA) * (1.0 - 1e-3)  # on the clamp the gradient is 0
        if self.cfg.normals == "autograd":
            grad, dens = density_gradient_autograd(field.density, pts, create_graph=True, return_density=True)
            valid = (dens > 1e-10) & (dens < ceiling)
            return grad, dens, grad / dens.clamp_min(1e-10)[:, None], valid
        h = self.cfg.normal_step
        sig = field.fd_densities(pts, h)  # [M, 6]
        return (*fd_gradient(sig, h), *fd_log_gradient(sig, h, ceiling=ceiling))

    def _density_gradient(self, field, pts):
        """``∇σ [M, 3]`` and ``σ [M]`` at ``pts [M, 3]`` (central differences or autograd)."""
        if self.cfg.normals == "autograd":
            return density_gradient_autograd(field.density, pts, create_graph=torch.is_grad_enabled(),
                                             return_density=True)
        return field.density_gradient_fd(pts, self.cfg.normal_step)

    # ------------------------------------------------------------ rendering
    def render_rays(
        self,
        origins: torch.Tensor,  # [R, 3]
        directions: torch.Tensor,  # [R, 3] camera-frame z = 1
        *,
        train: bool = False,
        generator: torch.Generator | None = None,
        normals: bool = False,
        normal_rays: torch.Tensor | None = None,  # [R] bool: rays that need normals
        R_cam: torch.Tensor | None = None,  # [R, 3, 3] or [3, 3] cam_from_nerf rotations
        distortion: bool = False,  # also return the distortion loss per ray (fast field)
        median: bool = False,  # also return depth_median [R] (rendering.median_depth)
        free_depth: torch.Tensor | None = None,  # [R] z-depth: also return free_mass [R] in front of it
    ) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        o, d = origins, directions
        R = o.shape[0]
        near, far, _ = ray_aabb(o, d, self.aabb, cfg.near_min)
        dnorm = d.norm(dim=-1, keepdim=True)  # [R, 1]: t to Euclidean length
        out: dict[str, torch.Tensor] = {}

        def jitter(n):
            return torch.rand(R, n, device=o.device, generator=generator) if train else None

        if cfg.field == "vanilla":
            t_c = stratified_samples(near, far, cfg.coarse_samples, jitter(cfg.coarse_samples))
            starts, ends = sample_intervals(t_c, near, far)
            sig_c, rgb_c = self._eval_dense(self.coarse, o, d, t_c)
            w_c, _ = render_weights(sig_c, (ends - starts) * dnorm)
            bg = self.background(d)
            out["rgb_coarse"] = composite_rgb(w_c, rgb_c, bg)
            bins = torch.cat([starts, ends[:, -1:]], dim=-1)  # [R, S+1]
            u = torch.sort(torch.rand(R, cfg.fine_samples, device=o.device, generator=generator), -1)[0] if train else None
            t_f = sample_pdf(bins, w_c, cfg.fine_samples, u)
            t, _ = torch.sort(torch.cat([t_c, t_f], dim=-1), dim=-1)
            field = self.field
        else:
            t = (stratified(near, far, cfg.samples, new_seed(generator, o.device)) if train
                 else stratified_samples(near, far, cfg.samples))  # [R, S]
            field = self.field
            sh = spherical_harmonics(d)  # [R, 16]: the background's and the colour MLP's
            bg = self.background(d, sh)
        if cfg.field == "vanilla":  # dense samples
            starts, ends = sample_intervals(t, near, far)
            deltas = (ends - starts) * dnorm  # [R, S]
            sigma, rgb = self._eval_dense(field, o, d, t)
            weights, _ = render_weights(sigma, deltas)
            out["rgb"] = composite_rgb(weights, rgb, bg)
            out["depth"] = render_depth(weights, t)
            out["opacity"] = weights.sum(dim=-1)
            if median:
                out["depth_median"] = median_depth(weights, t)
            out["num_samples"] = torch.tensor(t.numel())
            if normals or free_depth is not None:
                S = t.shape[1]
                ray = torch.arange(R, device=o.device).repeat_interleave(S)
                t_k, w_k = t.reshape(-1), weights.reshape(-1)
        else:  # fast: packed samples, only the kept ones
            S = t.shape[1]
            # training keeps every layer's activations for the backward, rendering the last's
            idx, delta_k, state = self._march(o, d, t, near, far,
                                              save=SAVE_ALL if torch.is_grad_enabled() else SAVE_LAST)
            ray = idx // S
            t_k = t.reshape(-1)[idx]
            if state is not None:  # the march's density pass, reused
                sig_k, rgb_k = field.forward_packed(state, d, ray, sh)
            else:
                sig_k, rgb_k = field(o[ray] + t_k[:, None] * d[ray], d[ray])
            rgb, depth, opacity, w_k = composite_packed(sig_k, rgb_k, delta_k, t_k, ray, R)
            out["rgb"] = rgb + (1.0 - opacity)[:, None] * bg
            out["depth"] = depth
            out["opacity"] = opacity
            if median:
                out["depth_median"] = median_depth_packed(w_k, t_k, ray, R)
            out["num_samples"] = torch.tensor(idx.numel())
            if distortion:
                out["distortion"] = distortion_packed(w_k, t_k * dnorm[ray, 0], delta_k, ray, R)
        if free_depth is not None:
            out["free_mass"] = free_mass(w_k, t_k, ray, free_depth)
        if normals:
            out["normal"] = self._normals(field, o, d, ray, t_k, w_k, R, normal_rays, R_cam, out)
        return out

    @torch.no_grad()
    def render_chunked(self, origins, directions, chunk: int = 8192, normals: bool = True, R_cam=None,
                       median: bool = False):
        """Render many rays without gradients, ``chunk`` at a time (the vanilla field, with
        its 192 dense samples per ray through an 8x256 MLP, at most 1,024); tensors on the CPU."""
        if self.cfg.field == "vanilla":
            chunk = min(chunk, 1024)
        parts: dict[str, list[torch.Tensor]] = {}
        for s in range(0, origins.shape[0], chunk):
            res = self.render_rays(origins[s : s + chunk], directions[s : s + chunk], normals=normals, R_cam=R_cam,
                                   median=median)
            for k, v in res.items():
                if v.dim() > 0:
                    parts.setdefault(k, []).append(v.cpu())
        return {k: torch.cat(v) for k, v in parts.items()}
