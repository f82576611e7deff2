"""SfM stage (``mvgnerf sfm``): wall time per step and pose accuracy against calibration.

For each photo set, runs the stage with its defaults (``--poses estimate``) and times
features / matching / mapping / undistortion; where calibrated poses exist
(templeRing's ``templeR_par.txt``, DTU's ``cameras_sphere.npz``, read by
``mvgnerf.data.readers``), evaluates the poses with ``mvgnerf.eval.poses`` (Sim(3)
alignment; centre errors in % of the diameter of the reference camera centres).

``--baseline NAME ...`` also runs plain pycolmap with the same settings (extract, exhaustive
match, incremental map; no checks, no undistortion) to show the stage adds no cost.

``--vs-plain NAME ...`` is the acceptance table of the stage against plain pycolmap with
pycolmap's own defaults (extract, exhaustive match, incremental map, largest model), one
after the other on the same photos: the shared sets, ``temple_ring_1024`` (templeRing with
both limited to 1,024 SIFT features: few features), and the built-in ``turntable``,
``object`` and ``truck`` scenes (generated here, exact cameras). Registered photos,
median and max rotation error and centre error after Sim(3) alignment, wall time.

``--study`` re-maps each calibrated set from the stage's own database (features and
matches fixed) with other camera models and principal-point treatments, to choose
the defaults by measurement.

Targets: templeRing and DTU scan24 register all their photos with a median rotation
error below 0.5 degrees.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402
import pycolmap  # noqa: E402
from common import record, table  # noqa: E402
from PIL import Image  # noqa: E402

from mvgnerf.data.colmap import read_model, views_from_reconstruction  # noqa: E402
from mvgnerf.data.colmap_log import colmap_log  # noqa: E402
from mvgnerf.data.images import list_images  # noqa: E402
from mvgnerf.data.readers import read_poses  # noqa: E402
from mvgnerf.data.workspace import Workspace  # noqa: E402
from mvgnerf.errors import MvgnerfError  # noqa: E402
from mvgnerf.eval.poses import evaluate_poses  # noqa: E402
from mvgnerf.sfm import SfmConfig  # noqa: E402
from mvgnerf.sfm import colmap_steps as steps  # noqa: E402
from mvgnerf.sfm.pipeline import build_estimated, run_sfm  # noqa: E402

# name -> (photo folder, pose reference or None), relative to the data folder
DATASETS = {
    "kermit": ("kermit/images", None),
    "temple_ring": ("temple_ring", "temple_ring/templeR_par.txt"),
    "dtu_scan24": ("dtu_scan24/image", "dtu_scan24"),
}
TARGET_MEDIAN_ROT_DEG = 0.5
SCENES = ("turntable", "object", "truck")  # built-in scenes for --vs-plain (exact cameras)
FEW_FEATURES = {"temple_ring_1024": ("temple_ring", 1024)}  # a shared set with --max-num-features N
VS_PLAIN = ["kermit", "temple_ring", "temple_ring_1024", "dtu_scan24", *SCENES]
VS_HEADER = ["set", "photos", "run", "registered", "rot med deg", "rot max deg", "centre med %", "total s",
             "time / plain", "retries", "principal point"]
STAGE_HEADER = ["photos", "n", "registered", "features s", "matching s", "mapping s", "undistort s", "total s",
                "rot med deg", "rot max deg", "centre med %", "pp (cx, cy) vs calibrated", "target met"]
BOUNDS_ROWS: list[list] = []  # filled by run_stage: scene box vs the calibrated object region
BOUNDS_HEADER = ["photos", "capture", "object points are those", "object / all points", "object points in box %",
                 "all points in box %", "box / object extent (x y z)"]
STUDY_HEADER = ["variant", "registered", "rot med deg", "rot max deg", "centre med %", "centre max %",
                "pp (cx, cy)", "map s"]

# --study variants: (label, camera model, mapper, principal point: fixed | after | during)
VARIANTS = [
    ("SIMPLE_RADIAL, pp fixed (pycolmap default)", "SIMPLE_RADIAL", "incremental", "fixed"),
    ("SIMPLE_RADIAL, pp refined after mapping (mvgnerf default)", "SIMPLE_RADIAL", "incremental", "after"),
    ("SIMPLE_RADIAL, pp refined during mapping", "SIMPLE_RADIAL", "incremental", "during"),
    ("RADIAL, pp refined after mapping", "RADIAL", "incremental", "after"),
    ("OPENCV, pp refined after mapping", "OPENCV", "incremental", "after"),
    ("PINHOLE (fx, fy), pp refined after mapping", "PINHOLE", "incremental", "after"),
    ("SIMPLE_RADIAL, global mapper, pp fixed", "SIMPLE_RADIAL", "global", "fixed"),
    ("SIMPLE_RADIAL, global mapper, pp refined after", "SIMPLE_RADIAL", "global", "after"),
]


def data_root(arg: str | None) -> Path:
    if arg:
        return Path(arg)
    env = os.environ.get("MVGNERF_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"


def pose_errors(views, reference) -> dict:
    r = evaluate_poses(views, reference)
    return {
        "alignment": r["alignment"],
        "registered": f"{r['num_registered']}/{r['num_reference']}",
        "rot_med": r["rotation_error_deg"]["median"],
        "rot_max": r["rotation_error_deg"]["max"],
        "cen_med": 100 * r["center_error"]["median"],
        "cen_max": 100 * r["center_error"]["max"],
        "ok": r["num_registered"] == r["num_reference"] and r["rotation_error_deg"]["median"] < TARGET_MEDIAN_ROT_DEG,
    }


def principal_point(cameras: list[dict]) -> str:
    cam = cameras[0]
    p = cam["params"]
    cx, cy = (p[1], p[2]) if cam["model"].startswith(("SIMPLE", "RADIAL")) else (p[2], p[3])
    return f"({cx:.1f}, {cy:.1f})"


def reference_principal_point(reference) -> str:
    K = reference[0].camera.K
    return f"({K[0, 2]:.1f}, {K[1, 2]:.1f})"


# --------------------------------------------------------------------------- stage runs


TEMPLE_BOX_RE = re.compile(r"\(([-0-9. ]+)\)")


def object_mask(name: str, ref_path: Path, xyz_ref: np.ndarray) -> tuple[np.ndarray, str] | None:
    """Which sparse points ``[N, 3]`` (reference world) lie on the calibrated object ``[N]``.

    templeRing: inside the tight bounding box of its README. DTU: inside the foreground
    mask of every view, and in frame in at least 90 % of the views (the object is in
    every DTU view; far background that leaves the frame is not the object).
    """
    if name == "temple_ring":
        text = (ref_path.parent / "README.txt").read_text()
        lo, hi = (np.array([float(v) for v in m.split()]) for m in TEMPLE_BOX_RE.findall(text)[:2])
        return np.all((xyz_ref >= lo) & (xyz_ref <= hi), axis=1), "inside the calibrated bounding box"
    posed = read_poses(ref_path)
    if not posed.masks:
        return None
    on_object, in_frame = np.ones(len(xyz_ref), bool), np.zeros(len(xyz_ref))
    for view in posed.views:
        with Image.open(posed.masks[view.name]) as im:
            mask = np.asarray(im.convert("L")) > 127  # [H, W]
        uv, z = view.project(xyz_ref)
        j, i = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        ok = (z > 0) & (j >= 0) & (j < mask.shape[1]) & (i >= 0) & (i < mask.shape[0])
        fg = np.zeros(len(xyz_ref), bool)
        fg[ok] = mask[i[ok], j[ok]]
        on_object &= fg | ~ok
        in_frame += ok
    return on_object & (in_frame >= 0.9 * len(posed.views)), "in every foreground mask (in frame in 90% of views)"


def bounds_check(name: str, ws_root: Path, ref_path: Path, alignment: dict) -> list | None:
    """Does the stage's scene box hold the object's sparse points, and how tightly?"""
    ws = Workspace(ws_root)
    xyz = ws.model()[1].xyz  # [N, 3] estimated world
    s, R, t = alignment["scale"], np.array(alignment["rotation"]), np.array(alignment["translation"])
    found = object_mask(name, ref_path, xyz @ (s * R).T + t)
    if found is None:
        return None
    on_object, rule = found
    norm = ws.normalization()
    inside = np.all((xyz >= norm.box_min) & (xyz <= norm.box_max), axis=1)
    obj = xyz[on_object]
    extent = np.percentile(obj, 99, axis=0) - np.percentile(obj, 1, axis=0)  # [3] robust object size
    ratio = (norm.box_max - norm.box_min) / extent
    entry = ws.stage("sfm")["bounds"]
    return [name, entry["capture"], rule, f"{int(on_object.sum())}/{len(xyz)}",
            round(100 * float(inside[on_object].mean()), 2), round(100 * float(inside.mean()), 1),
            " x ".join(f"{v:.2f}" for v in ratio)]


def run_stage(name: str, photos: Path, ref_path: Path | None, work: Path, args) -> tuple[list, Path]:
    config = SfmConfig(images=photos, output=work / name, poses="estimate", keep_database=args.study, seed=0,
                       num_threads=args.threads)
    t0 = time.perf_counter()
    ws = build_estimated(config)  # COLMAP's log goes to the workspace's logs/
    total = time.perf_counter() - t0
    entry = ws.stage("sfm")
    t, reg = entry["timings"], entry["registration"]
    row = [name, reg["readable"], f"{reg['registered']}/{reg['readable']}", t["features"], t["matching"],
           t["mapping"], t["undistortion"], round(total, 2)]
    if ref_path is not None:
        reference = read_poses(ref_path).views
        e = pose_errors(ws.views(), reference)
        pp = f"{principal_point(reg['cameras'])} vs {reference_principal_point(reference)}"
        row += [e["rot_med"], e["rot_max"], e["cen_med"], pp, "yes" if e["ok"] else "NO"]
        check = bounds_check(name, ws.root, ref_path, e["alignment"])
        if check is not None and name not in [r[0] for r in BOUNDS_ROWS]:  # first run of a set only
            BOUNDS_ROWS.append(check)
    else:
        row += ["-", "-", "-", principal_point(reg["cameras"]), "-"]
    return row, ws.root


def plain_pycolmap(photos: Path, work: Path, threads: int, max_num_features: int | None = None,
                   max_image_size: int | None = 1600):
    """pycolmap's own defaults: extract (one shared camera), exhaustive match, incremental
    map. Returns ``(largest model or None, [extract s, match s, map s], number of photos)``."""
    work.mkdir(parents=True)
    database = work / "database.db"
    names = [p.name for p in list_images(photos)]
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    if max_image_size is not None:
        extraction.max_image_size = max_image_size
    if max_num_features is not None:
        extraction.sift.max_num_features = max_num_features
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = threads
    times = []
    with colmap_log(work, "bench"):
        t0 = time.perf_counter()
        pycolmap.extract_features(database, photos, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  extraction_options=extraction)
        times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        pycolmap.match_exhaustive(database, matching_options=matching)
        times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        models = pycolmap.incremental_mapping(database, photos, work, mapping)
        times.append(time.perf_counter() - t0)
    best = max(models.values(), key=lambda r: r.num_reg_images()) if models else None
    return best, times, len(names)


def run_plain_pycolmap(name: str, photos: Path, work: Path, threads: int) -> list:
    """pycolmap's own defaults with the stage's settings: the cost floor of the stage."""
    best, times, n = plain_pycolmap(photos, work, threads)
    return [f"{name} (plain pycolmap)", n, f"{best.num_reg_images() if best else 0}/{n}",
            round(times[0], 3), round(times[1], 3), round(times[2], 3), "-", round(sum(times), 2)]


def fastest(rows: list[list]) -> list:
    """Per-column minimum of the timing columns (3..7) of repeated runs."""
    best = list(rows[0])
    for col in range(3, 8):
        values = [r[col] for r in rows if isinstance(r[col], float)]
        best[col] = min(values) if values else best[col]
    best[0] = f"{best[0]}, best of {len(rows)}" if len(rows) > 1 else best[0]
    return best


def compare_with_plain(name: str, photos: Path, ref_path: Path | None, work: Path, args) -> tuple[list, list, Path]:
    """Plain pycolmap and the stage alternately, ``--repeat`` times (the load of a shared
    machine varies); returns the fastest of each, and the first stage run's row and root."""
    plain, stage, first = [], [], None
    for i in range(args.repeat):
        plain.append(run_plain_pycolmap(name, photos, work / f"plain_{name}_{i}", args.threads))
        row, root = run_stage(name, photos, ref_path, work / f"stage_{i}", args)
        stage.append(row[:8])
        first = first or (row, root)
    return [fastest(plain), fastest(stage)], first[0], first[1]


