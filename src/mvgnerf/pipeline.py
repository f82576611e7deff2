"""Orchestration: ``compare`` and ``demo`` chain the stages.

This is the only module that calls more than one stage; stages never import each
other, they talk through the workspace.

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

The demo renders the built-in scene and runs ``compare`` on it. Its scene workspace has
exact cameras, so depth, normals and meshes compare with the ground truth in one frame
without an alignment step; ``--sfm`` also runs SfM on the photos alone and measures the
poses against the exact cameras.
"""

from __future__ import annotations

import json
import platform
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import numpy as np
import tyro

from mvgnerf.data.atomic import atomic_write_text
from mvgnerf.data.workspace import Workspace, render_path
from mvgnerf.errors import MvgnerfError
from mvgnerf.mvs.config import MAX_IMAGE_SIZE
from mvgnerf.nerf.losses import METHODS, MethodName
from mvgnerf.nerf.train import PAPER_TRAIN, TrainOptions
from mvgnerf.presets import from_preset
from mvgnerf.scenes.synthetic import SceneConfig, generate_scene
from mvgnerf.scenes.objects import PresetName

LABELS = {
    "nerf": "NeRF (rgb only)",
    "nerf-depth": "NeRF + depth",
    "mvg-nerf": "MVG-NeRF",
    "mvg-nerf-noconf": "MVG-NeRF, c = 1",
    "mvg-nerf-binary": "MVG-NeRF, binary c",
    "mvg-sdf": "MVG-NeRF as an SDF (beyond the paper)",
    "colmap-poisson": "COLMAP fusion + Poisson",
}


# The comparison's training where it differs from `mvgnerf train`'s defaults: a budget in
# minutes that ends every variant's training (the steps only bound it), so that the
# variants get the same time
# eval_views 0: the comparison renders the test views itself, at full resolution; the
# trainer's own half-resolution evaluations ran outside the time budget (3-4 s per method)
COMPARE_TRAIN = {"max_minutes": 2.5, "steps": 1_000_000, "eval_views": 0}

# `--preset paper`: the paper's protocol (each NeRF at `mvgnerf train --preset paper`, on
# top of the comparison's training defaults)
PAPER_COMPARE = {"train": PAPER_TRAIN, "threshold": 50.0, "mesh_resolution": 256}


# the variants meshed from their renders too, by default (compare's rows beyond the paper)
DEFAULT_FROM_RENDERS = ("mvg-nerf",)


@dataclass
class CompareConfig:
    """Table 1 of the paper on one workspace: nerf, nerf-depth, mvg-nerf and COLMAP fusion + Poisson, with figures and an HTML report."""

    workspace: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="WORKSPACE")]]
    """Workspace with images, poses and a split (from `mvgnerf scene` or `mvgnerf sfm`); MVS priors are made if missing."""
    preset: Literal["default", "paper"] = "default"
    """default: the settings below (a fast field and a budget in minutes, beyond the paper); paper: the paper's protocol as the defaults (options given explicitly win): each NeRF at `mvgnerf train --preset paper` (vanilla 8x256 field, 1,024 rays, 64 + 128 samples, 250k steps, lr 5e-4 to 5e-5, no background model), meshes at tau = 50 on 256^3, MVS priors from COLMAP's PatchMatch at its defaults where pycolmap has CUDA, else from the builtin PatchMatch (the table's caption says which, and lists every setting that differs from COLMAP's)."""
    methods: tuple[MethodName, ...] = ("nerf", "nerf-depth", "mvg-nerf")
    """NeRF variants to train, in table order (ablations: mvg-nerf-noconf, mvg-nerf-binary)."""
    baseline: bool = True
    """Also run COLMAP stereo fusion + Poisson meshing on the same MVS maps (the paper's COLMAP row)."""
    from_renders: tuple[MethodName, ...] = DEFAULT_FROM_RENDERS
    """Variants of --methods also meshed by `mvgnerf mesh --from renders` (TSDF fusion of their depth renders of every training view), each as its own row after the paper's, METHOD+renders, beyond the paper (the default's variants are left out when --methods has none of them); --from-renders with no value: none."""
    train: TrainOptions = field(default_factory=lambda: TrainOptions(**COMPARE_TRAIN))
    """Training of every NeRF variant alike, with `mvgnerf train`'s options (see its --help) but for the budget: by default --train.max-minutes of --train.clock time ends each variant's training (the lr schedule follows it) and --train.steps only bounds it; --preset paper: `mvgnerf train --preset paper`'s."""
    mesh_resolution: int = 256
    """Marching-cubes grid along the longest side of the scene box (paper: 256)."""
    threshold: float | Literal["auto"] = 50.0
    """Density level of every NeRF mesh (the paper's protocol: one level, 50, for all methods; NeRF units), or auto: each method's own level."""
    gt: Path | None = None
    """Ground-truth points or mesh in world units (default: WORKSPACE/gt/points.ply if present)."""
    fscore_tau: float | None = None
    """Distance of precision / recall / F-score in world units (default: 1% of the scene box's largest side)."""
    figure_views: int = 2
    """Test views shown in the render figure (and training views in the priors figure)."""
    lpips: bool = True
    """Compute LPIPS (AlexNet) when its weights load; otherwise it is reported as unavailable."""
    output: Path | None = None
    """Folder of the results (default: WORKSPACE/compare)."""
    overwrite: bool = False
    """Redo methods whose results exist in the output folder (by default a rerun reuses them)."""
    device: str = "auto"
    """torch device of MVS, training, rendering and meshing: auto, cpu, cuda, cuda:1, ..."""

    def output_dir(self) -> Path:
        return self.output if self.output is not None else self.workspace / "compare"

    def renders_rows(self) -> list[str]:
        """The variants meshed from their renders: --from-renders, less the default's that --methods lacks."""
        if self.from_renders == DEFAULT_FROM_RENDERS:
            return [m for m in self.from_renders if m in self.methods]
        return list(self.from_renders)

    def with_train(self, **options) -> "CompareConfig":
        """This comparison with the training options ``options`` changed."""
        return replace(self, train=replace(self.train, **options))

    PRESETS: ClassVar[dict[str, dict]] = {"paper": PAPER_COMPARE}

    @classmethod
    def from_preset(cls, name: str, **fields) -> "CompareConfig":
        """Built from preset ``name`` (``default``, ``paper``); ``fields`` win over it."""
        return from_preset(cls, name, **fields)


