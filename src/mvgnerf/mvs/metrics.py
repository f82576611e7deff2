"""Accuracy of depth and normal maps against a synthetic scene's exact ground truth.

Pixel classes come from ``gt/object_ids`` and ``manifest["scene"]["objects"]``:
*textured* pixels show an object whose tags include neither ``textureless`` nor
``shiny`` (the ground counts; the background, id 0, never does); *foreground* is
``gt/masks`` (every object but the ground). Metrics:

* ``within_1pct``: among textured pixels with an estimate, the fraction with
  ``|z - z_gt| / z_gt < 0.01`` (also ``within_5pct``, ``median_rel_error``);
* ``median_normal_deg``: median angle between estimated and true normals there;
* ``completeness``: estimated pixels over foreground pixels (``completeness_textured``:
  over textured pixels);
* ``background_valid``: fraction of background pixels (no surface) given a depth;
* ``completeness_textureless``, ``within_5pct_textureless``: the same two over the
  pixels of objects tagged ``textureless`` (where the planar fill of
  :mod:`mvgnerf.mvs.planar` works).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mvgnerf.data.arrays import read_array, resample_nearest
from mvgnerf.data.images import read_mask
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError

UNMATCHABLE_TAGS = ("textureless", "shiny")


def textured_ids(objects: dict) -> list[int]:
    """Object ids whose tags mark none of :data:`UNMATCHABLE_TAGS`."""
    return [int(i) for i, o in objects.items() if not set(o.get("tags", ())) & set(UNMATCHABLE_TAGS)]


def depth_metrics(
    depth: np.ndarray,  # [H, W] estimate, 0 = none
    normal: np.ndarray,  # [H, W, 3]
    gt_depth: np.ndarray,  # [H, W], 0 = no surface
    gt_normal: np.ndarray,  # [H, W, 3]
    object_ids: np.ndarray,  # [H, W] uint8
    foreground: np.ndarray,  # [H, W] bool
    objects: dict,
) -> dict:
    """The metrics of the module docstring for one image (plus the pixel counts behind them)."""
    valid = depth > 0
    textured = np.isin(object_ids, textured_ids(objects)) & (gt_depth > 0)
    sel = textured & valid
    rel = np.abs(depth[sel] - gt_depth[sel]) / gt_depth[sel]
    cos = np.clip((normal[sel] * gt_normal[sel]).sum(-1) / np.maximum(np.linalg.norm(normal[sel], axis=-1), 1e-12),
                  -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    background = object_ids == 0
    plain = np.isin(object_ids, [int(i) for i, o in objects.items() if "textureless" in o.get("tags", ())])
    plain &= gt_depth > 0
    plain_sel = plain & valid
    plain_rel = np.abs(depth[plain_sel] - gt_depth[plain_sel]) / gt_depth[plain_sel]
    nan = float("nan")
    return {
        "within_1pct": float(np.mean(rel < 0.01)) if sel.any() else nan,
        "within_5pct": float(np.mean(rel < 0.05)) if sel.any() else nan,
        "median_rel_error": float(np.median(rel)) if sel.any() else nan,
        "median_normal_deg": float(np.median(angle)) if sel.any() else nan,
        "completeness": float(valid[foreground].mean()) if foreground.any() else nan,
        "completeness_textured": float(valid[textured].mean()) if textured.any() else nan,
        "background_valid": float(valid[background].mean()) if background.any() else nan,
        "completeness_textureless": float(plain_sel.sum() / plain.sum()) if plain.any() else nan,
        "within_5pct_textureless": float(np.mean(plain_rel < 0.05)) if plain_sel.any() else nan,
        "n_textured_valid": int(sel.sum()),
        "n_foreground": int(foreground.sum()),
        "n_textureless": int(plain.sum()),
        "n_textureless_valid": int(plain_sel.sum()),
    }


def load_ground_truth(ws: Workspace, name: str, size: tuple[int, int] | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
    """``gt_depth, gt_normal, object_ids, foreground, objects`` of image ``name`` of a synthetic
    workspace; ``size = (H, W)``: sampled at the pixel centres of maps of that size (nearest)."""
    from PIL import Image

    gt = ws.gt_dir
    stem = Path(name).stem
    path = ws.gt_depth_map_path(name)
    if not path.exists():
        raise MvgnerfError(f"{ws.root} has no ground truth for {name}", hint="use a workspace from `mvgnerf scene`")
    with Image.open(gt / "object_ids" / f"{stem}.png") as im:
        ids = np.asarray(im)
    objects = ws.read_manifest().get("scene", {}).get("objects", {})
    maps = (read_array(path), read_array(ws.gt_normal_map_path(name)), ids, read_mask(gt / "masks" / f"{stem}.png"))
    if size is not None:
        maps = tuple(resample_nearest(m, *size) for m in maps)
    return (*maps, objects)


def summarize(per_image: list[dict]) -> dict:
    """Pixel-weighted means over images of the ratio metrics, medians of the medians."""
    if not per_image:
        return {}
    w = np.array([m["n_textured_valid"] for m in per_image], dtype=np.float64)
    f = np.array([m["n_foreground"] for m in per_image], dtype=np.float64)
    out = {}
    for key in ("within_1pct", "within_5pct"):
        vals = np.array([m[key] for m in per_image])
        ok = np.isfinite(vals)
        out[key] = float((vals[ok] * w[ok]).sum() / max(w[ok].sum(), 1))
    vals = np.array([m["completeness"] for m in per_image])
    ok = np.isfinite(vals)
    out["completeness"] = float((vals[ok] * f[ok]).sum() / max(f[ok].sum(), 1))
    n_plain = np.array([m.get("n_textureless", 0) for m in per_image], dtype=np.float64)
    n_plain_valid = np.array([m.get("n_textureless_valid", 0) for m in per_image], dtype=np.float64)
    vals = np.array([m.get("within_5pct_textureless", float("nan")) for m in per_image])
    ok = np.isfinite(vals)
    out["completeness_textureless"] = float(n_plain_valid.sum() / n_plain.sum()) if n_plain.sum() else float("nan")
    out["within_5pct_textureless"] = (float((vals[ok] * n_plain_valid[ok]).sum() / n_plain_valid[ok].sum())
                                      if n_plain_valid[ok].sum() else float("nan"))
    for key in ("median_normal_deg", "median_rel_error", "completeness_textured", "background_valid"):
        vals = np.array([m[key] for m in per_image])
        out[key] = float(np.nanmedian(vals)) if np.isfinite(vals).any() else float("nan")
    return out