# --------------------------------------------------------------------------- against plain pycolmap


def vs_plain_inputs(name: str, root: Path, work: Path, args) -> tuple[Path, list, dict]:
    """Photos, reference views (or None) and extra stage settings of a --vs-plain set."""
    if name in SCENES:
        from mvgnerf.scenes.synthetic import SceneConfig, generate_scene

        cached = Path(args.scene_cache) / name if args.scene_cache else work / f"scene_{name}"
        ws = Workspace(cached) if (cached / "manifest.json").is_file() else generate_scene(
            SceneConfig(output=cached, preset=name))
        return ws.images_dir, read_model(ws.gt_dir / "sparse")[0], {}
    base, features = FEW_FEATURES.get(name, (name, None))
    photo_dir, ref_dir = DATASETS[base]
    reference = read_poses(root / ref_dir).views if ref_dir else None
    return root / photo_dir, reference, ({"max_num_features": features} if features else {})


def _accuracy(views, reference) -> list:
    if reference is None or len(views) < 3:
        return ["-", "-", "-"]
    e = pose_errors(views, reference)
    return [e["rot_med"], e["rot_max"], e["cen_med"]]


def principal_point_text(pp: dict) -> str:
    """The stage's principal-point decision in a few words."""
    errors = pp.get("mean_reprojection_error_px")
    if not errors:
        return pp.get("decision", "-")
    gain = 100 * (1 - errors["refined"] / errors["fixed"])
    return f"{pp['decision']} (error {gain:.2f} % lower refined, {pp['shift_px']:.0f} px off centre)"


