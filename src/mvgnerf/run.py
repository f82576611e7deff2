"""``mvgnerf run``: photos to a mesh and a report, every stage in order."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from mvgnerf.data.workspace import Workspace, render_path
from mvgnerf.errors import MvgnerfError
from mvgnerf.mvs.config import MAX_IMAGE_SIZE
from mvgnerf.nerf.losses import METHODS, MethodName
from mvgnerf.nerf.train import check_budget
from mvgnerf.make_priors import make_confidence
from mvgnerf.compare.rows import TSDF_DEPTH
from mvgnerf.report.figures import priors_figure


# `mvgnerf run`'s mesh, by measurement (benchmarks/RESULTS.md): the TSDF of median-depth renders leads density by
# 0.015 F on object but 0.003 on truck (compare-object, compare-truck; run-to-run noise is ~0.01) and loses truck's
# thin recall (0.85 vs 0.90); on DTU's photos density's IoU is 0.02 higher (photos-dtu-meshes*), and renders would
# add a full-size render of every training view (minutes on real photos)
RUN_MESH_FROM = "density"


@dataclass
class RunConfig:
    """Photos to a mesh: sfm, mvs, confidence, train, render and mesh in order, each skipped when already done."""

    images: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="IMAGES")]]
    """Folder of photos (JPEG/PNG); with --poses known, a folder that also holds their cameras (see `mvgnerf sfm --help`)."""
    output: Annotated[Path, tyro.conf.arg(aliases=("-o",))] = Path("mvgnerf-run")
    """Workspace to create (or to resume: finished stages are kept)."""
    poses: Literal["auto", "estimate", "known"] = "auto"
    """Estimate the cameras with COLMAP, or import known ones (see `mvgnerf sfm --help`)."""
    method: MethodName = "mvg-nerf"
    """NeRF variant to train (see `mvgnerf train --help`)."""
    max_image_size: int = MAX_IMAGE_SIZE
    """Longest side of the MVS maps in pixels (0: the photos' size; see `mvgnerf mvs --help`): larger photos are reduced for MVS only, the NeRF trains on the full photos."""
    field: Literal["fast", "vanilla"] = "fast"
    """Radiance field (see `mvgnerf train --help`)."""
    background: Literal["auto", "learned", "envmap", "white", "black"] = "auto"
    """Colour of rays that leave the field's box (see `mvgnerf train --help`): auto (learned textures for methods with MVS depth, a small MLP for rgb-only nerf), learned (the MLP), envmap (the textures), or fixed white or black (photos of an object on a plain backdrop)."""
    train_minutes: float = 5.0
    """Training budget in minutes of --clock time (0: no time limit, --steps only); 5 keeps 11 photos within 10 minutes end to end on 2 cores."""
    steps: int = 0
    """Optimisation steps: 0 (auto) sets no step limit while --train-minutes is set (the budget ends training) and 5000 without it; a number: whichever of the two ends first."""
    mesh_resolution: int = 256
    """Grid of the mesh along the longest side of the scene box (marching cubes or TSDF voxels)."""
    mesh_from: Literal["density", "renders"] = RUN_MESH_FROM
    """How the mesh is made (see `mvgnerf mesh --help`): renders, TSDF fusion of the field's median-depth renders of every training view (rendered at full size after the held-out views), or density, marching cubes at --threshold (the paper's)."""
    threshold: float | Literal["auto"] = "auto"
    """Density level of the mesh with --mesh-from density: a number (the paper's 50) or auto (see `mvgnerf mesh --help`)."""
    render_downscale: int = 2
    """Render the held-out views at 1/N of the photos' size for the report, scored against the photos averaged down to it (1: full size, which on DTU's 800x600 takes 4x as long: about 3 minutes a view on 2 cores)."""
    clock: Literal["wall", "process"] = "wall"
    """Clock of --train-minutes: wall time, or this process's CPU time (fairer on a shared machine)."""
    seed: int = 0
    """Seed of every stage: COLMAP's RANSAC and the train/test split, PatchMatch's initialisation, the NeRF's initialisation and rays."""
    threads: int = 0
    """CPU threads for torch in training (0: torch's default)."""
    overwrite: bool = False
    """Redo every stage (by default a rerun resumes after the last finished stage)."""
    device: str = "auto"
    """torch device: auto, cpu, cuda, cuda:1, ..."""


def run_stage_configs(config: RunConfig, ws_root: Path):
    """The SfM, MVS and training configs `mvgnerf run` passes its options to."""
    from mvgnerf.mvs import MvsConfig
    from mvgnerf.nerf import TrainConfig
    from mvgnerf.sfm import SfmConfig

    sfm = SfmConfig(images=config.images, output=config.output, poses=config.poses, seed=config.seed,
                    overwrite=config.overwrite)
    mvs = MvsConfig(workspace=ws_root, max_image_size=config.max_image_size, fuse=False, previews=True,
                    device=config.device, seed=config.seed, overwrite=config.overwrite)
    train = TrainConfig(workspace=ws_root, method=config.method, field=config.field, background=config.background,
                        run_name=config.method,
                        steps=config.steps, max_minutes=config.train_minutes, clock=config.clock, seed=config.seed,
                        threads=config.threads, overwrite=True, device=config.device,
                        eval_views=0)  # the render stage scores every held-out view; the trainer's would eat the budget
    return sfm, mvs, train


def stages_of(config: RunConfig) -> list[str]:
    """The stages ``run`` chains for ``config``'s method, in order."""
    mode = METHODS[config.method].confidence_mode  # the confidence maps the method reads (None: none)
    return ["sfm", *(["mvs"] if config.method != "nerf" else []), *(["confidence"] if mode is not None else []),
            "train", "render", "mesh"]


def stage_done(ws: Workspace, config: RunConfig, stage: str) -> bool:
    """Whether a rerun skips ``stage``: recorded in the manifest (and, for render and mesh,
    with the --mesh-from this run asks for), unless --overwrite."""
    from mvgnerf.confidence import STAGE

    name = STAGE[METHODS[config.method].confidence_mode or "reprojection"] if stage == "confidence" else stage
    recorded = not config.overwrite and ws.exists() and ws.stage(name) is not None
    if recorded and stage == "render" and config.mesh_from == "renders":  # a rerun that switched --mesh-from
        return all(ws.render_path(config.method, "train", Path(n).stem, "depth.bin").is_file() for n in ws.split().train)
    if recorded and stage == "mesh":
        return ws.stage("mesh").get("config", {}).get("source", "density") == config.mesh_from
    return recorded


def render_configs(ws: Workspace, config: RunConfig) -> list:
    """The held-out views for the report, an orbit, and the training views a --mesh-from renders fuses."""
    from mvgnerf.nerf import RenderConfig

    common = {"workspace": ws.root, "run": config.method, "device": config.device}
    return [RenderConfig(views="test", downscale=config.render_downscale, **common),
            RenderConfig(views="none", path_frames=ORBIT_FRAMES, downscale=ORBIT_DOWNSCALE, normals=False, **common),
            *([RenderConfig(views="train", normals=False, depth=TSDF_DEPTH, **common)]
              if config.mesh_from == "renders" else [])]


def run_stage(ws: Workspace, config: RunConfig, stage: str, sfm, mvs, train) -> None:
    """One stage's entry point with the config ``run`` passes it."""
    if stage == "sfm":
        from mvgnerf.sfm import run_sfm

        run_sfm(sfm)
    elif stage == "mvs":
        from mvgnerf.mvs import run_mvs

        run_mvs(mvs)
    elif stage == "confidence":
        make_confidence(ws, METHODS[config.method].confidence_mode, config.device, previews=True,
                        overwrite=config.overwrite)
    elif stage == "train":
        from mvgnerf.nerf import run_train

        run_train(train)
    elif stage == "render":
        from mvgnerf.nerf import run_render

        for r in render_configs(ws, config):
            run_render(r)
    elif stage == "mesh":
        from mvgnerf.mesh import MeshConfig, run_mesh

        run_mesh(MeshConfig(workspace=ws.root, run=config.method, source=config.mesh_from,
                            resolution=config.mesh_resolution, threshold=config.threshold, device=config.device))
    else:
        raise ValueError(f"unknown stage {stage!r}")


def run_all(config: RunConfig) -> int:
    """The stages in order on the user's photos: SfM, then the plan (each later stage with
    an estimate, :mod:`mvgnerf.plan`), the stages, and the report ``WS/report.html``."""
    from mvgnerf.plan import format_actuals

    start = time.perf_counter()
    check_budget(config.train_minutes, config.steps, "--train-minutes and --steps")
    if config.render_downscale < 1:
        raise MvgnerfError(f"--render-downscale must be at least 1, got {config.render_downscale}")
    ws = Workspace(config.output)
    sfm, mvs, train = run_stage_configs(config, ws.root)
    stages = stages_of(config)
    actual: dict[str, float] = {}
    estimates, upfront = [], []
    for k, stage in enumerate(stages, 1):
        if stage_done(ws, config, stage):
            print(f"\n[{k}/{len(stages)}] {stage}: already done in {ws.root} (--overwrite redoes it)")
        else:
            print(f"\n[{k}/{len(stages)}] {stage}", flush=True)
            t = time.perf_counter()
            run_stage(ws, config, stage, sfm, mvs, train)
            actual[stage] = time.perf_counter() - t
        if stage == "sfm":
            estimates = _plan(ws, [s for s in stages[k:] if not stage_done(ws, config, s)], mvs, train,
                              config.mesh_resolution, config.render_downscale, config.mesh_from)
            upfront = [e.to_dict() for e in estimates]  # as printed (the render estimate is refined after training)
        if stage == "train" and not stage_done(ws, config, "render"):
            estimates = _replan_render(ws, config, estimates)
    report = _run_report(ws, config, estimates, actual)
    ws.record_stage("run", {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
                    outputs={"report": "report.html"}, seconds=time.perf_counter() - start,
                    stage_seconds={k: round(v, 1) for k, v in actual.items()},
                    estimates=[e.to_dict() for e in estimates], estimates_upfront=upfront)
    print("\n" + format_actuals(estimates, actual))
    mesh = (ws.stage("mesh") or {}).get("outputs", {}).get("mesh")
    print(f"\nrun finished in {time.perf_counter() - start:.0f} s; workspace {ws.root.resolve()}"
          + (f", mesh {ws.root / mesh}" if mesh else "") + f"\n  report: {report.resolve()}")
    return 0


ORBIT_FRAMES = 8  # renders along an orbit for the run's report, at 1/ORBIT_DOWNSCALE size
ORBIT_DOWNSCALE = 4  # colour only: the report shows the orbit's colour


def _run_render_views(ws: Workspace, render_downscale: int, mesh_from: str) -> float:
    """Views `mvgnerf run` renders, counted at the test cameras' full size (:func:`mvgnerf.plan.estimate_render`)."""
    split = ws.split()
    return (len(split.test) / render_downscale**2 + ORBIT_FRAMES / ORBIT_DOWNSCALE**2
            + (len(split.train) if mesh_from == "renders" else 0))


def _plan(ws: Workspace, todo: list[str], mvs, train, mesh_resolution: int, render_downscale: int,
          mesh_from: str) -> list:
    """Estimate the stages in ``todo`` on this machine and print the plan."""
    from mvgnerf.plan import Estimate, estimate_mvs, estimate_nerf, estimate_tsdf, format_plan, warm_kernels

    if not todo:
        return []
    compile_s = warm_kernels(mvs="mvs" in todo)
    t = time.perf_counter()
    estimates = []
    if "mvs" in todo:
        estimates += estimate_mvs(ws, mvs, "confidence" in todo, confidence_previews=True)  # run writes them
    views = _run_render_views(ws, render_downscale, mesh_from)
    estimates += [e for e in estimate_nerf(ws, train, views, mesh_resolution) if e.stage in todo]
    if mesh_from == "renders" and "mesh" in todo:  # fusion of the renders, not density queries
        fusion = estimate_tsdf(ws, len(ws.split().train), mesh_resolution)
        estimates = [Estimate("mesh", fusion.seconds, f"TSDF fusion: {fusion.basis}") if e.stage == "mesh" else e
                     for e in estimates]
    print(f"\n{format_plan(estimates, compile_s, time.perf_counter() - t)}", flush=True)
    return estimates


def _replan_render(ws: Workspace, config: RunConfig, estimates: list) -> list:
    """The render estimate again, from the trained field (see :mod:`mvgnerf.plan`)."""
    from mvgnerf.data.device import resolve_device
    from mvgnerf.nerf import load_model
    from mvgnerf.plan import estimate_render

    device = resolve_device(config.device)
    model, _ = load_model(ws.root, device, config.method)
    views = _run_render_views(ws, config.render_downscale, config.mesh_from)
    new = estimate_render(ws, model.eval(), views, device, "trained field")
    if new is None:
        return estimates
    print(f"render: about {new.seconds:.0f} s ({new.basis})", flush=True)
    return [new if e.stage == "render" else e for e in estimates] + ([] if any(e.stage == "render" for e in estimates)
                                                                      else [new])


def _held_out_scores(ws: Workspace, config: RunConfig) -> tuple[dict[str, str], list[tuple[Path, Path]], dict | None]:
    """The held-out views with renders (stem -> name), their (render, photo) pairs and
    PSNR / SSIM against the photo averaged down to the render's size (--render-downscale)."""
    from mvgnerf.data.images import read_image, resize_image
    from mvgnerf.eval.images import psnr, ssim

    test = ws.split().test
    stems = {Path(n).stem: n for n in test if ws.render_path(config.method, "test", Path(n).stem, "rgb.png").is_file()}
    pairs = [(ws.render_path(config.method, "test", s, "rgb.png"), ws.images_dir / n) for s, n in stems.items()]
    per_view = []
    for render, photo in pairs:
        pred = read_image(render)
        h, w = pred.shape[:2]
        f = read_image(photo)
        gt = resize_image(f[: h * (f.shape[0] // h), : w * (f.shape[1] // w)], w, h)
        per_view.append({"psnr": psnr(pred, gt), "ssim": ssim(pred, gt), "photo": gt})
    scores = ({"psnr": float(np.mean([m["psnr"] for m in per_view])), "ssim": float(np.mean([m["ssim"] for m in per_view])),
               "per_image": per_view} if per_view else None)
    return stems, pairs, scores


def _report_figures(ws: Workspace, config: RunConfig, stems: dict, pairs: list, scores: dict | None) -> list:
    """Cameras and points, priors, held-out views against their photos, an orbit."""
    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.images import read_image, write_png
    from mvgnerf.data.preview import depth_panel, normal_panel
    from mvgnerf.report.figures import cameras_figure, grid

    out = ws.root / "report"
    views, points = ws.model()
    write_png(out / "cameras.png", cameras_figure(np.array([v.center for v in views]), np.array([v.R[2] for v in views]),
                                                  points.xyz, points.rgb))
    figs = [("Cameras and sparse points", out / "cameras.png",
             f"{len(views)} cameras (red, with their optical axes) and {len(points.xyz):,} sparse points, seen from "
             "above the plane of the cameras (left) and from its side (right).")]
    prior = priors_figure(ws, list(ws.split().train)[:2], out / "priors.png")
    if prior is not None:
        figs.append(prior)
    rows, labels = [], []
    for stem, (render, _), m in zip(stems, pairs[:3], (scores or {}).get("per_image", [])):
        rows.append([m["photo"], read_image(render),
                     depth_panel(read_array(ws.render_path(config.method, "test", stem, "depth.bin"))),
                     normal_panel(read_array(ws.render_path(config.method, "test", stem, "normal.bin")))])
        labels.append(f"{m['psnr']:.1f} dB")
    if rows:
        write_png(out / "test_views.png", grid(rows, labels, ["photo", "render", "depth", "normal"]))
        figs.append(("Held-out views", out / "test_views.png", f"Photos the NeRF never saw ({', '.join(list(stems)[:3])}), "
                     "beside its renders from their cameras (PSNR on the left)."))
    orbit = sorted(render_path(ws.run_dir(config.method), "path", "frame_*", "rgb.png").parent.glob("frame_*_rgb.png"))
    if orbit:
        half = (len(orbit) + 1) // 2
        write_png(out / "orbit.png", grid([[read_image(p) for p in orbit[:half]], [read_image(p) for p in orbit[half:]]]))
        figs.append(("An orbit", out / "orbit.png", f"{len(orbit)} renders on a circle at the cameras' mean distance."))
    return figs


def _run_report(ws: Workspace, config: RunConfig, estimates: list, actual: dict[str, float]) -> Path:
    """``WS/report.html``: cameras and points, priors, test renders against the photos with
    PSNR / SSIM, an orbit, the mesh and the time of each stage."""
    from mvgnerf.report.figures import load_mesh_for_figure
    from mvgnerf.report.html import write_run_report

    views, points = ws.model()
    split = ws.split()
    stems, pairs, scores = _held_out_scores(ws, config)
    figs = _report_figures(ws, config, stems, pairs, scores)
    mesh_rel = (ws.stage("mesh") or {}).get("outputs", {}).get("mesh")
    mesh = load_mesh_for_figure(ws.root / mesh_rel) if mesh_rel else None
    by = {e.stage: e.seconds for e in estimates}
    fmt = (lambda x: "-" if x is None else f"{x:.0f} s")
    train = ((ws.stage("train") or {}).get("runs") or {}).get(config.method, {})
    mvs = ws.stage("mvs") or {}
    facts = [("photos registered", len(views)), ("sparse points", f"{len(points.xyz):,}"),
             ("train / test views", f"{len(split.train)} / {len(split.test)}")]
    if mvs.get("image_size"):
        facts.append(("MVS maps", ", ".join("x".join(map(str, s)) for s in mvs["image_size"]["map_sizes"])))
    facts += [("NeRF", f"{config.method}, {config.field} field, {train.get('steps', '?')} steps"),
              ("test PSNR / SSIM", f"{scores['psnr']:.2f} dB / {scores['ssim']:.3f}" if scores else "-"),
              ("held-out renders", "full size" if config.render_downscale <= 1 else f"1/{config.render_downscale} size"),
              ("mesh", f"{len(mesh.faces):,} faces ({mesh_rel})" if mesh is not None else "none")]
    summary = {
        "title": ws.root.name, "subtitle": f"from {config.images}; {time.strftime('%Y-%m-%d %H:%M')}",
        "facts": facts,
        "views": [(stem, f"{m['psnr']:.2f}", f"{m['ssim']:.3f}")
                  for stem, m in zip(stems, (scores or {}).get("per_image", []))],
        "timings": [(s, fmt(by.get(s)), fmt(actual.get(s)) if s in actual else "done before")
                    for s in dict.fromkeys([*actual, *by])],
        "notes": [] if actual.keys() >= by.keys() else ["Stages done before this run kept their results."],
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
    }
    view = None
    if split.test:
        cam = {v.name: v for v in views}.get(split.test[0])
        norm = ws.normalization()
        view = (cam.cam_from_world, (norm.box_min + norm.box_max) / 2) if cam is not None else None
    path = ws.root / "report.html"
    write_run_report(path, summary, figs, [(config.method, mesh)] if mesh is not None else [], view=view)
    return path

