"""The paper's claim and the demo's budget: ``mvgnerf demo`` (scene, then compare) per preset.

For each ``--presets`` entry: render the built-in scene at its default settings, run
``mvgnerf compare`` on it at its defaults (or the given clock / threads), and record
Table 1, the claim checks and the wall time of every part. With ``--reuse`` an existing
scene workspace (with its MVS priors) is kept and only the comparison is redone.

    python benchmarks/bench_compare.py                       # both presets, demo defaults
    python benchmarks/bench_compare.py --quick               # the --quick demo
    python benchmarks/bench_compare.py --presets object --clock process --threads 1
    python benchmarks/bench_compare.py --record-existing WS --note "how WS was made"
    python benchmarks/bench_compare.py --extraction WS [WS ...]   # each NeRF's mesh from density and from renders
    python benchmarks/bench_compare.py --timeline WS [WS ...] --minutes 1 2 5 10   # mvg-nerf's geometry against time
    python benchmarks/bench_compare.py --tsdf-depth WS:RUN [WS:RUN ...]   # TSDF of expected against median depth
    python benchmarks/bench_compare.py --variants old=/tmp/old/src new=src heaviest=src:train.normal_points=heaviest \
        --clock process --threads 1     # side by side in one run (each variant a process)

``--variants NAME=SRC[:key=value,...]``: the comparison with the code under ``SRC`` (a
``src/`` folder, e.g. of a ``git worktree`` of an older commit) and the given
``CompareConfig`` fields, on copies of one scene workspace with the same MVS priors;
the variants run at once, one process each (use ``--clock process``), and one table
puts them side by side. CD there is the paper's sum of both directions, for every
variant (older results stored the mean). A training option is ``train.NAME``
(``train.steps=100``, as ``mvgnerf compare --train.steps``); for an older ``src/``,
whose ``CompareConfig`` holds them flat, it is set as the flat field (``train.max_minutes``
as ``train_minutes``), and a flat key (``steps=100``) works with either code, so one
setting can be given to old and new code alike (:func:`apply_overrides`).
"""

from __future__ import annotations