def _plain_run(name, photos, reference, extra, work: Path, seed: int, args) -> tuple[int, list, float]:
    steps.seed_colmap(seed)  # plain's RANSAC seeded as the stage's
    best, times, _ = plain_pycolmap(photos, work / f"plain_{name}_{seed}", args.threads,
                                    extra.get("max_num_features"), max_image_size=None)
    views = views_from_reconstruction(best) if best is not None else []
    return len(views), _accuracy(views, reference), sum(times)


def _stage_run(name, photos, reference, extra, work: Path, seed: int, args) -> tuple[int, list, float, dict]:
    config = SfmConfig(images=photos, output=work / f"stage_{name}_{seed}", poses="estimate", seed=seed,
                       num_threads=args.threads, min_registered_fraction=0.0, **extra)
    t0 = time.perf_counter()
    try:
        run_sfm(config)  # as the command runs it (settings checked, COLMAP seeded)
        ws = Workspace(config.output)
        reg, views = ws.stage("sfm")["registration"], ws.views()
    except MvgnerfError as exc:  # fewer than 3 photos registered: recorded as such
        print(f"stage failed: {exc}", file=sys.stderr)
        reg, views = {"registered": 0, "retries": [], "principal_point": {"decision": "-"}}, []
    return reg["registered"], _accuracy(views, reference), time.perf_counter() - t0, reg


