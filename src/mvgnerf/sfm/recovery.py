"""When the first model leaves matched photos out: the steps an expert takes in COLMAP.

A photo is *matched* when it has a geometrically verified pair with at least the
mapper's ``min_num_matches`` inliers, so the mapper could have used it; photos without
one are beyond any retry and are not waited for. A capture whose first model leaves
matched photos out is a hard one (weak texture, narrow field of view, few overlaps),
and the ladder runs, in order:

1. ``relaxed``: continue mapping from the best model (COLMAP's ``mapper --input_path``)
   with the registration thresholds of :data:`RELAXED`; with no model yet, map afresh
   with them (COLMAP halves the initial-pair thresholds once more itself before it
   gives up).
2. ``features``: extract again with SIFT's contrast threshold lowered (:data:`FEATURES`),
   affine shape and domain-size pooling (COLMAP's advice for hard matching), more
   features, match with guided matching, map afresh, and continue with the relaxed
   thresholds if photos are still missing. It runs even when step 1 registered every
   photo: on weak texture it finds several times the matches (benchmarks/RESULTS.md,
   `sfm-vs-plain`), and a model held by few matches is the inaccurate one.
3. ``merge``: partial models that share registered photos with the best are aligned to
   it (a Sim(3) from reprojections, as COLMAP's ``model_merger``) and their other photos
   join with the aligned poses; only while matched photos are missing.

A step's model replaces the best when it registers more photos, or as many held by more
observations (image points with a 3-D point; more and better matches hold the poses
better). Once a step has changed the model, ``retriangulate`` triangulates every match
again with the poses held (COLMAP's ``point_triangulator``), runs one global bundle
adjustment and filters the points with COLMAP's default thresholds, so the points of
the final model pass them whatever a relaxed step let in. Every step is logged and
reported (:class:`Retry`), with why photos stayed out. Retries always map with the
incremental mapper (also after ``--mapper global``).

Conventions: reconstructions are pycolmap's; image and camera ids are the database's,
so models mapped from one database share them.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import pycolmap

from mvgnerf.sfm import colmap_steps as steps
from mvgnerf.sfm.config import SfmConfig

# Mapper thresholds of the `relaxed` step (COLMAP's defaults in the comments).
RELAXED = {
    "abs_pose_min_num_inliers": 15,  # 30
    "abs_pose_min_inlier_ratio": 0.1,  # 0.25
    "init_min_num_inliers": 50,  # 100
    "init_min_tri_angle": 8.0,  # 16
    "filter_max_reproj_error": 8.0,  # 4
    "max_reg_trials": 6,  # 3
}
# The `features` step's extraction: SIFT contrast threshold times `peak_threshold_scale`,
# `max_num_features` times --max-num-features (measured on `turntable`: neighbours share
# ~7x the verified matches with 1/3 of the threshold).
FEATURES = {"peak_threshold_scale": 1 / 3, "max_num_features": 2, "affine": True, "guided_matching": True}
MIN_COMMON_IMAGES = 3  # registered photos two models must share to be merged
COLMAP_ERRORS = (RuntimeError, ValueError)  # what pycolmap raises with COLMAP's message


@dataclass
class Recovered:
    """What the ladder leaves: the best model, the database it was mapped from, the
    other models of that database with photos it lacks, and the retries taken."""

    model: object | None
    database: Path
    others: list
    retries: list[Retry]


@dataclass
class Retry:
    """One step of the ladder, as the manifest records it."""

    step: str
    registered_before: int
    registered_after: int  # by the step's model, kept or not
    kept: bool
    seconds: float
    note: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


def registered_names(rec) -> set[str]:
    return {im.name for im in rec.images.values() if im.has_pose} if rec is not None else set()


def matched_photos(stats: dict[str, dict], min_inliers: int) -> set[str]:
    """Photos with a verified pair the mapper could use (``stats``: :func:`colmap_steps.database_stats`)."""
    return {name for name, s in stats.items() if s["best_inliers"] >= min_inliers}


def relaxed_options(config: SfmConfig) -> pycolmap.IncrementalPipelineOptions:
    options = steps.incremental_options(config)
    for key, value in RELAXED.items():
        setattr(options.mapper, key, value)
    options.init_num_trials = 400  # 200: more initial pairs to try among weak ones
    return options


def _largest(models: dict):
    return steps.largest_model(models)[1]


def continue_mapping(config: SfmConfig, database: Path, image_dir: Path, rec, scratch: Path):
    """The ``relaxed`` step: the best model grown further (or a fresh one when there is none)."""
    out = scratch / "relaxed"
    out.mkdir(parents=True)
    options = relaxed_options(config)
    if rec is None:
        return _largest(dict(pycolmap.incremental_mapping(database, image_dir, out, options)))
    start = scratch / "relaxed-input"
    start.mkdir()
    rec.write(str(start))
    try:
        return _largest(dict(pycolmap.incremental_mapping(database, image_dir, out, options, input_path=start)))
    finally:
        shutil.rmtree(start, ignore_errors=True)  # a copy of the model it started from


def remap_with_more_features(config: SfmConfig, image_dir: Path, names: list[str], single: bool, matcher: str,
                             scratch: Path) -> tuple[object, Path, dict, set[str]]:
    """The ``features`` step: ``(best model, its new database, all its models, its matched photos)``."""
    database = scratch / "database-features.db"
    richer = replace(config, max_num_features=FEATURES["max_num_features"] * config.max_num_features)
    steps.extract_features(richer, database, image_dir, names, single, affine=FEATURES["affine"],
                           peak_threshold_scale=FEATURES["peak_threshold_scale"])
    steps.match_features(richer, database, matcher, guided=FEATURES["guided_matching"])
    out = scratch / "features"
    out.mkdir(parents=True)
    models = dict(pycolmap.incremental_mapping(database, image_dir, out, steps.incremental_options(config)))
    best = _largest(models)
    wanted = matched_photos(steps.database_stats(database), steps.min_num_matches(config))
    if wanted - registered_names(best):
        grown = continue_mapping(config, database, image_dir, best, scratch / "features-relaxed")
        if _better(grown, best):
            best = grown
    return best, database, models, wanted


def _support(rec) -> tuple[int, int]:
    """What "better" compares: registered photos, then observations holding them."""
    return (len(registered_names(rec)), rec.compute_num_observations() if rec is not None else 0)


def _better(candidate, best) -> bool:
    return candidate is not None and _support(candidate) > _support(best)


def _poses(rec) -> dict[str, tuple[int, object]]:
    return {im.name: (im.camera_id, im.cam_from_world()) for im in rec.images.values() if im.has_pose}


def merge_models(best, others: list) -> tuple[dict[str, tuple[int, object]], dict, int]:
    """The ``merge`` step's poses: ``best``'s, plus those of photos only in ``others`` that
    share :data:`MIN_COMMON_IMAGES` registered photos with it, aligned into its frame.
    Returns ``(name -> (camera id, cam_from_world), camera id -> camera, photos added)``."""
    poses = _poses(best)
    cameras = dict(best.cameras)
    in_best = set(poses)  # each model is aligned to `best`, so it must share photos with it
    added = 0
    for other in sorted(others, key=lambda r: r.num_reg_images(), reverse=True):
        theirs = _poses(other)
        if len(theirs.keys() & in_best) < MIN_COMMON_IMAGES or not theirs.keys() - poses.keys():
            continue
        best_from_other = pycolmap.align_reconstructions_via_reprojections(other, best)
        if best_from_other is None:
            continue
        moved = pycolmap.Reconstruction(other)
        moved.transform(best_from_other)
        for name, pose in _poses(moved).items():
            if name not in poses:
                poses[name] = pose
                cameras.setdefault(pose[0], moved.cameras[pose[0]])
                added += 1
    return poses, cameras, added


def pose_only_reconstruction(database: Path, cameras: dict, poses: dict[str, tuple[int, object]]):
    """A reconstruction of ``poses`` without points, with the database's image ids."""
    ids = steps.database_image_ids(database)
    rec = pycolmap.Reconstruction()
    for camera in cameras.values():
        rec.add_camera_with_trivial_rig(camera)
    for name, (camera_id, cam_from_world) in poses.items():
        image = pycolmap.Image(name=name, camera_id=camera_id, image_id=ids[name])
        rec.add_image_with_trivial_frame(image, cam_from_world)
    return rec


