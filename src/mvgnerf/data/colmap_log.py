"""Where COLMAP's own log lines go: a file in the workspace, and the terminal only when asked.

pycolmap logs through glog, by default to the terminal (``alsologtostderr``), which
flooded the output of the stages that call it (``Fusing image [3/27] ...``). Inside
:func:`colmap_log` its lines go to ``WS/logs/colmap-STAGE.TIME.PID`` instead, errors
still reach the terminal, and ``verbose`` shows everything there as well.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def colmap_log(workspace: str | os.PathLike, stage: str, verbose: bool = False) -> Iterator[Path]:
    """Send COLMAP's log of the block to ``WORKSPACE/logs/colmap-STAGE.*`` (returns the folder)."""
    import pycolmap

    log = pycolmap.logging
    folder = Path(workspace) / "logs"
    folder.mkdir(parents=True, exist_ok=True)
    old = (log.logtostderr, log.alsologtostderr, log.minloglevel, log.stderrthreshold)
    log.logtostderr, log.alsologtostderr, log.minloglevel = False, bool(verbose), 0
    log.stderrthreshold = 0 if verbose else 2  # errors always reach the terminal
    log.set_log_destination(log.INFO, str(folder / f"colmap-{stage}."))
    for level in (log.WARNING, log.ERROR, log.FATAL):  # one file: INFO's holds every level
        log.set_log_destination(level, "")
    try:
        yield folder
    finally:
        log.info(f"mvgnerf: end of the {stage} stage's COLMAP log")
        # glog buffers its lines for up to 30 s; a new destination closes (flushes) the file
        log.set_log_destination(log.INFO, "")
        log.logtostderr, log.alsologtostderr, log.minloglevel, log.stderrthreshold = old
