"""Colour panels of depth, normal and confidence maps, and figures made of them.

Shared by every stage that writes a picture (``mvgnerf mvs --previews``, ``mvgnerf
confidence --previews``, the comparison report), so one map looks the same everywhere.
Panels are float RGB ``[H, W, 3]`` in ``[0, 1]``. Pixels without an estimate (depth 0,
normal of zero length) are black in every map panel.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mvgnerf.data.images import write_png


def turbo(x: np.ndarray) -> np.ndarray:
    """Google's Turbo colour map (polynomial fit), ``x [...]`` in ``[0, 1]`` to RGB ``[..., 3]``."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    r = 0.13572138 + x * (4.61539260 + x * (-42.66032258 + x * (132.13108234 + x * (-152.94239396 + x * 59.28637943))))
    g = 0.09140261 + x * (2.19418839 + x * (4.84296658 + x * (-14.18503333 + x * (4.27729857 + x * 2.82956604))))
    b = 0.10667330 + x * (12.64194608 + x * (-60.58204836 + x * (110.36276771 + x * (-89.90310912 + x * 27.34824973))))
    return np.clip(np.stack([r, g, b], axis=-1), 0.0, 1.0)


def depth_panel(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """Inverse depth through :func:`turbo` (near = red), between ``lo`` and ``hi`` (default: 2nd/98th percentile)."""
    valid = depth > 0
    out = np.zeros(depth.shape + (3,))
    if not valid.any():
        return out
    if lo is None or hi is None:
        lo, hi = np.percentile(depth[valid], [2.0, 98.0])
    lo, hi = float(lo), float(max(hi, lo * (1 + 1e-6)))
    x = (1.0 / np.clip(depth[valid], lo, hi) - 1.0 / hi) / (1.0 / lo - 1.0 / hi)
    out[valid] = turbo(x)
    return out


def normal_panel(normal: np.ndarray) -> np.ndarray:
    """Camera-frame normals as colour, ``(n_x, -n_y, -n_z) / 2 + 1/2`` (facing the camera = blue)."""
    valid = np.linalg.norm(normal, axis=-1) > 0
    out = (normal * np.array([1.0, -1.0, -1.0]) + 1.0) / 2.0
    return np.where(valid[..., None], out, 0.0)


def confidence_panel(confidence: np.ndarray) -> np.ndarray:
    """Confidence in ``[0, 1]`` as grey levels (white = confident, black = c 0 or no estimate)."""
    c = np.clip(np.nan_to_num(np.asarray(confidence, dtype=np.float64)), 0.0, 1.0)
    return np.repeat(c[..., None], 3, axis=-1)


def compose(panels: list[np.ndarray], gap: int = 4) -> np.ndarray:
    """Panels of equal height side by side with a white ``gap``."""
    H = panels[0].shape[0]
    sep = np.ones((H, gap, 3))
    parts = []
    for k, p in enumerate(panels):
        if k:
            parts.append(sep)
        parts.append(np.repeat(p[..., None], 3, axis=-1) if p.ndim == 2 else p)
    return np.concatenate(parts, axis=1)


def write_preview(path: Path, rgb: np.ndarray, depth: np.ndarray, normal: np.ndarray,
                  extra: list[np.ndarray] | None = None) -> None:
    """image | depth | normal (| extra panels) as one PNG."""
    write_png(path, compose([rgb, depth_panel(depth), normal_panel(normal), *(extra or [])]))
