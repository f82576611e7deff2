"""The NeRF stage: training throughput, time to quality, and whether geometry supervision works.

Modes (``--mode``):

* ``throughput``: rays/s and samples/s of full training steps (sampling, field forward
  + backward, volume rendering, loss, Adam) for both fields, after a warm-up; peak
  memory (max RSS of a child process per field).
* ``quality``: time to quality, code versions side by side: mvg-nerf with the fast
  field for each of ``--budgets`` minutes (1, 2.5, 5, 10), each its own run, for each
  ``--variants NAME=SRC[:key=value,...]`` (a ``src/`` folder and training options) on
  each of ``--workspaces`` (with MVS priors); test PSNR on every test view at full
  resolution, samples per ray at steps 100, 300 and 1,000, rays/s (a variant's option
  ``budgets=[10]`` runs it at those budgets only). A budget's
  variants run at once, one thread each, so a drift of the shared machine falls on
  all of them::

      git worktree add /tmp/old COMMIT
      python benchmarks/bench_nerf.py --mode quality --workspaces WS_OBJECT WS_TRUCK \\
          --variants old=/tmp/old/src new=src
* ``batch``: mvg-nerf for ``--minutes`` at each ``--targets`` samples per step (the
  adaptive ray batch aims at it); test PSNR, depth and normal errors of each.
* ``floaters``: test-view PSNR and geometry across training seeds for background
  models and distortion weights (floaters made seeds differ by 5 dB).
* ``occupancy``: how stale the occupancy grid gets with smaller update fractions.
* ``longrun``: mvg-nerf for ``--train-steps`` steps (learning rate over the steps) per
  seed: training PSNR, normal loss and the share of normal points whose log-density
  ``g_0`` is beyond the density's clamp, along the run (long runs used to diverge).
* ``normals``: how many samples per ray carry the composited normal, and what
  leaving out the light ones changes in ``N̂``.
* ``geometry``: nerf, nerf-depth, mvg-nerf
  for ``--minutes`` each; depth and normal error of the rendered test views against
  the exact ground truth, and PSNR.

Priors (``--priors``): ``mvs`` (default) runs the project's own MVS (builtin PatchMatch,
default settings) and reprojection confidence on the training views, as ``mvgnerf
compare`` does. ``corrupted-gt`` instead writes the scene's exact ground-truth maps
corrupted by a synthetic error model (:func:`write_corrupted_gt_priors`), the stand-in
used before the MVS stage existed; every table says which priors it used.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table, training_throughput  # noqa: E402

CLOCK = "process"  # budgets in CPU time of the (single-threaded) training process: the machine is shared
MVS_LABEL = ("Priors: the project's builtin PatchMatch MVS (default settings) with reprojection confidence, "
             "on the training views only.")
PRIOR_LABEL = (
    "**Priors: the synthetic scene's exact GT depth/normal maps CORRUPTED by a synthetic error model "
    "(holes on textureless/shiny/thin objects and at random, 1% depth noise, 8° normal noise, 4% outliers, "
    "confidence from the simulated error with 10% confidently-wrong outliers) -- NOT MVS results.**"
)


# ------------------------------------------------------------------- priors


def write_corrupted_gt_priors(ws_root: Path, seed: int = 0) -> dict:
    """Write stereo/{depth,normal,confidence}_maps from gt/ with realistic MVS-like errors.

    Per view: holes (75% of pixels of textureless, shiny and thin objects in random
    blobs, 8% elsewhere), multiplicative depth noise N(0, 1%), normals rotated by
    N(0, 8°), 4% outliers (depth x U(0.7, 1.3), random camera-facing normal).
    Confidence ``c = exp(-(e / 0.02)^2) U(0.85, 1)`` from the relative depth error
    ``e`` seen through estimator noise; 10% of outliers get c ~ U(0.5, 1).
    """
    from mvgnerf.data.arrays import read_array, write_array
    from PIL import Image

    rng = np.random.default_rng(seed)
    manifest = json.loads((ws_root / "manifest.json").read_text())
    objects = manifest.get("scene", {}).get("objects", {})
    hard = [int(i) for i, o in objects.items() if {"textureless", "shiny", "thin"} & set(o["tags"])]
    stats = {"pixels": 0, "kept": 0, "outliers": 0}
    for path in sorted((ws_root / "gt" / "depth_maps").glob("*.bin")):
        name = path.name[: -len(".bin")]
        depth = read_array(path).astype(np.float64)
        normal = read_array(ws_root / "gt" / "normal_maps" / path.name).astype(np.float64)
        ids = np.asarray(Image.open(ws_root / "gt" / "object_ids" / f"{Path(name).stem}.png"))
        h, w = depth.shape
        valid = depth > 0
        # blob-shaped holes: threshold a smoothed noise field
        noise = rng.standard_normal((h // 8 + 2, w // 8 + 2))
        blob = np.kron(noise, np.ones((8, 8)))[:h, :w]
        hole_hard = np.isin(ids, hard) & (blob < 0.67)  # ~75%
        hole_rand = rng.random((h, w)) < 0.08
        keep = valid & ~hole_hard & ~hole_rand
        rel = rng.normal(0.0, 0.01, (h, w))
        outlier = keep & (rng.random((h, w)) < 0.04)
        rel[outlier] = rng.uniform(-0.3, 0.3, outlier.sum())
        d_out = np.where(keep, depth * (1.0 + rel), 0.0)
        # normals: small random rotation (Rodrigues), outliers random facing the camera
        axis = rng.standard_normal((h, w, 3))
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        ang = np.radians(rng.normal(0.0, 8.0, (h, w)))[..., None]
        n = normal * np.cos(ang) + np.cross(axis, normal) * np.sin(ang) + axis * (axis * normal).sum(-1, keepdims=True) * (1 - np.cos(ang))
        rnd = rng.standard_normal((h, w, 3))
        rnd /= np.linalg.norm(rnd, axis=-1, keepdims=True)
        rnd[..., 2] = -np.abs(rnd[..., 2])  # face the camera (z towards it)
        n = np.where(outlier[..., None], rnd, n)
        n = np.where(keep[..., None], n / np.linalg.norm(n, axis=-1, keepdims=True).clip(1e-9), 0.0)
        e_seen = np.abs(rel) + np.abs(rng.normal(0.0, 0.005, (h, w)))
        conf = np.exp(-((e_seen / 0.02) ** 2)) * rng.uniform(0.85, 1.0, (h, w))
        fooled = outlier & (rng.random((h, w)) < 0.1)
        conf[fooled] = rng.uniform(0.5, 1.0, fooled.sum())
        conf = np.where(keep, conf, 0.0)
        write_array(ws_root / "stereo" / "depth_maps" / f"{name}.geometric.bin", d_out)
        write_array(ws_root / "stereo" / "normal_maps" / f"{name}.geometric.bin", n)
        write_array(ws_root / "stereo" / "confidence_maps" / f"{name}.bin", conf)
        stats["pixels"] += int(valid.sum())
        stats["kept"] += int(keep.sum())
        stats["outliers"] += int(outlier.sum())
    return stats


def ensure_scene(ws_root: Path, priors: str, seed: int = 0) -> str:
    """The object scene in ``ws_root`` with priors in stereo/; returns the label of the priors."""
    global PRIOR_LABEL
    from mvgnerf.scenes.synthetic import SceneConfig, generate_scene

    if not (ws_root / "manifest.json").exists():
        generate_scene(SceneConfig(output=ws_root))
    kind_file = ws_root / "stereo" / "priors.txt"
    if priors == "corrupted-gt":
        stats = write_corrupted_gt_priors(ws_root, seed)
        kind_file.write_text("corrupted-gt\n")
        print(f"priors: kept {stats['kept']} of {stats['pixels']} surface pixels, {stats['outliers']} outliers", flush=True)
        return PRIOR_LABEL
    from mvgnerf.confidence import ConfidenceConfig, run_confidence
    from mvgnerf.mvs import MvsConfig, run_mvs

    if not kind_file.exists() or kind_file.read_text().strip() != "mvs":
        run_mvs(MvsConfig(workspace=ws_root, overwrite=True))
        run_confidence(ConfidenceConfig(workspace=ws_root, overwrite=True))
        kind_file.write_text("mvs\n")
    PRIOR_LABEL = MVS_LABEL
    return MVS_LABEL


# ------------------------------------------------------------------ metrics


def evaluate_run(ws_root: Path, run: str, downscale: int = 2) -> dict:
    """PSNR, depth and normal errors of the rendered test views against ground truth
    (on pixels where the GT has a surface), at 1/``downscale`` resolution: the image
    box-filtered, depth and normals of the GT sampled at the low-res pixel centres."""
    import torch

    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.nerf.checkpoint import load_model
    from mvgnerf.nerf.data import view_rays
    from mvgnerf.nerf.render import render_view

    ws = Workspace(ws_root)
    model, state = load_model(ws_root / "nerf" / run)
    from mvgnerf.data.normalization import Normalization

    norm = Normalization.from_dict(state["normalization"])
    views = {v.name: v for v in ws.views()}
    psnrs, d_abs, d_rel, n_ang = [], [], [], []
    from mvgnerf.nerf.data import resize_view

    for name in ws.split().test:
        vr = resize_view(view_rays(views[name], norm, True, ws), downscale)
        res = render_view(model, vr, torch.device("cpu"))
        psnrs.append(-10 * np.log10(np.mean((res["rgb"] - vr.rgb.numpy()) ** 2)))
        # the low-res pixel (i, j) has its centre at full-res ((i + 0.5) f - 0.5): for even f
        # that falls between pixels, so take the nearest full-res pixel (f // 2 offset)
        off = downscale // 2
        gt_d = read_array(ws.gt_dir / "depth_maps" / f"{name}.bin")[off::downscale, off::downscale][: vr.height, : vr.width]
        gt_n = read_array(ws.gt_dir / "normal_maps" / f"{name}.bin")[off::downscale, off::downscale][: vr.height, : vr.width]
        m = gt_d > 0
        depth_world = res["depth"] / norm.scale
        d_abs.append(np.abs(depth_world[m] - gt_d[m]))
        d_rel.append(np.abs(depth_world[m] - gt_d[m]) / gt_d[m])
        cos = np.clip((res["normal"][m] * gt_n[m]).sum(-1), -1, 1)
        n_ang.append(np.degrees(np.arccos(cos)))
    d_abs, d_rel, n_ang = (np.concatenate(a) for a in (d_abs, d_rel, n_ang))
    return {
        "psnr": float(np.mean(psnrs)),
        "depth_mae": float(d_abs.mean()),
        "depth_rel_median": float(np.median(d_rel)),
        "depth_within_1pct": float((d_rel < 0.01).mean()),
        "normal_mean_deg": float(n_ang.mean()),
        "normal_median_deg": float(np.median(n_ang)),
        "normal_within_10deg": float((n_ang < 10).mean()),
        "steps": int(state["step"]),
        "train_minutes": float(state["elapsed"]) / 60,
    }


def train(ws_root: Path, run: str, minutes: float, threads: int, **kw) -> None:
    from mvgnerf.nerf import TrainConfig, run_train

    kw.setdefault("clock", CLOCK)
    cfg = TrainConfig(ws_root, run_name=run, max_minutes=minutes, steps=10**7, eval_every=kw.pop("eval_every", 400),
                      eval_downscale=4, overwrite=True, progress=False, threads=threads, **kw)
    run_train(cfg)


# ------------------------------------------------------------------- modes


def throughput_child(ws_root: Path, field: str, method: str, warmups: list[int], steps: int,
                     threads_list: list[int], repeats: int = 1) -> list[dict]:
    """Train (1 thread) up to each step of ``warmups``, then time ``repeats`` blocks of
    ``steps`` steps per thread count there, and keep the fastest block (the median is
    reported too): wall time and process CPU time (CPU time is what this process got
    when the machine is shared). Later steps sample fewer points per ray."""
    import torch

    from mvgnerf.nerf.train import TrainConfig, _Run

    cfg = TrainConfig(ws_root, method=method, field=field, run_name=f"bench-{field}", overwrite=True, progress=False,
                      threads=1, batch_rays=256 if field == "vanilla" else 4096)
    run = _Run(cfg)
    run.prepare()
    out = []
    for warmup in sorted(warmups):
        torch.set_num_threads(1)
        while run.step < warmup:
            run.train_step()
            run.step += 1
        for threads in threads_list:
            torch.set_num_threads(threads)
            run.train_step()  # settle the thread pool
            run.step += 1
            blocks = []
            for _ in range(repeats):  # the best block is the one least disturbed by other jobs
                rays = samples = 0
                t0, c0 = time.perf_counter(), time.process_time()
                for _ in range(steps):
                    r = run.train_step()
                    run.step += 1
                    rays += r["rays"]
                    samples += r["samples"]
                dt, dc = time.perf_counter() - t0, time.process_time() - c0
                blocks.append({"rays_per_s": rays / dt, "samples_per_s": samples / dt, "rays_per_cpu_s": rays / dc,
                               "samples_per_cpu_s": samples / dc, "cpu_share": dc / dt,
                               "samples_per_ray": samples / max(rays, 1), "step_s": dt / steps})
            best = max(blocks, key=lambda b: b["samples_per_s"])
            out.append({"field": field, "method": method, "threads": threads, **best,
                        "median_samples_per_s": float(np.median([b["samples_per_s"] for b in blocks])),
                        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                        "load": os.getloadavg()[0], "after_steps": run.step})
    return out


def mode_throughput(args) -> None:
    rows = []
    for field, warmups, steps, repeats in (("fast", args.warmup, args.steps, args.repeats), ("vanilla", [1], 2, 1)):
        cmd = [sys.executable, __file__, "--mode", "_child", "--ws", str(args.ws), "--field", field,
               "--warmup", *map(str, warmups), "--steps", str(steps), "--threads-list", *map(str, args.threads_list),
               "--repeats", str(repeats)]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            print(out.stderr[-3000:], file=sys.stderr)
            continue
        for r in json.loads(out.stdout.strip().splitlines()[-1]):
            rows.append([field, r["threads"], round(r["rays_per_s"]), round(r["samples_per_s"]),
                         round(r["median_samples_per_s"]),
                         round(r["rays_per_cpu_s"]), round(r["samples_per_cpu_s"]), round(r["cpu_share"], 2),
                         round(r["samples_per_ray"], 1), round(r["step_s"], 3), round(r["peak_rss_mib"]),
                         round(r["load"], 1), r["after_steps"]])
    body = (
        table(["field", "threads", "rays/s (wall)", "samples/s (wall)", "median samples/s", "rays per CPU-s",
               "samples per CPU-s",
               "CPU share", "samples/ray", "s/step (wall)", "peak RSS MiB", "load", "step"], rows)
        + f"\n\nFull mvg-nerf training steps (ray batch, occupancy-filtered sampling with early stop, "
        f"field forward + backward, packed volume rendering, loss with finite-difference normals, Adam, and the "
        f"occupancy-grid updates every 16 steps) on the object scene 320x240, {args.steps} steps timed after "
        f"{', '.join(map(str, sorted(args.warmup)))} training steps, the fastest of {args.repeats} such blocks "
        f"(fast; vanilla: one block after 1 step, 256 rays/step). "
        f"samples/s counts field samples evaluated with gradients (not the density-only early-stop pass nor the "
        f"normal offsets). 'CPU share' = process CPU time / wall time: below the thread count, other jobs held the "
        f"cores. {PRIOR_LABEL}" + (f"\n\n{args.note}" if args.note else "")
    )
    record("NeRF training throughput", body, id="nerf-throughput")


def mesh_scores(ws_root: Path, run: str) -> dict:
    """F-score, CD and per-class recall of the run's density mesh at the paper's tau = 50
    and, for an mvg-sdf run, of its zero level (``mvgnerf mesh --from sdf``)."""
    from mvgnerf.eval.geometry import EvalMeshConfig, run_eval_mesh
    from mvgnerf.mesh import MeshConfig, run_mesh
    from mvgnerf.nerf.checkpoint import read_checkpoint

    state = read_checkpoint(ws_root / "nerf" / run / "checkpoint.pt")
    sources = ["density"] + (["sdf"] if state["model_config"].get("eikonal_beta", 0) > 0 else [])
    out = {}
    for source in sources:
        mesh = ws_root / "mesh" / f"{run}{'' if source == 'density' else '-' + source}.ply"
        run_mesh(MeshConfig(ws_root, run=run, source=source, color=False, output=mesh))
        report = mesh.with_suffix(".eval.json")
        run_eval_mesh(EvalMeshConfig(mesh, gt=ws_root / "gt" / "points.ply", workspace=ws_root, output=report))
        e = json.loads(report.read_text())
        out[source] = {"fscore": e["fscore"], "chamfer": e["chamfer"],
                       "recall": {k: v["recall"] for k, v in (e.get("per_class") or {}).items()}}
    return out


def quality_child(ws_root: Path, run: str, minutes: float, threads: int, options: dict,
                  meshes: bool = False) -> dict:
    """Train ``run`` (mvg-nerf, fast field) for ``minutes`` with the ``mvgnerf`` on the path
    (a variant's code), then score every test view at full resolution (the time per view
    includes rgb, depth and normals and reading the ground truth); plus samples per ray
    and throughput from the run's log."""
    from mvgnerf.data.workspace import Workspace

    train(ws_root, run, minutes, threads, eval_every=0, **options)
    t0 = time.perf_counter()
    res = evaluate_run(ws_root, run, downscale=1)
    res["render_s_per_view"] = (time.perf_counter() - t0) / len(Workspace(ws_root).split().test)
    if meshes:
        res["meshes"] = mesh_scores(ws_root, run)
    log = [json.loads(line) for line in (ws_root / "nerf" / run / "log.jsonl").read_text().splitlines()]
    steps = [e for e in log if "rays" in e]
    spr = {e["step"]: e["samples"] / max(e["rays"], 1) for e in steps}
    rays, samples = training_throughput(ws_root / "nerf" / run, from_step=50)  # from step 50: the kernel is warm
    return {**res, "samples_per_ray": {str(k): round(spr[k], 1) for k in (100, 300, 1000) if k in spr},
            "samples_per_ray_end": round(spr[steps[-1]["step"]], 1), "rays_per_s": rays, "samples_per_s": samples}