def mvs_backend_for(config: CompareConfig) -> str:
    """The MVS backend that makes missing priors: COLMAP's PatchMatch (at its defaults) for
    the paper's protocol where pycolmap has CUDA, else the builtin one."""
    if config.preset == "paper":
        import pycolmap

        if getattr(pycolmap, "has_cuda", False):
            return "colmap"
    return "builtin"


def train_config(ws_root: Path, method: str, config: CompareConfig):
    """The `mvgnerf train` config of one NeRF variant of the comparison: its training
    options, the variant's method and run name, and the comparison's preset and device."""
    from mvgnerf.nerf import TrainConfig

    return TrainConfig.from_options(config.train, workspace=ws_root, preset=config.preset, method=method,
                                    run_name=method, overwrite=True, device=config.device)


def protocol_caption(config: CompareConfig, mvs: dict | None) -> str:
    """Table 1's caption: which protocol produced its numbers, and where it is not the paper's."""
    if mvs is None:
        priors = "no MVS priors"
    else:
        from mvgnerf.mvs import colmap_differences

        recorded = {**(mvs.get("config") or {}), "backend": mvs.get("backend")}
        differs = colmap_differences(recorded)
        if mvs.get("backend") == "colmap":
            priors = ("MVS priors from COLMAP's PatchMatch at its defaults (as in the paper)" if not differs else
                      "MVS priors from COLMAP's PatchMatch, not at its defaults: " + ", ".join(differs))
        else:
            priors = ("MVS priors from mvgnerf's builtin PatchMatch, not COLMAP's"
                      + (" (pycolmap has no CUDA here)" if config.preset == "paper" else "")
                      + "; where it differs from COLMAP's defaults: " + ", ".join(differs))
    mesh = f"meshes by marching cubes at tau = {config.threshold} on {config.mesh_resolution}^3"
    if config.renders_rows():
        mesh += (f" (+renders rows: TSDF fusion of the field's median-depth renders of the training views on "
                 f"{config.mesh_resolution}^3, beyond the paper)")
    train = train_config(Path(config.workspace), "mvg-nerf", config)
    normals = ("normals over every sample" if train.normal_points == "all"
               else "normals at each ray's 8 heaviest samples (beyond the paper)")
    weight = "as in the paper" if train.lambda_geom == 0.1 else "the paper: 0.1"
    loss = f"the paper's loss terms (L_rgb summed over channels; lambda_geom {train.lambda_geom:g}, {weight}; {normals})"
    nerf = ("fast field (hash grid, occupancy grid; the paper's is the vanilla 8x256 MLP), an adaptive batch of "
            f"{train.target_samples:,} samples per step (the paper: 1,024 rays)" if train.field == "fast"
            else f"vanilla NeRF (8x256 MLP, 64 + 128 samples), {train.batch_rays:,} rays per step")
    backgrounds = {m: train_config(Path(config.workspace), m, config).model_config((1.0, 1.0, 1.0)).background
                   for m in config.methods}
    names = {"learned": "an MLP of the direction", "envmap": "learned equirectangular textures",
             "black": "none (black, NeRF's composite)", "white": "none (white, the photos' composite colour)"}
    if len(set(backgrounds.values())) == 1:
        b = next(iter(backgrounds.values()), "learned")
        nerf += f"; background: {names.get(b, b)}"
    else:
        nerf += "; background by method: " + ", ".join(f"{m} {names.get(b, b)}" for m, b in backgrounds.items())
    if config.preset == "paper":
        budget = f"{train.resolved_steps():,} steps" + (f" or {train.max_minutes:g} min" if train.max_minutes > 0 else "")
        return f"Protocol: the paper's (--preset paper): {nerf}, lr 5e-4 to 5e-5, {budget}; {loss}; {mesh}; {priors}."
    budget = (f"{train.max_minutes:g} min ({train.clock} clock) per NeRF" if train.max_minutes > 0
              else f"{train.resolved_steps():,} steps per NeRF") + " instead of the paper's 250k steps"
    return f"Protocol: mvgnerf's defaults, beyond the paper: {nerf}; {budget}; {loss}; {mesh}; {priors}."


def _rel(path: Path, root: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(Path(root).resolve()))
    except ValueError:
        return str(path)


def _ensure_priors(ws: Workspace, config: CompareConfig, timings: dict) -> None:
    """MVS maps and confidence of the training views, made with the stages' defaults when missing."""
    from mvgnerf.confidence import STAGE
    from mvgnerf.mvs import MvsConfig, run_mvs

    need = any(m != "nerf" for m in config.methods) or config.baseline
    if not need:
        return
    if ws.stage("mvs") is None:
        print("\n[compare] mvs: PatchMatch depth and normal maps of the training views", flush=True)
        t = time.perf_counter()
        backend = mvs_backend_for(config)
        run_mvs(MvsConfig(workspace=ws.root, backend=backend, colmap_defaults=backend == "colmap",
                          device=config.device))
        timings["mvs"] = time.perf_counter() - t
    for mode in _missing_confidence(ws, config.methods):
        print(f"\n[compare] confidence: {'forward-backward reprojection' if mode == 'reprojection' else mode} "
              "confidence", flush=True)
        t = time.perf_counter()
        _make_confidence(ws, mode, config.device)
        timings[STAGE[mode]] = time.perf_counter() - t


def _missing_confidence(ws: Workspace, methods) -> list[str]:
    """The confidence modes ``methods`` read whose maps ``ws`` lacks (reprojection first)."""
    from mvgnerf.confidence import STAGE

    modes = {METHODS[m].confidence_mode for m in methods} - {None}
    return [m for m in sorted(modes, key=list(STAGE).index) if ws.stage(STAGE[m]) is None]


def _make_confidence(ws: Workspace, mode: str, device: str, previews: bool = False, overwrite: bool = False) -> int:
    """``mvgnerf confidence`` in ``mode``; the binary ablation marks the pixels that agree
    with the fused cloud, so it fuses the maps first when ``stereo/fused.ply`` is missing."""
    from mvgnerf.confidence import ConfidenceConfig, run_confidence
    from mvgnerf.mvs import fuse

    if mode == "binary" and not (ws.stereo_dir / "fused.ply").is_file():
        fuse(ws)
    return run_confidence(ConfidenceConfig(workspace=ws.root, mode=mode, previews=previews, device=device,
                                           overwrite=overwrite))


def _image_and_map_metrics(ws: Workspace, run_dir: Path, config: CompareConfig) -> dict:
    from mvgnerf.data.arrays import read_array
    from mvgnerf.eval.images import evaluate_images
    from mvgnerf.eval.maps import map_errors, pool_map_errors

    test = list(ws.split().test)
    def render(stem: str, what: str) -> Path:
        return render_path(run_dir, "test", stem, what)

    pairs = [(render(Path(n).stem, "rgb.png"), ws.images_dir / n) for n in test]
    images = evaluate_images(pairs, device="cpu", use_lpips=config.lpips)
    out = {"psnr": images["psnr"], "ssim": images["ssim"],
           "lpips": images["lpips"]["mean"] if images["lpips"]["available"] else None,
           "lpips_status": images["lpips"], "per_view": images["per_image"]}
    per_view = []
    for n in test:
        gt_depth = ws.gt_depth_map_path(n)
        if not gt_depth.is_file():
            return out
        gt_normal = ws.gt_normal_map_path(n)
        stem = Path(n).stem
        per_view.append(map_errors(
            read_array(render(stem, "depth.bin")), read_array(gt_depth),
            read_array(render(stem, "normal.bin")), read_array(gt_normal) if gt_normal.is_file() else None,
        ))
    out.update(pool_map_errors(per_view))
    return out


def _geometry(mesh_path: Path, gt, region, tau: float | None, classes: dict[int, str] | None = None) -> dict:
    from mvgnerf.eval.geometry import evaluate_geometry, load_mesh

    r = evaluate_geometry(load_mesh(mesh_path), gt, region, tau=tau, classes=classes)
    keys = ("chamfer", "chamfer_mean", "chamfer_gt_to_mesh", "chamfer_mesh_to_gt", "accuracy", "completeness", "precision", "recall",
            "fscore", "tau", "normal_consistency", "num_mesh_faces", "per_class")
    return {k: r[k] for k in keys if k in r}


def _run_nerf(ws: Workspace, method: str, config: CompareConfig, out: Path, gt, region, classes,
              trained=None) -> dict:
    """``trained(method)`` is called between the training and the renders (the plan's)."""
    from mvgnerf.mesh import MeshConfig, run_mesh
    from mvgnerf.nerf import RenderConfig, run_render, run_train

    seconds: dict[str, float] = {}
    t = time.perf_counter()
    run_train(train_config(ws.root, method, config))
    seconds["train"] = time.perf_counter() - t
    if trained is not None:
        trained(method)
    run_dir = ws.run_dir(method)
    t = time.perf_counter()
    run_render(RenderConfig(workspace=ws.root, run=method, views="test", device=config.device))
    seconds["render"] = time.perf_counter() - t
    t = time.perf_counter()
    result = _image_and_map_metrics(ws, run_dir, config)
    seconds["eval_images"] = time.perf_counter() - t
    mesh_path = out / "meshes" / f"{method}.ply"
    t = time.perf_counter()
    try:
        run_mesh(MeshConfig(workspace=ws.root, run=method, resolution=config.mesh_resolution, threshold=config.threshold,
                            output=mesh_path, device=config.device))
        result["threshold"] = (ws.stage("mesh") or {}).get("threshold")
    except MvgnerfError as exc:  # e.g. a density that never reaches tau: an empty mesh is this method's result
        result["error"] = f"no mesh: {exc}"
        result["threshold"] = config.threshold if config.threshold != "auto" else None
    seconds["mesh"] = time.perf_counter() - t
    if gt is not None and "error" not in result:
        t = time.perf_counter()
        result.update(_geometry(mesh_path, gt, region, config.fscore_tau, classes))
        seconds["eval_mesh"] = time.perf_counter() - t
    train_stage = (ws.stage("train") or {}).get("runs", {}).get(method, {})
    result.update({
        "name": method, "label": LABELS.get(method, method), "kind": "nerf", "field": config.train.field,
        "steps": train_stage.get("steps"), "train_seconds": train_stage.get("train_seconds", seconds["train"]),
        "mesh": _rel(mesh_path, out), "run": _rel(run_dir, ws.root), "seconds": seconds,
        "total_seconds": sum(seconds.values()),
    })
    return result


# Depth of the training-view renders a TSDF fuses: median, not the expected D̂. On the same fields it gave the
# higher F and lower CD on both presets at 2 and 10 minutes (object 2 min: F 0.876 -> 0.883; truck: 0.897 -> 0.909,
# thin recall 0.39 -> 0.71): a half-transparent pole's expected depth lies behind it.
TSDF_DEPTH = "median"