import argparse
import inspect
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table, training_throughput  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", nargs="+", default=["object", "truck"])
    p.add_argument("--root", type=Path, default=Path("/tmp/mvgnerf-bench-compare"))
    p.add_argument("--quick", action="store_true")
    p.add_argument("--clock", choices=["wall", "process"], default="wall")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--train-minutes", type=float, default=None, help="override the demo's per-method budget")
    p.add_argument("--reuse", action="store_true", help="keep an existing scene workspace and its MVS priors")
    p.add_argument("--record-existing", type=Path, default=None,
                   help="only record the finished comparison in this workspace (WS/compare/results.json)")
    p.add_argument("--note", default="", help="with --record-existing: how that comparison was run")
    p.add_argument("--tau-sweep", type=Path, default=None,
                   help="re-mesh the NeRF runs of this compared workspace at each --taus and score the meshes")
    p.add_argument("--taus", type=float, nargs="+", default=[10.0, 25.0, 50.0, 100.0])
    p.add_argument("--extraction", type=Path, nargs="+", default=None, metavar="WS",
                   help="finished comparisons: mesh every NeRF run from its density (tau) and from TSDF fusion of its "
                        "renders of the training views, scored like Table 1 beside the baseline")
    p.add_argument("--timeline", type=Path, nargs="+", default=None, metavar="WS",
                   help="finished comparisons: train mvg-nerf again for each of --minutes and score both its meshes "
                        "(density and renders) beside the comparison's baseline")
    p.add_argument("--minutes", type=float, nargs="+", default=[1.0, 2.0, 5.0, 10.0])
    p.add_argument("--tsdf-depth", nargs="+", default=None, metavar="WS:RUN",
                   help="trained runs of synthetic workspaces: the TSDF of their training-view renders with expected "
                        "and with median depth, scored like Table 1 with the hard classes' recall")
    p.add_argument("--variants", nargs="+", default=None, metavar="NAME=SRC[:key=value,...]",
                   help="compare code versions / settings side by side (see the module doc)")
    args = p.parse_args()
    if args.variants:
        for preset in args.presets:
            variants_side_by_side(args, preset)
        return
    if args.tau_sweep is not None:
        tau_sweep(args.tau_sweep, args.taus)
        return
    if args.tsdf_depth is not None:
        tsdf_depth(args.tsdf_depth)
        return
    if args.timeline is not None:
        for ws_root in args.timeline:
            timeline(ws_root, args.minutes, args.clock, args.threads)
        return
    if args.extraction is not None:
        for ws_root in args.extraction:
            extraction(ws_root)
        return
    if args.record_existing is not None:
        results = json.loads((args.record_existing / "compare" / "results.json").read_text())
        manifest = json.loads((args.record_existing / "manifest.json").read_text())
        preset = manifest.get("stages", {}).get("scene", {}).get("config", {}).get("preset", "?")
        record_results(results, preset, 0.0, None, args.note or "recorded from an earlier `mvgnerf compare` run")
        return

    from mvgnerf.compare import run_compare
    from mvgnerf.demo import DemoConfig
    from mvgnerf.scenes.synthetic import generate_scene

    for preset in args.presets:
        demo = DemoConfig(output=args.root / (preset + ("-quick" if args.quick else "")), preset=preset, quick=args.quick)
        if args.train_minutes is not None:
            demo = replace(demo, train_minutes=args.train_minutes)
        scene_cfg = demo.scene_config()
        t0 = time.perf_counter()
        if args.reuse and (scene_cfg.output / "manifest.json").exists():
            ws_root, scene_s = scene_cfg.output, 0.0
            shutil.rmtree(ws_root / "compare", ignore_errors=True)
        else:
            ws_root = generate_scene(scene_cfg).root
            scene_s = time.perf_counter() - t0
        cfg = demo.compare_config(ws_root).with_train(clock=args.clock, threads=args.threads, progress=False)
        t1 = time.perf_counter()
        run_compare(cfg)
        compare_s = time.perf_counter() - t1
        results = json.loads((ws_root / "compare" / "results.json").read_text())
        note = (f"Training clock {args.clock}, {args.threads or 'default'} torch threads."
                + (" Scene and MVS priors reused from an earlier run." if scene_s == 0.0 else ""))
        record_results(results, preset + (" --quick" if args.quick else ""), scene_s, compare_s, note)


def _parse_variant(spec: str) -> tuple[str, Path, dict]:
    name, _, rest = spec.partition("=")
    src, _, opts = rest.partition(":")
    overrides = {}
    for kv in filter(None, opts.split(",")):
        k, _, v = kv.partition("=")
        overrides[k] = json.loads(v) if v[:1] in "0123456789-[{" or v in ("true", "false") else v
    return name, Path(src).resolve(), overrides


def apply_overrides(cfg, overrides: dict):
    """``cfg`` (a ``CompareConfig``) with ``overrides`` set: ``train.NAME`` and a flat
    training option such as ``steps`` go into its nested ``cfg.train``, or, for an older
    flat ``CompareConfig`` without one, to the flat field of that name (``max_minutes``
    was ``train_minutes`` there). Runs in the variant's process, with its code: it is
    sent as source and imports nothing of the code it runs with."""
    from dataclasses import replace

    nested = hasattr(cfg, "train")
    top, train = {}, {}
    for key, value in overrides.items():
        head, _, name = key.rpartition(".")
        if head not in ("", "train"):
            raise ValueError(f"unknown nested config {head!r} in {key!r}")
        if nested and (head or not hasattr(cfg, key)):
            train[{"train_minutes": "max_minutes"}.get(name, name)] = value
        else:
            top[{"max_minutes": "train_minutes"}.get(name, name) if head else key] = value
    return replace(cfg, **top, **({"train": replace(cfg.train, **train)} if train else {}))


