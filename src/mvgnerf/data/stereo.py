"""COLMAP's dense-workspace config files, ``stereo/patch-match.cfg`` and ``stereo/fusion.cfg``.

``patch-match.cfg`` holds pairs of lines: a reference image, then its sources, comma
separated (COLMAP also accepts ``;``), or ``__auto__, N`` (the N images sharing most
sparse points) or ``__all__``. ``fusion.cfg`` lists the images to fuse, one per line.
Names are image file names with their extension, as in ``images/``. This is the one
reader and writer of both (map paths are :class:`mvgnerf.data.workspace.Workspace`'s).
"""

from __future__ import annotations

import os
from pathlib import Path

from mvgnerf.data.atomic import atomic_write_text
from mvgnerf.errors import MvgnerfError


COLMAP_AUTO_SOURCES = 20  # COLMAP's undistorter writes `__auto__, 20`: its sources per image


def write_stereo_configs(stereo_dir: str | os.PathLike, sources: dict[str, list[str] | None],
                         auto_sources: int = COLMAP_AUTO_SOURCES) -> None:
    """``patch-match.cfg`` (``None`` sources: ``__auto__, auto_sources``) and ``fusion.cfg``, atomically."""
    stereo_dir = Path(stereo_dir)
    names = sorted(sources)
    lines = "".join(f"{n}\n{', '.join(sources[n]) if sources[n] is not None else f'__auto__, {auto_sources}'}\n"
                    for n in names)
    atomic_write_text(stereo_dir / "patch-match.cfg", lines)
    atomic_write_text(stereo_dir / "fusion.cfg", "".join(f"{n}\n" for n in names))


def read_patch_match_cfg(path: str | os.PathLike) -> dict[str, list[str] | None]:
    """Reference name -> source names, ``None`` for ``__auto__`` / ``__all__`` (blank lines and
    ``#`` comments ignored)."""
    path = Path(path)
    lines = [ln.strip() for ln in path.read_text().splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    if len(lines) % 2:
        raise MvgnerfError(
            f"{path}: expected pairs of lines (reference image, source images), got {len(lines)} lines",
            hint="fix or delete the file; without it every other training view is a source",
        )
    config: dict[str, list[str] | None] = {}
    for ref, src in zip(lines[::2], lines[1::2]):
        if src.startswith(("__auto__", "__all__")):
            config[ref] = None
        elif "," in src or ";" in src:
            config[ref] = [s.strip() for s in src.replace(";", ",").split(",") if s.strip()]
        else:
            config[ref] = src.split()
    return config


def read_fusion_cfg(path: str | os.PathLike) -> list[str]:
    """The image names of a ``fusion.cfg``."""
    return [ln.strip() for ln in Path(path).read_text().splitlines() if ln.strip() and not ln.startswith("#")]