def _run_from_renders(ws: Workspace, parent: dict, config: CompareConfig, out: Path, gt, region, classes) -> dict:
    """A trained variant's row beyond the paper: its mesh by TSDF fusion of its renders of
    the training views (``mvgnerf mesh --from renders``); image metrics are its parent's."""
    from mvgnerf.mesh import MeshConfig, run_mesh
    from mvgnerf.nerf import RenderConfig, run_render

    method = parent["name"]
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    run_render(RenderConfig(workspace=ws.root, run=method, views="train", normals=False, depth=TSDF_DEPTH,
                            device=config.device))
    seconds["render_train"] = time.perf_counter() - t
    mesh_path = out / "meshes" / f"{method}-renders.ply"
    result: dict = {}
    t = time.perf_counter()
    try:
        run_mesh(MeshConfig(workspace=ws.root, run=method, source="renders", resolution=config.mesh_resolution,
                            output=mesh_path, device=config.device))
    except MvgnerfError as exc:
        result["error"] = f"no mesh: {exc}"
    seconds["fusion"] = time.perf_counter() - t
    if gt is not None and "error" not in result:
        t = time.perf_counter()
        result.update(_geometry(mesh_path, gt, region, config.fscore_tau, classes))
        seconds["eval_mesh"] = time.perf_counter() - t
    result.update({
        "name": f"{method}+renders", "label": f"{parent['label']}, TSDF of renders (beyond the paper)",
        "kind": "from-renders", "parent": method, "field": parent.get("field"), "steps": parent.get("steps"),
        "train_seconds": parent.get("train_seconds"), "mesh": _rel(mesh_path, out), "run": parent.get("run"),
        "seconds": seconds, "total_seconds": (parent.get("train_seconds") or 0.0) + sum(seconds.values()),
    })
    return result


def _run_baseline(ws: Workspace, config: CompareConfig, out: Path, gt, region, classes) -> dict:
    from mvgnerf.mesh import BaselineConfig, run_baseline

    mesh_path = out / "baseline" / "mesh.ply"
    result = {"name": "colmap-poisson", "label": LABELS["colmap-poisson"], "kind": "baseline", "mesh": _rel(mesh_path, out),
              "fused": _rel(out / "baseline" / "fused.ply", out)}
    t = time.perf_counter()
    try:
        run_baseline(BaselineConfig(workspace=ws.root, output=out / "baseline"))
    except MvgnerfError as exc:  # an empty Poisson mesh is a result of the baseline, not a failure of compare
        result["error"] = str(exc)
    seconds = {"fusion_poisson": time.perf_counter() - t}
    if gt is not None and "error" not in result:
        t = time.perf_counter()
        result.update(_geometry(mesh_path, gt, region, config.fscore_tau, classes))
        seconds["eval_mesh"] = time.perf_counter() - t
    result.update({"seconds": seconds, "total_seconds": sum(seconds.values())})
    return result


def _claim(methods: list[dict]) -> dict | None:
    """The paper's claim on this run, each part checked on the numbers."""
    by = {m["name"]: m for m in methods}
    nerfs = [m for m in methods if m["kind"] == "nerf" and m.get("chamfer") is not None]
    if "mvg-nerf" not in by or "nerf" not in by or by["mvg-nerf"].get("chamfer") is None or by["nerf"].get("chamfer") is None:
        return None
    mvg, nerf = by["mvg-nerf"], by["nerf"]
    checks = [
        {"id": "lowest_chamfer", "holds": mvg["chamfer"] <= min(m["chamfer"] for m in nerfs),
         "text": f"MVG-NeRF has the lowest Chamfer distance of the NeRF variants ({mvg['chamfer']:.3e})"},
        {"id": "highest_fscore", "holds": mvg["fscore"] >= max(m["fscore"] for m in nerfs),
         "text": f"MVG-NeRF has the highest F-score of the NeRF variants ({mvg['fscore']:.3f})"},
        {"id": "chamfer_20pct_below_nerf", "holds": mvg["chamfer"] <= 0.8 * nerf["chamfer"],
         "text": f"its Chamfer distance is at least 20% below NeRF's ({100 * (1 - mvg['chamfer'] / nerf['chamfer']):.0f}% below)"},
        {"id": "psnr_within_half_db", "holds": mvg["psnr"] >= nerf["psnr"] - 0.5,
         "text": f"its PSNR is within 0.5 dB of NeRF's ({mvg['psnr'] - nerf['psnr']:+.2f} dB)"},
    ]
    if mvg.get("depth_mae") is not None and nerf.get("depth_mae") is not None:
        checks.append({"id": "lower_depth_error", "holds": mvg["depth_mae"] < nerf["depth_mae"],
                       "text": f"its test-view depth error is below NeRF's ({mvg['depth_mae']:.4f} vs {nerf['depth_mae']:.4f})"})
    if mvg.get("normal_deg") is not None and nerf.get("normal_deg") is not None:
        checks.append({"id": "lower_normal_error", "holds": mvg["normal_deg"] < nerf["normal_deg"],
                       "text": f"its test-view normal error is below NeRF's ({mvg['normal_deg']:.1f} vs {nerf['normal_deg']:.1f} deg)"})
    return {"holds": all(c["holds"] for c in checks), "checks": checks}