def _median_runs(runs: list[tuple]) -> tuple[int, list, float]:
    """Fewest registered, median accuracy and time over seeds."""
    acc = [[r[1][k] for r in runs if r[1][k] != "-"] for k in range(3)]
    return (min(r[0] for r in runs), [round(float(np.median(a)), 4) if a else "-" for a in acc],
            float(np.median([r[2] for r in runs])))


def vs_plain(name: str, root: Path, work: Path, args) -> tuple[list[list], dict]:
    """One set: plain pycolmap then the stage, for each of ``--seeds`` seeds; two table
    rows (fewest registered, median errors and time over the seeds) and the verdict."""
    print(f"=== {name}", flush=True)
    photos, reference, extra = vs_plain_inputs(name, root, work, args)
    n = len(list_images(photos))
    plain_runs, stage_runs = [], []
    for seed in range(args.seeds):
        plain_runs.append(_plain_run(name, photos, reference, extra, work, seed, args))
        stage_runs.append(_stage_run(name, photos, reference, extra, work, seed, args))
    plain_n, plain_acc, plain_s = _median_runs(plain_runs)
    stage_n, stage_acc, stage_s = _median_runs([r[:3] for r in stage_runs])
    reg = stage_runs[0][3]
    retries = "; ".join(f"{r['step']}: {r['registered_before']}->{r['registered_after']}"
                        + ("" if r["kept"] else " (not kept)") for r in reg.get("retries", [])) or "none"
    rows = [
        [name, n, "plain pycolmap", f"{plain_n}/{n}", *plain_acc, round(plain_s, 1), 1.0, "-", "fixed"],
        [name, n, "mvgnerf sfm", f"{stage_n}/{n}", *stage_acc, round(stage_s, 1),
         round(stage_s / plain_s, 2), retries, principal_point_text(reg.get("principal_point", {}))],
    ]
    verdict = {"more_or_equal": stage_n >= plain_n}
    if reference is not None and stage_acc[0] != "-":
        p_med, s_med = plain_acc[0], stage_acc[0]
        verdict["rotation"] = p_med == "-" or (s_med <= p_med and (p_med >= 1.0 or s_med < 0.5))
    if plain_n == n:  # plain's first model has every photo
        verdict["time"] = stage_s <= 1.5 * plain_s
    if name == "turntable":
        verdict["turntable"] = stage_n >= 0.9 * n and stage_acc[0] != "-" and stage_acc[0] < 1.0
    print(table(VS_HEADER, rows), verdict, flush=True)
    return rows, verdict


