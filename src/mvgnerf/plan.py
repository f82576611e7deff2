"""The plan of ``mvgnerf run`` / ``compare``: each long stage with an estimated time, before it starts.

Estimates come from rates measured on this machine in a few seconds, not from constants:

* **mvs**: the builtin PatchMatch's photometric pass, with the run's options, on the
  first reference image at half its map size; its time per (pixel x source) scales to
  every reference, and the geometric pass adds ``geom_iterations / num_iterations`` of it.
* **confidence**: the forward-backward reprojection of that small map against itself,
  per (pixel x source), scaled to every map and its sources.
* **train**: the budget itself (``run --train-minutes``, ``compare --train.max-minutes``), the stage stops on it.
* **render**: the field renders a small view; per ray, scaled to the views' pixels.
  Before training that is an untrained field, whose cost per ray differs from the
  trained one's (a fog costs more than empty space or a surface), so ``run``
  estimates it again from the trained field before rendering.
* **mesh**: the untrained field's density per grid point, scaled to the grid.

Calibration runs on the workspace's own images and cameras (so after SfM).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from mvgnerf.data.camera import capped_size, resized_view
from mvgnerf.data.workspace import Workspace


@dataclass
class Estimate:
    stage: str
    seconds: float | None  # None: not estimated
    basis: str  # how it was estimated

    def to_dict(self) -> dict:
        return {"stage": self.stage, "seconds": None if self.seconds is None else round(self.seconds, 1),
                "basis": self.basis}


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def estimate_mvs(ws: Workspace, mvs_config, confidence: bool) -> list[Estimate]:
    """``mvs`` (and ``confidence``) from one small PatchMatch pass on this workspace."""
    from mvgnerf.confidence.reprojection import pixel_errors
    from mvgnerf.mvs.inputs import load_viewset, resolve_device
    from mvgnerf.mvs.patchmatch import patch_match, resolve_kernel
    from mvgnerf.mvs.pipeline import depth_ranges, open_workspace
    from mvgnerf.mvs.views import select_sources

    _, views, points, train = open_workspace(ws.root)
    choices = select_sources(views, points, train, mvs_config.max_src)
    by_name = {v.name: v for v in views}
    names = sorted(choices)
    ref = names[0]
    full = resized_view(by_name[ref], mvs_config.max_image_size).camera
    small = max(32, max(full.width, full.height) // 2)
    device = resolve_device(mvs_config.device)
    rng = depth_ranges(views, points, ws, [ref], mvs_config.depth_min, mvs_config.depth_max)[ref]
    srcs = [by_name[s] for s in choices[ref].sources]
    vs = load_viewset(ws, by_name[ref], srcs, rng[:2], device, None, small)
    gen = torch.Generator(device=device).manual_seed(0)
    resolve_kernel(mvs_config.patchmatch.kernel, device)  # a first use compiles it: not part of the rate
    result = {}
    seconds = _timed(lambda: result.setdefault("r", patch_match(vs, mvs_config.patchmatch, gen)))
    h, w = result["r"].depth.shape
    per_px_src = seconds / (h * w * len(srcs))
    cap = mvs_config.max_image_size
    work = sum(np.prod(capped_size(by_name[n].camera.width, by_name[n].camera.height, cap)) * len(choices[n].sources)
               for n in names)
    pm = mvs_config.patchmatch
    geom = pm.geom_iterations / max(pm.num_iterations, 1) if mvs_config.geometric else 0.0
    size = f"{full.width}x{full.height}"
    out = [Estimate("mvs", work * per_px_src * (1 + geom),
                    f"{len(names)} images at {size}, {seconds:.1f} s for one photometric pass at {w}x{h}")]
    if confidence:
        depth = result["r"].depth
        K = torch.tensor(resized_view(by_name[ref], small).camera.K, dtype=torch.float32, device=device)
        pose = torch.eye(3, 4, device=device)
        t = _timed(lambda: pixel_errors(depth, K, [(depth, K, pose)], k=1))
        out.append(Estimate("confidence", work * t / (h * w), f"{t * 1e3:.0f} ms for one reprojection at {w}x{h}"))
    return out


def estimate_nerf(ws: Workspace, train_config, render_views: float, mesh_resolution: int) -> list[Estimate]:
    """``train`` (its budget), ``render`` and ``mesh`` from an untrained field of the run's kind."""
    from mvgnerf.data.device import resolve_device
    from mvgnerf.nerf.model import RadianceModel
    from mvgnerf.nerf.train import scene_extent

    out = []
    if train_config.max_minutes > 0:
        out.append(Estimate("train", 60.0 * train_config.max_minutes,
                            f"the budget, {train_config.max_minutes:g} min ({train_config.clock} clock)"))
    else:
        out.append(Estimate("train", None, f"no time budget: {train_config.steps:,} steps (the bar shows the ETA)"))
    norm = ws.normalization()
    device = resolve_device(train_config.device)
    torch.manual_seed(0)
    model = RadianceModel(train_config.model_config(scene_extent(norm))).to(device).eval()
    render = estimate_render(ws, model, render_views, device, "untrained field")
    if render is not None:
        out.append(render)
    x = torch.rand(1 << 17, 3, device=device) * 2 - 1
    with torch.no_grad():
        t = _timed(lambda: model.field.density(x))
    points = mesh_resolution ** 3
    out.append(Estimate("mesh", points * t / len(x), f"{mesh_resolution}^3 density queries at {len(x) / t:,.0f}/s"))
    return out


def estimate_render(ws: Workspace, model, num_views: float, device, what: str) -> Estimate | None:
    """``render`` of ``num_views`` views of the test cameras' size by ``model``, from one small
    view (a fraction counts smaller views: a view at half size is 1/4)."""
    from mvgnerf.nerf.data import view_rays
    from mvgnerf.nerf.render import render_view

    views = {v.name: v for v in ws.views()}
    test = [views[n] for n in ws.split().test if n in views]
    if not test or num_views <= 0:
        return None
    small = resized_view(test[0], 48)
    with torch.no_grad():
        t = _timed(lambda: render_view(model, view_rays(small, ws.normalization(), False), device))
    per_ray = t / (small.camera.width * small.camera.height)
    rays = num_views * test[0].camera.width * test[0].camera.height
    return Estimate("render", rays * per_ray, f"{num_views:g} full views, {1 / per_ray:,.0f} rays/s ({what})")


def format_plan(estimates: list[Estimate]) -> str:
    known = [e.seconds for e in estimates if e.seconds is not None]
    lines = ["plan (estimated on this machine):"]
    for e in estimates:
        lines.append(f"  {e.stage:<11} {_fmt(e.seconds):>9}   {e.basis}")
    lines.append(f"  {'total':<11} {_fmt(sum(known)):>9}" + ("" if len(known) == len(estimates) else "   (+ stages not estimated)"))
    return "\n".join(lines)


def format_actuals(estimates: list[Estimate], actual: dict[str, float]) -> str:
    by = {e.stage: e.seconds for e in estimates}
    lines = ["time per stage (estimated -> actual):"]
    for stage, seconds in actual.items():
        lines.append(f"  {stage:<11} {_fmt(by.get(stage)):>9} -> {_fmt(seconds)}")
    lines.append(f"  {'total':<11} {_fmt(sum(x for x in by.values() if x is not None)):>9} -> {_fmt(sum(actual.values()))}")
    return "\n".join(lines)


def _fmt(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    if seconds < 60:
        return f"{seconds:.0f} s"
    if seconds < 3600:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"
