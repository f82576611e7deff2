"""The comparison's plan: each row's time estimate, refined once its field is trained."""

from __future__ import annotations

import time

from mvgnerf.data.workspace import Workspace
from mvgnerf.compare.config import CompareConfig, mvs_backend_for, train_config
from mvgnerf.make_priors import missing_confidence


def compare_plan(ws: Workspace, config: CompareConfig) -> list:
    """The comparison's stages with estimates (:mod:`mvgnerf.plan`), printed; those whose results exist are left out."""
    from mvgnerf.mvs import MvsConfig
    from mvgnerf.plan import (Estimate, estimate_mvs, estimate_nerf, estimate_tsdf, format_plan, format_seconds,
                              warm_kernels)

    geometric = any(m != "nerf" for m in config.methods) or config.baseline
    compile_s = warm_kernels(mvs=geometric and ws.stage("mvs") is None)
    t = time.perf_counter()
    estimates = []
    if geometric and ws.stage("mvs") is None:
        conf = bool(missing_confidence(ws, config.methods))
        estimates += estimate_mvs(ws, MvsConfig(workspace=ws.root, backend=mvs_backend_for(config), device=config.device),
                                  conf)
    todo = [m for m in config.methods if config.overwrite or not (config.output_dir() / "methods" / f"{m}.json").is_file()]
    later = []
    if todo:
        parts = {e.stage: e for e in estimate_nerf(ws, train_config(ws.root, todo[0], config), len(ws.split().test),
                                                   config.mesh_resolution)}
        known = {k: parts[k].seconds for k in ("train", "render", "mesh") if k in parts}
        seconds = None if any(x is None for x in known.values()) else sum(known.values())
        basis = "; ".join(f"{k} {parts[k].basis}" for k in ("train", "render", "mesh") if k in parts)
        estimates += [Estimate(m, seconds, basis if i == 0 else "as above", None if seconds is None else known)
                      for i, m in enumerate(todo)]
        split = ws.split()
        render = parts.get("render")
        per_train = (None if render is None or render.seconds is None or not split.test
                     else render.seconds * len(split.train) / len(split.test))
        rows = [m for m in config.renders_rows() if m in todo]
        if rows:
            fusion = estimate_tsdf(ws, len(split.train), config.mesh_resolution)
            seconds = None if per_train is None else per_train + fusion.seconds
            later = [Estimate(f"{m}+renders", seconds, f"render of the {len(split.train)} training views as the "
                              f"test views' above ({format_seconds(per_train)}), then TSDF fusion ({fusion.basis})",
                              None if seconds is None else {"render": per_train, "tsdf": fusion.seconds})
                     for m in rows]
    if config.baseline and (config.overwrite or not (config.output_dir() / "methods" / "colmap-poisson.json").is_file()):
        estimates.append(Estimate("colmap-poisson", None, "not estimated (fusion + Poisson, usually well under a minute)"))
    estimates += later
    if estimates:
        print(f"\n{format_plan(estimates, compile_s, time.perf_counter() - t)}", flush=True)
    return estimates


def refine_plan(ws: Workspace, config: CompareConfig, estimates: list, method: str) -> list:
    """After ``method``'s training, before its renders: the render part of its row and of
    its ``+renders`` row again, from the trained field (a field trained for minutes can
    still be a fog that costs many times what the plan's stand-in did); printed."""
    from mvgnerf.data.device import resolve_device
    from mvgnerf.nerf import load_model
    from mvgnerf.plan import estimate_render, format_seconds

    rows = {e.stage: e for e in estimates if e.parts and "render" in e.parts}
    if method not in rows and f"{method}+renders" not in rows:
        return estimates
    device = resolve_device(config.device)
    model, _ = load_model(ws.root, device, method)
    split = ws.split()
    new = dict(rows)
    for row, views in ((method, len(split.test)), (f"{method}+renders", len(split.train))):
        if row in rows:
            r = estimate_render(ws, model.eval(), views, device, "its trained field")
            if r is not None:
                new[row] = rows[row].with_part("render", r.seconds, f"{rows[row].basis}; render again: {r.basis}")
                print(f"plan: {row}: render about {format_seconds(r.seconds)} from the trained field "
                      f"(was {format_seconds(rows[row].parts['render'])}); the row {format_seconds(new[row].seconds)}", flush=True)
    return [new.get(e.stage, e) for e in estimates]


