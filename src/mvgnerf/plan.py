"""The plan of ``mvgnerf run`` / ``compare``: each long stage with an estimated time, before it starts.

Estimates come from rates measured on this machine in a few seconds, not from constants.
Kernels are compiled (or loaded from the cache) first, and each timed call follows an
untimed one, so a first run's compile (tens of seconds) is neither a rate nor hidden:
the plan says it apart.

* **mvs**: the builtin PatchMatch's photometric pass, with the run's options, on the
  first reference image at half its map size; its time per (pixel x source) scales to
  every reference, and the geometric pass adds ``geom_iterations / num_iterations`` of it.
* **confidence**: the forward-backward reprojection of that small map against itself,
  per (pixel x source), scaled to every map and its sources.
* **train**: the budget itself (``run --train-minutes``, ``compare --train.max-minutes``);
  the stage ends on it, its evaluations and checkpoints included.
* **render**: a field of the run's kind that renders at about a trained field's cost
  (:func:`trained_like`) draws a small view; per ray, scaled to the views' pixels. An
  untrained field is a fog that fills the whole box: its rays evaluate every sample,
  tens of times a trained field's, whose occupancy grid is empty but near surfaces and
  whose rays stop at the first one. ``run`` estimates it again from the trained field
  before rendering.
* **mesh**: the field's density per grid point, scaled to the grid.
* **TSDF fusion** (compare's ``+renders`` rows): one view integrated into a 128³ grid,
  per voxel, scaled to the grid and the views, plus marching cubes on it, per voxel.

Calibration runs on the workspace's own images and cameras (so after SfM).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mvgnerf.data.camera import capped_size, resized_view
from mvgnerf.data.workspace import Workspace


@dataclass
class Estimate:
    stage: str
    seconds: float | None  # None: not estimated
    basis: str  # how it was estimated
    parts: dict[str, float] | None = None  # a row of several stages: each one's seconds (they sum to seconds)

    def to_dict(self) -> dict:
        d = {"stage": self.stage, "seconds": None if self.seconds is None else round(self.seconds, 1),
             "basis": self.basis}
        return d if self.parts is None else {**d, "parts": {k: round(v, 1) for k, v in self.parts.items()}}

    def with_part(self, name: str, seconds: float, basis: str) -> "Estimate":
        """This row with part ``name`` estimated again (``seconds``, said in ``basis``)."""
        parts = {**(self.parts or {}), name: seconds}
        return Estimate(self.stage, sum(parts.values()), basis, parts)


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _preview_seconds(ws: Workspace, name: str, width: int, height: int) -> float:
    """One four-panel preview (image | depth | normal | confidence) at ``width x height``, written."""
    import tempfile

    from mvgnerf.data.images import read_image, resize_image
    from mvgnerf.data.preview import confidence_panel, write_preview

    g = np.random.default_rng(0)
    depth, normal = g.uniform(1, 2, (height, width)).astype(np.float32), g.normal(size=(height, width, 3))
    with tempfile.TemporaryDirectory() as tmp:
        def once():
            rgb = resize_image(read_image(ws.images_dir / name), width, height)
            write_preview(Path(tmp) / "p.png", rgb, depth, normal.astype(np.float32),
                          [confidence_panel(g.uniform(0, 1, (height, width)).astype(np.float32))])
        return _timed(once)


def estimate_mvs(ws: Workspace, mvs_config, confidence: bool, confidence_previews: bool = False) -> list[Estimate]:
    """``mvs`` (and ``confidence``, with its previews when ``confidence_previews``) from one
    small PatchMatch pass on this workspace."""
    from mvgnerf.confidence.reprojection import pixel_errors
    from mvgnerf.data.device import resolve_device
    from mvgnerf.mvs.inputs import load_viewset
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
    if confidence:  # at the maps' full size, K = 4 of 4 sources: the stage's own shape of work
        depth = torch.nn.functional.interpolate(result["r"].depth[None, None], size=(full.height, full.width),
                                                mode="nearest")[0, 0]
        K = torch.tensor(full.K, dtype=torch.float32, device=device)
        pose = torch.eye(3, 4, device=device)
        pixel_errors(depth[:8, :8], K, [(depth[:8, :8], K, pose)], k=1)  # untimed: the first call's set-up
        t = _timed(lambda: pixel_errors(depth, K, [(depth, K, pose)] * 4, k=4))
        seconds, basis = work * t / (4 * full.width * full.height), f"{t * 1e3:.0f} ms for 4 reprojections"
        if confidence_previews:
            p = _preview_seconds(ws, ref, full.width, full.height)
            seconds += len(names) * p
            basis += f", {p * 1e3:.0f} ms a preview"
        out.append(Estimate("confidence", seconds, f"{basis} at {full.width}x{full.height}"))
    return out


def warm_kernels(mvs: bool = True) -> float:
    """Compile, or load from the cache, the kernels of the estimated stages (PatchMatch
    with ``mvs``, the NeRF's, TSDF fusion's); returns the seconds (a first run's compile,
    apart from every rate)."""
    from mvgnerf.mesh import tsdf
    from mvgnerf.nerf import ops

    t = time.perf_counter()
    if mvs:
        from mvgnerf.mvs.patchmatch import load_kernel

        load_kernel()
    ops.load_kernel()
    tsdf.load_kernel()
    return time.perf_counter() - t


SURFACE_OPTICAL_DEPTH = 3.0  # σ δ per sample in trained_like's occupied cells: 95 % opaque in one, 99.99 % in three


def trained_like(model, ws: Workspace):
    """``model`` (a fast field, changed in place) made to cost what a trained field costs to
    render: its occupancy grid holds only the cells within one cell of an SfM point (the
    scene box's cells when there are none), and its density there is ``σ`` with ``σ δ =``
    :data:`SURFACE_OPTICAL_DEPTH` per sample, so a ray that meets them stops within a few
    samples, as at a trained surface. A vanilla field samples every ray alike, trained
    or not: returned as it is."""
    occ = model.occupancy
    if occ is None:
        return model
    n = occ.resolution
    _, points = ws.model()
    norm = ws.normalization()
    x = torch.from_numpy(norm.nerf_from_world_points(points.xyz)).float().to(occ.aabb.device) if len(points.xyz) \
        else torch.zeros(0, 3, device=occ.aabb.device)
    inside = ((x >= occ.aabb[0]) & (x <= occ.aabb[1])).all(dim=-1)
    grid = torch.zeros(n**3, dtype=torch.float32, device=occ.aabb.device)
    if inside.any():
        grid[occ.cell_index(x[inside])] = 1.0
        grid = torch.nn.functional.max_pool3d(grid.view(1, 1, n, n, n), 3, stride=1, padding=1).reshape(-1)
    else:  # no points: the scene box, in which the field's box has a margin of --bound
        centers = occ.cell_centers(torch.arange(n**3, device=occ.aabb.device))
        half = torch.tensor(model.cfg.extent, dtype=torch.float32, device=occ.aabb.device)
        grid = (centers.abs() <= half).all(dim=-1).float()
    occ.binary = grid > 0
    with torch.no_grad():  # σ = exp(raw): the untrained MLP's output is near its bias
        model.field.density_mlp[-1].bias[0] = float(np.log(SURFACE_OPTICAL_DEPTH / model.render_step))
    return model


def estimate_nerf(ws: Workspace, train_config, render_views: float, mesh_resolution: int) -> list[Estimate]:
    """``train`` (its budget), ``render`` (a :func:`trained_like` field) and ``mesh`` for a
    field of the run's kind."""
    from mvgnerf.data.device import resolve_device
    from mvgnerf.nerf.model import RadianceModel
    from mvgnerf.nerf.train import scene_extent

    out = []
    if train_config.max_minutes > 0:
        out.append(Estimate("train", 60.0 * train_config.max_minutes,
                            f"the budget, {train_config.max_minutes:g} min ({train_config.clock} clock)"))
    else:
        out.append(Estimate("train", None, f"no time budget: {train_config.resolved_steps():,} steps (the bar shows the ETA)"))
    norm = ws.normalization()
    device = resolve_device(train_config.device)
    torch.manual_seed(0)
    model = RadianceModel(train_config.model_config(scene_extent(norm))).to(device).eval()
    model = trained_like(model, ws)
    what = "a field with a trained one's occupancy" if model.occupancy is not None else "the vanilla field"
    render = estimate_render(ws, model, render_views, device, what)
    if render is not None:
        out.append(render)
    x = torch.rand(1 << 17, 3, device=device) * 2 - 1
    with torch.no_grad():
        model.field.density(x[:1024])  # untimed: the first call's set-up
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
    norm = ws.normalization()
    small = resized_view(test[0], 96)
    with torch.no_grad():
        render_view(model, view_rays(resized_view(test[0], 8), norm, False), device)  # untimed: first-call set-up
        t = _timed(lambda: render_view(model, view_rays(small, norm, False), device))
    per_ray = t / (small.camera.width * small.camera.height)
    rays = num_views * test[0].camera.width * test[0].camera.height
    return Estimate("render", rays * per_ray, f"{num_views:g} full views, {1 / per_ray:,.0f} rays/s ({what})")


def estimate_tsdf(ws: Workspace, num_views: int, resolution: int) -> Estimate:
    """TSDF fusion of ``num_views`` depth maps of the test cameras' size into a grid of
    ``resolution`` voxels along the scene box's longest side, and its marching cubes."""
    from mvgnerf.mesh import tsdf

    views = {v.name: v for v in ws.views()}
    cam = next((views[n] for n in ws.split().test if n in views), None) or next(iter(views.values()))
    norm = ws.normalization()
    size = norm.box_max - norm.box_min
    voxel = float(size.max()) / resolution
    cells = float(np.prod(np.clip(np.ceil(size / voxel), 2, None)))
    n = 128
    volume = tsdf.Volume.empty(norm.box_min, float(size.max()) / n, (n, n, n), 4 * float(size.max()) / n, True)
    depth = np.full((cam.camera.height, cam.camera.width), float(np.linalg.norm(size)), np.float32)
    view = tsdf.DepthView(cam.camera.K, cam.cam_from_world[:3], depth, np.zeros((*depth.shape, 3), np.float32))
    tsdf.integrate(volume, view)  # untimed: the first call's set-up
    per_voxel = _timed(lambda: tsdf.integrate(volume, view)) / n**3
    g = (torch.arange(n, dtype=torch.float32) + 0.5) / n - 0.5
    r = (g[:, None, None] ** 2 + g[None, :, None] ** 2 + g[None, None, :] ** 2).sqrt()
    volume.tsdf = ((r - 0.3) * n / 4).clamp(-1, 1)  # a sphere: a surface's faces, as fused ones have
    volume.weight.fill_(1.0)
    mc = _timed(lambda: tsdf.extract_mesh(volume)) / n**3
    seconds = cells * (num_views * per_voxel + mc)
    return Estimate("tsdf", seconds, f"{num_views} views into {cells:,.0f} voxels, {per_voxel * 1e9:.1f} ns a voxel "
                    f"and view, marching cubes {mc * 1e9:.0f} ns a voxel")


def format_plan(estimates: list[Estimate], compile_seconds: float | None = None,
                calibration_seconds: float | None = None) -> str:
    known = [e.seconds for e in estimates if e.seconds is not None]
    width = max([len(e.stage) for e in estimates] + [len("total")])
    lines = ["plan (estimated on this machine):"]
    for e in estimates:
        lines.append(f"  {e.stage:<{width}}  {format_seconds(e.seconds):>9}   {e.basis}")
    lines.append(f"  {'total':<{width}}  {format_seconds(sum(known)):>9}"
                 + ("" if len(known) == len(estimates) else "   (+ stages not estimated)"))
    said = []
    if compile_seconds is not None:
        said.append(f"kernels ready in {compile_seconds:.1f} s" + (" (compiled: once per machine)"
                                                                    if compile_seconds > 5 else ""))
    if calibration_seconds is not None:
        said.append(f"calibrated in {calibration_seconds:.1f} s")
    if said:
        lines.append(f"  ({'; '.join(said)})")
    return "\n".join(lines)


def format_actuals(estimates: list[Estimate], actual: dict[str, float]) -> str:
    by = {e.stage: e.seconds for e in estimates}
    width = max([len(s) for s in actual] + [len("total")])
    lines = ["time per stage (estimated -> actual):"]
    for stage, seconds in actual.items():
        est = by.get(stage)
        ratio = f"   x{seconds / est:.2f}" if est and est > 0 else ""
        lines.append(f"  {stage:<{width}}  {format_seconds(est):>9} -> {format_seconds(seconds):>9}{ratio}")
    lines.append(f"  {'total':<{width}}  {format_seconds(sum(x for x in by.values() if x is not None)):>9} -> "
                 f"{format_seconds(sum(actual.values())):>9}")
    return "\n".join(lines)


def format_seconds(seconds: float | None) -> str:
    """``42 s``, ``1.5 min``, ``2.0 h``; ``?`` for None."""
    if seconds is None:
        return "?"
    if seconds < 60:
        return f"{seconds:.0f} s"
    if seconds < 3600:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"
