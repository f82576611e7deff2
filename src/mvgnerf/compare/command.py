"""``mvgnerf compare``: Table 1 of the paper on one workspace.

``compare`` is the paper's experiment on one workspace: it makes the MVS priors when
they are missing (MVS with its defaults, reprojection confidence), trains ``nerf``,
``nerf-depth`` and ``mvg-nerf`` with the same field, budget and seed, renders their
test views, meshes each one, runs COLMAP fusion + Poisson on the same MVS maps, and
evaluates everything on the held-out split. It writes ``WS/compare/``::

    results.json          every number, per method, with the settings and timings
    table.md, table.csv   Table 1
    methods/NAME.json     one method's results (a rerun reuses them; --overwrite redoes)
    meshes/NAME.ply       the NeRF variants' meshes (world units); NAME-renders.ply: the
                          --from-renders rows' (TSDF fusion of the training views' renders)
    baseline/             COLMAP fusion + Poisson: fused.ply and mesh.ply
    figures/*.png         test renders, priors with confidence, meshes from one camera
    report.html           one self-contained page: table, figures, 3-D mesh viewer

Geometry is scored against ``--gt`` (default ``WS/gt/points.ply``, written by ``mvgnerf
scene``) inside the workspace's scene box; without ground truth the geometric columns
are empty. Every NeRF is meshed at the same density level, the paper's ``tau = 50``
(``--threshold``; ``auto`` meshes each method at its own level instead, the density
where its camera rays become half opaque, see ``mvgnerf mesh --help``). A common level
is the paper's protocol and the fairer one: with ``auto`` the sharp density of
``mvg-nerf`` got a high level (76) that cut holes in its mesh, while the diffuse
density of ``nerf`` got a low one (11) that turned its fog into surfaces
(``benchmarks/RESULTS.md``, ``compare-thresholds``).

Rows beyond the paper follow the paper's: ``--from-renders`` meshes the listed variants
again with ``mvgnerf mesh --from renders`` (TSDF fusion of their depth renders of every
training view), rows named ``METHOD+renders``. On synthetic scenes every mesh is also
scored per object class (textured, textureless, shiny, thin, ground; the scene's tags).
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict
from pathlib import Path

from mvgnerf.data.atomic import atomic_write_text
from mvgnerf.data.workspace import Workspace, relative_path
from mvgnerf.errors import MvgnerfError
from mvgnerf.nerf.train import check_budget
from mvgnerf.make_priors import ensure_priors
from mvgnerf.compare.config import CompareConfig, mvs_backend_for, protocol_caption
from mvgnerf.compare.estimates import compare_plan, refine_plan
from mvgnerf.compare.figures import comparison_figures
from mvgnerf.compare.rows import claim, baseline_row, renders_row, nerf_row


def check_request(ws: Workspace, config: CompareConfig) -> None:
    """A clear error for a comparison that cannot run, before any work."""
    if not config.methods and not config.baseline:
        raise MvgnerfError("nothing to compare: no --methods and --no-baseline")
    if len(set(config.methods)) != len(config.methods):
        raise MvgnerfError(f"--methods lists a method twice: {' '.join(config.methods)}")
    if extra := [m for m in config.renders_rows() if m not in config.methods]:
        raise MvgnerfError(f"--from-renders names {' '.join(extra)}, which --methods does not train",
                           hint="add it to --methods, or leave it out of --from-renders")
    check_budget(config.train.max_minutes, config.train.steps, "--train.max-minutes and --train.steps")
    if not ws.split().test:
        raise MvgnerfError(f"the split of {ws.root} has no test views", hint="the comparison scores held-out views")


def ground_truth(ws: Workspace, config: CompareConfig) -> tuple[Path | None, tuple]:
    """``--gt`` (default ``WS/gt/points.ply`` where it exists) and what scoring needs:
    ``(points, region, classes)``, all ``None`` without ground truth."""
    from mvgnerf.eval.geometry import load_ground_truth, workspace_classes
    from mvgnerf.eval.region import BoxRegion

    path = config.gt if config.gt is not None else (ws.gt_dir / "points.ply" if (ws.gt_dir / "points.ply").is_file() else None)
    if path is None:
        return None, (None, None, None)
    norm = ws.normalization()
    return path, (load_ground_truth(path)[0], BoxRegion(norm.box_min, norm.box_max), workspace_classes(ws))


def table_rows(ws: Workspace, config: CompareConfig, out: Path, scoring: tuple, estimates: list) -> tuple[list[dict], list]:
    """Every row of Table 1 in order, each reused from ``out/methods/NAME.json`` unless
    --overwrite; returns the rows and the plan, refined as each field is trained."""
    names = (list(config.methods) + (["colmap-poisson"] if config.baseline else [])
             + [f"{m}+renders" for m in config.renders_rows()])
    methods: list[dict] = []
    for k, name in enumerate(names, 1):
        cached = out / "methods" / f"{name}.json"
        if cached.is_file() and not config.overwrite:
            print(f"\n[compare {k}/{len(names)}] {name}: reusing {cached} (--overwrite redoes it)", flush=True)
            methods.append(json.loads(cached.read_text()))
            continue
        print(f"\n[compare {k}/{len(names)}] {name}", flush=True)
        if name == "colmap-poisson":
            result = baseline_row(ws, config, out, *scoring)
        elif name.endswith("+renders"):
            parent = next(m for m in methods if m["name"] == name.removesuffix("+renders"))
            result = renders_row(ws, parent, config, out, *scoring)
        else:
            def trained(method: str) -> None:
                nonlocal estimates
                estimates = refine_plan(ws, config, estimates, method)

            result = nerf_row(ws, name, config, out, *scoring, trained)
        atomic_write_text(cached, json.dumps(result, indent=2) + "\n")
        methods.append(result)
    return methods, estimates


def notes_of(methods: list[dict], has_gt: bool) -> list[str]:
    """What the table's reader must know: LPIPS unavailable, rows that failed, no ground truth."""
    lp = next((m["lpips_status"] for m in methods if "lpips_status" in m), None)
    notes = [f"LPIPS unavailable: {lp['reason']}"] if lp is not None and not lp["available"] else []
    notes += [f"{m['name']}: {m['error']}" for m in methods if m.get("error")]
    if not has_gt:
        notes.append("No ground-truth geometry (--gt): CD, F-score, depth and normal errors are not computed.")
    return notes


