"""Which source views each reference image is matched against, and its depth range.

Only training images take part: test images (the manifest's split) are never a
reference nor a source.

Source views are scored from the sparse points the two images share, as COLMAP's
``__auto__`` selection and MVSNet / OpenMVS refine it. For a shared point ``X`` with
triangulation angle ``θ`` between the rays from the two camera centres::

    G(θ) = exp(-(θ - θ0)² / (2 σ1²))  for θ <= θ0      (tiny baselines: depth is unconstrained)
           exp(-(θ - θ0)² / (2 σ2²))  for θ > θ0       (wide baselines: appearance changes)

with ``θ0 = 5°, σ1 = 1°, σ2 = 10°`` (MVSNet's), and a resolution term on the footprint
ratio ``ρ = (f_s / |X - C_s|) / (f_r / |X - C_r|)`` (OpenMVS's)::

    w(ρ) = (1.6 / ρ)²  for ρ > 1.6,   1  for 1 <= ρ <= 1.6,   ρ²  for ρ < 1

The score of a source is ``Σ_X G(θ) w(ρ)``; the ``max_src`` best sources with a score of
at least ``min_score_fraction`` of the best one are kept.

The depth range of a reference image comes from the z-depths of the sparse points it
observes (1st and 99th percentile, widened by ``margin``), else of all sparse points in
its frustum, else of the corners of the workspace's normalisation box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from mvgnerf.data.camera import View
from mvgnerf.data.colmap import SparsePoints
from mvgnerf.data.normalization import Normalization
from mvgnerf.errors import MvgnerfError

THETA0_DEG, SIGMA1_DEG, SIGMA2_DEG = 5.0, 1.0, 10.0
MAX_SCALE_RATIO = 1.6


def angle_weight(theta_deg: np.ndarray) -> np.ndarray:
    """MVSNet's piecewise Gaussian ``G(θ)`` (peak at 5°), ``θ`` in degrees."""
    theta_deg = np.asarray(theta_deg, dtype=np.float64)
    sigma = np.where(theta_deg <= THETA0_DEG, SIGMA1_DEG, SIGMA2_DEG)
    return np.exp(-((theta_deg - THETA0_DEG) ** 2) / (2.0 * sigma**2))


def scale_weight(ratio: np.ndarray) -> np.ndarray:
    """OpenMVS's footprint-ratio weight ``w(ρ)``."""
    ratio = np.asarray(ratio, dtype=np.float64)
    return np.where(ratio > MAX_SCALE_RATIO, (MAX_SCALE_RATIO / ratio) ** 2, np.where(ratio >= 1.0, 1.0, ratio**2))


@dataclass(frozen=True)
class SourceChoice:
    """Sources of one reference image, best first, with their scores."""

    reference: str
    sources: tuple[str, ...]
    scores: tuple[float, ...]
    shared_points: tuple[int, ...]


def observation_matrix(points: SparsePoints, num_views: int) -> sparse.csr_matrix:
    """``[V, N]`` sparse 0/1 matrix: view ``v`` observes point ``k``."""
    rows = [vi for track in points.tracks for vi, _, _ in track]
    cols = [k for k, track in enumerate(points.tracks) for _ in track]
    m = sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(num_views, len(points.tracks)))
    m.data[:] = 1.0  # a view listed twice in a track still observes the point once
    return m


