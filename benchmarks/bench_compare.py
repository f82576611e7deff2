"""The paper's claim and the demo's budget: ``mvgnerf demo`` (scene, then compare) per preset.

For each ``--presets`` entry: render the built-in scene at its default settings, run
``mvgnerf compare`` on it at its defaults (or the given clock / threads), and record
Table 1, the claim checks and the wall time of every part. With ``--reuse`` an existing
scene workspace (with its MVS priors) is kept and only the comparison is redone.

    python benchmarks/bench_compare.py                       # both presets, demo defaults
    python benchmarks/bench_compare.py --quick               # the --quick demo
    python benchmarks/bench_compare.py --presets object --clock process --threads 1
    python benchmarks/bench_compare.py --record-existing WS --note "how WS was made"
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table  # noqa: E402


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
    args = p.parse_args()
    if args.tau_sweep is not None:
        tau_sweep(args.tau_sweep, args.taus)
        return
    if args.record_existing is not None:
        results = json.loads((args.record_existing / "compare" / "results.json").read_text())
        manifest = json.loads((args.record_existing / "manifest.json").read_text())
        preset = manifest.get("stages", {}).get("scene", {}).get("config", {}).get("preset", "?")
        record_results(results, preset, 0.0, None, args.note or "recorded from an earlier `mvgnerf compare` run")
        return

    from mvgnerf.pipeline import DemoConfig, run_compare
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
        cfg = replace(demo.compare_config(ws_root), clock=args.clock, threads=args.threads, progress=False)
        t1 = time.perf_counter()
        run_compare(cfg)
        compare_s = time.perf_counter() - t1
        results = json.loads((ws_root / "compare" / "results.json").read_text())
        note = (f"Training clock {args.clock}, {args.threads or 'default'} torch threads."
                + (" Scene and MVS priors reused from an earlier run." if scene_s == 0.0 else ""))
        record_results(results, preset + (" --quick" if args.quick else ""), scene_s, compare_s, note)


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
    record("Comparison meshes at fixed density thresholds", body)


def record_results(results: dict, preset: str, scene_s: float, compare_s: float | None, note: str) -> None:
    from mvgnerf.report import tables

    checks = (results["claim"] or {}).get("checks", [])
    parts = ([("scene", scene_s)] if scene_s else []) + [(k, v) for k, v in results["prior_seconds"].items()]
    parts += [(m["name"], m["total_seconds"]) for m in results["methods"]]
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
        + "\n\nGeometry in detail (CD = mean of the two squared terms; accuracy/completeness unsquared, capped):\n\n"
        + table(["method", "CD gt->mesh", "CD mesh->gt", "accuracy", "completeness", "precision", "recall",
                 "normal cons.", "faces", "tau"], extra_rows)
        + "\n\n"
        + table(["part", "seconds"], rows)
        + f"\n\nPreset `{preset}`: {results['subtitle']}. {note} "
        "Geometry inside the scene box against gt/points.ply; image metrics on the held-out views. "
        + " ".join(results.get("notes", []))
    )
    record(f"Comparison (Table 1) on the built-in '{preset}' scene", body)


if __name__ == "__main__":
    main()
