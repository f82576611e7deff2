"""``mvgnerf sfm``: photos (or photos with known poses) to an undistorted COLMAP workspace.

Estimated poses: SIFT extraction -> matching -> mapping (pycolmap) -> optional
principal-point refinement -> undistortion to PINHOLE with COLMAP's undistorter.
Known poses: the pose readers of :mod:`mvgnerf.data.readers` -> undistortion by
:func:`mvgnerf.data.undistort.undistort_to_workspace` -> optional triangulation of
sparse points with the poses held fixed.

Where things are written: the whole workspace is built in a temporary folder beside
``--output`` (``.NAME.XXXX.tmp``, same file system) and swapped in only when complete
(:func:`mvgnerf.data.atomic.atomic_directory`), so a failure or an interruption leaves
no half-written workspace and the previous one, if any, untouched. COLMAP's database
and raw (distorted) models are scratch inside that folder and are deleted, unless
``--keep-database`` keeps them as ``WS/sfm/``. Written::

    images/          undistorted PINHOLE images (registered photos only; photos with alpha
                     composited over --alpha-background)
    masks/           with known poses only, where a photo has alpha or the source masks:
                     NAME.png, the foreground (Workspace.mask_path)
    sparse/          COLMAP model (cameras, images, points3D, rigs, frames; .bin)
    stereo/          patch-match.cfg, fusion.cfg, empty depth_maps/ normal_maps/ ...
    manifest.json    split (seeded 90/10 over registered names, or the capture's own),
                     normalisation, and stages.sfm: settings, timings, registration, bounds
                     and alpha (what was composited over what) reports
    sfm/             only with --keep-database: database.db, distorted/N (the mapper's raw
                     models), retries/ (the retries' models, and their database when more
                     features were extracted), model/ (the one undistorted)
"""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from mvgnerf.data.atomic import atomic_directory
from mvgnerf.data.colmap import SparsePoints, points_from_reconstruction, write_model
from mvgnerf.data.colmap_log import colmap_log
from mvgnerf.data.images import composite, has_alpha, read_rgba, write_image
from mvgnerf.data.readers import PosedImages, detect_formats, read_poses
from mvgnerf.data.split import Split, given_split, make_split
from mvgnerf.data.undistort import WrittenImages, write_workspace_images
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.sfm import colmap_steps as steps
from mvgnerf.sfm import recovery
from mvgnerf.sfm.bounds import SceneBounds, estimate_bounds
from mvgnerf.sfm.config import SfmConfig
from mvgnerf.sfm.inputs import PhotoSet, check_output, read_photo_set

SCRATCH = ".sfm-scratch"  # inside the temporary workspace; renamed to sfm/ by --keep-database
KEPT = "sfm"


class Progress:
    """Numbered step lines with their wall time (kept in ``timings``)."""

    def __init__(self, total: int) -> None:
        self.total, self.index = total, 0
        self.timings: dict[str, float] = {}

    @contextlib.contextmanager
    def step(self, name: str, what: str) -> Iterator[None]:
        self.index += 1
        print(f"[sfm {self.index}/{self.total}] {name}: {what}", flush=True)
        start = time.perf_counter()
        yield
        self.timings[name] = round(time.perf_counter() - start, 3)
        print(f"    {name} done in {self.timings[name]:.1f} s", flush=True)


def _size_text(config: SfmConfig) -> str:
    return "full size" if config.max_image_size <= 0 else f"longest side <= {config.max_image_size} px"


# --------------------------------------------------------------------------- shared


def _bounds_and_split(ws: Workspace, config: SfmConfig, hint: dict | None = None,
                      given: Split | None = None) -> tuple[SceneBounds, object, int]:
    views, points = ws.model()
    bounds = estimate_bounds(views, points.xyz, hint, seed=config.seed)
    split = given or make_split([v.name for v in views], config.test_fraction, config.seed)
    ws.update(split=split.to_dict(), normalization=bounds.normalization.to_dict())
    return bounds, split, len(points.xyz)


def _camera_report(cameras: dict) -> list[dict]:
    return [
        {"model": c.model.name, "width": int(c.width), "height": int(c.height), "params": [float(p) for p in c.params]}
        for c in cameras.values()
    ]


def _finish(ws: Workspace, config: SfmConfig, start: float, progress: Progress, outputs: dict, **extra) -> None:
    ws.record_stage("sfm", config.to_dict(), outputs, time.perf_counter() - start, timings=progress.timings, **extra)


