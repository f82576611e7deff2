"""COLMAP's dense array format (``stereo/depth_maps/*.bin``, ``normal_maps``).

A text header ``"W&H&C&"`` followed by float32 values, channel planes one after the
other, each plane in row-major order: the layout of COLMAP's ``Mat<float>`` and of
its ``read_write_dense.py``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mvgnerf.data.atomic import atomic_path
from mvgnerf.errors import MvgnerfError


def _header(data: bytes, path) -> tuple[int, int, int, int]:
    """``(width, height, channels, offset of the values)`` from the start of an array file."""
    header_end = -1
    for _ in range(3):
        header_end = data.find(b"&", header_end + 1)
        if header_end < 0:
            raise MvgnerfError(f"{path} is not a COLMAP array file (no W&H&C& header)")
    try:
        width, height, channels = (int(v) for v in data[:header_end].split(b"&"))
    except ValueError as exc:
        raise MvgnerfError(f"{path} has a malformed COLMAP array header") from exc
    return width, height, channels, header_end + 1


def array_shape(path: str | os.PathLike) -> tuple[int, int]:
    """``(height, width)`` of a COLMAP array, from its header alone."""
    with open(path, "rb") as f:
        width, height, _, _ = _header(f.read(64), path)
    return height, width


def read_array(path: str | os.PathLike) -> np.ndarray:
    """Read a COLMAP array as ``[H, W]`` (one channel) or ``[H, W, C]`` float32."""
    data = Path(path).read_bytes()
    width, height, channels, offset = _header(data, path)
    values = np.frombuffer(data, dtype=np.float32, offset=offset)
    if values.size != width * height * channels:
        raise MvgnerfError(
            f"{path}: header says {width}x{height}x{channels} values, file holds {values.size}"
        )
    array = values.reshape(channels, height, width).transpose(1, 2, 0)
    return array[..., 0].copy() if channels == 1 else array.copy()


def write_array(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write ``[H, W]`` or ``[H, W, C]`` as a COLMAP array, atomically."""
    array = np.asarray(array, dtype=np.float32)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3:
        raise ValueError(f"expected [H, W] or [H, W, C], got shape {array.shape}")
    height, width, channels = array.shape
    header = f"{width}&{height}&{channels}&".encode()
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header)
            f.write(np.ascontiguousarray(array.transpose(2, 0, 1)).tobytes())


def resample_nearest(array: np.ndarray, height: int, width: int) -> np.ndarray:
    """A map ``[H, W, ...]`` sampled at the pixel centres of a ``[height, width]`` grid over
    the same image: output pixel ``(i, j)`` is input pixel
    ``(floor((i + 0.5) H / height), floor((j + 0.5) W / width))`` (nearest, so "no estimate"
    zeros are never blended into depths)."""
    H, W = array.shape[:2]
    if (H, W) == (height, width):
        return array
    rows = np.minimum(((np.arange(height) + 0.5) * (H / height)).astype(np.int64), H - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * (W / width)).astype(np.int64), W - 1)
    return array[rows[:, None], cols[None, :]]