def _variant(spec: str) -> tuple[str, Path, dict]:
    """``NAME=SRC[:key=value,...]``: a ``src/`` folder and training options (JSON values)."""
    name, rest = spec.split("=", 1)
    src, _, opts = rest.partition(":")
    options = {}
    for kv in filter(None, opts.split(",")):
        k, v = kv.split("=", 1)
        try:
            options[k] = json.loads(v)
        except json.JSONDecodeError:
            options[k] = v
    return name, Path(src).resolve(), options


def mode_quality(args) -> None:
    """Test PSNR after each of ``--budgets`` minutes of training (each its own run, with
    the learning-rate schedule over its budget), for each ``--variants`` code version,
    on each workspace of ``--workspaces``; a budget's variants run at once, one process
    and one thread each (``--together``, the default) or one after another."""
    variants = [_variant(v) for v in args.variants]
    rows, results = [], {}
    names = [Path(w).name for w in args.workspaces]

    def label(ws) -> str:  # workspaces that share a folder name (WS/scene) get their parent's in the label
        ws = Path(ws)
        return ws.name if names.count(ws.name) == 1 else f"{ws.parent.name}/{ws.name}"

    for ws in args.workspaces:
        for minutes in args.budgets:
            procs = []
            for name, src, options in variants:
                only = options.get("budgets")
                if only is not None and minutes not in only:  # a variant measured at some budgets only
                    continue
                options = {k: v for k, v in options.items() if k != "budgets"}
                run = f"ttq-{name}-{minutes:g}min"
                cmd = [sys.executable, __file__, "--mode", "_quality_child", "--ws", str(ws), "--run", run,
                       "--minutes", str(minutes), "--threads", str(args.threads or 1),
                       "--options", json.dumps({"clock": args.clock, **options})] + (["--meshes"] if args.meshes else [])
                env = {**os.environ, "PYTHONPATH": str(src)}
                proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                if not args.together:
                    proc.wait()
                procs.append((name, proc))
            for name, proc in procs:
                out, err = proc.communicate()
                if proc.returncode != 0:
                    raise SystemExit(f"{name} on {ws} at {minutes:g} min failed:\n{err[-3000:]}")
                r = json.loads(out.strip().splitlines()[-1])
                results[(str(ws), minutes, name)] = r
                spr = r["samples_per_ray"]
                rows.append([label(ws), minutes, name, r["steps"], round(r["psnr"], 2),
                             round(r["depth_mae"], 4), round(r["normal_mean_deg"], 1),
                             *(spr.get(k, "-") for k in ("100", "300", "1000")), r["samples_per_ray_end"],
                             round(r["rays_per_s"]) if r["rays_per_s"] else "-",
                             round(r["samples_per_s"]) if r["samples_per_s"] else "-",
                             round(r["render_s_per_view"], 2)])
                print(rows[-1], flush=True)
    mesh_rows = []
    for (ws, minutes, name), r in results.items():
        for source, m in (r.get("meshes") or {}).items():
            rec = m["recall"]
            mesh_rows.append([label(ws), minutes, name, source, round(m["fscore"], 4), f"{m['chamfer']:.3e}",
                              *(round(rec[k], 3) if rec.get(k) is not None else "-"
                                for k in ("textured", "textureless", "shiny", "thin"))])
    ratios = []
    base = variants[0][0]
    for ws in args.workspaces:
        for name, *_ in variants[1:]:
            for minutes in args.budgets:
                if (str(ws), minutes, base) not in results or (str(ws), minutes, name) not in results:
                    continue
                a, b = results[(str(ws), minutes, base)], results[(str(ws), minutes, name)]
                ratios.append([label(ws), minutes, f"{name} / {base}", round(b["psnr"] - a["psnr"], 2),
                               round(b["steps"] / a["steps"], 2),
                               round(b["rays_per_s"] / a["rays_per_s"], 2) if a["rays_per_s"] and b["rays_per_s"] else "-"])
    legend = "\n".join(f"- `{n}`: code in `{s}`" + (f", training options {o}" if o else "") for n, s, o in variants)
    together = "at once, one process each" if args.together else "one after another"
    body = (table(["workspace", "budget (min)", "variant", "steps", "test PSNR (all test views, full res)",
                   "depth MAE", "normal mean deg", "samples/ray @100", "@300", "@1000", "at the end", "rays/s",
                   "samples/s", "render s / view"], rows)
            + "\n\n" + table(["workspace", "budget (min)", "variants", "PSNR difference (dB)", "steps ratio",
                              "rays/s ratio"], ratios)
            + ("\n\nMeshes (density: marching cubes at tau = 50 on 256^3; sdf: an mvg-sdf run's zero level), "
               "F-score at 1 % of the box, CD the sum of the two mean squared distances, recall per object class:\n\n"
               + table(["workspace", "budget (min)", "variant", "mesh", "F-score", "CD", "textured R",
                        "textureless R", "shiny R", "thin R"], mesh_rows) if mesh_rows else "")
            + f"\n\n{legend}\n\nmvg-nerf (unless a variant sets `method`), fast field, each budget its own run (learning rate decayed over it), "
            f"{args.threads or 1} thread(s) per run, budgets in {args.clock} time; a budget's variants ran {together}, on "
            f"the same workspace (same MVS priors and confidence). rays/s and samples/s: means over the logged steps "
            f"from step 50 on, per second of the training clock. " + MVS_LABEL + (f"\n\n{args.note}" if args.note else ""))
    record(args.title or "NeRF time to quality, code versions side by side", body,
           id=args.record_id or "nerf-time-to-quality-versions")