def retriangulate(config: SfmConfig, database: Path, image_dir: Path, poses: dict, cameras: dict, scratch: Path):
    """Points triangulated again from every match with the poses held, one global bundle
    adjustment (focal length and distortion refined; principal point fixed), then the
    points filtered with the mapper's default thresholds. Raises what pycolmap raises."""
    scratch.mkdir(parents=True, exist_ok=True)
    options = steps.incremental_options(config)
    rec = pose_only_reconstruction(database, cameras, poses)
    rec = pycolmap.triangulate_points(rec, database, image_dir, scratch, options=options)
    failed = steps.global_bundle_adjustment(config, rec, refine_principal_point=False)
    if failed:
        raise RuntimeError(f"bundle adjustment failed ({failed})")
    pycolmap.ObservationManager(rec).filter_all_points3D(options.mapper.filter_max_reproj_error,
                                                          options.mapper.filter_min_tri_angle)
    return rec


def recover(
    config: SfmConfig,
    database: Path,
    image_dir: Path,
    names: list[str],
    single: bool,
    matcher: str,
    models: dict,
    scratch: Path,
    log: Callable[[str], None] = print,
) -> Recovered:
    """The ladder of the module docstring from the first mapper's ``models``."""
    best = _largest(models)
    stats = steps.database_stats(database)
    wanted = matched_photos(stats, steps.min_num_matches(config))
    retries: list[Retry] = []

    def missing() -> set[str]:
        return wanted - registered_names(best)  # noqa: B023 (wanted grows with the features step)

    def attempt(step: str, run: Callable[[], object], note: str = "") -> bool:
        nonlocal best
        before = len(registered_names(best))
        log(f"    retry '{step}': {len(missing())} matched photos are not registered ({note})")
        t0 = time.perf_counter()
        try:
            candidate = run()
        except COLMAP_ERRORS as exc:  # a retry may fail: the model stands
            candidate, note = None, f"{note}; failed: {exc}"
        after = len(registered_names(candidate))
        kept = _better(candidate, best)
        if kept:
            best = candidate
        retries.append(Retry(step, before, after, kept, round(time.perf_counter() - t0, 2), note))
        log(f"    retry '{step}': {after} registered ({'kept' if kept else f'the model of {before} stands'})")
        return kept

    if not missing():
        return unchanged(models, database)
    attempt("relaxed", lambda: continue_mapping(config, database, image_dir, best, scratch),
            ", ".join(f"{k} {v}" for k, v in RELAXED.items()))
    found: dict = {}

    def features():
        rec, found["database"], found["models"], found["wanted"] = remap_with_more_features(
            config, image_dir, names, single, matcher, scratch)
        return rec

    if attempt("features", features, f"SIFT peak threshold x{FEATURES['peak_threshold_scale']:.2f}, "
               f"{FEATURES['max_num_features'] * config.max_num_features} features, affine shape, domain-size "
               "pooling, guided matching"):
        database, models = found["database"], found["models"]  # ids are the new database's from here on
        wanted |= found["wanted"]
    others = _others(models, best)
    if missing() and best is not None and others:
        def merge():
            poses, cameras, added = merge_models(best, others)
            if not added:
                return None
            return retriangulate(config, database, image_dir, poses, cameras, scratch / "merge")

        attempt("merge", merge, f"{len(others)} other models")
    merged = retries[-1].step == "merge" and retries[-1].kept  # already retriangulated
    if any(r.kept for r in retries) and not merged:
        before = len(registered_names(best))
        t0 = time.perf_counter()
        note = "all matches, poses held; global bundle adjustment; points filtered"
        try:
            best = retriangulate(config, database, image_dir, _poses(best), dict(best.cameras), scratch / "final")
            kept = True
            log(f"    retriangulated and bundle-adjusted: {best.num_points3D()} points")
        except COLMAP_ERRORS as exc:
            kept, note = False, f"{note}; failed, the model stands: {exc}"
            log(f"    re-triangulation failed ({exc}); the model stands")
        retries.append(Retry("retriangulate", before, len(registered_names(best)), kept,
                             round(time.perf_counter() - t0, 2), note))
    return Recovered(best, database, _others(models, best), retries)


def _others(models: dict, best) -> list:
    return [m for m in models.values() if registered_names(m) - registered_names(best)]


def unchanged(models: dict, database: Path) -> Recovered:
    """The first mapper's result, as the ladder leaves it when it takes no step."""
    best = _largest(models)
    return Recovered(best, database, _others(models, best), [])
