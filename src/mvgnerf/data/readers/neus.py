"""NeuS / IDR ``cameras_sphere.npz`` (DTU and BlendedMVS as preprocessed by IDR/NeuS).

Conventions of the format, and what this reader does with them:

* ``world_mat_i`` is ``[4, 4]``; its top ``[3, 4]`` is a projection ``P = K [R | t]``
  (up to scale and sign) of image ``i``, where ``i`` indexes the images of ``image/``
  sorted by name. As for DTU's own calibration, **pixel centres sit on integers**.
* ``P`` is decomposed with an RQ decomposition of its left ``[3, 3]`` block: signs are
  fixed so that ``K`` has a positive diagonal and ``det(R) = +1`` (``P`` and ``-P``
  are the same projection), then ``K`` is scaled to ``K[2, 2] = 1``. ``K`` keeps its
  skew (DTU's calibration has ``K[0, 1] ~ 1e-4``); undistortion removes it later.
* ``cx, cy`` are then shifted by +0.5 to COLMAP's pixel convention
  (:func:`~mvgnerf.data.readers.base.shift_to_colmap_pixels`), so projecting with the
  imported camera equals ``P`` followed by ``+0.5``.
* ``scale_mat_i`` maps the unit sphere (NeuS' normalised frame) to the world; its
  centre and radius become :attr:`PosedImages.normalization` in world units.
* Foreground masks in ``mask/`` (sorted; names differ from the images', e.g.
  ``000.png`` vs ``000000.png``) are matched to the images by index.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np
import scipy.linalg

from mvgnerf.data.camera import Camera, View
from mvgnerf.data.readers.base import (
    PosedImages,
    as_path,
    checked_pose,
    image_size,
    shift_to_colmap_pixels,
    sorted_images,
)
from mvgnerf.errors import MvgnerfError

FORMAT = "cameras_sphere.npz"


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``P = K [R | t]`` (``[3, 4]``, any scale and sign) -> ``K [3, 3]``, ``R [3, 3]``, ``t [3]``.

    ``K`` is upper triangular with a positive diagonal and ``K[2, 2] = 1``;
    ``det(R) = +1``. Pixel conventions are left as they are in ``P``.
    """
    P = np.asarray(P, dtype=np.float64).reshape(3, 4)
    if np.linalg.det(P[:, :3]) < 0:  # -P is the same projection; RQ then gives det(R) = +1
        P = -P
    K, R = scipy.linalg.rq(P[:, :3])
    signs = np.sign(np.diag(K))  # K @ D, D @ R with D = diag(signs) leaves K @ R unchanged
    K, R = K * signs[None, :], R * signs[:, None]
    t = np.linalg.solve(K, P[:, 3])
    return K / K[2, 2], R, t


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as npz:
            return {k: npz[k] for k in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise MvgnerfError(f"{path} is not a readable .npz file: {exc}", hint="re-download or re-create it") from exc


def _matrix(arrays: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    m = np.asarray(arrays[key], dtype=np.float64)
    if m.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(m)):
        raise MvgnerfError(f"{path}: {key} must be a finite 4x4 (or 3x4) matrix, got shape {m.shape}")
    return m


def _view(name: str, world_mat: np.ndarray, size: tuple[int, int], what: str) -> View:
    K, R, t = decompose_projection(world_mat[:3, :4])
    cam_from_world = checked_pose(R, t, what)
    return View(name, Camera(size[0], size[1], shift_to_colmap_pixels(K)), cam_from_world)


def _sphere(scale_mat: np.ndarray) -> dict:
    """The unit sphere mapped to the world by ``scale_mat``: centre and radius."""
    A = scale_mat[:3, :3]  # uniform scale in NeuS; the cube root of |det| otherwise
    return {"center": scale_mat[:3, 3].tolist(), "radius": float(abs(np.linalg.det(A)) ** (1.0 / 3.0))}


def read_cameras_sphere(path: str | os.PathLike) -> PosedImages:
    """Read ``cameras_sphere.npz`` (the file, or its folder with ``image/`` and ``mask/``)."""
    path = as_path(path)
    if path.is_dir():
        path = path / "cameras_sphere.npz"
    if not path.is_file():
        raise MvgnerfError(f"{path} does not exist", hint="pass cameras_sphere.npz or the folder that holds it")
    root = path.parent
    images = sorted_images(root / "image")
    if not images:
        raise MvgnerfError(
            f"{root / 'image'} holds no images", hint="NeuS/IDR data keep image i as the i-th file of image/"
        )
    arrays = _load_npz(path)
    n_mats = sum(1 for k in arrays if k.startswith("world_mat_") and not k.startswith("world_mat_inv"))
    if n_mats != len(images):
        raise MvgnerfError(
            f"{path} has {n_mats} world_mat_i but {root / 'image'} holds {len(images)} images",
            hint="image i must be the i-th file of image/ sorted by name; add or remove images to match",
        )
    views = []
    for i, image in enumerate(images):
        key = f"world_mat_{i}"
        if key not in arrays:
            raise MvgnerfError(f"{path} has no {key} (for {image.name})")
        views.append(_view(image.name, _matrix(arrays, key, path), image_size(image), f"{path}: {key}"))
    normalization = _sphere(_matrix(arrays, "scale_mat_0", path)) if "scale_mat_0" in arrays else None
    return PosedImages(
        views=views,
        image_paths={im.name: im for im in images},
        format=FORMAT,
        normalization=normalization,
        masks=_masks(root / "mask", images),
    )


def _masks(folder: Path, images: list[Path]) -> dict[str, Path]:
    masks = sorted_images(folder)
    if not masks:
        return {}
    if len(masks) != len(images):
        raise MvgnerfError(
            f"{folder} holds {len(masks)} masks but there are {len(images)} images",
            hint="mask i belongs to image i (both sorted by name); fix the masks or remove the mask folder",
        )
    return {im.name: m for im, m in zip(images, masks)}
