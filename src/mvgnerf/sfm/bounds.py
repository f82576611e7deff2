"""Robust scene bounds from sparse points and cameras: the box the NeRF normalises to.

Conventions: world units of the workspace, ``cam_from_world`` ``[3, 4]`` with OpenCV
axes (the optical axis of a camera is the third row of ``R``), pinhole cameras.

The sparse points of SfM hold the scene but also background (walls, the floor, the
sky) and a few outliers. The box must hold what the cameras look at:

1. **Capture type.** The optical axes' least-squares meeting point ``p*`` is well
   defined when the axes spread (the smallest eigenvalue of
   ``mean_i (I - d_i d_i^T)`` is at least :data:`MIN_AXIS_SPREAD`) and lies in front
   of nearly all cameras: an *object-centred* capture (ring, dome, arc). Otherwise
   the cameras look roughly the same way: *forward-facing*.
2. **Points the cameras look at.** A point is kept when it lies inside the view
   frustum (in front, projecting into the image) of at least half the cameras.
   Object-centred: also within ``r`` of ``p*``, with ``r`` the median distance of the
   cameras to ``p*`` (the object is inside the ring, never farther than the
   cameras). Forward-facing: also no deeper than :data:`FAR_DEPTH_FACTOR` times the
   median depth of the kept points (far background, the sky).
3. **Box.** Per-axis percentiles (1 %, 99 %) of the kept points, grown by 10 % of its
   size (:meth:`Normalization.from_points`).

A sphere hint from the pose source (NeuS' ``scale_mat`` sphere: the dataset's own region
of interest) bounds the box: with at least :data:`MIN_POINTS` sparse points inside the
sphere, the box is theirs (steps 2-3 on those points), cut to the sphere's box; otherwise
it is the sphere's box. Such spheres are drawn generously (DTU's holds the table around
the object and much air), and a box that large left the field with a fraction of the
resolution on the object and room for floaters. Without points, an object-centred box is centred on
``p*`` with the half-size of an object that fills the (wider) field of view at distance
``r``; a forward-facing one without points is only a rough guess (a warning says so).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from mvgnerf.data.camera import View
from mvgnerf.data.normalization import Normalization

MIN_AXIS_SPREAD = 0.03  # ~10 degrees of spread between the optical axes
MIN_FRONT_FRACTION = 0.9  # share of cameras that must have p* in front of them
MIN_FRUSTUM_FRACTION = 0.5  # a kept point is inside this share of the view frusta
FAR_DEPTH_FACTOR = 3.0  # forward-facing: points deeper than this x the median depth are background
MIN_POINTS = 20  # fewer kept points than this: relax the filters
MAX_POINTS = 50_000  # bounds from a seeded random subset of larger point sets...
MAX_VIEW_POINTS = 20_000_000  # ... small enough that views x points stays ~200 MB
PERCENTILES = (1.0, 99.0)
MARGIN = 0.1


@dataclass
class SceneBounds:
    normalization: Normalization
    capture: str  # "object" | "forward"
    method: str  # how the box was found (for the manifest)
    points_used: int
    fraction_inside: float  # share of all sparse points inside the box (NaN without points)
    convergence: np.ndarray | None  # [3] p*, object-centred captures only

    def to_dict(self) -> dict:
        return {
            "capture": self.capture,
            "method": self.method,
            "points_used": self.points_used,
            "fraction_of_points_inside": None if np.isnan(self.fraction_inside) else round(self.fraction_inside, 4),
            "convergence_point": None if self.convergence is None else self.convergence.tolist(),
        }


# --------------------------------------------------------------------------- cameras


def camera_axes(views: list[View]) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres ``[V, 3]`` and unit optical axes ``[V, 3]`` in world coordinates."""
    centers = np.stack([v.center for v in views])
    axes = np.stack([v.R[2] for v in views])  # the camera z axis is R's third row
    return centers, axes / np.linalg.norm(axes, axis=1, keepdims=True)