def mode_batch(args) -> None:
    rows = []
    for target in args.targets:
        run = f"batch-{target}"
        train(args.ws, run, args.minutes, args.threads, eval_every=0, target_samples=target)
        r = evaluate_run(args.ws, run)
        rows.append([target, r["steps"], round(r["psnr"], 2), round(r["depth_mae"], 4), round(r["normal_mean_deg"], 1),
                     round(r["normal_median_deg"], 1)])
    body = (table(["samples/step", "steps", "test PSNR", "depth MAE (world)", "normal mean deg", "normal median deg"], rows)
            + f"\n\nmvg-nerf, fast field, {args.minutes:g} min ({CLOCK} time) each, {args.threads} thread(s), object scene "
            f"320x240; test views rendered at 1/2 resolution. {PRIOR_LABEL}")
    record("NeRF samples per step at a fixed budget", body, id="nerf-samples-per-step")


def mode_geometry(args) -> None:
    runs = [("nerf", {}), ("nerf-depth", {}), ("mvg-nerf", {})]
    runs = [r for r in runs if r[0] in args.methods]
    rows, results = [], {}
    for name, extra in runs:
        method = "mvg-nerf" if name.startswith("mvg-nerf") else name
        train(args.ws, f"geom-{name}", args.minutes, args.threads, method=method, **extra)
        r = evaluate_run(args.ws, f"geom-{name}")
        results[name] = r
        rows.append([name, r["steps"], round(r["psnr"], 2), round(r["depth_mae"], 4), round(r["depth_rel_median"], 4),
                     round(r["depth_within_1pct"], 3), round(r["normal_mean_deg"], 1), round(r["normal_median_deg"], 1),
                     round(r["normal_within_10deg"], 3)])
    body = (table(["method", "steps", "test PSNR", "depth MAE (world)", "depth rel. median", "depth <1%",
                   "normal mean deg", "normal median deg", "normal <10deg"], rows)
            + f"\n\nFast field, {args.minutes:g} min ({CLOCK} time) of training each, {args.threads} thread(s), object scene 320x240 "
            f"(27 train / 3 test views); errors on the test views' GT surface pixels, rendered at 1/2 resolution "
            f"(160x120; GT depth/normals at the nearest full-res pixel, half a full-res pixel off the low-res centre; "
            f"depth normalised by opacity). "
            f"{PRIOR_LABEL}")
    title = "MVS priors" if PRIOR_LABEL == MVS_LABEL else "corrupted GT priors, not MVS"
    priors = "mvs" if PRIOR_LABEL == MVS_LABEL else "gt"
    record(f"NeRF geometry supervision ({title})", body, id=f"nerf-geometry-{priors}-{'-'.join(args.methods)}")
    (args.ws / "geometry_results.json").write_text(json.dumps(results, indent=2))