_CHILD = inspect.getsource(apply_overrides) + """
import json, sys
from pathlib import Path
try:
    from mvgnerf.compare import run_compare
    from mvgnerf.demo import DemoConfig
except ImportError:  # an older src/, before the commands had their own modules
    from mvgnerf.pipeline import DemoConfig, run_compare
ws, preset, train_minutes, clock, threads, overrides = sys.argv[1:]
demo = DemoConfig(preset=preset, train_minutes=float(train_minutes)) if float(train_minutes) > 0 else DemoConfig(preset=preset)
cfg = apply_overrides(demo.compare_config(Path(ws)),
                      {"clock": clock, "threads": int(threads), "progress": False, **json.loads(overrides)})
run_compare(cfg)
"""


def variants_side_by_side(args, preset: str) -> None:
    import os
    import subprocess

    from mvgnerf.confidence import ConfidenceConfig, run_confidence
    from mvgnerf.mvs import MvsConfig, run_mvs
    from mvgnerf.demo import DemoConfig
    from mvgnerf.scenes.synthetic import generate_scene

    variants = [_parse_variant(v) for v in args.variants]
    base = args.root / preset / "scene"
    scene_cfg = replace(DemoConfig(preset=preset).scene_config(), output=base)
    if not (args.reuse and (base / "manifest.json").exists()):
        generate_scene(scene_cfg)
    from mvgnerf.data.workspace import Workspace

    ws = Workspace(base)
    if ws.stage("mvs") is None:
        run_mvs(MvsConfig(workspace=base))
    if ws.stage("confidence") is None:
        run_confidence(ConfidenceConfig(workspace=base))
    procs = []
    for name, src, overrides in variants:
        dst = args.root / preset / name
        shutil.rmtree(dst, ignore_errors=True)
        shutil.copytree(base, dst, ignore=shutil.ignore_patterns("nerf", "compare"))
        env = {**os.environ, "PYTHONPATH": str(src)}
        cmd = [sys.executable, "-c", _CHILD, str(dst), preset, str(args.train_minutes or 0), args.clock,
               str(args.threads), json.dumps(overrides)]
        log = open(args.root / preset / f"{name}.log", "w")
        procs.append((name, src, overrides, dst, subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)))
    for name, *_, proc in procs:
        if proc.wait() != 0:
            raise SystemExit(f"variant {name} failed: see {args.root / preset / (name + '.log')}")
    rows = []
    for name, src, overrides, dst, _ in procs:
        results = json.loads((dst / "compare" / "results.json").read_text())
        for m in results["methods"]:
            cd = (m["chamfer_gt_to_mesh"] + m["chamfer_mesh_to_gt"]) if m.get("chamfer_gt_to_mesh") is not None else None
            rays = samples = None
            if m["kind"] == "nerf":
                rays, samples = training_throughput(dst / m["run"])
            per_class = m.get("per_class") or {}
            recall = [None if c not in per_class else round(per_class[c]["recall"], 3) for c in HARD_CLASSES]
            rows.append([name, m["name"], *(None if m.get(k) is None else round(m[k], 4) for k in
                                           ("psnr", "ssim", "fscore", "depth_mae", "normal_deg")),
                         None if cd is None else f"{cd:.3e}", *recall, m.get("steps"),
                         None if rays is None else round(rays), None if samples is None else round(samples)])
    legend = "\n".join(f"- `{n}`: code in `{s}`" + (f", {o}" if o else "") for n, s, o, *_ in procs)
    body = (table(["variant", "method", "PSNR", "SSIM", "F-score", "depth MAE", "normal err (deg)", "CD (sum)",
                   *(f"{c} R" for c in HARD_CLASSES), "steps", "rays/s", "samples/s"], [[("-" if v is None else v) for v in r] for r in rows])
            + f"\n\n{legend}\n\nThe demo's comparison on the built-in '{preset}' scene, every variant on a copy of "
            f"one workspace (same MVS priors and confidence), run at once, one process each; training clock "
            f"{args.clock}, {args.threads or 'default'} torch thread(s), "
            f"{args.train_minutes or DemoConfig().train_minutes:g} min per NeRF. CD is the paper's sum of the two "
            "mean squared distances for every variant; rays/s and samples/s are means over the logged training steps.")
    record(f"Comparison variants side by side on '{preset}'", body, id=f"compare-variants-{preset}")


