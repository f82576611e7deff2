"""Checks of the photo folder and the output folder, run before any long computation.

Unreadable photos (corrupt, truncated, empty or not images at all) are **skipped with a
warning**, as COLMAP itself would skip them, as long as enough readable photos remain;
the skipped names and reasons are recorded in the manifest. Every other problem is a
:class:`MvgnerfError` naming the fix.
"""

from __future__ import annotations

import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from PIL import Image, UnidentifiedImageError

from mvgnerf.data.images import list_images
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError

MIN_IMAGES = 3  # two views fix only a relative pose up to scale; three is the least SfM can check


@dataclass
class PhotoSet:
    """The readable photos of a folder: names relative to ``folder``, and their sizes."""

    folder: Path
    names: list[str]
    sizes: dict[str, tuple[int, int]]  # name -> (width, height)
    skipped: dict[str, str] = field(default_factory=dict)  # name -> why it was skipped

    @property
    def uniform_size(self) -> bool:
        return len(set(self.sizes.values())) <= 1


def image_folder(folder: Path) -> Path:
    """``folder``, or its ``images/`` or ``image/`` subfolder when only that holds photos."""
    if list_images(folder):
        return folder
    for sub in ("images", "image"):
        if (folder / sub).is_dir() and list_images(folder / sub):
            return folder / sub
    return folder


def check_image(path: Path) -> tuple[int, int]:
    """Decode ``path`` fully (JPEGs at 1/8 scale, which still reads every byte); ``(w, h)``."""
    if path.stat().st_size == 0:
        raise ValueError("the file is empty (0 bytes)")
    try:
        with Image.open(path) as im:
            size = (int(im.width), int(im.height))
            if im.format == "JPEG":
                im.draft("RGB", (max(1, size[0] // 8), max(1, size[1] // 8)))
            im.load()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ValueError(str(exc) or type(exc).__name__) from exc
    if min(size) < 16:
        raise ValueError(f"the image is only {size[0]}x{size[1]} pixels")
    return size


def read_photo_set(folder: Path) -> PhotoSet:
    """The readable photos of ``folder``; warns about and skips unreadable ones."""
    root = image_folder(Path(folder))
    paths = list_images(root)
    if not paths:
        raise MvgnerfError(
            f"no photos in {folder}",
            hint="pass a folder of .jpg/.png/.tif photos (or one with an images/ subfolder)",
        )
    names, sizes, skipped = [], {}, {}
    for path in paths:
        try:
            sizes[path.name] = check_image(path)
            names.append(path.name)
        except ValueError as exc:
            skipped[path.name] = str(exc)
    for name, why in skipped.items():
        print(f"warning: skipping {root / name}: cannot be read ({why})", file=sys.stderr)
    if len(names) < MIN_IMAGES:
        bad = f" ({len(skipped)} more could not be read)" if skipped else ""
        raise MvgnerfError(
            f"{root} holds {len(names)} readable photo(s){bad}; structure from motion needs at least {MIN_IMAGES}",
            hint="add overlapping photos of the scene taken from different positions",
        )
    return PhotoSet(root, names, sizes, skipped)


def _nearest_existing(path: Path) -> Path:
    path = path.absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_writable_parent(output: Path) -> None:
    """Fail early unless the folder that will hold ``output`` can be created and written.

    Tests both permissions (``os.access``) and reality (creating a temporary folder),
    since root passes every permission check but not, e.g., a path under a file.
    """
    anchor = _nearest_existing(output.parent)
    if not anchor.is_dir():
        raise MvgnerfError(f"cannot create --output {output}: {anchor} is a file, not a folder")
    if not os.access(anchor, os.W_OK | os.X_OK):
        raise MvgnerfError(f"cannot write to {anchor}", hint="choose a writable output folder")
    try:
        tempfile.TemporaryDirectory(dir=anchor, prefix=".mvgnerf-write-test-").cleanup()
    except OSError as exc:
        why = exc.strerror or exc
        raise MvgnerfError(f"cannot write to {anchor}: {why}", hint="choose a writable output folder") from exc


def _inside(path: Path, folder: Path) -> bool:
    path, folder = path.resolve(), folder.resolve()
    return path == folder or folder in path.parents


def check_output(output: Path, overwrite: bool, inputs: list[Path]) -> None:
    """Refuse to clobber a workspace without --overwrite, a non-workspace folder ever, or
    a folder that holds the input photos (the swap would delete them)."""
    for source in inputs:
        if _inside(source, output):
            raise MvgnerfError(
                f"the photos ({source}) are inside --output {output}, which is replaced as a whole",
                hint="write the workspace to another folder",
            )
    if output.exists():
        if not output.is_dir():
            raise MvgnerfError(f"--output {output} exists and is not a folder")
        if any(output.iterdir()):
            if not overwrite:
                raise MvgnerfError(f"--output {output} already exists", hint="pass --overwrite to replace it")
            if not Workspace(output).exists():
                raise MvgnerfError(
                    f"--output {output} is not an mvgnerf workspace; refusing to replace it",
                    hint="choose a new or empty folder",
                )
    check_writable_parent(output)