def mode_floaters(args) -> None:
    """Test-view quality against the training seed, per background model and distortion
    weight: ``--configs BACKGROUND:LAMBDA_DIST ...``, ``--seeds``, ``--train-steps``
    steps each (step budgets: the result does not depend on the machine's load)."""
    from mvgnerf.nerf import TrainConfig, run_train

    rows, summary = [], {}
    for spec in args.configs:
        background, lambda_dist = spec.split(":")
        for seed in args.seeds:
            run = f"floaters-{background}-{lambda_dist}-s{seed}"
            run_train(TrainConfig(args.ws, run_name=run, steps=args.train_steps, eval_every=0, overwrite=True,
                                  progress=False, threads=args.threads or 1, seed=seed, background=background,
                                  lambda_dist=float(lambda_dist)))
            r = evaluate_run(args.ws, run)
            summary.setdefault(spec, []).append(r["psnr"])
            rows.append([background, lambda_dist, seed, round(r["psnr"], 2), round(r["depth_mae"], 4),
                         round(r["depth_within_1pct"], 3), round(r["normal_mean_deg"], 1)])
    means = table(["background", "lambda_dist", "mean test PSNR", "min", "max"],
                  [[*k.split(":"), round(float(np.mean(v)), 2), round(min(v), 2), round(max(v), 2)]
                   for k, v in summary.items()])
    body = (table(["background", "lambda_dist", "seed", "test PSNR", "depth MAE", "depth <1%", "normal mean deg"], rows)
            + "\n\n" + means
            + f"\n\nmvg-nerf, fast field, {args.train_steps} steps each, {args.threads or 1} thread(s), object scene "
            f"320x240 (27 train / 3 test views), test views rendered at 1/2 resolution. {PRIOR_LABEL}")
    distortion = any(float(spec.split(":")[1]) != 0 for spec in args.configs)
    record("NeRF floaters: background model and distortion loss across seeds", body,
           id="nerf-floaters-distortion" if distortion else "nerf-floaters")