def tau_sweep(ws_root: Path, taus: list[float]) -> None:
    """CD and F-score of every NeRF variant of a finished comparison at fixed density levels."""
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.eval.geometry import evaluate_geometry, load_ground_truth, load_mesh
    from mvgnerf.eval.region import BoxRegion
    from mvgnerf.mesh import MeshConfig, run_mesh

    results = json.loads((ws_root / "compare" / "results.json").read_text())
    ws = Workspace(ws_root)
    norm = ws.normalization()
    gt, _ = load_ground_truth(ws.gt_dir / "points.ply")
    region = BoxRegion(norm.box_min, norm.box_max)
    rows = []
    for m in results["methods"]:
        if m["kind"] != "nerf":
            continue
        rows.append([m["name"], f"auto ({m['threshold']:.3g})", f"{m['chamfer']:.3e}", round(m["fscore"], 3),
                     round(m["recall"], 3), round(m["precision"], 3)])
        for tau in taus:
            out = ws_root / "compare" / "tau-sweep" / f"{m['name']}-{tau:g}.ply"
            run_mesh(MeshConfig(workspace=ws_root, run=m["name"], threshold=tau, output=out, color=False))
            r = evaluate_geometry(load_mesh(out), gt, region)
            rows.append([m["name"], f"{tau:g}", f"{r['chamfer']:.3e}", round(r["fscore"], 3), round(r["recall"], 3),
                         round(r["precision"], 3)])
    body = (table(["method", "tau", "CD", "F-score", "recall", "precision"], rows)
            + f"\n\nThe NeRF runs of the comparison in `{ws_root.name}` ({results['subtitle']}) re-meshed at fixed "
            "density levels (NeRF units; 'auto' is the comparison's own level), scored like Table 1.")
    record("Comparison meshes at fixed density thresholds", body, id="compare-thresholds")


def extraction(ws_root: Path) -> None:
    """Each NeRF run of a finished comparison meshed two ways, scored like Table 1: the
    comparison's own marching cubes on the density, and ``mvgnerf mesh --from renders``
    (TSDF fusion of ``mvgnerf render --views train``), beside COLMAP fusion + Poisson."""
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.eval.geometry import evaluate_geometry, load_ground_truth, load_mesh
    from mvgnerf.eval.region import BoxRegion
    from mvgnerf.mesh import MeshConfig, run_mesh
    from mvgnerf.nerf import RenderConfig, run_render

    results = json.loads((ws_root / "compare" / "results.json").read_text())
    ws = Workspace(ws_root)
    norm = ws.normalization()
    gt, _ = load_ground_truth(ws.gt_dir / "points.ply")
    region = BoxRegion(norm.box_min, norm.box_max)
    preset = (ws.stage("scene") or {}).get("config", {}).get("preset", ws_root.name)
    rows = []

    def score(name, how, path, seconds):
        r = evaluate_geometry(load_mesh(path), gt, region)
        rows.append([name, how, f"{r['chamfer']:.3e}", round(r["fscore"], 3), round(r["precision"], 3),
                     round(r["recall"], 3), "-" if seconds is None else round(seconds, 1)])

    for m in results["methods"]:
        if m["kind"] != "nerf":
            score(m["name"], "COLMAP fusion + Poisson", ws_root / "compare" / m["mesh"], m.get("total_seconds"))
            continue
        run = Path(m["run"]).name
        score(m["name"], f"density, tau = {m['threshold']:g}", ws_root / "compare" / m["mesh"], m["seconds"].get("mesh"))
        t = time.perf_counter()
        run_render(RenderConfig(workspace=ws_root, run=run, views="train", normals=False, depth="median"))
        render_s = time.perf_counter() - t
        out = ws_root / "compare" / "extraction" / f"{m['name']}-renders.ply"
        t = time.perf_counter()
        run_mesh(MeshConfig(workspace=ws_root, run=run, source="renders", output=out, color=False))
        score(m["name"], f"TSDF of renders (render {render_s:.0f} s + fusion)", out, render_s + time.perf_counter() - t)
    body = (table(["method", "mesh", "CD", "F-score", "precision", "recall", "seconds"], rows)
            + f"\n\nThe NeRF runs of the comparison in `{ws_root.name}` ({results['subtitle']}), each meshed by the "
            "comparison's marching cubes on the density and by `mvgnerf mesh --from renders`: TSDF fusion (Open3D, "
            "256 voxels along the scene box, truncation 4 voxels) of its median-depth renders of every training view at full "
            "size; scored like Table 1 (CD: the sum of the two mean squared distances; F-score at 1 % of the box).")
    record(f"Mesh extraction from the field's renders on '{preset}'", body, id=f"compare-extraction-{preset}")