def _figures(ws: Workspace, config: CompareConfig, out: Path, methods: list[dict], gt_mesh: Path | None) -> list[tuple[str, Path, str]]:
    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.images import read_image, write_png
    from mvgnerf.data.preview import depth_panel, normal_panel
    from mvgnerf.report.figures import grid, load_mesh_for_figure, render_mesh

    figs: list[tuple[str, Path, str]] = []
    fig_dir = out / "figures"
    split = ws.split()
    nerfs = [m for m in methods if m["kind"] == "nerf"]
    views = {v.name: v for v in ws.views()}

    def depth_range(d: np.ndarray) -> tuple[float, float] | tuple[None, None]:
        v = d[d > 0]
        return tuple(np.percentile(v, [2, 98])) if len(v) else (None, None)

    for name in list(split.test)[: config.figure_views]:
        stem = Path(name).stem
        gt_d, gt_n = ws.gt_depth_map_path(name), ws.gt_normal_map_path(name)
        ref_depth = read_array(gt_d) if gt_d.is_file() else None
        lo, hi = depth_range(ref_depth) if ref_depth is not None else (None, None)
        cells, labels = [], []
        cells.append([read_image(ws.images_dir / name),
                      depth_panel(ref_depth, lo, hi) if ref_depth is not None else None,
                      normal_panel(read_array(gt_n)) if gt_n.is_file() else None])
        labels.append("ground truth")
        for m in nerfs:
            run_dir = ws.root / m["run"]
            d = read_array(render_path(run_dir, "test", stem, "depth.bin"))
            if lo is None:
                lo, hi = depth_range(d)
            cells.append([read_image(render_path(run_dir, "test", stem, "rgb.png")), depth_panel(d, lo, hi),
                          normal_panel(read_array(render_path(run_dir, "test", stem, "normal.bin")))])
            labels.append(m["name"])
        path = fig_dir / f"renders_{stem}.png"
        write_png(path, grid(cells, labels, ["rgb", "depth", "normal"]))
        figs.append((f"Test view {name}", path, "Rows: the photo with the exact depth and normals, then each method's "
                     "render. Depth: inverse depth, near = red, one colour scale per view; normals in the camera frame."))

    prior = _priors_figure(ws, list(split.train)[: config.figure_views], fig_dir / "priors.png")
    if prior is not None:
        figs.append(prior)

    cam_name = next(iter(split.test), None) or next(iter(views), None)
    if cam_name in views:
        view = views[cam_name]
        items = ([("ground truth", gt_mesh)] if gt_mesh is not None else []) + [(m["name"], out / m["mesh"]) for m in methods]
        renders = [render_mesh(mesh, view) if (mesh := load_mesh_for_figure(p)) is not None else None for _, p in items]
        if any(r is not None for r in renders):
            path = fig_dir / "meshes.png"
            write_png(path, grid([renders], None, [n for n, _ in items]))
            figs.append(("Meshes from one camera", path, f"Every mesh ray-cast from test camera {cam_name}; grey = missing mesh."))
    return figs


def _compare_plan(ws: Workspace, config: CompareConfig) -> list:
    """The comparison's stages with estimates (:mod:`mvgnerf.plan`), printed; those whose results exist are left out."""
    from mvgnerf.mvs import MvsConfig
    from mvgnerf.plan import (Estimate, estimate_mvs, estimate_nerf, estimate_tsdf, format_plan, format_seconds,
                              warm_kernels)

    geometric = any(m != "nerf" for m in config.methods) or config.baseline
    compile_s = warm_kernels(mvs=geometric and ws.stage("mvs") is None)
    t = time.perf_counter()
    estimates = []
    if geometric and ws.stage("mvs") is None:
        conf = bool(_missing_confidence(ws, config.methods))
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


def _refine_compare_plan(ws: Workspace, config: CompareConfig, estimates: list, method: str) -> list:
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


def _priors_figure(ws: Workspace, names: list[str], path: Path) -> tuple[str, Path, str] | None:
    """image | MVS depth | normal | confidence of ``names`` (those with maps), or None."""
    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.images import read_image, resize_image, write_png
    from mvgnerf.data.preview import confidence_panel, depth_panel, normal_panel
    from mvgnerf.report.figures import grid

    rows, labels = [], []
    for name in names:
        kind = next((k for k in ("geometric", "photometric") if ws.depth_map_path(name, k).is_file()), None)
        if kind is None:
            continue
        d_path, n_path = ws.depth_map_path(name, kind), ws.normal_map_path(name, kind)
        c_path = ws.confidence_map_path(name)
        depth = read_array(d_path)
        rows.append([resize_image(read_image(ws.images_dir / name), depth.shape[1], depth.shape[0]), depth_panel(depth),
                     normal_panel(read_array(n_path)) if n_path.is_file() else None,
                     confidence_panel(read_array(c_path)) if c_path.is_file() else None])
        labels.append(Path(name).stem)
    if not rows:
        return None
    write_png(path, grid(rows, labels, ["image", "MVS depth", "MVS normal", "confidence"]))
    return ("MVS priors of training views", path, "PatchMatch depth and normals with the reprojection "
            "confidence c = exp(-(e/e_bar)^2) (white = 1); black = no estimate. The paper's Fig. 5.")


def _check_training_budget(minutes: float, steps: int, flags: str) -> None:
    """``flags``: the command's names of the two options, for the message (steps 0 is
    auto: 5000 without a time budget, none with one)."""
    if minutes < 0 or steps < 0:
        raise MvgnerfError(f"{flags} must not be negative (got {minutes:g} and {steps})",
                           hint="0 minutes: no time budget; 0 steps: auto (5000 without a time budget, no limit with one)")


