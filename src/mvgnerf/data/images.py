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
BACKGROUNDS = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0)}  # what alpha is composited over
FOREGROUND_ALPHA = 0.5  # a pixel of an alpha channel is foreground above this (its mask)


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


def _open_failed(path: Path, exc: Exception) -> MvgnerfError:
    return MvgnerfError(f"image {path} cannot be read: {exc}", hint="remove or replace the file")


def has_alpha(path: str | os.PathLike) -> bool:
    """Whether the image file has an alpha channel (or a transparent palette colour); header only."""
    try:
        with Image.open(path) as im:
            return im.mode in ("RGBA", "LA", "PA", "RGBa", "La") or "transparency" in im.info
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise _open_failed(Path(path), exc) from exc


def read_rgba(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """An image as float32 RGB ``[H, W, 3]`` and its alpha ``[H, W]`` in ``[0, 1]``
    (``None`` without an alpha channel). The colour is as stored (straight alpha)."""
    path = Path(path)
    if not has_alpha(path):
        return read_image(path), None
    try:
        with Image.open(path) as im:
            im.load()
            rgba = np.asarray(im.convert("RGBA"), dtype=np.float32) / 255.0
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise _open_failed(path, exc) from exc
    return rgba[..., :3], rgba[..., 3]


def composite(rgb: np.ndarray, alpha: np.ndarray, background: str) -> np.ndarray:
    """``rgb [H, W, 3]`` over the ``background`` colour (a :data:`BACKGROUNDS` name) by
    ``alpha [H, W]``: ``a c + (1 - a) b``, PNG's straight alpha."""
    if background not in BACKGROUNDS:
        raise MvgnerfError(f"unknown background {background!r}", hint=f"use one of {', '.join(BACKGROUNDS)}")
    a = np.asarray(alpha, dtype=np.float32)[..., None]
    return (a * rgb + (1.0 - a) * np.asarray(BACKGROUNDS[background], dtype=np.float32)).astype(np.float32)


def resize_image(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """A float image ``[H, W, C]`` (or ``[H, W]``) resized to ``[height, width]`` by area
    averaging (each output pixel is the mean over its footprint, as
    :meth:`mvgnerf.data.camera.Camera.resized` assumes)."""
    a = np.asarray(rgb, dtype=np.float32)
    if a.shape[:2] == (height, width):
        return a
    planes = a[..., None] if a.ndim == 2 else a
    out = np.stack([np.asarray(Image.fromarray(np.ascontiguousarray(planes[..., c]))
                               .resize((width, height), Image.Resampling.BOX)) for c in range(planes.shape[2])], -1)
    return out[..., 0] if a.ndim == 2 else out


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """A mask image as bool ``[H, W]`` (any channel above half intensity)."""
    path = Path(path)
    try:
        with Image.open(path) as im:
            a = np.asarray(im.convert("L"))
    except (UnidentifiedImageError, OSError) as exc:
        raise MvgnerfError(f"mask {path} cannot be read: {exc}") from exc
    return a > 127


def _uint8(array: np.ndarray) -> np.ndarray:
    a = np.asarray(array)
    if a.dtype == bool:
        return a.astype(np.uint8) * 255
    if a.dtype != np.uint8:
        return np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)
    return a


def encode_png(array: np.ndarray) -> bytes:
    """Encode float ``[0, 1]`` or uint8 ``[H, W]`` / ``[H, W, 3]`` as PNG bytes."""
    buf = io.BytesIO()
    Image.fromarray(_uint8(array)).save(buf, format="PNG")
    return buf.getvalue()


def write_image(path: str | os.PathLike, array: np.ndarray) -> None:
    """Like :func:`write_png`, in the format of the path's extension (8 bits)."""
    path = Path(path)
    buf = io.BytesIO()
    Image.fromarray(_uint8(array)).save(buf, format=Image.registered_extensions().get(path.suffix.lower(), "PNG"))
    atomic_write_bytes(path, buf.getvalue())


def write_png(path: str | os.PathLike, array: np.ndarray) -> None:
    atomic_write_bytes(path, encode_png(array))
