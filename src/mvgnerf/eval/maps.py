"""Rendered depth and normal maps against ground-truth maps of the same view.

Both depth maps hold world-unit z-depth with 0 for "no estimate"; normals are unit
camera-frame vectors facing the camera (zero length = none), the convention of
:mod:`mvgnerf.data.camera`. Errors are taken over the pixels where the ground truth
has a surface *and* the prediction an estimate; ``coverage`` says how many of the
ground-truth pixels that is. Pooling several views sums their pixels
(:func:`pool_map_errors`), so larger views weigh more, as in a per-pixel mean.
"""

from __future__ import annotations

import numpy as np


def map_errors(
    pred_depth: np.ndarray,  # [H, W]
    gt_depth: np.ndarray,  # [H, W]
    pred_normal: np.ndarray | None = None,  # [H, W, 3]
    gt_normal: np.ndarray | None = None,  # [H, W, 3]
) -> dict:
    """Per-pixel errors of one view, as arrays plus counts (see :func:`pool_map_errors`)."""
    if pred_depth.shape != gt_depth.shape:
        raise ValueError(f"depth maps differ in size: {pred_depth.shape} vs {gt_depth.shape}")
    gt_valid = gt_depth > 0
    both = gt_valid & (pred_depth > 0)
    out = {
        "gt_pixels": int(gt_valid.sum()),
        "abs": np.abs(pred_depth[both] - gt_depth[both]),
        "rel": np.abs(pred_depth[both] - gt_depth[both]) / gt_depth[both],
    }
    if pred_normal is not None and gt_normal is not None:
        nv = both & (np.linalg.norm(pred_normal, axis=-1) > 0.5) & (np.linalg.norm(gt_normal, axis=-1) > 0.5)
        a = pred_normal[nv] / np.linalg.norm(pred_normal[nv], axis=-1, keepdims=True)
        b = gt_normal[nv] / np.linalg.norm(gt_normal[nv], axis=-1, keepdims=True)
        out["angle_deg"] = np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))
    return out


def pool_map_errors(per_view: list[dict]) -> dict:
    """Means and medians over every pixel of every view; ``None`` where nothing is valid."""
    gt_pixels = sum(v["gt_pixels"] for v in per_view)
    abs_err = np.concatenate([v["abs"] for v in per_view]) if per_view else np.zeros(0)
    rel = np.concatenate([v["rel"] for v in per_view]) if per_view else np.zeros(0)
    angles = [v["angle_deg"] for v in per_view if "angle_deg" in v]
    ang = np.concatenate(angles) if angles else np.zeros(0)

    def stat(fn, x):
        return float(fn(x)) if len(x) else None

    return {
        "depth_mae": stat(np.mean, abs_err),
        "depth_rel_median": stat(np.median, rel),
        "depth_within_1pct": stat(lambda x: np.mean(x < 0.01), rel),
        "normal_deg": stat(np.mean, ang),
        "normal_median_deg": stat(np.median, ang),
        "coverage": len(abs_err) / gt_pixels if gt_pixels else None,
    }
