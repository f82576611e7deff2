"""Middlebury multi-view stereo ``*_par.txt`` (templeRing, dinoSparseRing, ...).

Format: the first line is the number of images, then one line per image::

    imgname.png k11 k12 k13 k21 k22 k23 k31 k32 k33 r11 r12 r13 r21 r22 r23 r31 r32 r33 t1 t2 t3

with the projection ``P = K [R | t]`` (row-major ``K`` and ``R``); the images lie
beside the file. The README only says "the image origin is top-left"; this reader
assumes, as for DTU, that **pixel centres sit on integers** (the usual convention of
calibration toolboxes, which put pixel ``(0, 0)``'s centre at the origin) and shifts
``cx, cy`` by +0.5 to COLMAP's convention, so the imported camera projects like ``P``
followed by ``+0.5``. ``K`` is scaled to ``K[2, 2] = 1`` and keeps any skew.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mvgnerf.data.camera import Camera, View
from mvgnerf.data.readers.base import PosedImages, as_path, checked_pose, image_size, shift_to_colmap_pixels
from mvgnerf.errors import MvgnerfError

FORMAT = "middlebury"
_HINT = "each line must be: imgname.png k11 .. k33 r11 .. r33 t1 t2 t3 (21 numbers after the name)"


def _parse_line(line: str, path: Path, lineno: int) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    """``name, K [3, 3], R [3, 3], t [3]`` of one line."""
    parts = line.split()
    if len(parts) != 22:
        raise MvgnerfError(
            f"{path}, line {lineno}: expected a name and 21 numbers, got {len(parts)} fields", hint=_HINT
        )
    try:
        values = np.array([float(x) for x in parts[1:]])  # [21]
    except ValueError as exc:
        raise MvgnerfError(f"{path}, line {lineno}: {exc}", hint=_HINT) from None
    if not np.all(np.isfinite(values)):
        raise MvgnerfError(f"{path}, line {lineno}: NaN or infinite values", hint=_HINT)
    return parts[0], values[:9].reshape(3, 3), values[9:18].reshape(3, 3), values[18:]


def _read_lines(path: Path) -> list[str]:
    try:
        lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise MvgnerfError(f"cannot read {path}: {exc}") from exc
    try:
        count = int(lines[0].split()[0])
    except (IndexError, ValueError):
        raise MvgnerfError(f"{path}: the first line must be the number of images", hint=_HINT) from None
    if count != len(lines) - 1:
        raise MvgnerfError(f"{path}: the first line says {count} images but {len(lines) - 1} lines follow", hint=_HINT)
    return lines[1:]


def find_par_file(folder: Path) -> Path | None:
    """The one ``*_par.txt`` in ``folder``, ``None`` if there is none."""
    found = sorted(folder.glob("*_par.txt"))
    if len(found) > 1:
        raise MvgnerfError(
            f"{folder} holds several Middlebury parameter files: {', '.join(p.name for p in found)}",
            hint="pass the *_par.txt file to use",
        )
    return found[0] if found else None


def read_middlebury(path: str | os.PathLike) -> PosedImages:
    """Read a Middlebury ``*_par.txt`` (the file, or the folder that holds exactly one)."""
    path = as_path(path)
    if path.is_dir():
        found = find_par_file(path)
        if found is None:
            raise MvgnerfError(f"{path} holds no *_par.txt", hint="pass the Middlebury *_par.txt file")
        path = found
    if not path.is_file():
        raise MvgnerfError(f"{path} does not exist", hint="pass the Middlebury *_par.txt file")
    views, image_paths = [], {}
    for lineno, line in enumerate(_read_lines(path), start=2):
        name, K, R, t = _parse_line(line, path, lineno)
        image = path.parent / name
        if not image.is_file():
            raise MvgnerfError(
                f"{path}, line {lineno}: image {image} does not exist", hint="images lie beside the *_par.txt file"
            )
        if K[2, 2] <= 0 or K[0, 0] <= 0 or K[1, 1] <= 0 or np.any(np.tril(K, -1) != 0):
            raise MvgnerfError(
                f"{path}, line {lineno}: K must be upper triangular with a positive diagonal", hint=_HINT
            )
        width, height = image_size(image)
        cam_from_world = checked_pose(R, t, f"{path}, line {lineno}")
        views.append(View(name, Camera(width, height, shift_to_colmap_pixels(K / K[2, 2])), cam_from_world))
        image_paths[name] = image
    return PosedImages(views=views, image_paths=image_paths, format=FORMAT)