def pair_weights(ref: View, srcs: list[View], src_index: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """``G(θ) w(ρ)`` ``[M]`` of observation pairs: point ``xyz[m]`` seen by the reference and by
    ``srcs[src_index[m]]``."""
    centers = np.stack([s.center for s in srcs])[src_index]  # [M, 3]
    f_src = np.array([0.5 * (s.camera.fx + s.camera.fy) for s in srcs])[src_index]
    f_ref = 0.5 * (ref.camera.fx + ref.camera.fy)
    a = xyz - ref.center
    b = xyz - centers
    da, db = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    cos = np.clip((a * b).sum(1) / np.maximum(da * db, 1e-12), -1.0, 1.0)
    ratio = (f_src / np.maximum(db, 1e-12)) / (f_ref / np.maximum(da, 1e-12))
    return angle_weight(np.degrees(np.arccos(cos))) * scale_weight(ratio)


def select_sources(
    views: list[View],
    points: SparsePoints,
    train: list[str] | tuple[str, ...],
    max_src: int,
    min_score_fraction: float = 0.01,
) -> dict[str, SourceChoice]:
    """Sources for every training image (see the module docstring); test images take no part.

    Vectorised over the observations the reference shares (``O(Σ track length²)`` in
    all). Raises :class:`MvgnerfError` when a training image has no source at all (it
    shares no sparse point with any other training image).
    """
    if max_src < 1:
        raise MvgnerfError(f"--max-src must be at least 1, got {max_src}")
    index = {v.name: i for i, v in enumerate(views)}
    missing = [n for n in train if n not in index]
    if missing:
        raise MvgnerfError(
            f"{len(missing)} training image(s) are not in the sparse model, e.g. {missing[0]}",
            hint="the manifest's split and sparse/ disagree; re-run `mvgnerf sfm`",
        )
    train_idx = np.array([index[n] for n in train], dtype=np.int64)
    train_views = [views[i] for i in train_idx]
    obs = observation_matrix(points, len(views))[train_idx]  # [T, N] training views only
    obs_t = obs.T.tocsr()  # [N, T]
    choices: dict[str, SourceChoice] = {}
    isolated = []
    for r, ref in enumerate(train_views):
        pts = obs.indices[obs.indptr[r] : obs.indptr[r + 1]]  # points the reference observes
        sub = obs_t[pts].tocoo()  # entries (m, s): point pts[m] also seen by training view s
        keep = sub.col != r
        m, s = sub.row[keep], sub.col[keep]
        w = pair_weights(ref, train_views, s, points.xyz[pts[m]])
        score = np.bincount(s, weights=w, minlength=len(train_views))
        shared = np.bincount(s, minlength=len(train_views))
        order = sorted((k for k in range(len(train_views)) if shared[k] > 0 and score[k] > 0),
                       key=lambda k: (-score[k], train_views[k].name))
        best = score[order[0]] if order else 0.0
        kept = [k for k in order if score[k] >= min_score_fraction * best][:max_src]
        if not kept:
            isolated.append(ref.name)
            continue
        choices[ref.name] = SourceChoice(
            ref.name, tuple(train_views[k].name for k in kept), tuple(float(score[k]) for k in kept),
            tuple(int(shared[k]) for k in kept),
        )
    if isolated:
        raise MvgnerfError(
            f"{len(isolated)} training image(s) have no source view to match against "
            f"(no sparse point shared with another training image): {', '.join(isolated[:5])}",
            hint="these images did not connect to the rest in SfM; remove them from images/ and re-run "
            "`mvgnerf sfm`, or check that sparse/ holds 3-D points with tracks",
        )
    return choices


def depth_range(
    view: View,
    observed: np.ndarray,  # [M, 3] sparse points the view observes
    all_points: np.ndarray,  # [N, 3] every sparse point
    normalization: Normalization | None,
    margin: float = 0.25,
    min_points: int = 10,
) -> tuple[float, float, str]:
    """``(near, far, how)`` z-depth range of ``view`` (see the module docstring).

    ``[near, far] = [(1 - margin) z_1%, (1 + margin) z_99%]``; ``how`` says which
    source gave it. Raises :class:`MvgnerfError` when none does.
    """
    candidates = [("observed sparse points", observed)]
    if len(all_points):
        uv, z = view.project(all_points)
        cam = view.camera
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        candidates.append(("sparse points in the frustum", all_points[inside]))
    for how, pts in candidates:
        if len(pts) < min_points:
            continue
        _, zz = view.project(pts)
        zz = zz[zz > 0]
        if len(zz) < min_points:
            continue
        near, far = np.percentile(zz, 1.0), np.percentile(zz, 99.0)
        if far > near > 0:
            return float((1.0 - margin) * near), float((1.0 + margin) * far), how
    if normalization is not None:
        lo, hi = normalization.box_min, normalization.box_max
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        _, zc = view.project(corners)
        if zc.max() > 0:
            far = float(zc.max())
            near = max(float(zc.min()), 1e-3 * far)
            if far > near:
                return near, far, "normalisation box"
    raise MvgnerfError(
        f"cannot derive a depth range for {view.name}: it observes no sparse points, none lie in its view "
        "and the workspace has no scene box in front of it",
        hint="run `mvgnerf sfm` (with triangulation) so that sparse/ holds 3-D points, "
        "or pass --depth-min and --depth-max",
    )


def observed_points(points: SparsePoints, num_views: int) -> list[np.ndarray]:
    """Per view, the indices ``[M]`` of the sparse points it observes."""
    obs = observation_matrix(points, num_views)
    return [obs.indices[obs.indptr[v] : obs.indptr[v + 1]].astype(np.int64) for v in range(num_views)]
