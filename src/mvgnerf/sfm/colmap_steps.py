"""The pycolmap calls of the SfM stage, one small function per COLMAP step.

Conventions: COLMAP's own (pixel (0, 0) is the top-left image corner, OpenCV axes,
``cam_from_world``), which are mvgnerf's (:mod:`mvgnerf.data.camera`). Every
function takes plain paths and the :class:`SfmConfig`; the database and the raw
models live in a scratch folder chosen by the caller.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pycolmap
from tqdm import tqdm

from mvgnerf.data.camera import View
from mvgnerf.errors import MvgnerfError
from mvgnerf.sfm.config import AUTO_EXHAUSTIVE_MAX_IMAGES, SfmConfig


def seed_colmap(seed: int) -> None:
    """Seed COLMAP's global random generator (RANSAC, mapper sampling)."""
    pycolmap.set_random_seed(seed)


def _colmap_error(step: str, exc: Exception, hint: str | None = None) -> MvgnerfError:
    return MvgnerfError(f"COLMAP {step} failed: {exc}", hint=hint)


# --------------------------------------------------------------------------- features


def extract_features(
    config: SfmConfig,
    database: Path,
    image_dir: Path,
    names: list[str],
    single_camera: bool,
    camera_model: str | None = None,
    affine: bool = False,
    peak_threshold_scale: float = 1.0,
) -> None:
    """SIFT keypoints and descriptors of ``names`` (relative to ``image_dir``) into ``database``;
    ``affine``: affine-covariant features with domain-size pooling (slower, more robust);
    ``peak_threshold_scale``: times COLMAP's contrast threshold (< 1 finds features on weak texture)."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model or config.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = config.max_image_size
    extraction.num_threads = config.num_threads
    extraction.sift.max_num_features = config.max_num_features
    extraction.sift.estimate_affine_shape = affine
    extraction.sift.domain_size_pooling = affine
    extraction.sift.peak_threshold *= peak_threshold_scale
    mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.PER_IMAGE
    try:
        pycolmap.extract_features(
            database,
            image_dir,
            image_names=names,
            camera_mode=mode,
            reader_options=reader,
            extraction_options=extraction,
        )
    except Exception as exc:  # pycolmap raises RuntimeError/ValueError with COLMAP's message
        raise _colmap_error("feature extraction", exc) from exc


# --------------------------------------------------------------------------- matching


def resolve_matcher(config: SfmConfig, num_images: int) -> str:
    """The matcher ``--matcher auto`` stands for (see :class:`SfmConfig`)."""
    if config.matcher != "auto":
        return config.matcher
    if num_images <= AUTO_EXHAUSTIVE_MAX_IMAGES:
        return "exhaustive"
    if config.vocab_tree is not None:
        return "vocabtree"
    print(
        f"warning: {num_images} photos: matching neighbours in file-name order (--matcher sequential); "
        "for unordered photos pass --matcher vocabtree --vocab-tree FILE",
        file=sys.stderr,
    )
    return "sequential"


def _verification_options(config: SfmConfig) -> pycolmap.TwoViewGeometryOptions:
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = config.seed
    return verification


def match_features(config: SfmConfig, database: Path, matcher: str, guided: bool = False) -> None:
    """Match SIFT features between the pairs ``matcher`` proposes and verify them geometrically;
    ``guided``: match again along the verified geometry (more inliers on weak texture)."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = config.num_threads
    matching.guided_matching = guided
    verification = _verification_options(config)
    try:
        if matcher == "exhaustive":
            pycolmap.match_exhaustive(database, matching_options=matching, verification_options=verification)
        elif matcher == "sequential":
            pairing = pycolmap.SequentialPairingOptions()
            pairing.num_threads = config.num_threads
            pycolmap.match_sequential(
                database, matching_options=matching, pairing_options=pairing, verification_options=verification
            )
        elif matcher == "vocabtree":
            pairing = pycolmap.VocabTreePairingOptions()
            pairing.num_threads = config.num_threads
            if config.vocab_tree is not None:
                pairing.vocab_tree_path = str(config.vocab_tree)
            pycolmap.match_vocabtree(
                database, matching_options=matching, pairing_options=pairing, verification_options=verification
            )
        else:
            raise MvgnerfError(f"unknown matcher {matcher!r}")
    except MvgnerfError:
        raise
    except Exception as exc:
        hint = "pass --vocab-tree FILE or use --matcher exhaustive/sequential" if matcher == "vocabtree" else None
        raise _colmap_error(f"{matcher} matching", exc, hint) from exc