# --------------------------------------------------------------------------- study


def _set_camera_model(database: Path, model: str) -> None:
    """Re-initialise every database camera as ``model`` with the same prior f, cx, cy."""
    db = pycolmap.Database.open(database)
    try:
        for cam in db.read_all_cameras():
            f, cx, cy = cam.mean_focal_length(), cam.principal_point_x, cam.principal_point_y
            params = {"SIMPLE_RADIAL": [f, cx, cy, 0.0], "RADIAL": [f, cx, cy, 0.0, 0.0],
                      "OPENCV": [f, f, cx, cy, 0.0, 0.0, 0.0, 0.0], "PINHOLE": [f, f, cx, cy]}[model]
            new = pycolmap.Camera(model=model, width=cam.width, height=cam.height, params=params,
                                  camera_id=cam.camera_id)
            new.has_prior_focal_length = cam.has_prior_focal_length
            db.update_camera(new)
    finally:
        db.close()


def run_variant(ws_root: Path, photos: Path, reference, index: int, work: Path, threads: int) -> list:
    label, model, mapper, pp = VARIANTS[index]
    tag = f"{ws_root.name}_variant{index}"
    database = work / f"{tag}.db"
    shutil.copy(ws_root / "sfm" / "database.db", database)
    _set_camera_model(database, model)
    config = SfmConfig(images=photos, output=work / "unused", camera_model=model, mapper=mapper, seed=0,
                       refine_principal_point=pp == "after", num_threads=threads)
    t0 = time.perf_counter()
    with colmap_log(work, "bench"):
        if pp == "during":
            options = steps.incremental_options(config)
            options.ba_refine_principal_point = True
            (work / tag).mkdir()
            models = dict(pycolmap.incremental_mapping(database, photos, work / tag, options))
        else:
            models = steps.run_mapper(config, database, photos, work / tag, len(reference))
        _, rec = steps.largest_model(models)
        status = "-"
        if rec is not None:
            rec, status = steps.refine_principal_point(config, rec)
    seconds = time.perf_counter() - t0
    if rec is None:
        return [label, "0", "-", "-", "-", "-", "-", round(seconds, 1)]
    e = pose_errors(views_from_reconstruction(rec), reference)
    cam = next(iter(rec.cameras.values()))
    pp_text = f"({cam.principal_point_x:.1f}, {cam.principal_point_y:.1f})"
    if status.startswith("rejected"):
        pp_text += " (refinement rejected)"
    return [label, e["registered"], e["rot_med"], e["rot_max"], e["cen_med"], e["cen_max"], pp_text, round(seconds, 1)]