def run_compare(config: CompareConfig) -> int:
    from mvgnerf.eval.geometry import load_ground_truth, workspace_classes
    from mvgnerf.eval.region import BoxRegion
    from mvgnerf.report import tables
    from mvgnerf.report.figures import load_mesh_for_figure
    from mvgnerf.report.html import write_report

    start = time.perf_counter()
    ws = Workspace(config.workspace)
    ws.read_manifest()
    if not config.methods and not config.baseline:
        raise MvgnerfError("nothing to compare: no --methods and --no-baseline")
    if len(set(config.methods)) != len(config.methods):
        raise MvgnerfError(f"--methods lists a method twice: {' '.join(config.methods)}")
    if extra := [m for m in config.renders_rows() if m not in config.methods]:
        raise MvgnerfError(f"--from-renders names {' '.join(extra)}, which --methods does not train",
                           hint="add it to --methods, or leave it out of --from-renders")
    _check_training_budget(config.train.max_minutes, config.train.steps, "--train.max-minutes and --train.steps")
    split = ws.split()
    if not split.test:
        raise MvgnerfError(f"the split of {ws.root} has no test views", hint="the comparison scores held-out views")
    out = config.output_dir()
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    estimates = _compare_plan(ws, config)
    upfront = [e.to_dict() for e in estimates]  # the plan as printed before the stages (estimates may be refined)
    _ensure_priors(ws, config, timings)

    gt_path = config.gt if config.gt is not None else (ws.gt_dir / "points.ply" if (ws.gt_dir / "points.ply").is_file() else None)
    gt = region = classes = None
    norm = ws.normalization()
    if gt_path is not None:
        gt, _ = load_ground_truth(gt_path)
        region = BoxRegion(norm.box_min, norm.box_max)
        classes = workspace_classes(ws)
    method_dir = out / "methods"
    methods: list[dict] = []
    names = (list(config.methods) + (["colmap-poisson"] if config.baseline else [])
             + [f"{m}+renders" for m in config.renders_rows()])
    for k, name in enumerate(names, 1):
        cached = method_dir / f"{name}.json"
        if cached.is_file() and not config.overwrite:
            print(f"\n[compare {k}/{len(names)}] {name}: reusing {cached} (--overwrite redoes it)", flush=True)
            methods.append(json.loads(cached.read_text()))
            continue
        print(f"\n[compare {k}/{len(names)}] {name}", flush=True)
        if name == "colmap-poisson":
            result = _run_baseline(ws, config, out, gt, region, classes)
        elif name.endswith("+renders"):
            parent = next(m for m in methods if m["name"] == name.removesuffix("+renders"))
            result = _run_from_renders(ws, parent, config, out, gt, region, classes)
        else:
            def trained(method: str) -> None:
                nonlocal estimates
                estimates = _refine_compare_plan(ws, config, estimates, method)

            result = _run_nerf(ws, name, config, out, gt, region, classes, trained)
        atomic_write_text(cached, json.dumps(result, indent=2) + "\n")
        methods.append(result)

    lp = next((m["lpips_status"] for m in methods if "lpips_status" in m), None)
    notes = []
    if lp is not None and not lp["available"]:
        notes.append(f"LPIPS unavailable: {lp['reason']}")
    for m in methods:
        if m.get("error"):
            notes.append(f"{m['name']}: {m['error']}")
    if gt is None:
        notes.append("No ground-truth geometry (--gt): CD, F-score, depth and normal errors are not computed.")
    results = {
        "title": ws.root.name,
        "subtitle": (f"{len(split.train)} training / {len(split.test)} test views; {config.train.field} field, "
                     f"{config.train.max_minutes:g} min ({config.train.clock} clock) per NeRF; meshes at {config.mesh_resolution}^3, "
                     f"threshold {config.threshold}; {platform.machine()}, {time.strftime('%Y-%m-%d %H:%M')}"),
        "protocol": protocol_caption(config, ws.stage("mvs")),
        "workspace": str(ws.root.resolve()),
        "gt": str(gt_path) if gt_path else None,
        "fscore_tau": next((m["tau"] for m in methods if m.get("tau") is not None), None),
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
        "prior_seconds": {k: round(v, 1) for k, v in timings.items()},
        "methods": methods,
        "claim": _claim(methods),
        "notes": notes,
    }
    t = time.perf_counter()
    gt_mesh = ws.gt_dir / "mesh.ply" if (ws.gt_dir / "mesh.ply").is_file() else None
    figures = _figures(ws, config, out, methods, gt_mesh)
    results["figures"] = [{"title": title, "path": _rel(p, out), "caption": c} for title, p, c in figures]
    actual = {**{k: v for k, v in timings.items() if k in ("mvs", "confidence")},
              **{m["name"]: sum(m["seconds"].values()) for m in methods if "seconds" in m}}  # a row's own work
    results["plan"] = {"estimates": [e.to_dict() for e in estimates], "upfront": upfront,
                       "actual_seconds": {k: round(v, 1) for k, v in actual.items()}}
    atomic_write_text(out / "results.json", json.dumps(results, indent=2) + "\n")
    atomic_write_text(out / "table.md", tables.to_markdown(results))
    atomic_write_text(out / "table.csv", tables.to_csv(results))
    meshes = [(n, m) for n, p in ([("ground truth", gt_mesh)] if gt_mesh else []) + [(m["name"], out / m["mesh"]) for m in methods]
              if (m := load_mesh_for_figure(p)) is not None]
    view = None
    views = {v.name: v for v in ws.views()}
    if split.test and split.test[0] in views:
        view = (views[split.test[0]].cam_from_world, (norm.box_min + norm.box_max) / 2)
    write_report(out / "report.html", results, figures, meshes, view=view)
    timings["report"] = time.perf_counter() - t
    total = time.perf_counter() - start
    ws.record_stage("compare", {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
                    outputs={"report": _rel(out / "report.html", ws.root), "results": _rel(out / "results.json", ws.root)},
                    seconds=total, claim=(results["claim"] or {}).get("holds"),
                    stage_seconds=results["plan"]["actual_seconds"], estimates=results["plan"]["estimates"],
                    estimates_upfront=upfront)
    print("\n" + tables.to_markdown(results))
    if results["claim"]:
        for c in results["claim"]["checks"]:
            print(f"  [{'x' if c['holds'] else ' '}] {c['text']}")
    from mvgnerf.plan import format_actuals

    print("\n" + format_actuals(estimates, actual))
    print(f"\ncompare finished in {total:.0f} s; report: {(out / 'report.html').resolve()}")
    return 0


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


def run_all(config: RunConfig) -> int:
    """The stages in order on the user's photos: SfM, then the plan (each later stage with
    an estimate, :mod:`mvgnerf.plan`), the stages, and the report ``WS/report.html``."""
    from mvgnerf.mesh import MeshConfig, run_mesh
    from mvgnerf.mvs import run_mvs
    from mvgnerf.nerf import RenderConfig, run_render, run_train
    from mvgnerf.confidence import STAGE
    from mvgnerf.plan import format_actuals
    from mvgnerf.sfm import run_sfm

    start = time.perf_counter()
    _check_training_budget(config.train_minutes, config.steps, "--train-minutes and --steps")
    if config.render_downscale < 1:
        raise MvgnerfError(f"--render-downscale must be at least 1, got {config.render_downscale}")
    ws = Workspace(config.output)
    geometric = config.method != "nerf"
    mode = METHODS[config.method].confidence_mode  # the confidence maps the method reads (None: none)
    confidence_stage = STAGE[mode or "reprojection"]
    sfm, mvs, train = run_stage_configs(config, ws.root)

    def done(stage: str) -> bool:
        recorded = (not config.overwrite and ws.exists()
                    and ws.stage(confidence_stage if stage == "confidence" else stage) is not None)
        if recorded and stage == "render" and config.mesh_from == "renders":  # a rerun that switched --mesh-from
            return all(ws.render_path(config.method, "train", Path(n).stem, "depth.bin").is_file()
                       for n in ws.split().train)
        if recorded and stage == "mesh":
            return ws.stage("mesh").get("config", {}).get("source", "density") == config.mesh_from
        return recorded

    renders = [  # the held-out views for the report, an orbit, and the training views a --mesh-from renders fuses
        RenderConfig(workspace=ws.root, run=config.method, views="test", downscale=config.render_downscale,
                     device=config.device),
        RenderConfig(workspace=ws.root, run=config.method, views="none", path_frames=ORBIT_FRAMES,
                     downscale=ORBIT_DOWNSCALE, normals=False, device=config.device),
    ] + ([RenderConfig(workspace=ws.root, run=config.method, views="train", normals=False, depth=TSDF_DEPTH,
                       device=config.device)]
         if config.mesh_from == "renders" else [])

    steps = [
        ("sfm", lambda: run_sfm(sfm)),
        ("mvs", lambda: run_mvs(mvs)) if geometric else None,
        ("confidence", lambda: _make_confidence(ws, mode, config.device, previews=True, overwrite=config.overwrite))
        if mode is not None else None,
        ("train", lambda: run_train(train)),
        ("render", lambda: [run_render(r) for r in renders]),
        ("mesh", lambda: run_mesh(MeshConfig(workspace=ws.root, run=config.method, source=config.mesh_from,
                                             resolution=config.mesh_resolution, threshold=config.threshold,
                                             device=config.device))),
    ]
    steps = [s for s in steps if s is not None]
    actual: dict[str, float] = {}
    estimates, upfront = [], []
    for k, (stage, fn) in enumerate(steps, 1):
        if done(stage):
            print(f"\n[{k}/{len(steps)}] {stage}: already done in {ws.root} (--overwrite redoes it)")
        else:
            print(f"\n[{k}/{len(steps)}] {stage}", flush=True)
            t = time.perf_counter()
            fn()
            actual[stage] = time.perf_counter() - t
        if stage == "sfm":
            estimates = _plan(ws, [s for s, _ in steps[k:] if not done(s)], mvs, train, config.mesh_resolution,
                              config.render_downscale, config.mesh_from)
            upfront = [e.to_dict() for e in estimates]  # as printed (the render estimate is refined after training)
        if stage == "train" and not done("render"):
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


def _run_report(ws: Workspace, config: RunConfig, estimates: list, actual: dict[str, float]) -> Path:
    """``WS/report.html``: cameras and points, priors, test renders against the photos with
    PSNR / SSIM, an orbit, the mesh and the time of each stage."""
    from mvgnerf.data.images import read_image, write_png
    from mvgnerf.data.preview import depth_panel, normal_panel
    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.images import resize_image
    from mvgnerf.eval.images import psnr, ssim
    from mvgnerf.report.figures import cameras_figure, grid, load_mesh_for_figure
    from mvgnerf.report.html import write_run_report

    out = ws.root / "report"
    figs: list[tuple[str, Path, str]] = []
    views, points = ws.model()
    split = ws.split()
    centers = np.array([v.center for v in views])
    axes = np.array([v.R[2] for v in views])
    write_png(out / "cameras.png", cameras_figure(centers, axes, points.xyz, points.rgb))
    figs.append(("Cameras and sparse points", out / "cameras.png",
                 f"{len(views)} cameras (red, with their optical axes) and {len(points.xyz):,} sparse points, seen from "
                 "above the plane of the cameras (left) and from its side (right)."))
    prior = _priors_figure(ws, list(split.train)[:2], out / "priors.png")
    if prior is not None:
        figs.append(prior)
    run_dir = ws.run_dir(config.method)
    stems = {Path(n).stem: n for n in split.test if ws.render_path(config.method, "test", Path(n).stem, "rgb.png").is_file()}
    pairs = [(ws.render_path(config.method, "test", s, "rgb.png"), ws.images_dir / n) for s, n in stems.items()]
    per_view = []
    for render, photo in pairs:  # the photo averaged down to the render's size (--render-downscale)
        pred = read_image(render)
        h, w = pred.shape[:2]
        f = read_image(photo)
        gt = resize_image(f[: h * (f.shape[0] // h), : w * (f.shape[1] // w)], w, h)
        per_view.append({"psnr": psnr(pred, gt), "ssim": ssim(pred, gt), "photo": gt})
    scores = ({"psnr": float(np.mean([m["psnr"] for m in per_view])), "ssim": float(np.mean([m["ssim"] for m in per_view])),
               "per_image": per_view} if per_view else None)
    rows, labels = [], []
    for stem, (render, _), m in zip(stems, pairs[:3], per_view):
        rows.append([m["photo"], read_image(render),
                     depth_panel(read_array(ws.render_path(config.method, "test", stem, "depth.bin"))),
                     normal_panel(read_array(ws.render_path(config.method, "test", stem, "normal.bin")))])
        labels.append(f"{m['psnr']:.1f} dB")
    if rows:
        write_png(out / "test_views.png", grid(rows, labels, ["photo", "render", "depth", "normal"]))
        figs.append(("Held-out views", out / "test_views.png", f"Photos the NeRF never saw ({', '.join(list(stems)[:3])}), "
                     "beside its renders from their cameras (PSNR on the left)."))
    orbit = sorted(render_path(run_dir, "path", "frame_*", "rgb.png").parent.glob("frame_*_rgb.png"))
    if orbit:
        half = (len(orbit) + 1) // 2
        cells = [[read_image(p) for p in orbit[:half]], [read_image(p) for p in orbit[half:]]]
        write_png(out / "orbit.png", grid(cells))
        figs.append(("An orbit", out / "orbit.png", f"{len(orbit)} renders on a circle at the cameras' mean distance."))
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


@dataclass
class DemoConfig:
    """Generate the built-in scene and run the whole comparison on it (`mvgnerf compare`), with its report."""

    output: Annotated[Path, tyro.conf.arg(aliases=("-o",))] = Path("mvgnerf-demo")
    """Folder for the demo's workspaces (OUTPUT/scene, and OUTPUT/sfm with --sfm)."""
    preset: PresetName = "object"
    """Built-in scene to generate (see `mvgnerf scene --help`)."""
    quick: bool = False
    """A run of about three minutes: 20 views at 200x150, 20 s of training per method, meshes at 128^3 at each method's auto threshold."""
    train_minutes: float = 2.0
    """Training budget of each NeRF variant in minutes (ignored with --quick); the default keeps the demo under 15 minutes on 2 cores."""
    sfm: bool = False
    """Also run SfM on the rendered photos alone and measure its poses against the exact cameras."""
    overwrite: bool = True
    """Replace the results of an earlier demo in --output."""

    def scene_config(self) -> SceneConfig:
        size = {"num_views": 20, "width": 200, "height": 150} if self.quick else {}
        return SceneConfig(output=self.output / "scene", preset=self.preset, overwrite=self.overwrite, **size)

    def compare_config(self, workspace: Path) -> CompareConfig:
        """`mvgnerf compare` at its defaults but for the demo's budget (its one training
        option, mapped into the comparison's training here) and the --quick sizes."""
        cfg = CompareConfig(workspace=workspace, overwrite=self.overwrite)
        cfg = cfg.with_train(max_minutes=1.0 / 3.0 if self.quick else self.train_minutes)
        if self.quick:
            # 20 s of training rarely reaches the paper's tau anywhere: mesh each method at its own level
            cfg = replace(cfg, mesh_resolution=128, threshold="auto", figure_views=1)
        return cfg


def _step(number: int, title: str) -> float:
    print(f"\n[{number}] {title}", flush=True)
    return time.perf_counter()


def run_demo(config: DemoConfig) -> int:
    start = time.perf_counter()
    timings: dict[str, float] = {}
    scene_cfg = config.scene_config()

    t = _step(1, f"scene: rendering the built-in '{scene_cfg.preset}' scene into {scene_cfg.output}")
    ws = generate_scene(scene_cfg)
    timings["scene"] = time.perf_counter() - t

    if config.sfm:
        from mvgnerf.eval.poses import EvalPosesConfig, run_eval_poses
        from mvgnerf.sfm import SfmConfig, run_sfm

        t = _step(2, "sfm: COLMAP (pycolmap) on the rendered photos alone, then poses against the exact cameras")
        try:
            run_sfm(SfmConfig(images=ws.images_dir, output=config.output / "sfm", poses="estimate", overwrite=config.overwrite))
            run_eval_poses(EvalPosesConfig(workspace=config.output / "sfm", reference=ws.gt_dir / "sparse"))
        except MvgnerfError as exc:  # the comparison uses the exact cameras, so the demo goes on
            print(f"    sfm did not succeed on these photos: {exc}")
        timings["sfm"] = time.perf_counter() - t

    compare = config.compare_config(ws.root)
    if config.overwrite and compare.output_dir().exists():
        shutil.rmtree(compare.output_dir())
    t = _step(3 if config.sfm else 2, "compare: MVS priors, nerf / nerf-depth / mvg-nerf, COLMAP fusion + Poisson, report")
    run_compare(compare)
    timings["compare"] = time.perf_counter() - t

    total = time.perf_counter() - start
    report = compare.output_dir() / "report.html"
    summary = {"seconds": {k: round(v, 1) for k, v in timings.items()}, "total_seconds": round(total, 1),
               "report": str(report.resolve()), "quick": config.quick, "preset": config.preset}
    atomic_write_text(config.output / "demo.json", json.dumps(summary, indent=2) + "\n")
    print(
        f"\nDemo finished in {total:.0f} s ({', '.join(f'{k} {v:.0f} s' for k, v in timings.items())}).\n"
        f"  report:          {report.resolve()}\n"
        f"  Table 1:         {(compare.output_dir() / 'table.md').resolve()}\n"
        f"  scene workspace: {ws.root.resolve()}"
    )
    return 0