# --------------------------------------------------------------------------- mapping


def incremental_options(config: SfmConfig) -> pycolmap.IncrementalPipelineOptions:
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = config.num_threads
    options.random_seed = config.seed
    options.ba_refine_focal_length = config.refine_focal_length
    options.ba_refine_extra_params = config.refine_extra_params
    options.ba_refine_principal_point = False  # refined once at the end, see refine_principal_point()
    return options


def _global_options(config: SfmConfig) -> pycolmap.GlobalPipelineOptions:
    options = pycolmap.GlobalPipelineOptions()
    options.num_threads = config.num_threads
    options.random_seed = config.seed
    ba = options.mapper.bundle_adjustment
    ba.refine_focal_length = config.refine_focal_length
    ba.refine_extra_params = config.refine_extra_params
    ba.refine_principal_point = False
    # This pycolmap may be built without CUDA; asking for the GPU only logs a warning.
    options.mapper.global_positioning.use_gpu = False
    ba.ceres.use_gpu = False
    return options


def run_mapper(config: SfmConfig, database: Path, image_dir: Path, output: Path, num_images: int) -> dict:
    """Map the matched images into ``output/0``, ``output/1``, ...; ``{index: Reconstruction}``."""
    output.mkdir(parents=True, exist_ok=True)
    try:
        if config.mapper == "global":
            return dict(pycolmap.global_mapping(database, image_dir, output, _global_options(config)))
        with tqdm(total=num_images, desc="registering", unit="image", disable=None, leave=False) as bar:

            def registered(count: int) -> None:
                bar.update(min(count, num_images - bar.n))  # later models restart the count: cap it

            return dict(
                pycolmap.incremental_mapping(
                    database,
                    image_dir,
                    output,
                    incremental_options(config),
                    initial_image_pair_callback=lambda: registered(2),
                    next_image_callback=lambda: registered(1),
                )
            )
    except Exception as exc:
        raise _colmap_error(f"{config.mapper} mapping", exc) from exc


def largest_model(models: dict) -> tuple[int | None, object | None]:
    """The reconstruction with most registered images (mapping may split into several)."""
    if not models:
        return None, None
    index = max(models, key=lambda k: (models[k].num_reg_images(), models[k].num_points3D()))
    return index, models[index]


def min_num_matches(config: SfmConfig) -> int:
    """Verified matches COLMAP's mapper needs between two photos to use the pair."""
    return int(incremental_options(config).min_num_matches)


MAX_PRINCIPAL_POINT_SHIFT = 0.1  # of the longest image side; a larger shift is taken as drift
# The refinement must lower the mean reprojection error by this fraction to be kept.
# Measured (benchmarks/RESULTS.md, `sfm-vs-plain`): freeing the principal point of an
# exact pinhole camera (built-in scenes) or of kermit's centred lens lowers it by at most
# 0.03 % (two more parameters, traded against the rotations of a ring of views), while the
# real off-centre principal points of templeRing (19 px off: 0.86-1.04 %) and DTU scan 24
# (15 px off: 0.52 %) lower it far more; 0.2 % lies between them in ratio.
MIN_PRINCIPAL_POINT_GAIN = 0.002


def global_bundle_adjustment(config: SfmConfig, reconstruction, refine_principal_point: bool) -> str | None:
    """One global bundle adjustment of ``reconstruction`` in place (poses, points, the
    intrinsics ``config`` refines). Returns ``None``, or why it failed."""
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = config.refine_focal_length
    options.refine_extra_params = config.refine_extra_params
    options.refine_principal_point = refine_principal_point
    options.print_summary = False
    ba_config = pycolmap.BundleAdjustmentConfig()
    for image_id in reconstruction.reg_image_ids():
        ba_config.add_image(image_id)
    ba_config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)  # as COLMAP's global BA
    try:
        # The adjuster object, not pycolmap.bundle_adjustment(), which resets glog to INFO.
        summary = pycolmap.create_default_bundle_adjuster(options, ba_config, reconstruction).solve()
    except Exception as exc:  # pycolmap raises RuntimeError/ValueError with COLMAP's message
        return str(exc) or "error"
    return "failure" if summary.termination_type == pycolmap.BundleAdjustmentTerminationType.FAILURE else None