def mode_occupancy(args) -> None:
    """How stale the occupancy grid is, per update fraction (``--fractions``): at a few
    training steps, 3000 fixed training rays rendered with the grid against every seen
    cell occupied (mean colour and opacity difference: what the grid wrongly skips),
    samples per ray with the grid, and the training PSNR of those rays."""
    import torch

    from mvgnerf.nerf.train import TrainConfig, _Run

    torch.set_num_threads(1)
    checkpoints = [100, 250, 500, 1000, 1600]
    rows = []
    for fraction in args.fractions:
        cfg = TrainConfig(args.ws, method="mvg-nerf", run_name=f"bench-occ-{fraction:g}", overwrite=True,
                          progress=False, threads=1, occ_update_fraction=fraction)
        run = _Run(cfg)
        run.prepare()
        model = run.model
        b = run.bank.batch(torch.randint(0, len(run.bank), (3000,), generator=torch.Generator().manual_seed(123)))
        while run.step < checkpoints[-1]:
            run.train_step()
            run.step += 1
            if run.step not in checkpoints:
                continue
            with torch.no_grad():
                grid = model.render_rays(b["origins"], b["directions"])
                kept = model.occupancy.binary
                model.occupancy.binary = model.occupancy.occs >= 0
                full = model.render_rays(b["origins"], b["directions"])
                model.occupancy.binary = kept
            rows.append([fraction, run.step, int(kept.sum()), round(int(grid["num_samples"]) / 3000, 1),
                         round(int(full["num_samples"]) / 3000, 1),
                         round((grid["rgb"] - full["rgb"]).abs().mean().item(), 4),
                         round((full["opacity"] - grid["opacity"]).abs().mean().item(), 4),
                         round(-10 * torch.log10(((grid["rgb"] - b["rgb"]) ** 2).mean()).item(), 2)])
    body = (table(["update fraction", "step", "occupied cells", "samples/ray", "samples/ray, all seen cells",
                   "mean |rgb - rgb_all|", "mean |opacity - opacity_all|", "train-ray PSNR"], rows)
            + f"\n\nmvg-nerf, fast field, 1 thread, occupancy grid {model.cfg.occ_resolution}^3 updated every "
            f"{cfg.occ_update_every} steps (a fraction of the cells at random plus as many occupied ones); renders "
            f"without jitter. {PRIOR_LABEL}")
    record("NeRF occupancy-grid update fraction", body, id="nerf-occupancy-update")


