"""Camera poses against a reference: Sim(3) alignment, rotation and centre errors.

Conventions
-----------
* Poses are :class:`~mvgnerf.data.camera.View` objects (``cam_from_world`` ``[3, 4]``,
  OpenCV axes). The estimated and reference worlds differ by an unknown similarity
  (SfM fixes neither scale nor frame), so the estimated camera centres are first
  aligned to the reference ones with Umeyama's closed form (:func:`umeyama`):
  ``c_ref ~ s R c_est + t``.
* **Rotation error** of a camera: the angle (degrees) of ``R_est' R_ref^T`` where
  ``R_est' = R_est R^T`` is the estimated rotation expressed in the reference world.
* **Centre error** of a camera: ``|s R c_est + t - c_ref|`` divided by the *scene
  size*, defined as the diameter of the reference camera centres (the largest
  distance between two reference centres, over all reference views). For a ring or
  dome of cameras this is the ring's diameter, so 0.01 means 1 % of it. It is also
  reported in reference world units.
* Views are matched by name; when fewer than half of the estimated views match by
  name, by file stem (``000000.png`` ~ ``000000.jpg``), then, when both lists have the
  same length, by sorted order. ``matched_by`` says which was used.
* Registered = estimated views that match a reference view; the reference count is
  the total.

The alignment is plain least squares over all matched centres (no outlier
rejection), so one lost camera shows up in ``max`` and, a little, in every error.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from mvgnerf.data.atomic import atomic_write_text
from mvgnerf.data.camera import View
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError

# --------------------------------------------------------------------------- maths


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity ``(s, R, t)`` minimising ``sum |dst - (s R src + t)|^2``.

    ``src, dst``: ``[N, 3]`` corresponding points, N >= 3 and not all collinear for a
    unique rotation. Umeyama (1991), "Least-squares estimation of transformation
    parameters between two point patterns", with the reflection fix.
    """
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if len(src) != len(dst):
        raise ValueError(f"umeyama: {len(src)} source and {len(dst)} target points")
    if len(src) < 3:
        raise ValueError("umeyama needs at least 3 point pairs")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)  # [3]
    src_c, dst_c = src - mu_src, dst - mu_dst  # [N, 3]
    var_src = float(np.mean(np.sum(src_c**2, axis=1)))
    if var_src <= 0:
        raise ValueError("umeyama: the source points all coincide")
    cov = dst_c.T @ src_c / len(src)  # [3, 3]
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # a reflection fits best: flip the weakest axis
        S[2] = -1.0
    R = U @ np.diag(S) @ Vt
    s = float(np.sum(D * S) / var_src)
    t = mu_dst - s * R @ mu_src
    return s, R, t


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle in degrees of a rotation matrix ``[3, 3]``.

    ``atan2(sin, cos)`` rather than ``arccos(cos)``, which loses half the digits near 0.
    """
    R = np.asarray(R, dtype=np.float64)
    cos = (np.trace(R) - 1.0) / 2.0
    sin = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    return float(np.degrees(np.arctan2(sin, cos)))


def scene_size(centers: np.ndarray) -> float:
    """Diameter of a set of camera centres ``[N, 3]``: the largest pairwise distance."""
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    if len(c) < 2:
        return 0.0
    # The diameter is reached between hull vertices, but N is small (hundreds): O(N^2) in chunks.
    best = 0.0
    for i in range(0, len(c), 1024):
        d = np.linalg.norm(c[i : i + 1024, None, :] - c[None, :, :], axis=-1)  # [b, N]
        best = max(best, float(d.max()))
    return best


# --------------------------------------------------------------------------- matching


def _stem(name: str) -> str:
    return Path(name).stem


def match_views(estimated: list[View], reference: list[View]) -> tuple[list[tuple[View, View]], str]:
    """Pairs ``(estimated, reference)`` and how they were matched (see module doc)."""
    ref_by_name = {v.name: v for v in reference}
    pairs = [(e, ref_by_name[e.name]) for e in estimated if e.name in ref_by_name]
    if 2 * len(pairs) >= len(estimated) and pairs:
        return pairs, "name"
    ref_by_stem = {_stem(v.name): v for v in reference}
    if len(ref_by_stem) == len(reference):
        by_stem = [(e, ref_by_stem[_stem(e.name)]) for e in estimated if _stem(e.name) in ref_by_stem]
        if 2 * len(by_stem) >= len(estimated) and by_stem:
            return by_stem, "stem"
    if len(estimated) == len(reference) and estimated:
        est = sorted(estimated, key=lambda v: v.name)
        ref = sorted(reference, key=lambda v: v.name)
        return list(zip(est, ref, strict=True)), "sorted order"
    return pairs, "name"


# --------------------------------------------------------------------------- metrics


def _stats(values: np.ndarray) -> dict:
    return {
        "median": float(np.median(values)),
        "mean": float(np.mean(values)),
        "max": float(np.max(values)),
    }


def evaluate_poses(estimated: list[View], reference: list[View]) -> dict:
    """Rotation and centre errors of ``estimated`` after Sim(3) alignment to ``reference``.

    Returns a JSON-ready dict; see the module docstring for the definitions. Raises
    :class:`MvgnerfError` when fewer than 3 views can be matched.
    """
    if not reference:
        raise MvgnerfError("the reference holds no posed views")
    pairs, matched_by = match_views(estimated, reference)
    if len(pairs) < 3:
        raise MvgnerfError(
            f"only {len(pairs)} estimated view(s) match a reference view; at least 3 are needed to align",
            hint="check that the reference describes the same photos (names, or the same number of images)",
        )
    c_est = np.stack([e.center for e, _ in pairs])  # [M, 3]
    c_ref = np.stack([r.center for _, r in pairs])  # [M, 3]
    size = scene_size(np.stack([v.center for v in reference]))
    if not size > 0:
        raise MvgnerfError("the reference camera centres all coincide: the scene size is undefined")
    s, R_align, t_align = umeyama(c_est, c_ref)
    c_aligned = c_est @ (s * R_align).T + t_align  # [M, 3]
    center_err = np.linalg.norm(c_aligned - c_ref, axis=1)  # [M] world units of the reference
    rot_err = np.array([rotation_angle_deg(e.R @ R_align.T @ r.R.T) for e, r in pairs])  # [M]
    matched_ref = {r.name for _, r in pairs}
    return {
        "num_reference": len(reference),
        "num_estimated": len(estimated),
        "num_registered": len(pairs),
        "matched_by": matched_by,
        "unregistered": sorted(v.name for v in reference if v.name not in matched_ref),
        "scene_size": size,
        "scene_size_definition": "diameter of the reference camera centres (reference world units)",
        "alignment": {"scale": s, "rotation": R_align.tolist(), "translation": t_align.tolist()},
        "rotation_error_deg": _stats(rot_err),
        "center_error": _stats(center_err / size),
        "center_error_world": _stats(center_err),
        "per_image": [
            {"name": e.name, "reference": r.name, "rotation_error_deg": float(a), "center_error": float(c / size)}
            for (e, r), a, c in zip(pairs, rot_err, center_err, strict=True)
        ],
    }


def format_table(result: dict) -> str:
    """A short human-readable summary of :func:`evaluate_poses`' result."""
    rot, cen = result["rotation_error_deg"], result["center_error"]
    rows = [
        ("registered", f"{result['num_registered']} / {result['num_reference']} (matched by {result['matched_by']})"),
        ("rotation error median", f"{rot['median']:.3f} deg"),
        ("rotation error max", f"{rot['max']:.3f} deg"),
        ("centre error median", f"{100 * cen['median']:.3f} % of scene size"),
        ("centre error max", f"{100 * cen['max']:.3f} % of scene size"),
        ("scene size", f"{result['scene_size']:.4g} (reference units, camera-centre diameter)"),
    ]
    width = max(len(k) for k, _ in rows)
    lines = [f"{k:<{width}}  {v}" for k, v in rows]
    if result["unregistered"]:
        shown = ", ".join(result["unregistered"][:10])
        more = f" and {len(result['unregistered']) - 10} more" if len(result["unregistered"]) > 10 else ""
        lines.append(f"{'not registered':<{width}}  {shown}{more}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- command


@dataclass
class EvalPosesConfig:
    """Compare a workspace's camera poses with reference poses (e.g. a calibration)."""

    workspace: tyro.conf.Positional[Path]
    """Workspace whose sparse/ model holds the estimated poses (written by `mvgnerf sfm`)."""
    reference: Annotated[Path, tyro.conf.arg(aliases=("-r",))]
    """Reference poses: a COLMAP model folder, or any folder (or pose file) that mvgnerf's readers understand: transforms.json, cameras_sphere.npz, a Middlebury *_par.txt."""
    output: Path | None = None
    """Where to write the JSON report (default: WORKSPACE/eval/poses.json)."""


def read_reference(path: str | os.PathLike) -> list[View]:
    """Reference views from a COLMAP model folder or any format of ``mvgnerf.data.readers``."""
    from mvgnerf.data.colmap import read_model

    path = Path(path)
    if path.is_dir() and any((path / f"cameras.{e}").is_file() for e in ("bin", "txt")):
        return read_model(path)[0]
    from mvgnerf.data.readers import read_poses

    return read_poses(path).views


def run_eval_poses(config: EvalPosesConfig) -> int:
    """Evaluate, print a table and write the JSON report atomically."""
    ws = Workspace(config.workspace)
    estimated = ws.views()
    reference = read_reference(config.reference)
    result = evaluate_poses(estimated, reference)
    result["workspace"] = str(ws.root)
    result["reference_path"] = str(config.reference)
    out = config.output if config.output is not None else ws.root / "eval" / "poses.json"
    atomic_write_text(out, json.dumps(result, indent=2) + "\n")
    print(format_table(result))
    print(f"wrote {out}")
    return 0
