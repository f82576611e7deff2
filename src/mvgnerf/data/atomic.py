"""Atomic file and directory writes.

Every output is written under a temporary name beside its destination and renamed
into place only once complete, so an interrupted or failed stage never leaves a
half-written file and never destroys the previous result.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from mvgnerf.errors import MvgnerfError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _check_writable(directory: Path) -> None:
    if not os.access(directory, os.W_OK | os.X_OK):
        raise MvgnerfError(f"cannot write to {directory}", hint="choose a writable output folder")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` on success.

    The caller writes the file at the yielded path (any library, any format). On an
    exception the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _check_writable(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; outputs are ordinary files
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            raise _disk_full(path, _size(tmp_path)) from exc
        raise
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


class DiskFullError(MvgnerfError):
    """A write ran out of space (the message says which file, how much, what is left)."""


def _size(tmp: Path) -> int:
    if tmp.is_dir():
        return sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file())
    return tmp.stat().st_size if tmp.exists() else 0


def _disk_full(path: Path, written: int, needed: int | None = None) -> DiskFullError:
    free = shutil.disk_usage(path.parent).free
    need = (f"{needed / 1e6:.2f} MB needed" if needed else
            f"more than the {written / 1e6:.2f} MB written before it filled")
    return DiskFullError(f"no space left on the device writing {path} ({need}; {free / 1e6:.2f} MB free there)",
                         hint="free some space or choose an output folder on another disk; earlier outputs are intact")


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            tmp.write_bytes(data)
    except DiskFullError as exc:
        raise _disk_full(path, 0, len(data)) from exc.__cause__


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty temporary directory beside ``path``; swap it in on success.

    An existing ``path`` is replaced only after the new one is complete; on an
    exception the temporary directory is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _check_writable(path.parent)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700
    try:
        try:
            yield tmp
        except OSError as exc:
            if exc.errno == errno.ENOSPC:
                raise _disk_full(path, _size(tmp)) from exc
            raise
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.replace(path, old / path.name)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