def mode_normals(args) -> None:
    """Which samples carry the normal: N̂ = Σ w n over each ray's ``normal_samples``
    largest weights above ``normal_weight_min``, against the sum over every sample,
    on training rays of a model trained ``--warmup`` steps (the cost is 6 density
    evaluations, forward and backward, per normal point)."""
    import torch

    from mvgnerf.nerf.losses import ray_confidence
    from mvgnerf.nerf.train import TrainConfig, _Run

    torch.set_num_threads(1)
    cfg = TrainConfig(args.ws, method="mvg-nerf", run_name="bench-normals", overwrite=True, progress=False, threads=1)
    run = _Run(cfg)
    run.prepare()
    steps = max(args.warmup)
    while run.step < steps:
        run.train_step()
        run.step += 1
    model, mcfg = run.model, run.model.cfg
    idx = torch.randint(0, len(run.bank), (2000,), generator=torch.Generator().manual_seed(0))
    b = run.bank.batch(idx)
    conf = ray_confidence(run.method, b["depth"], b["confidence"])
    normal_rays = (conf > 0) & (b["normal"].norm(dim=-1) > 0.5)
    settings = [(mcfg.samples, 0.0), (8, 1e-3), (8, 3e-3), (8, 1e-2), (8, 3e-2), (6, 1e-3), (4, 1e-3), (4, 1e-2)]
    rows, ref = [], None
    for k, w_min in settings:
        mcfg.normal_samples, mcfg.normal_weight_min = k, w_min
        calls = []
        density = model.field.density
        model.field.density = lambda x, f=density: (calls.append(x.shape[0]), f(x))[1]
        with torch.no_grad():
            n = model.render_rays(b["origins"], b["directions"], normals=True, normal_rays=normal_rays,
                                  R_cam=b["R_cam"])["normal"][normal_rays]
        del model.field.density
        ref = n if ref is None else ref
        err = (n - ref).norm(dim=-1)
        rows.append([k, w_min, round(sum(calls) / 6 / int(normal_rays.sum()), 2), round(err.mean().item(), 4),
                     round(err.quantile(0.95).item(), 4), round(err.max().item(), 3)])
    body = (table(["normal_samples", "normal_weight_min", "normal points/ray", "mean |N̂ - N̂_all|",
                   "p95 |N̂ - N̂_all|", "max"], rows)
            + f"\n\nmvg-nerf, fast field, object scene, after {steps} training steps (1 thread); 2000 training rays, "
            f"{int(normal_rays.sum())} with an MVS normal; N̂_all sums over every kept sample (mean |N̂_all| "
            f"{ref.norm(dim=-1).mean().item():.3f}). {PRIOR_LABEL}")
    record("NeRF normal samples", body, id="nerf-normal-samples")


