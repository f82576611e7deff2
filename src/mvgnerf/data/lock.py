"""One writer per workspace: an advisory lock file beside the folder.

``.NAME.lock`` in the folder's parent (so a folder that does not exist yet can be
locked, and the workspace itself stays as COLMAP expects it; inside the folder where
only it is writable) holds the writer's PID and command. The lock is ``flock``: the kernel drops it when its process ends, however it
ends, so a killed run never leaves a stale lock.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

from mvgnerf.errors import MvgnerfError


def lock_path(folder: str | os.PathLike) -> Path:
    """``.NAME.lock`` beside ``folder``; inside it (``.mvgnerf.lock``) where only the
    folder itself is writable (a workspace at the root of a mount, say)."""
    folder = Path(folder).resolve()
    beside = folder.parent / f".{folder.name}.lock"
    if folder.is_dir() and not os.access(folder.parent, os.W_OK | os.X_OK) and not beside.exists():
        return folder / ".mvgnerf.lock"
    return beside


@contextlib.contextmanager
def workspace_lock(folder: str | os.PathLike, what: str) -> Iterator[None]:
    """Hold the lock of ``folder`` while the block runs; a clear error if another process holds it."""
    path = lock_path(folder)
    if not path.parent.is_dir():  # a new nested output (the command makes it) or a wrong path (it says so)
        yield
        return
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise MvgnerfError(f"cannot write to {path.parent}: {exc.strerror}", hint="choose a writable output folder") from exc
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if not isinstance(exc, BlockingIOError):
                raise MvgnerfError(f"cannot lock {path}: {exc.strerror}",
                                   hint="the file system does not support locks; choose another output folder") from exc
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "unknown"
            raise MvgnerfError(
                f"{Path(folder)} is being written by another mvgnerf process (PID {holder})",
                hint="wait for it to finish or stop it: two writers would mix their outputs",
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}: {what}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock
