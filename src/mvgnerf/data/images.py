"""Reading and writing images, with errors that name the file and the fix."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from mvgnerf.data.atomic import atomic_write_bytes
from mvgnerf.errors import MvgnerfError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files directly in ``folder``, sorted by name."""
    folder = Path(folder)
    if not folder.exists():
        raise MvgnerfError(f"image folder {folder} does not exist", hint="check the path")
    if not folder.is_dir():
        raise MvgnerfError(f"{folder} is not a folder", hint="pass the folder that holds the images")
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)


def read_image(path: str | os.PathLike) -> np.ndarray:
    """An image as float32 RGB ``[H, W, 3]`` in ``[0, 1]``."""
    path = Path(path)
    if not path.exists():
        raise MvgnerfError(f"image {path} does not exist")
    if path.stat().st_size == 0:
        raise MvgnerfError(f"image {path} is empty (0 bytes)", hint="remove or replace the file")
    try:
        with Image.open(path) as im:
            im.load()
            rgb = np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise MvgnerfError(f"image {path} cannot be read: {exc}", hint="remove or replace the file") from exc
    return rgb


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """A mask image as bool ``[H, W]`` (any channel above half intensity)."""
    path = Path(path)
    try:
        with Image.open(path) as im:
            a = np.asarray(im.convert("L"))
    except (UnidentifiedImageError, OSError) as exc:
        raise MvgnerfError(f"mask {path} cannot be read: {exc}") from exc
    return a > 127


def encode_png(array: np.ndarray) -> bytes:
    """Encode float ``[0, 1]`` or uint8 ``[H, W]`` / ``[H, W, 3]`` as PNG bytes."""
    a = np.asarray(array)
    if a.dtype == bool:
        a = a.astype(np.uint8) * 255
    elif a.dtype != np.uint8:
        a = np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


def write_png(path: str | os.PathLike, array: np.ndarray) -> None:
    atomic_write_bytes(path, encode_png(array))
