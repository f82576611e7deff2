"""Does the MVG-NeRF confidence rank depth errors well? (``mvgnerf confidence``)

On a workspace with ground truth (the built-in scene), compares each training pixel's
confidence ``c`` with its depth error ``|D - D_gt| / D_gt``:

* the mean error per confidence decile (most confident first), which must rise;
* the Spearman correlation between ``c`` and the error (should be negative);
* the sparsification curve (mean error of the pixels left after removing the fraction
  ``f`` least confident) against the oracle (removing the largest errors first) and a
  random order, and AUSE = area between the curve and the oracle's (lower is better;
  random ranking gives AUSE_random);
* the mean confidence (and error) on textureless, shiny, thin, textured objects and the
  ground, from the scene's object tags.

Depth maps, two sources:

* default, ``--depth synthetic``: **not MVS**. The ground-truth depth of every training
  image corrupted independently per view by a synthetic error model (noise, smooth
  low-frequency distortion, clustered outliers and holes, much stronger on textureless
  and shiny objects; shiny outliers lie *behind* the surface, like reflections), written
  into a scratch copy of the workspace. Results are labelled as such in RESULTS.md.
* ``--depth mvs --workspace WS``: the real MVS depth maps in WS/stereo/depth_maps (from
  ``mvgnerf mvs``) with WS/gt/ ground truth; the confidence maps in WS are reused if
  present (``--recompute`` to recompute them with this script's settings).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import zoom
from scipy.stats import spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table  # noqa: E402

from mvgnerf.confidence import ConfidenceConfig, compute_confidence, read_confidence  # noqa: E402
from mvgnerf.confidence.inputs import resolve_depth_kind  # noqa: E402
from mvgnerf.data.arrays import read_array, write_array  # noqa: E402
from mvgnerf.data.atomic import atomic_write_text  # noqa: E402
from mvgnerf.data.images import read_image  # noqa: E402
from mvgnerf.data.workspace import Workspace  # noqa: E402
from mvgnerf.scenes.synthetic import SceneConfig, generate_scene  # noqa: E402

# The synthetic error model: per object class, (white noise σ, smooth distortion σ,
# outlier fraction, outlier offset range, hole fraction); offsets relative to depth.
ERROR_MODEL = {
    "textured": (0.001, 0.002, 0.02, (-0.10, 0.10), 0.02),
    "ground": (0.001, 0.002, 0.03, (-0.10, 0.10), 0.03),
    "thin": (0.003, 0.005, 0.15, (-0.30, 0.30), 0.15),
    "textureless": (0.006, 0.020, 0.30, (-0.20, 0.20), 0.25),
    "shiny": (0.006, 0.020, 0.40, (0.05, 0.50), 0.20),  # reflections: too far
}
CLASSES = ["textured", "ground", "thin", "textureless", "shiny"]


def object_classes(manifest: dict) -> dict[int, str]:
    """Object id -> one class from its tags (untagged objects are "textured")."""
    out = {}
    for k, o in manifest["scene"]["objects"].items():
        tags = o["tags"]
        out[int(k)] = next((c for c in ("shiny", "textureless", "thin", "ground") if c in tags), "textured")
    return out


def read_ids(ws: Workspace, name: str) -> np.ndarray:
    return np.round(read_image(ws.gt_dir / "object_ids" / f"{Path(name).stem}.png")[..., 0] * 255).astype(int)


def class_map(ids: np.ndarray, classes: dict[int, str]) -> np.ndarray:
    """Per-pixel class names ("sky" for the background) from object ids."""
    lut = np.array(["sky"] * 256, dtype=object)
    for i, name in classes.items():
        lut[i] = name
    return lut[ids].astype(str)


def smooth_field(rng, shape, cells=(6, 8)) -> np.ndarray:
    """A unit-variance random field varying over ~1/8 of the image (bilinear upsampling)."""
    coarse = rng.standard_normal(cells)
    f = zoom(coarse, (shape[0] / cells[0], shape[1] / cells[1]), order=1, mode="nearest")[: shape[0], : shape[1]]
    return (f - f.mean()) / (f.std() + 1e-12)


def corrupt(gt: np.ndarray, cls: np.ndarray, rng) -> np.ndarray:
    """Apply ERROR_MODEL to one ground-truth depth map; cls holds class names per pixel."""
    H, W = gt.shape
    d = gt.astype(np.float64).copy()
    white, smooth = rng.standard_normal((H, W)), smooth_field(rng, (H, W))
    clump, clump2, offset_field = smooth_field(rng, (H, W), (12, 16)), smooth_field(rng, (H, W), (12, 16)), rng.random((H, W))
    holes = np.zeros((H, W), dtype=bool)
    for name, (s_white, s_smooth, p_out, (lo, hi), p_hole) in ERROR_MODEL.items():
        m = (cls == name) & (gt > 0)
        if not m.any():
            continue
        d[m] *= 1 + s_white * white[m] + s_smooth * smooth[m]
        # clustered outliers: the fraction p_out of this class's pixels where a smooth field is highest
        out = m & (clump >= np.quantile(clump[m], 1 - p_out))
        d[out] = gt[out] * (1 + lo + (hi - lo) * offset_field[out])
        holes |= m & (clump2 >= np.quantile(clump2[m], 1 - p_hole))
    d[holes | (gt <= 0)] = 0
    return d.astype(np.float32)


def write_patch_match_cfg(ws: Workspace, train: list[str], num_sources: int) -> None:
    """Sources per image: the training views sharing the most sparse points (like COLMAP's __auto__)."""
    views, points = ws.model()
    index = {v.name: i for i, v in enumerate(views)}
    covis = np.zeros((len(views), len(views)), dtype=np.int64)
    for track in points.tracks:
        ids = sorted({vi for vi, _, _ in track})
        for a in ids:
            for b in ids:
                covis[a, b] += 1
    lines = []
    for ref in train:
        others = [s for s in train if s != ref]
        others.sort(key=lambda s: -covis[index[ref], index[s]])
        lines += [ref, ", ".join(others[:num_sources])]
    atomic_write_text(ws.stereo_dir / "patch-match.cfg", "\n".join(lines) + "\n")


def prepare_synthetic(src: Workspace, dst: Path, seed: int, num_sources: int) -> Workspace:
    """A scratch copy of ``src`` (no images) with corrupted GT depth as its MVS depth maps."""
    shutil.copytree(src.root, dst, ignore=shutil.ignore_patterns("images", "stereo", "mesh.ply", "points.ply"))
    ws = Workspace(dst)
    classes = object_classes(ws.read_manifest())
    rng = np.random.default_rng(seed)
    train = list(ws.split().train)
    for name in train:
        gt = read_array(ws.gt_dir / "depth_maps" / f"{name}.bin")
        ids = read_ids(ws, name)
        cls = class_map(ids, classes)
        write_array(ws.depth_map_path(name, "geometric"), corrupt(gt, cls, rng))
    write_patch_match_cfg(ws, train, num_sources)
    return ws


def gather(ws: Workspace, kind: str):
    """Per pixel with depth (and GT): confidence, relative depth error, class; and counts."""
    classes = object_classes(ws.read_manifest())
    cs, errs, cls = [], [], []
    no_gt = 0
    for name in ws.split().train:
        p = ws.depth_map_path(name, kind)
        if not p.exists():
            continue
        d = read_array(p)
        gt = read_array(ws.gt_dir / "depth_maps" / f"{name}.bin")
        ids = read_ids(ws, name)
        if gt.shape != d.shape:  # MVS at reduced resolution: nearest GT pixel centre
            ii = ((np.arange(d.shape[0]) + 0.5) * gt.shape[0] / d.shape[0]).astype(int)
            jj = ((np.arange(d.shape[1]) + 0.5) * gt.shape[1] / d.shape[1]).astype(int)
            gt, ids = gt[np.ix_(ii, jj)], ids[np.ix_(ii, jj)]
        c = read_confidence(ws, name)
        m = (d > 0) & (gt > 0)
        no_gt += int(((d > 0) & (gt <= 0)).sum())
        cs.append(c[m])
        errs.append(np.abs(d[m] - gt[m]) / gt[m])
        cls.append(class_map(ids, classes)[m])
    return np.concatenate(cs).astype(np.float64), np.concatenate(errs).astype(np.float64), np.concatenate(cls), no_gt


def sparsification(c: np.ndarray, err: np.ndarray, seed: int, steps: int = 100):
    """Mean error left after removing the fraction f least confident (ties broken at random)."""
    rng = np.random.default_rng(seed)
    n = len(c)
    perm = rng.permutation(n)
    by_conf = perm[np.argsort(-c[perm], kind="stable")]  # most confident first
    by_err = np.argsort(err, kind="stable")  # oracle: smallest error first
    fractions = np.arange(steps) / steps
    keep = np.maximum(1, np.round((1 - fractions) * n).astype(int))

    def curve(order):
        csum = np.cumsum(err[order])
        return csum[keep - 1] / keep

    conf, oracle = curve(by_conf), curve(by_err)
    rand = np.full(steps, err.mean())
    ause = float(np.trapezoid(conf - oracle, fractions))
    ause_random = float(np.trapezoid(rand - oracle, fractions))
    return fractions, conf, oracle, ause, ause_random


def deciles(c: np.ndarray, err: np.ndarray, seed: int) -> list[tuple[float, float, float]]:
    """(mean c, mean error, median error) per tenth of the pixels, most confident first."""
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(c))
    order = perm[np.argsort(-c[perm], kind="stable")]
    return [(float(c[b].mean()), float(err[b].mean()), float(np.median(err[b]))) for b in np.array_split(order, 10)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--depth", choices=["synthetic", "mvs"], default="synthetic",
                        help="synthetic: GT corrupted by the error model (NOT MVS); mvs: the workspace's real MVS maps")
    parser.add_argument("--workspace", type=Path, default=None,
                        help="workspace with gt/ (required for --depth mvs); default: generate the built-in scene")
    parser.add_argument("--preset", choices=["object", "truck"], default="object")
    parser.add_argument("--num-views", type=int, default=24)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--num-sources", type=int, default=10, help="synthetic: sources per image in patch-match.cfg")
    parser.add_argument("--k", type=int, default=4)
    parser.add_argument("--min-valid", type=int, default=1)
    parser.add_argument("--sampling", choices=["bilinear", "nearest"], default="bilinear")
    parser.add_argument("--recompute", action="store_true", help="mvs: recompute WS's confidence maps")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-record", action="store_true", help="print only; do not append to RESULTS.md")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.depth == "mvs" and args.workspace is None:
        parser.error("--depth mvs needs --workspace WS (a workspace with MVS depth maps and gt/)")

    with tempfile.TemporaryDirectory(prefix="bench-confidence-") as tmp:
        t0 = time.perf_counter()
        if args.workspace is None:
            src = generate_scene(SceneConfig(output=Path(tmp) / "scene", preset=args.preset, num_views=args.num_views,
                                             width=args.width, height=args.height))
            scene_s = time.perf_counter() - t0
        else:
            src, scene_s = Workspace(args.workspace), 0.0
        if not (src.gt_dir / "depth_maps").is_dir():
            sys.exit(f"error: {src.root} has no gt/depth_maps (ground truth is needed; use a built-in scene)")
        config = dict(k=args.k, min_valid=args.min_valid, sampling=args.sampling)
        if args.depth == "synthetic":
            ws = prepare_synthetic(src, Path(tmp) / "bench", args.seed, args.num_sources)
            t1 = time.perf_counter()
            result = compute_confidence(ConfidenceConfig(ws.root, **config))
            conf_s = time.perf_counter() - t1
        else:
            ws = src
            entry = ws.stage("confidence")
            if entry is None or args.recompute:
                t1 = time.perf_counter()
                result = compute_confidence(ConfidenceConfig(ws.root, overwrite=True, **config))
                conf_s = time.perf_counter() - t1
            else:
                result, conf_s = entry, float(entry["seconds"])
                config = {k: entry["config"].get(k) for k in config}
            if result.get("mode") != "reprojection":
                sys.exit("error: the workspace's confidence maps are not --mode reprojection; pass --recompute")
        kind = resolve_depth_kind(ws, list(ws.split().train), "auto")
        manifest = ws.read_manifest()
        c, err, cls, no_gt = gather(ws, kind)

    rho = float(spearmanr(c, err).statistic)
    fractions, curve, oracle, ause, ause_random = sparsification(c, err, args.seed)
    dec = deciles(c, err, args.seed)
    rises = sum(dec[i + 1][1] > dec[i][1] for i in range(9))

    scene = manifest.get("scene", {})
    if args.depth == "synthetic":
        label = "SYNTHETIC depth error model on ground truth -- NOT MVS results"
    elif "mvs" in manifest.get("stages", {}):
        label = f"real MVS depth maps ({kind}, from the workspace's `mvgnerf mvs` stage)"
    else:  # never call maps of unknown origin MVS results
        label = f"{kind} depth maps in {ws.root}/stereo of UNKNOWN origin (the manifest records no `mvs` stage)"
    n_train = len(manifest["split"]["train"])
    lines = [
        f"**Depth maps: {label}.** Scene: {scene.get('preset', '?')} preset, {n_train} training views"
        + (f" of {args.num_views} at {args.width}x{args.height}" if args.workspace is None else f" ({ws.root})")
        + f"; confidence k={config['k']}, min_valid={config['min_valid']}, sampling={config['sampling']}"
        + (f", {args.num_sources} sources per image by shared sparse points" if args.depth == "synthetic" else "")
        + ".",
        "",
        table(["metric", "value"], [
            ["pixels (depth and GT)", len(c)],
            ["pixels with depth but no GT surface (left out)", no_gt],
            ["ē (px²)", float(result["e_bar"])],
            ["mean relative depth error", float(err.mean())],
            ["Spearman ρ(c, error)", rho],
            ["AUSE (mean rel. error)", ause],
            ["AUSE of a random order", ause_random],
            ["AUSE / random", ause / ause_random if ause_random > 0 else float("nan")],
            ["deciles whose error rises over the previous one", f"{rises} / 9"],
            ["confidence stage s", round(conf_s, 2)],
        ] + ([["scene generation s", round(scene_s, 2)]] if scene_s else [])),
        "",
        "Mean error per confidence decile (most confident tenth first):",
        "",
        table(["decile", "mean c", "mean rel. error", "median rel. error"],
              [[i + 1, *d] for i, d in enumerate(dec)]),
        "",
        "Sparsification (mean rel. error left after removing the fraction f least confident):",
        "",
        table(["f", "by confidence", "oracle", "random"],
              [[f"{f:.1f}", float(curve[i]), float(oracle[i]), float(err.mean())]
               for i, f in enumerate(fractions) if i % 10 == 0] + [["0.95", float(curve[95]), float(oracle[95]), float(err.mean())]]),
        "",
        "By object class (scene tags; 'textured' = untagged objects):",
        "",
        table(["class", "pixels", "mean c", "mean rel. error", "fraction with error > 1%"],
              [[k, int((cls == k).sum()), float(c[cls == k].mean()), float(err[cls == k].mean()),
                float((err[cls == k] > 0.01).mean())] for k in CLASSES if (cls == k).any()]),
    ]
    if args.depth == "synthetic":
        lines += ["", "Error model per class (relative to depth; independent per view): "
                  + "; ".join(f"{k}: noise {w}, smooth {s}, outliers {p:.0%} in [{lo:+.2f}, {hi:+.2f}], holes {h:.0%}"
                              for k, (w, s, p, (lo, hi), h) in ERROR_MODEL.items()) + "."]
    body = "\n".join(lines)
    origin = "MVS" if "real MVS" in label else "depth of unknown origin, not known to be MVS"
    title = "Confidence ranking (" + ("synthetic error model, NOT MVS" if args.depth == "synthetic" else origin) + ")"
    if args.no_record:
        print(f"\n## {title}\n\n{body}")
    else:
        depth_id = "synthetic" if args.depth == "synthetic" else "mvs" if origin == "MVS" else "unknown-depth"
        suffix = f"-min-valid-{config['min_valid']}" if config.get("min_valid") not in (None, 1) else ""
        record(title, body, id=f"confidence-{depth_id}{suffix}")


if __name__ == "__main__":
    main()
