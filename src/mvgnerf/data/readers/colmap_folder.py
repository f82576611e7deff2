"""A COLMAP sparse model in a folder (``sparse/0``, ``sparse`` or the folder itself).

Poses and cameras are COLMAP's own, which is mvgnerf's convention (see
:mod:`mvgnerf.data.colmap`); the model's cameras may be distorted (OPENCV, RADIAL...).
Image names are relative to the image folder, looked for at ``images/`` beside the
model's ``sparse/`` folder (or inside the folder that holds the model files).
"""

from __future__ import annotations

import os
from pathlib import Path

from mvgnerf.data.colmap import points_from_reconstruction, read_reconstruction, views_from_reconstruction
from mvgnerf.data.readers.base import PosedImages, as_path
from mvgnerf.errors import MvgnerfError

FORMAT = "colmap"


def is_colmap_model(folder: Path) -> bool:
    """Whether ``folder`` holds ``cameras`` and ``images`` model files of one kind."""
    return any((folder / f"cameras.{e}").is_file() and (folder / f"images.{e}").is_file() for e in ("bin", "txt"))


def find_colmap_model(root: Path) -> Path | None:
    for folder in (root / "sparse" / "0", root / "sparse", root):
        if is_colmap_model(folder):
            return folder
    return None


def _image_folder_candidates(model: Path) -> list[Path]:
    """``images/`` of the workspace that holds ``sparse/0`` or ``sparse``, then near the model."""
    out = []
    if model.name != "sparse" and model.parent.name == "sparse":
        out.append(model.parent.parent / "images")
    out += [model.parent / "images", model / "images"]
    return list(dict.fromkeys(out))


def read_colmap_folder(path: str | os.PathLike, images: str | os.PathLike | None = None) -> PosedImages:
    """Read a COLMAP model found in ``path``; ``images`` overrides the image folder."""
    path = as_path(path)
    model = find_colmap_model(path)
    if model is None:
        raise MvgnerfError(f"{path} holds no COLMAP model (in sparse/0, sparse/ or the folder itself)")
    rec = read_reconstruction(model)
    views = views_from_reconstruction(rec)
    if not views:
        raise MvgnerfError(f"the COLMAP model in {model} has no registered images")
    candidates = [as_path(images)] if images is not None else _image_folder_candidates(model)
    for folder in candidates:
        if all((folder / v.name).is_file() for v in views):
            return PosedImages(
                views=views,
                image_paths={v.name: folder / v.name for v in views},
                format=FORMAT,
                points=points_from_reconstruction(rec, views),
            )
    raise MvgnerfError(
        f"the images of the COLMAP model in {model} were not found (e.g. {views[0].name})",
        hint=f"looked in {', '.join(str(c) for c in candidates)}; put the images in one of them",
    )
