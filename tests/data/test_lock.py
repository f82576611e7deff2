"""One writer per workspace: a second mvgnerf process on the same folder stops with the PID."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from mvgnerf.data.lock import lock_path, workspace_lock
from mvgnerf.errors import MvgnerfError


def test_a_second_writer_is_stopped_with_the_first_ones_pid(tmp_path):
    ws = tmp_path / "ws"  # need not exist yet
    with workspace_lock(ws, "mvgnerf train"):
        assert lock_path(ws).read_text().startswith(f"{os.getpid()}: mvgnerf train")
        # another process: the CLI refuses with a message, no traceback
        out = subprocess.run([sys.executable, "-m", "mvgnerf", "scene", "-o", str(ws), "--num-views", "4"],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 2
        assert f"is being written by another mvgnerf process (PID {os.getpid()}: mvgnerf train)" in out.stderr
        assert "Traceback" not in out.stderr and not ws.exists()
    # released: the folder is free again, also for this process
    with workspace_lock(ws, "again"):
        pass


def test_the_lock_dies_with_its_process(tmp_path):
    ws = tmp_path / "ws"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from mvgnerf.data.lock import workspace_lock\n"
                               f"with workspace_lock({str(ws)!r}, 'x'):\n    print('held', flush=True); time.sleep(60)"],
                              stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(MvgnerfError, match=f"PID {holder.pid}: x"):
        with workspace_lock(ws, "y"):
            pass
    holder.kill()  # kill -9: the kernel drops the lock, nothing stale remains
    holder.wait()
    with workspace_lock(ws, "y"):
        pass