# --------------------------------------------------------------------------- main


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--datasets", nargs="+", default=list(DATASETS), choices=list(DATASETS))
    parser.add_argument("--data", default=None, help="shared data folder (default ../shared/data or $MVGNERF_DATA)")
    parser.add_argument("--threads", type=int, default=-1, help="COLMAP threads (-1: all cores)")
    parser.add_argument("--baseline", nargs="*", default=[], choices=list(DATASETS), metavar="NAME",
                        help="also time plain pycolmap with the same settings on these photo sets")
    parser.add_argument("--no-record", action="store_true", help="print only; do not append to RESULTS.md")
    parser.add_argument("--repeat", type=int, default=1, help="--baseline runs per set (fastest reported)")
    parser.add_argument("--study", action="store_true", help="re-map calibrated sets with other camera settings")
    parser.add_argument("--vs-plain", nargs="*", default=None, choices=VS_PLAIN, metavar="NAME",
                        help=f"the acceptance table against plain pycolmap on these sets (none given: {' '.join(VS_PLAIN)})")
    parser.add_argument("--seeds", type=int, default=1,
                        help="--vs-plain: seeds 0..N-1 per set and run; rows give the fewest registered and the "
                        "medians (recorded as sfm-vs-plain-seeds when N > 1)")
    parser.add_argument("--scene-cache", default=None,
                        help="--vs-plain: keep the generated built-in scenes in DIR/NAME and reuse them")
    args = parser.parse_args()
    root = data_root(args.data)
    if args.vs_plain is not None:
        main_vs_plain(args, root)
        return

    rows, baseline_rows, study = [], [], {}
    with tempfile.TemporaryDirectory(prefix="bench_sfm_") as tmp:
        work = Path(tmp)
        for name in args.datasets:
            photo_dir, ref_dir = DATASETS[name]
            photos, ref_path = root / photo_dir, (root / ref_dir if ref_dir else None)
            if not photos.is_dir():
                print(f"skipping {name}: {photos} not found", file=sys.stderr)
                continue
            print(f"=== {name}", flush=True)
            if name in args.baseline:
                pair, row, ws_root = compare_with_plain(name, photos, ref_path, work, args)
                baseline_rows += pair
            else:
                row, ws_root = run_stage(name, photos, ref_path, work, args)
            rows.append(row)
            if args.study and ref_path is not None:
                reference = read_poses(ref_path).views
                study[name] = [run_variant(ws_root, photos, reference, i, work, args.threads)
                               for i in range(len(VARIANTS))]
                print(table(STUDY_HEADER, study[name]), flush=True)

    body = table(STAGE_HEADER, rows)
    body += ("\n\nDefaults of `mvgnerf sfm` (`--poses estimate`): SIMPLE_RADIAL shared camera, exhaustive matching, "
             "incremental mapper, principal point refined in one final bundle adjustment, images at native size "
             "(all are under the 1600 px default). Centre errors are % of the diameter of the calibrated camera "
             f"centres. Target: all photos registered and median rotation error < {TARGET_MEDIAN_ROT_DEG} deg. "
             "`mapping s` includes the registration report and the principal-point refinement.")
    if BOUNDS_ROWS:
        body += ("\n\nScene box (the manifest's normalisation) against the object: sparse points classified with the "
                 "calibration (after the pose alignment), box size over the object's 1-99 % extent per axis of the "
                 "estimated world:\n\n") + table(BOUNDS_HEADER, BOUNDS_ROWS)
    if baseline_rows:
        body += ("\n\nSame settings, plain pycolmap (extract, exhaustive match, incremental map) vs the stage, "
                 "run alternately; `total s` of the stage also covers undistortion and the checks:\n\n")
        body += table(STAGE_HEADER[:8], baseline_rows)
    for name, vrows in study.items():
        body += f"\n\nCamera-model study on {name} (same features and matches; `map s` = mapping + refinement):\n\n"
        body += table(STUDY_HEADER, vrows)
    if args.no_record:
        print(body)
    else:
        record("SfM stage (pycolmap)", body,
               id="sfm-camera-models" if study else "sfm-real")