def alpha_background(config: SfmConfig, format: str | None) -> str:
    """The colour photos' alpha is composited over: ``auto`` is white for transforms.json
    captures (the NeRF/Blender format, nerf-synthetic's benchmark composites over white),
    black for the others (``format`` None: photos without poses)."""
    if config.alpha_background != "auto":
        return config.alpha_background
    return "white" if format == "transforms.json" else "black"


def _alpha_report(config: SfmConfig, background: str, composited: int, masks: int) -> dict:
    return {"option": config.alpha_background, "background": background, "composited": composited,
            "masks": masks, "foreground": "alpha > 0.5"}


def _composite_photos(photos: PhotoSet, folder: Path, background: str) -> int:
    """Copies of the photos in ``folder`` (same names), those with alpha composited over
    ``background`` (COLMAP itself drops alpha); returns how many were."""
    folder.mkdir(parents=True)
    done = 0
    for name in photos.names:
        src = photos.folder / name
        if not has_alpha(src):
            shutil.copyfile(src, folder / name)
            continue
        rgb, alpha = read_rgba(src)
        write_image(folder / name, composite(rgb, alpha, background))  # the name's own format
        done += 1
    return done


# --------------------------------------------------------------------------- estimate


def _registration_report(photos: PhotoSet, rec, others: list, database: Path, config: SfmConfig) -> dict:
    """Which photos registered in ``rec``, and why the others did not (from COLMAP's database)."""
    registered = sorted(recovery.registered_names(rec))
    elsewhere = {}
    for other in others:
        for name in recovery.registered_names(other) - set(registered):
            elsewhere[name] = other.num_reg_images()
    stats = steps.database_stats(database)
    min_inliers = steps.min_num_matches(config)
    last_tried = recovery.relaxed_options(config) if config.retry else steps.incremental_options(config)
    init = None if rec is not None else int(last_tried.mapper.init_min_num_inliers)
    done = set(registered)
    missing = [n for n in photos.names if n not in done]
    return {
        "photos": len(photos.names) + len(photos.skipped),
        "readable": len(photos.names),
        "skipped_unreadable": photos.skipped,
        "registered": len(registered),
        "required": steps.required_registered(config, len(photos.names)),
        "unregistered": {n: steps.unregistered_reason(n, stats, elsewhere, min_inliers, init) for n in missing},
        "models": sorted((m.num_reg_images() for m in [rec, *others] if m is not None), reverse=True),
        "num_points3D": rec.num_points3D() if rec is not None else 0,
        "mean_reprojection_error_px": steps.mean_reprojection_error(rec) if rec is not None else None,
        "mean_track_length": float(rec.compute_mean_track_length()) if rec is not None else None,
        "median_keypoints": float(np.median([s["keypoints"] for s in stats.values()])) if stats else 0.0,
    }


def _check_registration(report: dict, folder: Path) -> None:
    unregistered = report["unregistered"]
    for name, why in list(unregistered.items())[:20]:
        print(f"warning: {name} was not registered: {why}", file=sys.stderr)
    if len(unregistered) > 20:
        print(f"warning: ... and {len(unregistered) - 20} more photos were not registered", file=sys.stderr)
    if report["registered"] >= report["required"]:
        return
    reasons = "; ".join(f"{n}: {w}" for n, w in list(unregistered.items())[:3])
    raise MvgnerfError(
        f"only {report['registered']} of {report['readable']} photos in {folder} could be registered "
        f"(at least {report['required']} needed). {reasons}",
        hint="the photos must overlap (each scene point in 3+ photos, ~60-80% overlap between neighbours) and "
        "show textured, static surfaces; try a larger --max-image-size, --mapper global, or lower "
        "--min-registered-fraction to accept a partial model",
    )