HARD_CLASSES = ("textureless", "shiny", "thin")


def timeline(ws_root: Path, minutes: list[float], clock: str, threads: int) -> None:
    """Geometry against training time: for each budget, ``mvgnerf compare`` of mvg-nerf
    alone (its density mesh at the comparison's tau and its ``+renders`` row) into
    ``WS/compare-timeline/Nmin``, one training per budget (the lr schedule follows the
    budget, as in every comparison), beside the comparison's COLMAP fusion + Poisson,
    whose time is the MVS priors' and its own."""
    from mvgnerf.compare import CompareConfig, run_compare

    main_results = json.loads((ws_root / "compare" / "results.json").read_text())
    manifest = json.loads((ws_root / "manifest.json").read_text())
    preset = manifest.get("stages", {}).get("scene", {}).get("config", {}).get("preset", ws_root.name)
    head = ["budget", "mesh", "steps", "PSNR", "CD", "F-score", *(f"{c} recall" for c in HARD_CLASSES)]

    def row(budget: str, m: dict) -> list:
        per_class = m.get("per_class") or {}
        return [budget, m["label"], m.get("steps") or "-", "-" if m.get("psnr") is None else round(m["psnr"], 2),
                "-" if m.get("chamfer") is None else f"{m['chamfer']:.3e}",
                "-" if m.get("fscore") is None else round(m["fscore"], 3),
                *(round(per_class[c]["recall"], 3) if c in per_class else "-" for c in HARD_CLASSES)]

    rows = []
    base = next((m for m in main_results["methods"] if m["kind"] == "baseline"), None)
    if base is not None:
        prior_s = sum(v for k, v in main_results["prior_seconds"].items() if k in ("mvs", "confidence"))
        rows.append(row(f"MVS + fusion, {prior_s + base['seconds']['fusion_poisson']:.0f} s", base))
    for budget in minutes:
        out = ws_root / "compare-timeline" / f"{budget:g}min"
        cfg = CompareConfig(workspace=ws_root, methods=("mvg-nerf",), baseline=False, output=out, figure_views=1,
                            overwrite=True).with_train(max_minutes=budget, clock=clock, threads=threads, progress=False)
        run_compare(cfg)
        for m in json.loads((out / "results.json").read_text())["methods"]:
            parent = m if m["kind"] == "nerf" else None
            rows.append(row(f"{budget:g} min", {**m, "psnr": (parent or {}).get("psnr")}))
    body = (table(head, rows)
            + f"\n\nPreset `{preset}`, the scene and MVS priors of the comparison in `{ws_root.name}` "
            f"({main_results['subtitle']}). Each budget is its own `mvgnerf compare --methods mvg-nerf` "
            f"(--train.max-minutes N, {clock} clock, {threads or 'default'} torch threads): the density mesh at the "
            "comparison's tau and the TSDF fusion of its renders of the training views (+renders); the baseline is "
            "the comparison's COLMAP fusion + Poisson, whose time is the MVS priors' (with confidence) and its own. "
            "CD: the sum of the two mean squared distances; F-score and per-class recall at 1 % of the box.")
    record(f"Geometry against training time on '{preset}'", body, id=f"compare-timeline-{preset}")


