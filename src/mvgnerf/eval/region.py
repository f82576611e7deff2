"""Evaluation regions: which points count, so that the background does not decide a score.

* :class:`BoxRegion`: an axis-aligned box in world units, by default the scene box of
  the workspace normalisation (``manifest["normalization"]["box_min" / "box_max"]``).
* :class:`MaskRegion`: the visual hull of foreground masks: a point counts when it
  projects inside at least ``min_views`` images and, in *every* image it projects
  into, onto a foreground pixel of the mask dilated by ``dilate_px`` (the dilation
  forgives calibration error and the mask's own border).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import binary_dilation

from mvgnerf.data.camera import View
from mvgnerf.errors import MvgnerfError


@dataclass(frozen=True)
class BoxRegion:
    box_min: np.ndarray  # [3] world
    box_max: np.ndarray  # [3] world

    def __post_init__(self) -> None:
        lo = np.asarray(self.box_min, dtype=np.float64).reshape(3)
        hi = np.asarray(self.box_max, dtype=np.float64).reshape(3)
        if not np.all(hi > lo):
            raise MvgnerfError(f"evaluation box is empty: min {lo.tolist()}, max {hi.tolist()}")
        object.__setattr__(self, "box_min", lo)
        object.__setattr__(self, "box_max", hi)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """``[N]`` bool for points ``[N, 3]``."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.all((p >= self.box_min) & (p <= self.box_max), axis=1)

    def describe(self) -> dict:
        return {"type": "box", "box_min": self.box_min.tolist(), "box_max": self.box_max.tolist()}

    @property
    def size(self) -> float:
        """Largest side of the box: the length that default distance thresholds scale with."""
        return float(np.max(self.box_max - self.box_min))


@dataclass(frozen=True)
class MaskRegion:
    views: list[View]
    masks: dict[str, np.ndarray]  # view name -> bool [H, W]
    dilate_px: int = 0
    min_views: int = 1
    _dilated: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        for v in self.views:
            m = self.masks.get(v.name)
            if m is None:
                continue
            if m.shape != (v.camera.height, v.camera.width):
                raise MvgnerfError(
                    f"mask of {v.name} is {m.shape[1]}x{m.shape[0]}, the camera is {v.camera.width}x{v.camera.height}"
                )
            self._dilated[v.name] = binary_dilation(m, iterations=self.dilate_px) if self.dilate_px > 0 else m
        if not self._dilated:
            raise MvgnerfError("none of the views has a mask: the mask region is undefined")

    def contains(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        seen = np.zeros(len(p), dtype=np.int64)
        keep = np.ones(len(p), dtype=bool)
        for v in self.views:
            mask = self._dilated.get(v.name)
            if mask is None:
                continue
            uv, z = v.project(p)
            col, row = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)  # pixel (j, i)
            inside = (z > 0) & (col >= 0) & (col < mask.shape[1]) & (row >= 0) & (row < mask.shape[0])
            fg = np.zeros(len(p), dtype=bool)
            fg[inside] = mask[row[inside], col[inside]]
            seen += inside
            keep &= ~inside | fg
        return keep & (seen >= self.min_views)

    def describe(self) -> dict:
        return {"type": "masks", "views": len(self._dilated), "dilate_px": self.dilate_px, "min_views": self.min_views}