def build_estimated(config: SfmConfig) -> Workspace:
    """Run SfM on the photos of ``config.images`` and write the workspace."""
    start = time.perf_counter()
    photos = read_photo_set(config.images)
    check_output(config.output, config.overwrite, [photos.folder])
    n = len(photos.names)
    single = config.single_camera and photos.uniform_size
    if config.single_camera and not single:
        print("warning: the photos differ in size: estimating one camera per photo", file=sys.stderr)
    matcher = steps.resolve_matcher(config, n)
    progress = Progress(4)
    with atomic_directory(config.output) as tmp, colmap_log(tmp, "sfm", config.verbose):
        scratch = tmp / SCRATCH
        scratch.mkdir()
        database = scratch / "database.db"
        background = alpha_background(config, None)
        source = photos.folder
        if any(has_alpha(photos.folder / name) for name in photos.names):
            photos = dataclasses.replace(photos, folder=scratch / "composited")
            composited = _composite_photos(PhotoSet(source, photos.names, photos.sizes), photos.folder, background)
            print(f"    {composited} photos with alpha composited over {background} (no masks: they are kept "
                  "with --poses known only)", flush=True)
        else:
            composited = 0
        with progress.step("features", f"SIFT on {n} photos from {source} ({_size_text(config)})"):
            steps.extract_features(config, database, photos.folder, photos.names, single)
        with progress.step("matching", f"{matcher} matching"):
            steps.match_features(config, database, matcher)
        with progress.step("mapping", f"{config.mapper} mapping"):
            models = steps.run_mapper(config, database, photos.folder, scratch / "distorted", n)
            if config.retry:
                found = recovery.recover(config, database, photos.folder, photos.names, single, matcher, models,
                                         scratch / "retries")
            else:
                found = recovery.unchanged(models, database)
            rec = found.model
            report = _registration_report(photos, rec, found.others, found.database, config)
            report["retries"] = [r.to_dict() for r in found.retries]
            _check_registration(report, source)
            rec, principal_point = steps.refine_principal_point(config, rec)
            model_dir = scratch / "model"
            model_dir.mkdir()
            rec.write(str(model_dir))
            report["principal_point"] = principal_point
            report["cameras"] = _camera_report(rec.cameras)
            report["mean_reprojection_error_px"] = steps.mean_reprojection_error(rec)  # after refinement
            print(f"    registered {report['registered']}/{report['readable']} photos, {rec.num_points3D()} points, "
                  f"mean reprojection error {report['mean_reprojection_error_px']:.2f} px", flush=True)
        with progress.step("undistortion", f"to PINHOLE ({_size_text(config)})"):
            steps.undistort(config, model_dir, photos.folder, tmp)
        ws = Workspace(tmp)
        bounds, split, num_points = _bounds_and_split(ws, config)
        outputs = {k: ws.relative(d) for k, d in (("images", ws.images_dir), ("sparse", ws.sparse_dir),
                                                  ("stereo", ws.stereo_dir))}
        if config.keep_database:
            shutil.move(str(scratch), str(tmp / KEPT))
            used = found.database.relative_to(scratch).as_posix()  # the retries' own database, if one was kept
            outputs |= {"database": f"{KEPT}/{used}", "raw_models": f"{KEPT}/distorted", "model": f"{KEPT}/model"}
        else:
            shutil.rmtree(scratch)
        counts = {"views": report["registered"], "points": num_points}
        _finish(ws, config, start, progress, outputs, poses="estimated", matcher=matcher,
                registration=report, bounds=bounds.to_dict(), counts=counts,
                alpha=_alpha_report(config, background, composited, 0))
    _summary(Workspace(config.output), split, bounds)
    return Workspace(config.output)


# --------------------------------------------------------------------------- known poses


def _undistort_known(posed: PosedImages, root: Path, config: SfmConfig, background: str) -> WrittenImages:
    return write_workspace_images(posed, root, None if config.max_image_size <= 0 else config.max_image_size,
                                  background)


def _given_split(posed: PosedImages, views: list, config: SfmConfig) -> Split | None:
    """The capture's own split in the workspace's names (``None``: draw one)."""
    if posed.split is None or config.split == "random":
        return None
    rename = {old.name: new.name for old, new in zip(posed.views, views)}
    return given_split([v.name for v in views], [rename[n] for n in posed.split.train],
                       [rename[n] for n in posed.split.test], posed.split.source, config.seed)


def _has_points(points: SparsePoints | None) -> bool:
    return points is not None and len(points.xyz) > 0