def tsdf_depth(specs: list[str]) -> None:
    """For each ``WS:RUN``: ``mvgnerf render --views train --depth expected|median`` and
    ``mvgnerf mesh --from renders`` of each, scored against the scene's ground truth."""
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.eval.geometry import evaluate_geometry, load_ground_truth, load_mesh, workspace_classes
    from mvgnerf.eval.region import BoxRegion
    from mvgnerf.mesh import MeshConfig, run_mesh
    from mvgnerf.nerf import RenderConfig, run_render

    rows = []
    for spec in specs:
        root, _, run = spec.rpartition(":")
        ws = Workspace(Path(root))
        norm = ws.normalization()
        gt, _ = load_ground_truth(ws.gt_dir / "points.ply")
        preset = (ws.stage("scene") or {}).get("config", {}).get("preset", Path(root).name)
        steps = json.loads((ws.run_dir(run) / "log.jsonl").read_text().splitlines()[-1])["step"]
        for depth in ("expected", "median"):
            run_render(RenderConfig(workspace=ws.root, run=run, views="train", normals=False, depth=depth))
            out = ws.root / "mesh" / f"{run}-renders-{depth}.ply"
            run_mesh(MeshConfig(workspace=ws.root, run=run, source="renders", output=out, color=False))
            r = evaluate_geometry(load_mesh(out), gt, BoxRegion(norm.box_min, norm.box_max),
                                  classes=workspace_classes(ws))
            pc = r["per_class"]
            rows.append([preset, run, steps, depth, f"{r['chamfer']:.3e}", round(r["fscore"], 3),
                         *(round(pc[c]["recall"], 3) if c in pc else "-" for c in HARD_CLASSES)])
    body = (table(["scene", "run", "steps", "depth", "CD", "F-score", *(f"{c} recall" for c in HARD_CLASSES)], rows)
            + "\n\nEach trained run's training views rendered at full size (`mvgnerf render --views train --depth "
            "expected|median`) and fused by `mvgnerf mesh --from renders` (Open3D TSDF, 256 voxels along the scene "
            "box, truncation 4 voxels). Expected: Σ w t / Σ w; median: t where the accumulated weight reaches 0.5. "
            "CD: the sum of the two mean squared distances; F-score and recall at 1 % of the box.")
    record("TSDF of renders: expected against median depth", body, id="mesh-tsdf-depth")


def record_results(results: dict, preset: str, scene_s: float, compare_s: float | None, note: str) -> None:
    from mvgnerf.report import tables

    checks = (results["claim"] or {}).get("checks", [])
    parts = ([("scene", scene_s)] if scene_s else []) + [(k, v) for k, v in results["prior_seconds"].items()]
    parts += [(m["name"], sum(m["seconds"].values())) for m in results["methods"]]  # each row's own work
    extra_rows = [[m["name"], *(m.get(k) if m.get(k) is None else round(m[k], 5) for k in
                                 ("chamfer_gt_to_mesh", "chamfer_mesh_to_gt", "accuracy", "completeness", "precision",
                                  "recall", "normal_consistency", "num_mesh_faces", "threshold"))]
                  for m in results["methods"]]
    rows = [[k, round(v, 1)] for k, v in parts]
    if compare_s is not None:
        rows.append(["total (scene + compare, wall)", round(scene_s + compare_s, 1)])
    body = (
        tables.to_markdown(results)
        + "\n"
        + "\n".join(f"- {'holds' if c['holds'] else 'DOES NOT HOLD'}: {c['text']}" for c in checks)
        + "\n\nGeometry in detail (the two squared terms whose sum is CD; accuracy/completeness unsquared, capped):\n\n"
        + table(["method", "CD gt->mesh", "CD mesh->gt", "accuracy", "completeness", "precision", "recall",
                 "normal cons.", "faces", "tau"], extra_rows)
        + "\n\n"
        + table(["part", "seconds"], rows)
        + f"\n\nPreset `{preset}`: {results['subtitle']}. {note} "
        "Geometry inside the scene box against gt/points.ply; image metrics on the held-out views. "
        + " ".join(results.get("notes", []))
    )
    record(f"Comparison (Table 1) on the built-in '{preset}' scene", body, id=f"compare-{preset}")


if __name__ == "__main__":
    main()