def mean_reprojection_error(reconstruction) -> float:
    """Mean reprojection error (px) of the current poses and points (COLMAP caches each
    point's error; bundle adjustment leaves the cache stale)."""
    reconstruction.update_point_3d_errors()
    return float(reconstruction.compute_mean_reprojection_error())


def principal_point_decision(before: float, after: float, shift: float, limit: float,
                             failed: str | None = None) -> tuple[bool, str]:
    """Whether a refined principal point is kept, and why (the rule of :func:`refine_principal_point`)."""
    if failed:
        return False, f"bundle adjustment failed ({failed})"
    if shift > limit:
        return False, f"it moved {shift:.0f} px from the image centre"
    gain = (before - after) / before if before > 0 else 0.0
    if gain < MIN_PRINCIPAL_POINT_GAIN:
        return False, (f"it lowered the mean reprojection error by only {100 * gain:.2f} % "
                       f"({before:.4f} -> {after:.4f} px; {100 * MIN_PRINCIPAL_POINT_GAIN:.1f} % needed)")
    return True, f"{shift:.1f} px from the image centre, mean reprojection error {before:.3f} -> {after:.3f} px"


def refine_principal_point(config: SfmConfig, reconstruction) -> tuple[object, dict]:
    """One global bundle adjustment that also refines the principal point, kept only when it helps.

    Mapping keeps the principal point at the image centre (COLMAP's default, stable
    while few images are registered); once the model is complete, a real lens's
    off-centre principal point is well determined by all views of a shared camera
    and freeing it removes a constant rotation bias (benchmarks/RESULTS.md,
    `sfm-camera-models`). Only for a shared camera. The refined model is kept when the
    mean reprojection error falls by :data:`MIN_PRINCIPAL_POINT_GAIN` or more and the
    principal point stays within :data:`MAX_PRINCIPAL_POINT_SHIFT` of the centre, against
    the same adjustment with it fixed; otherwise that one stands (an exact pinhole camera
    keeps plain COLMAP's poses, adjusted once more).
    Returns ``(reconstruction, decision)``, the decision as the manifest records it.
    """
    if not config.refine_principal_point:
        return reconstruction, {"decision": "off"}
    if reconstruction.num_cameras() != 1:
        return reconstruction, {"decision": "skipped: one camera per photo"}
    # Both candidates get the same global adjustment, so the gain is the principal point's alone.
    fixed, refined = pycolmap.Reconstruction(reconstruction), pycolmap.Reconstruction(reconstruction)
    if global_bundle_adjustment(config, fixed, refine_principal_point=False):
        fixed = reconstruction  # that adjustment failed: compare with the input as mapped
    failed = global_bundle_adjustment(config, refined, refine_principal_point=True)
    cam = next(iter(refined.cameras.values()))
    shift = math.hypot(cam.principal_point_x - cam.width / 2, cam.principal_point_y - cam.height / 2)
    before, after = mean_reprojection_error(fixed), mean_reprojection_error(refined)
    limit = MAX_PRINCIPAL_POINT_SHIFT * max(cam.width, cam.height)
    keep, why = principal_point_decision(before, after, shift, limit, failed)
    decision = {"decision": "refined" if keep else "kept at the centre", "why": why,
                "mean_reprojection_error_px": {"fixed": before, "refined": after}, "shift_px": shift,
                "refined": [cam.principal_point_x, cam.principal_point_y]}
    print(f"    principal point {'refined' if keep else 'kept at the image centre'}: {why}", flush=True)
    return (refined if keep else fixed), decision


# --------------------------------------------------------------------------- undistortion


def undistort(config: SfmConfig, model_dir: Path, image_dir: Path, output: Path) -> None:
    """``images/``, ``sparse/`` (PINHOLE) and ``stereo/`` (with patch-match.cfg and
    fusion.cfg) of COLMAP's undistorter in ``output``; drops its helper scripts."""
    options = pycolmap.UndistortCameraOptions()
    options.max_image_size = config.max_image_size
    try:
        pycolmap.undistort_images(
            output,
            model_dir,
            image_dir,
            output_type="COLMAP",
            undistort_options=options,
            num_threads=config.num_threads,
        )
    except Exception as exc:
        raise _colmap_error("undistortion", exc) from exc
    for script in output.glob("run-colmap-*.sh"):
        script.unlink()


# --------------------------------------------------------------------------- known poses