def main_vs_plain(args, root: Path) -> None:
    rows, verdicts = [], {}
    with tempfile.TemporaryDirectory(prefix="bench_sfm_") as tmp:
        for name in args.vs_plain or VS_PLAIN:
            pair, verdicts[name] = vs_plain(name, root, Path(tmp), args)
            rows += pair
    failed = {k: [c for c, ok in v.items() if not ok] for k, v in verdicts.items()}
    body = table(VS_HEADER, rows)
    body += ("\n\nPlain pycolmap: its own defaults (SIMPLE_RADIAL shared camera, exhaustive matching, incremental "
             "mapper, principal point fixed at the centre), largest model. `mvgnerf sfm`: its defaults, with "
             "`--min-registered-fraction 0` so that a partial model is measured rather than refused. Rotation and "
             "centre errors after Sim(3) alignment to the calibrated or exact cameras (centre: % of the diameter of "
             "the camera centres); kermit has no reference. `temple_ring_1024`: both runs with at most 1,024 SIFT "
             "features per photo. Done when the stage registers at least as many photos everywhere, its median "
             "rotation error is at most plain's (and < 0.5 deg where plain's is < 1 deg), turntable has >= 90 % "
             "registered at < 1 deg, and the stage takes <= 1.5x plain's time where plain's first model has every "
             "photo." + (f" Each run with seeds 0..{args.seeds - 1} (COLMAP's and the stage's): the fewest photos "
                         "registered, the median errors and time over the seeds; retries and principal point of seed 0."
                         if args.seeds > 1 else " One run each, seed 0.")
             + "\n\nCriteria not met: "
             + (", ".join(f"{k}: {', '.join(v)}" for k, v in failed.items() if v) or "none"))
    if args.no_record:
        print(body)
    else:
        title = "SfM against plain pycolmap" + (f", {args.seeds} seeds" if args.seeds > 1 else "")
        record(title, body, id="sfm-vs-plain-seeds" if args.seeds > 1 else "sfm-vs-plain")


if __name__ == "__main__":
    main()
