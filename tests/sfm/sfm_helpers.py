"""Helpers of the SfM tests: where the real photo sets are, and synthetic inputs.

The photos are read from ``../shared/data`` (or ``$MVGNERF_DATA``) and never copied into
the repository; tests that need them are skipped with the reason when absent.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

KERMIT_SIZE = 320  # longest side for features and undistorted images: keeps a run ~3 s


def data_root() -> Path:
    env = os.environ.get("MVGNERF_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "data"


def kermit_dir() -> Path:
    folder = data_root() / "kermit" / "images"
    if not folder.is_dir() or len(list(folder.glob("*.jpg"))) < 11:
        pytest.skip(f"kermit photos not found in {folder} (set MVGNERF_DATA to the shared data folder)")
    return folder


def noise_images(folder: Path, count: int, size: tuple[int, int] = (320, 240), seed: int = 0) -> Path:
    """``count`` unrelated random-noise PNGs (plenty of SIFT features, nothing to match)."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(count):
        img = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
        Image.fromarray(img).save(folder / f"noise{i}.png")
    return folder


def leftovers(parent: Path) -> list[Path]:
    """Temporary files or folders that a write left beside its destination."""
    return [p for p in parent.iterdir() if p.name.startswith(".")]