def mode_longrun(args) -> None:
    """Per seed, one run of ``--train-steps`` steps; every ``--every`` steps: the mean
    training PSNR and normal loss over the last 50 steps, and on a fixed batch of 4096
    training rays the share of normal points with ``g_0 > MAX_LOG_SIGMA`` (saturated
    density) and the largest ``g_0`` there; the test PSNR at the end."""
    import torch

    from mvgnerf.nerf.ops.hash_mlp import MAX_LOG_SIGMA, hash_encode_torch
    from mvgnerf.nerf.losses import psnr, ray_confidence
    from mvgnerf.nerf.train import TrainConfig, _Run

    rows = []
    for seed in args.seeds:
        cfg = TrainConfig(args.ws, method="mvg-nerf", field="fast", run_name=f"longrun-s{seed}", steps=args.train_steps,
                          eval_every=0, eval_views=3, eval_downscale=2, overwrite=True, progress=False,
                          threads=args.threads or 1, seed=seed)
        run = _Run(cfg)
        run.prepare()
        f = run.model.field
        fixed = torch.randint(0, len(run.bank), (4096,), generator=torch.Generator().manual_seed(123))
        points = {}

        def keep(x, h, _orig=f.density_gradient_fd):
            points["x"] = x.detach()
            return _orig(x, h)

        recent = []
        while run.step < args.train_steps:
            res = run.train_step()
            run.step += 1
            recent = (recent + [(res["mse"], res["normal"])])[-50:]
            if run.step % args.every == 0 or run.step == args.train_steps:
                batch = run.bank.batch(fixed)
                conf = ray_confidence(run.method, batch["depth"], batch["confidence"])
                nr = (conf > 0) & (batch["normal"].norm(dim=-1) > 0.5)
                f.density_gradient_fd = keep
                with torch.no_grad():
                    run.model.render_rays(batch["origins"], batch["directions"], train=True,
                                          generator=torch.Generator().manual_seed(5), normals=True, normal_rays=nr,
                                          R_cam=batch["R_cam"])
                    del f.density_gradient_fd
                    x = points["x"]
                    g0 = f.density_mlp(hash_encode_torch(f._x01(x), f.table, f.resolutions, f.table_size))[:, 0]
                rgb = float(np.mean([r for r, _ in recent]))
                rows.append([seed, run.step, round(psnr(rgb), 2), round(float(np.mean([n for _, n in recent])), 4),
                             round((g0 > MAX_LOG_SIGMA).float().mean().item(), 4), round(g0.max().item(), 1),
                             round(run.evaluate()["test_psnr"], 2) if run.step == args.train_steps else ""])
                print(rows[-1], flush=True)
    body = (table(["seed", "step", "train PSNR (last 50 steps)", "normal loss (last 50)",
                   f"normal points with g0 > {MAX_LOG_SIGMA:g}", "max g0", "test PSNR (3 views, 1/2 res)"], rows)
            + f"\n\nmvg-nerf, fast field, {args.train_steps} steps (learning rate decayed over them), "
            f"{args.threads or 1} thread(s), object scene 320x240. g0 on the normal points of a fixed batch of "
            f"4096 training rays. {PRIOR_LABEL}" + (f"\n\n{args.note}" if args.note else ""))
    record("NeRF long-run divergence", body, id="nerf-longrun")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mode", choices=["throughput", "quality", "batch", "geometry", "normals", "floaters", "occupancy",
                                      "longrun", "_child", "_quality_child"], required=True)
    p.add_argument("--ws", type=Path, default=Path("/tmp/nerf_bench_ws"), help="workspace (created if missing)")
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--threads-list", type=int, nargs="+", default=[1, 2])
    p.add_argument("--methods", nargs="+", default=["nerf", "nerf-depth", "mvg-nerf"])
    p.add_argument("--field", default="fast")
    p.add_argument("--warmup", type=int, nargs="+", default=[150, 800],
                   help="throughput: training steps before each timing (early steps sample more points per ray)")
    p.add_argument("--steps", type=int, default=32, help="throughput: steps timed (32 holds exactly two occupancy updates)")
    p.add_argument("--note", default="", help="a line added to the recorded result (e.g. which code was measured)")
    p.add_argument("--repeats", type=int, default=3,
                   help="throughput: timed blocks per stage and thread count (the fastest is kept: the machine is shared)")
    p.add_argument("--eval-every", type=int, default=150)
    p.add_argument("--targets", type=int, nargs="+", default=[16384, 32768, 65536, 131072])
    p.add_argument("--configs", nargs="+", default=["learned:0", "learned:0.002"],
                   help="floaters: BACKGROUND:LAMBDA_DIST settings compared")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="floaters: training seeds")
    p.add_argument("--train-steps", type=int, default=2000, help="floaters, longrun: training steps per run")
    p.add_argument("--every", type=int, default=1000, help="longrun: steps between measurements")
    p.add_argument("--fractions", type=float, nargs="+", default=[0.25, 0.0625],
                   help="occupancy: update fractions compared")
    p.add_argument("--variants", nargs="+", default=["new=" + str(Path(__file__).resolve().parents[1] / "src")],
                   metavar="NAME=SRC[:key=value,...]",
                   help="quality: code versions (a src/ folder, e.g. of a git worktree) and training options; the first "
                        "is the one the others are compared with")
    p.add_argument("--workspaces", type=Path, nargs="+", default=None,
                   help="quality: workspaces with MVS priors (default: --ws)")
    p.add_argument("--budgets", type=float, nargs="+", default=[1.0, 2.5, 5.0, 10.0], help="quality: minutes per run")
    p.add_argument("--together", action=argparse.BooleanOptionalAction, default=True,
                   help="quality: run a budget's variants at once (one thread each)")
    p.add_argument("--clock", choices=["process", "wall"], default=CLOCK,
                   help="quality: training clock of the budgets (process: CPU time, for runs at once)")
    p.add_argument("--record-id", default="", help="quality: RESULTS.md id (default nerf-time-to-quality-versions)")
    p.add_argument("--title", default="", help="quality: RESULTS.md title")
    p.add_argument("--meshes", action="store_true",
                   help="quality: also mesh each run (density at tau 50; an mvg-sdf run's zero level too) and score it")
    p.add_argument("--run", default="", help=argparse.SUPPRESS)
    p.add_argument("--options", default="{}", help=argparse.SUPPRESS)
    p.add_argument("--priors", choices=["mvs", "corrupted-gt"], default="mvs",
                   help="depth/normal/confidence priors of the geometric methods")
    args = p.parse_args()
    if args.mode == "_child":
        print(json.dumps(throughput_child(args.ws, args.field, "mvg-nerf", args.warmup, args.steps, args.threads_list,
                                          args.repeats)))
        return
    if args.mode == "_quality_child":
        print(json.dumps(quality_child(args.ws, args.run, args.minutes, args.threads, json.loads(args.options),
                                       args.meshes)))
        return
    if args.mode == "quality" and args.workspaces:
        mode_quality(args)
        return
    args.workspaces = [args.ws]
    ensure_scene(args.ws, args.priors)
    {"throughput": mode_throughput, "quality": mode_quality, "batch": mode_batch, "geometry": mode_geometry,
     "normals": mode_normals, "floaters": mode_floaters, "occupancy": mode_occupancy,
     "longrun": mode_longrun}[args.mode](args)


if __name__ == "__main__":
    main()
