"""Fixtures of the SfM tests: one small SfM run on kermit shared by the read-only tests."""

from __future__ import annotations

from pathlib import Path

import pytest
from sfm_helpers import KERMIT_SIZE, kermit_dir

from mvgnerf.sfm import SfmConfig, run_sfm


@pytest.fixture(scope="session")
def kermit_photos(tmp_path_factory) -> Path:
    """A folder of links to the 11 kermit photos plus one truncated (corrupt) JPEG."""
    src = kermit_dir()
    folder = tmp_path_factory.mktemp("kermit_photos")
    for path in sorted(src.glob("*.jpg")):
        (folder / path.name).symlink_to(path)
    data = (src / "kermit000.jpg").read_bytes()
    (folder / "broken.jpg").write_bytes(data[: len(data) // 3])  # truncated mid-scan
    return folder


@pytest.fixture(scope="session")
def kermit_ws(kermit_photos, tmp_path_factory) -> Path:
    """One estimated-pose workspace of kermit (features and images at 320 px)."""
    out = tmp_path_factory.mktemp("kermit_run") / "ws"
    assert run_sfm(SfmConfig(images=kermit_photos, output=out, max_image_size=KERMIT_SIZE, seed=0)) == 0
    return out
