"""`mvgnerf mvs --executor ray` (and confidence) on a local Ray cluster: the same maps as
the local executor bit for bit, and a worker killed mid-run loses nothing."""

from __future__ import annotations

import os
import shutil
import signal
import threading
import time

import numpy as np
import pytest

from mvgnerf.confidence import ConfidenceConfig, run_confidence
from mvgnerf.data.arrays import read_array
from mvgnerf.data.executor import ClusterOptions
from mvgnerf.data.workspace import Workspace
from mvgnerf.mvs import MvsConfig, run_mvs


def _maps(ws_root, sub):
    return {p.name: read_array(p) for p in sorted((ws_root / "stereo" / sub).glob("*.bin"))}


@pytest.fixture(scope="module")
def local_run(mvs_scene, quick, tmp_path_factory):
    root = tmp_path_factory.mktemp("ray_local") / "ws"
    shutil.copytree(mvs_scene.root, root, ignore=shutil.ignore_patterns("stereo"))
    assert run_mvs(MvsConfig(workspace=root, **quick)) == 0
    assert run_confidence(ConfidenceConfig(workspace=root)) == 0
    return root


@pytest.mark.parametrize("shared", [False, True])
def test_ray_maps_equal_the_local_executors(ray_cluster, local_run, mvs_scene, quick, tmp_path, shared):
    root = tmp_path / "ws"
    shutil.copytree(mvs_scene.root, root, ignore=shutil.ignore_patterns("stereo"))
    cluster = ClusterOptions(executor="ray", shared_workspace=root if shared else None)
    assert run_mvs(MvsConfig(workspace=root, cluster=cluster, **quick)) == 0
    assert run_confidence(ConfidenceConfig(workspace=root, cluster=cluster)) == 0
    for sub in ("depth_maps", "normal_maps", "confidence_maps"):
        want, got = _maps(local_run, sub), _maps(root, sub)
        assert sorted(got) == sorted(want) and len(want) > 0
        for name in want:
            assert np.array_equal(got[name], want[name]), (sub, name)
    entry = Workspace(root).stage("mvs")
    assert entry["executor"] == "ray" and Workspace(root).stage("confidence")["config"]["cluster"]["executor"] == "ray"


def _busy_workers() -> list:
    import psutil

    return [p for p in psutil.process_iter(["cmdline"]) if any("ray::_with_threads" in a for a in (p.info["cmdline"] or []))]


def test_a_killed_worker_is_retried_and_nothing_is_lost(ray_cluster, local_run, mvs_scene, quick, tmp_path):
    root = tmp_path / "ws"
    shutil.copytree(mvs_scene.root, root, ignore=shutil.ignore_patterns("stereo"))
    errors = []

    def run():
        try:
            run_mvs(MvsConfig(workspace=root, cluster=ClusterOptions(executor="ray"), **quick))
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    thread = threading.Thread(target=run)
    thread.start()
    killed = None
    deadline = time.time() + 120
    while killed is None and thread.is_alive() and time.time() < deadline:
        busy = _busy_workers()
        if busy:
            killed = busy[0].pid
            os.kill(killed, signal.SIGKILL)  # kill -9 of a worker running a task
        time.sleep(0.01)
    thread.join(timeout=300)
    assert killed is not None, "no worker was seen running a task"
    assert not errors, errors
    for sub in ("depth_maps", "normal_maps"):
        want, got = _maps(local_run, sub), _maps(root, sub)
        assert sorted(got) == sorted(want)
        assert all(np.array_equal(got[n], want[n]) for n in want)
