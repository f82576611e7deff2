"""Readers of foreign pose formats: a folder of posed photos -> :class:`PosedImages`.

Supported formats, looked for in this order in a folder:

=====================  ==============================================================
``colmap``             a COLMAP model in ``sparse/0``, ``sparse/`` or the folder itself
``transforms.json``    instant-ngp / nerfstudio, or nerf-synthetic's ``transforms_train.json`` +
                       ``transforms_test.json`` with their split (:mod:`.transforms_json`)
``cameras_sphere.npz`` NeuS / IDR, e.g. DTU (:mod:`.neus`)
``middlebury``         one ``*_par.txt`` (:mod:`.middlebury`)
=====================  ==============================================================

A file (``transforms.json``, ``*.npz``, ``*_par.txt``) may be passed instead of a
folder, and ``format=`` picks a format when a folder holds several. Every reader
returns the source's own cameras (possibly distorted or skewed) in mvgnerf's one
convention (:mod:`mvgnerf.data.camera`); :func:`mvgnerf.data.undistort.undistort_to_workspace`
makes them pinhole.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from mvgnerf.data.readers.base import GivenSplit, PosedImages, as_path
from mvgnerf.data.readers.colmap_folder import find_colmap_model, read_colmap_folder
from mvgnerf.data.readers.middlebury import find_par_file, read_middlebury
from mvgnerf.data.readers.neus import read_cameras_sphere
from mvgnerf.data.readers.transforms_json import has_split_files, read_transforms_json
from mvgnerf.errors import MvgnerfError

__all__ = [
    "FORMATS",
    "GivenSplit",
    "PosedImages",
    "detect_formats",
    "read_cameras_sphere",
    "read_colmap_folder",
    "read_middlebury",
    "read_poses",
    "read_transforms_json",
]

FORMATS: dict[str, Callable[[Path], PosedImages]] = {
    "colmap": read_colmap_folder,
    "transforms.json": read_transforms_json,
    "cameras_sphere.npz": read_cameras_sphere,
    "middlebury": read_middlebury,
}
_LOOKED_FOR = (
    "a COLMAP model (cameras.bin/.txt and images.bin/.txt) in sparse/0, sparse/ or the folder itself; "
    "transforms.json (or transforms_train.json); cameras_sphere.npz; a Middlebury *_par.txt"
)


def detect_formats(folder: Path) -> list[str]:
    """The formats found in ``folder``, in order of preference."""
    found = []
    if find_colmap_model(folder) is not None:
        found.append("colmap")
    if (folder / "transforms.json").is_file() or has_split_files(folder):
        found.append("transforms.json")
    if (folder / "cameras_sphere.npz").is_file():
        found.append("cameras_sphere.npz")
    if find_par_file(folder) is not None:
        found.append("middlebury")
    return found


def _format_of_file(path: Path) -> str:
    if path.suffix.lower() == ".json":
        return "transforms.json"
    if path.suffix.lower() == ".npz":
        return "cameras_sphere.npz"
    if path.name.endswith("_par.txt"):
        return "middlebury"
    raise MvgnerfError(
        f"{path} is not a pose file mvgnerf can read",
        hint="pass a transforms.json, a cameras_sphere.npz, a Middlebury *_par.txt or a folder holding one",
    )


def read_poses(folder: str | os.PathLike, format: str | None = None) -> PosedImages:
    """Detect the pose format in ``folder`` (or of a pose file) and read it.

    ``format`` (one of :data:`FORMATS`) skips the detection, e.g. to read the
    ``cameras_sphere.npz`` of a folder that also holds a COLMAP run.
    """
    path = as_path(folder)
    if format is not None and format not in FORMATS:
        raise MvgnerfError(f"unknown pose format {format!r}", hint=f"use one of {', '.join(FORMATS)}")
    if not path.exists():
        raise MvgnerfError(f"{path} does not exist", hint="pass the folder that holds the posed images")
    if path.is_file():
        return FORMATS[format or _format_of_file(path)](path)
    if format is None:
        found = detect_formats(path)
        if not found:
            raise MvgnerfError(f"no camera poses found in {path}", hint=f"looked for {_LOOKED_FOR}")
        format = found[0]
    return FORMATS[format](path)