def axes_convergence(centers: np.ndarray, axes: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares meeting point ``[3]`` of the optical axes and their spread.

    Minimises ``sum_i |(I - d_i d_i^T)(p - c_i)|^2``. The spread is the smallest
    eigenvalue of ``mean_i (I - d_i d_i^T)``: 0 for parallel axes, up to 2/3.
    """
    proj = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]  # [V, 3, 3]
    A = proj.mean(axis=0)  # [3, 3]
    b = np.einsum("vij,vj->i", proj, centers) / len(centers)  # [3]
    spread = float(np.linalg.eigvalsh(A)[0])
    point = np.linalg.lstsq(A, b, rcond=None)[0]
    return point, spread


def half_fov(view: View) -> float:
    """Half the larger field-of-view angle (radians) of a pinhole view."""
    cam = view.camera
    return float(max(np.arctan2(cam.width / 2, cam.fx), np.arctan2(cam.height / 2, cam.fy)))


# --------------------------------------------------------------------------- points


def frustum_fraction(views: list[View], xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Share of the views whose frustum holds each point ``[N]`` and each point's median
    z-depth over those views ``[N]`` (NaN when in none)."""
    inside = np.zeros((len(views), len(xyz)), dtype=bool)
    depth = np.full((len(views), len(xyz)), np.nan)
    for i, view in enumerate(views):
        x_cam = xyz @ view.R.T + view.t  # [N, 3]
        z = x_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = x_cam @ view.camera.K.T
            u, v = uvw[:, 0] / z, uvw[:, 1] / z
        ok = (z > 0) & (u >= 0) & (u <= view.camera.width) & (v >= 0) & (v <= view.camera.height)
        inside[i], depth[i, ok] = ok, z[ok]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: points in no frustum
        median_depth = np.nanmedian(depth, axis=0)
    return inside.mean(axis=0), median_depth


def _subsample(xyz: np.ndarray, num_views: int, seed: int) -> np.ndarray:
    count = max(MIN_POINTS, min(MAX_POINTS, MAX_VIEW_POINTS // max(num_views, 1)))
    if len(xyz) <= count:
        return xyz
    return xyz[np.random.default_rng(seed).choice(len(xyz), count, replace=False)]


def looked_at_points(
    views: list[View], xyz: np.ndarray, convergence: np.ndarray | None, radius: float | None
) -> tuple[np.ndarray, str]:
    """The points the cameras look at (see the module doc) ``[M, 3]`` and the rule used."""
    frac, depth = frustum_fraction(views, xyz)
    seen = frac >= MIN_FRUSTUM_FRACTION
    if convergence is not None and radius is not None:
        near = np.linalg.norm(xyz - convergence, axis=1) <= radius
        candidates = [
            (seen & near, "in half the frusta and within the camera radius of the axes' meeting point"),
            (near, "within the camera radius of the axes' meeting point"),
        ]
    else:
        median = float(np.median(depth[seen])) if seen.any() else np.nan  # finite where seen
        with np.errstate(invalid="ignore"):
            shallow = depth <= FAR_DEPTH_FACTOR * median if np.isfinite(median) else np.zeros(len(xyz), bool)
        candidates = [
            (seen & shallow, f"in half the frusta, at most {FAR_DEPTH_FACTOR:g}x the median depth"),
            (seen, "in half the frusta"),
        ]
    for keep, rule in candidates:
        if keep.sum() >= MIN_POINTS:
            return xyz[keep], rule
    return xyz, "all points (too few passed the filters)"


# --------------------------------------------------------------------------- bounds


def _inside_fraction(norm: Normalization, xyz: np.ndarray) -> float:
    if len(xyz) == 0:
        return float("nan")
    inside = np.all((xyz >= norm.box_min) & (xyz <= norm.box_max), axis=1)
    return float(inside.mean())


def estimate_bounds(
    views: list[View],
    xyz: np.ndarray | None,  # [N, 3] sparse points, or None
    sphere_hint: dict | None = None,  # {"center": [3], "radius": r} from the pose source
    seed: int = 0,
) -> SceneBounds:
    """The scene box and its normalisation (see the module doc)."""
    centers, axes = camera_axes(views)
    point, spread = axes_convergence(centers, axes)
    in_front = np.mean(np.einsum("vi,vi->v", point - centers, axes) > 0)
    object_centred = spread >= MIN_AXIS_SPREAD and in_front >= MIN_FRONT_FRACTION and len(views) >= 3
    capture = "object" if object_centred else "forward"
    convergence = point if object_centred else None
    radius = float(np.median(np.linalg.norm(centers - point, axis=1))) if object_centred else None
    xyz = np.zeros((0, 3)) if xyz is None else np.asarray(xyz, dtype=np.float64).reshape(-1, 3)

    sphere_box = None
    if sphere_hint is not None:
        c, r = np.asarray(sphere_hint["center"], dtype=np.float64), float(sphere_hint["radius"])
        sphere_box = (c - r, c + r)
        points = xyz[np.linalg.norm(xyz - c, axis=1) <= r]
        if len(points) < MIN_POINTS:
            norm = Normalization.from_box(*sphere_box)
            method = "sphere of interest given with the poses"
            return SceneBounds(norm, capture, method, 0, _inside_fraction(norm, xyz), convergence)
    else:
        points = xyz
    if len(points) >= MIN_POINTS:
        kept, rule = looked_at_points(views, _subsample(points, len(views), seed), convergence, radius)
        norm = Normalization.from_points(kept, PERCENTILES, MARGIN)
        method = f"percentiles {PERCENTILES[0]:g}-{PERCENTILES[1]:g} of sparse points {rule}, +{MARGIN:.0%} margin"
        if sphere_box is not None:
            norm = Normalization.from_box(np.maximum(norm.box_min, sphere_box[0]), np.minimum(norm.box_max, sphere_box[1]))
            method += ", of those inside the sphere of interest given with the poses, cut to the sphere's box"
        return SceneBounds(norm, capture, method, len(kept), _inside_fraction(norm, xyz), convergence)
    if object_centred:
        half = radius * np.tan(np.median([half_fov(v) for v in views]))  # an object filling the image
        norm = Normalization.from_box(point - half, point + half)
        method = "cameras only: the field of view at the axes' meeting point"
        return SceneBounds(norm, capture, method, 0, _inside_fraction(norm, xyz), convergence)
    # Forward-facing without points: a cube in front of the cameras as deep as they are spread.
    extent = max(float(np.max(np.ptp(centers, axis=0))), 1e-6)
    middle = centers.mean(axis=0) + axes.mean(axis=0) * 2 * extent
    norm = Normalization.from_box(middle - 2 * extent, middle + 2 * extent)
    method = "cameras only: rough guess (no sparse points)"
    return SceneBounds(norm, capture, method, 0, _inside_fraction(norm, xyz), None)
