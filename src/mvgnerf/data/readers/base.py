"""What every reader returns, and the small helpers the readers share.

A reader turns a foreign pose format into :class:`PosedImages`: mvgnerf
:class:`~mvgnerf.data.camera.View` objects in the one convention of
:mod:`mvgnerf.data.camera` (OpenCV axes, ``cam_from_world``, COLMAP pixel centres at
``(j + 0.5, i + 0.5)``), with each camera still in the source's own model (it may be
distorted or skewed). :mod:`mvgnerf.data.undistort` turns them into pinhole cameras.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from mvgnerf.data.camera import View
from mvgnerf.data.colmap import SparsePoints
from mvgnerf.errors import MvgnerfError


@dataclass(frozen=True)
class GivenSplit:
    """The train and test views (view names) a capture names itself, and from where."""

    train: tuple[str, ...]
    test: tuple[str, ...]
    source: str  # e.g. "transforms_train.json + transforms_test.json"


@dataclass
class PosedImages:
    """Posed source images as a reader found them (before undistortion).

    ``normalization`` is an optional hint of where the object is: a sphere
    ``{"center": [x, y, z], "radius": r}`` in world units (NeuS' ``scale_mat``), or
    ``None``. ``masks`` maps view names to foreground-mask files (empty when the
    source has none). ``points`` holds the sparse points of a COLMAP model (``None``
    for the other formats); their track pixels are in the *source* cameras. ``split``
    is the capture's own train/test split (``None``: the workspace draws one).
    """

    views: list[View]
    image_paths: dict[str, Path]  # name -> absolute path of the source image
    format: str
    normalization: dict | None = None
    masks: dict[str, Path] = field(default_factory=dict)
    points: SparsePoints | None = None
    split: GivenSplit | None = None

    def __post_init__(self) -> None:
        names = [v.name for v in self.views]
        if len(set(names)) != len(names):
            raise MvgnerfError(f"{self.format}: image names are not unique")
        missing = [n for n in names if n not in self.image_paths]
        if missing:
            raise MvgnerfError(f"{self.format}: no image path for view(s) {', '.join(missing[:5])}")
        if self.split is not None:
            unknown = sorted(set(self.split.train + self.split.test) - set(names))
            if unknown:
                raise MvgnerfError(f"{self.format}: the split names unknown view(s) {', '.join(unknown[:5])}")


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of an image file, read from its header only."""
    try:
        with Image.open(path) as im:
            return int(im.width), int(im.height)
    except (UnidentifiedImageError, OSError) as exc:
        raise MvgnerfError(f"image {path} cannot be read: {exc}", hint="remove or replace the file") from exc


def sorted_images(folder: Path) -> list[Path]:
    """Image files directly in ``folder`` sorted by name, or ``[]`` if it is absent."""
    from mvgnerf.data.images import IMAGE_EXTENSIONS

    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)


def shift_to_colmap_pixels(K: np.ndarray) -> np.ndarray:
    """``K`` of a projection with pixel centres on integers -> COLMAP's (centres at +0.5).

    A point that projects to integer pixel ``(x, y)`` (the centre of pixel ``(y, x)``)
    must land on ``(x + 0.5, y + 0.5)``: left-multiply by a +0.5 translation. With
    ``K[2] = (0, 0, 1)`` this adds 0.5 to ``cx`` and ``cy`` and leaves skew alone.
    """
    shift = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    return shift @ K


def checked_pose(R: np.ndarray, t: np.ndarray, what: str, tol: float = 1e-4) -> np.ndarray:
    """``[3, 4]`` ``[R | t]`` after checking that ``R`` is a rotation up to ``tol``.

    ``R`` is kept exactly as stored, so the imported camera projects exactly as the
    source's matrices do; files round their rotations (instant-ngp's fox is
    orthonormal to 1e-6 only), and :func:`mvgnerf.data.undistort.undistort_to_workspace`
    makes the poses exactly rigid when it writes the COLMAP model. Scaled, sheared
    or mirrored matrices are an error naming ``what``.
    """
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(3, 1)
    if not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
        raise MvgnerfError(f"{what}: the pose holds NaN or infinite values")
    if np.abs(R @ R.T - np.eye(3)).max() > tol or np.linalg.det(R) < 0:
        raise MvgnerfError(
            f"{what}: the rotation is not orthonormal with determinant +1",
            hint="scaled, sheared or mirrored camera poses are not supported; store rigid poses",
        )
    return np.concatenate([R, t], axis=1)


def closest_rigid(a_from_b: np.ndarray) -> np.ndarray:
    """The rigid ``[3, 4]`` nearest a nearly rigid one: polar factor of ``R``, same ``t``.

    COLMAP stores unit quaternions; this is how rounded rotations become exact ones.
    """
    U, _, Vt = np.linalg.svd(a_from_b[:, :3])
    return np.concatenate([U @ Vt, a_from_b[:, 3:4]], axis=1)


def as_path(path: str | os.PathLike) -> Path:
    return Path(path).expanduser().resolve()
