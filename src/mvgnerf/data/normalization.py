"""The similarity from world units to the NeRF's frame, kept in the workspace.

``nerf_from_world`` maps ``x_nerf = scale * (x_world - center)``. The scene box
``[box_min, box_max]`` (world units) lands inside ``[-1, 1]^3``. Meshes and metrics
are mapped back with :meth:`Normalization.world_from_nerf_points`.

Cameras follow the points: with ``cam_from_world = [R | t]``,
``cam_from_nerf = [R | scale * (R @ center + t)]``, i.e. the camera frame is scaled
by ``scale`` too, so z-depths in the NeRF frame are ``scale`` times the world ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Normalization:
    center: np.ndarray  # [3] world
    scale: float  # NeRF units per world unit
    box_min: np.ndarray  # [3] world
    box_max: np.ndarray  # [3] world

    def __post_init__(self) -> None:
        for name in ("center", "box_min", "box_max"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(3))
        if not self.scale > 0:
            raise ValueError(f"normalisation scale must be positive, got {self.scale}")

    @staticmethod
    def from_box(box_min: np.ndarray, box_max: np.ndarray) -> "Normalization":
        """Centre the box and scale its largest half-extent to 1."""
        box_min = np.asarray(box_min, dtype=np.float64)
        box_max = np.asarray(box_max, dtype=np.float64)
        half = float(np.max(box_max - box_min)) / 2.0
        if not half > 0:
            raise ValueError("scene box is empty")
        return Normalization((box_min + box_max) / 2.0, 1.0 / half, box_min, box_max)

    @staticmethod
    def from_points(
        points: np.ndarray,  # [N, 3]
        percentiles: tuple[float, float] = (1.0, 99.0),
        margin: float = 0.1,
    ) -> "Normalization":
        """A box robust to outliers: per-axis percentiles, grown by ``margin`` of its size."""
        lo = np.percentile(points, percentiles[0], axis=0)
        hi = np.percentile(points, percentiles[1], axis=0)
        pad = margin * (hi - lo)
        return Normalization.from_box(lo - pad, hi + pad)

    @property
    def half_extent(self) -> np.ndarray:
        """The scene box's half-extents in NeRF units, ``[3]`` (the largest is 1)."""
        return (self.box_max - self.box_min) / 2.0 * self.scale

    @property
    def matrix(self) -> np.ndarray:
        """``nerf_from_world`` as a ``[4, 4]`` homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] *= self.scale
        m[:3, 3] = -self.scale * self.center
        return m

    def nerf_from_world_points(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, dtype=np.float64) - self.center) * self.scale

    def world_from_nerf_points(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=np.float64) / self.scale + self.center

    def cam_from_nerf(self, cam_from_world: np.ndarray) -> np.ndarray:
        R, t = cam_from_world[:, :3], cam_from_world[:, 3]
        return np.concatenate([R, (self.scale * (R @ self.center + t))[:, None]], axis=1)

    def to_dict(self) -> dict:
        return {
            "center": self.center.tolist(),
            "scale": self.scale,
            "box_min": self.box_min.tolist(),
            "box_max": self.box_max.tolist(),
            "nerf_from_world": self.matrix.tolist(),
        }

    @staticmethod
    def from_dict(d: dict) -> "Normalization":
        return Normalization(np.array(d["center"]), float(d["scale"]), np.array(d["box_min"]), np.array(d["box_max"]))