def _set_known_cameras(database: Path, by_name: dict[str, View]):
    """Give every database image its known pinhole camera; returns a pose-only
    ``Reconstruction`` whose ids are the database's (COLMAP's triangulator needs that)."""
    reconstruction = pycolmap.Reconstruction()
    db = pycolmap.Database.open(database)
    try:
        for image in db.read_all_images():
            view = by_name[image.name]
            camera = view.camera.to_pycolmap(camera_id=image.camera_id)
            camera.has_prior_focal_length = True  # calibrated: verify pairs with E, not F
            db.update_camera(camera)
            reconstruction.add_camera_with_trivial_rig(camera)
            posed = pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image.image_id)
            reconstruction.add_image_with_trivial_frame(posed, pycolmap.Rigid3d(view.cam_from_world))
    finally:
        db.close()
    return reconstruction


def triangulate_known(config: SfmConfig, views: list[View], image_dir: Path, scratch: Path, matcher: str):
    """Sparse points for fixed, known pinhole ``views`` of the images in ``image_dir``.

    Features are extracted with one camera per image, the database cameras are then
    replaced by the known ones (so geometric verification is calibrated), and
    ``pycolmap.triangulate_points`` triangulates with every pose held constant.
    Returns the triangulated ``Reconstruction`` (ids are the database's).
    """
    database = scratch / "database.db"
    names = [v.name for v in views]
    extract_features(config, database, image_dir, names, single_camera=False, camera_model="PINHOLE")
    reconstruction = _set_known_cameras(database, {v.name: v for v in views})
    match_features(config, database, matcher)
    options = incremental_options(config)
    out = scratch / "triangulated"
    out.mkdir(parents=True, exist_ok=True)
    try:
        return pycolmap.triangulate_points(reconstruction, database, image_dir, out, options=options)
    except Exception as exc:
        raise _colmap_error("triangulation", exc) from exc


# --------------------------------------------------------------------------- reports


def database_image_ids(database: Path) -> dict[str, int]:
    """Image id per name in a COLMAP database."""
    db = pycolmap.Database.open(database)
    try:
        return {im.name: im.image_id for im in db.read_all_images()}
    finally:
        db.close()


def database_stats(database: Path) -> dict[str, dict]:
    """Per image name: keypoints, verified pairs and the best pair's inlier count."""
    db = pycolmap.Database.open(database)
    try:
        images = {im.image_id: im.name for im in db.read_all_images()}
        empty = {"verified_pairs": 0, "best_inliers": 0, "best_partner": ""}
        stats = {name: {"keypoints": db.num_keypoints_for_image(iid), **empty} for iid, name in images.items()}
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    finally:
        db.close()
    for pair_id, n in zip(pair_ids, inliers, strict=True):
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        if n <= 0 or a not in images or b not in images:
            continue
        for me, other in ((a, b), (b, a)):
            s = stats[images[me]]
            s["verified_pairs"] += 1
            if n > s["best_inliers"]:
                s["best_inliers"], s["best_partner"] = int(n), images[other]
    return stats


def unregistered_reason(name: str, stats: dict[str, dict], other_models: dict[str, int], min_inliers: int,
                        init_inliers: int | None = None) -> str:
    """Why COLMAP left ``name`` out, as far as the database tells; ``init_inliers``: no
    model exists at all, and starting one needs a pair with this many inliers."""
    s = stats.get(name)
    if s is None:
        return "COLMAP could not read the image"
    if s["keypoints"] == 0:
        return "no SIFT features (blank, blurred or textureless image)"
    if s["verified_pairs"] == 0:
        return f"{s['keypoints']} features but no geometrically verified match with any other photo (no overlap?)"
    if name in other_models:
        return f"registered only in a separate model of {other_models[name]} photos, not connected to the largest"
    if s["best_inliers"] < min_inliers:
        return f"too few verified matches (best: {s['best_inliers']} with {s['best_partner']})"
    if init_inliers is not None:
        best = max(v["best_inliers"] for v in stats.values())
        return (f"no model could be started: no pair of photos had both enough verified matches and enough "
                f"parallax (the best pair of all photos has {best} matches; COLMAP asks for {init_inliers} and "
                "halves that itself before giving up)")
    return (
        f"matched ({s['verified_pairs']} verified pairs, best {s['best_inliers']} inliers with {s['best_partner']}) "
        "but its pose could not be estimated from the 3-D points"
    )


def required_registered(config: SfmConfig, num_images: int) -> int:
    """The fewest registered photos accepted (both thresholds of :class:`SfmConfig`)."""
    return max(config.min_registered, math.ceil(config.min_registered_fraction * num_images - 1e-9))