def results_of(ws: Workspace, config: CompareConfig, methods: list[dict], gt_path: Path | None, timings: dict) -> dict:
    """``results.json`` but for the figures and the plan."""
    split = ws.split()
    return {
        "title": ws.root.name,
        "subtitle": (f"{len(split.train)} training / {len(split.test)} test views; {config.train.field} field, "
                     f"{config.train.max_minutes:g} min ({config.train.clock} clock) per NeRF; meshes at {config.mesh_resolution}^3, "
                     f"threshold {config.threshold}; {platform.machine()}, {time.strftime('%Y-%m-%d %H:%M')}"),
        "protocol": protocol_caption(config, ws.stage("mvs")),
        "workspace": str(ws.root.resolve()),
        "gt": str(gt_path) if gt_path else None,
        "fscore_tau": next((m["tau"] for m in methods if m.get("tau") is not None), None),
        "settings": config_dict(config),
        "prior_seconds": {k: round(v, 1) for k, v in timings.items()},
        "methods": methods,
        "claim": claim(methods),
        "notes": notes_of(methods, gt_path is not None),
    }


def config_dict(config: CompareConfig) -> dict:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()}


def write_outputs(ws: Workspace, config: CompareConfig, out: Path, results: dict) -> None:
    """``results.json``, Table 1 (``table.md``, ``table.csv``), the figures and ``report.html``."""
    from mvgnerf.report import tables
    from mvgnerf.report.figures import load_mesh_for_figure
    from mvgnerf.report.html import write_report

    methods = results["methods"]
    gt_mesh = ws.gt_dir / "mesh.ply" if (ws.gt_dir / "mesh.ply").is_file() else None
    figures = comparison_figures(ws, config, out, methods, gt_mesh)
    results["figures"] = [{"title": title, "path": relative_path(p, out), "caption": c} for title, p, c in figures]
    atomic_write_text(out / "results.json", json.dumps(results, indent=2) + "\n")
    atomic_write_text(out / "table.md", tables.to_markdown(results))
    atomic_write_text(out / "table.csv", tables.to_csv(results))
    meshes = [(n, m) for n, p in ([("ground truth", gt_mesh)] if gt_mesh else []) + [(m["name"], out / m["mesh"]) for m in methods]
              if (m := load_mesh_for_figure(p)) is not None]
    view = None
    views, test = {v.name: v for v in ws.views()}, ws.split().test
    if test and test[0] in views:
        norm = ws.normalization()
        view = (views[test[0]].cam_from_world, (norm.box_min + norm.box_max) / 2)
    write_report(out / "report.html", results, figures, meshes, view=view)


def run_compare(config: CompareConfig) -> int:
    from mvgnerf.plan import format_actuals
    from mvgnerf.report import tables

    start = time.perf_counter()
    ws = Workspace(config.workspace)
    ws.read_manifest()
    check_request(ws, config)
    out = config.output_dir()
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    estimates = compare_plan(ws, config)
    upfront = [e.to_dict() for e in estimates]  # the plan as printed before the stages (estimates may be refined)
    ensure_priors(ws, config.methods, config.baseline, mvs_backend_for(config), config.device, timings)
    gt_path, scoring = ground_truth(ws, config)
    methods, estimates = table_rows(ws, config, out, scoring, estimates)
    results = results_of(ws, config, methods, gt_path, timings)
    actual = {**{k: v for k, v in timings.items() if k in ("mvs", "confidence")},
              **{m["name"]: sum(m["seconds"].values()) for m in methods if "seconds" in m}}  # a row's own work
    results["plan"] = {"estimates": [e.to_dict() for e in estimates], "upfront": upfront,
                       "actual_seconds": {k: round(v, 1) for k, v in actual.items()}}
    t = time.perf_counter()
    write_outputs(ws, config, out, results)
    timings["report"] = time.perf_counter() - t
    total = time.perf_counter() - start
    ws.record_stage("compare", config_dict(config),
                    outputs={"report": ws.relative(out / "report.html"), "results": ws.relative(out / "results.json")},
                    seconds=total, claim=(results["claim"] or {}).get("holds"),
                    stage_seconds=results["plan"]["actual_seconds"], estimates=results["plan"]["estimates"],
                    estimates_upfront=upfront)
    print("\n" + tables.to_markdown(results))
    for c in (results["claim"] or {}).get("checks", []):
        print(f"  [{'x' if c['holds'] else ' '}] {c['text']}")
    print("\n" + format_actuals(estimates, actual))
    print(f"\ncompare finished in {total:.0f} s; report: {(out / 'report.html').resolve()}")
    return 0