def build_known(config: SfmConfig) -> Workspace:
    """Import the poses found in ``config.images`` and write the same workspace."""
    start = time.perf_counter()
    posed = read_poses(config.images)
    check_output(config.output, config.overwrite, sorted({p.parent for p in posed.image_paths.values()}))
    triangulate = config.triangulate and not _has_points(posed.points)
    progress = Progress(2 if triangulate else 1)
    with atomic_directory(config.output) as tmp, \
            (colmap_log(tmp, "sfm", config.verbose) if triangulate else contextlib.nullcontext()):
        ws = Workspace(tmp)
        background = alpha_background(config, posed.format)
        with progress.step("import", f"{len(posed.views)} posed photos ({posed.format}), undistorted to PINHOLE"):
            written = _undistort_known(posed, tmp, config, background)
            views = written.views
            if written.composited:
                print(f"    {len(written.composited)} photos with alpha composited over {background}", flush=True)
            if written.masks:
                print(f"    {len(written.masks)} foreground masks in masks/", flush=True)
        report: dict = {"photos": len(posed.views), "registered": len(views), "format": posed.format}
        if triangulate:
            with progress.step("triangulation", "SIFT + matching + triangulation with the poses held fixed"):
                scratch = tmp / SCRATCH
                scratch.mkdir()
                matcher = steps.resolve_matcher(config, len(views))
                rec = steps.triangulate_known(config, views, ws.images_dir, scratch, matcher)
                points = points_from_reconstruction(rec, views)
                write_model(ws.sparse_dir, views, points)
                report["triangulated_points"] = len(points.xyz)
                report["mean_reprojection_error_px"] = steps.mean_reprojection_error(rec)
                print(f"    {len(points.xyz)} points", flush=True)
                if config.keep_database:
                    shutil.move(str(scratch), str(tmp / KEPT))
                else:
                    shutil.rmtree(scratch)
        ws.write_dense_layout([v.name for v in views])
        bounds, split, num_points = _bounds_and_split(ws, config, posed.normalization,
                                                      _given_split(posed, views, config))
        if num_points == 0:
            print("warning: the workspace has no sparse points; --triangulate adds them (view selection, bounds)",
                  file=sys.stderr)
        outputs = {k: ws.relative(d) for k, d in (("images", ws.images_dir), ("sparse", ws.sparse_dir),
                                                  ("stereo", ws.stereo_dir))}
        if written.masks:
            outputs["masks"] = ws.relative(ws.masks_dir)
        if triangulate and config.keep_database:
            outputs["database"] = f"{KEPT}/database.db"
        _finish(ws, config, start, progress, outputs, poses=f"known ({posed.format})", source=str(config.images),
                registration=report, bounds=bounds.to_dict(), counts={"views": len(views), "points": num_points},
                alpha=_alpha_report(config, background, len(written.composited), len(written.masks)))
    _summary(Workspace(config.output), split, bounds)
    return Workspace(config.output)


# --------------------------------------------------------------------------- entry point


def resolve_poses(config: SfmConfig) -> str:
    """'known' or 'estimate' for ``--poses``."""
    if config.poses != "auto":
        return config.poses
    folder = Path(config.images)
    if folder.is_file():
        return "known"
    return "known" if folder.is_dir() and detect_formats(folder) else "estimate"


def _summary(ws: Workspace, split, bounds: SceneBounds) -> None:
    entry = ws.stage("sfm")
    size = bounds.normalization.box_max - bounds.normalization.box_min
    given = f", the split of {split.source}" if split.source else ""
    print(
        f"wrote {ws.root}: {entry['counts']['views']} views ({len(split.train)} train / {len(split.test)} test{given}), "
        f"{entry['counts']['points']} sparse points, {bounds.capture}-centred box "
        f"{' x '.join(f'{s:.3g}' for s in size)}, in {entry['seconds']:.1f} s"
    )


def check_settings(config: SfmConfig) -> None:
    """Settings errors, raised before any work."""
    if not 0.0 <= config.test_fraction < 1.0:
        raise MvgnerfError(f"--test-fraction must be in [0, 1), got {config.test_fraction}")
    if not 0.0 <= config.min_registered_fraction <= 1.0:
        raise MvgnerfError(f"--min-registered-fraction must be in [0, 1], got {config.min_registered_fraction}")
    tree = config.vocab_tree
    if (config.matcher == "vocabtree" and tree is None) or (tree is not None and not Path(tree).is_file()):
        # Without a file pycolmap downloads one, and aborts the whole process when it cannot.
        missing = f" ({tree} does not exist)" if tree else ""
        raise MvgnerfError(
            f"--matcher vocabtree needs --vocab-tree FILE{missing}",
            hint="get a COLMAP vocabulary tree (vocab_tree_faiss_flickr100K_words*.bin) or use --matcher exhaustive",
        )
    if config.min_registered < 1:
        raise MvgnerfError(f"--min-registered must be at least 1, got {config.min_registered}")


def run_sfm(config: SfmConfig) -> int:
    """The ``mvgnerf sfm`` command; returns the exit status."""
    check_settings(config)
    mode = resolve_poses(config)
    steps.seed_colmap(config.seed)
    if mode == "known":
        build_known(config)
    else:
        build_estimated(config)
    return 0

