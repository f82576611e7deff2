"""Data-parallel training with torch.distributed: 2 gloo ranks against one process with the
same global batch, rank-0-only outputs, and --resume with N ranks."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from mvgnerf.nerf import TrainConfig, run_train
from mvgnerf.nerf.checkpoint import CHECKPOINT_NAME, read_checkpoint
from mvgnerf.nerf.distributed import rank_seed

STEPS = 20


def _cfg(ws, ranks: int, **kw) -> TrainConfig:
    """The tiny fast-field run of the training tests; the per-rank batch halves with 2 ranks."""
    per = 512 // ranks
    base = dict(method="mvg-nerf", steps=STEPS, batch_rays=per, target_samples=16384 // ranks, max_batch_rays=per,
                samples=64, log2_table=12, eval_every=0, eval_views=0, checkpoint_every=10, log_every=1,
                progress=False, threads=1, run_name=f"r{ranks}", nproc=ranks)
    base.update(kw)
    return TrainConfig(ws, **base)


def _log(ws, name) -> list[dict]:
    lines = (ws / "nerf" / name / "log.jsonl").read_text().splitlines()
    return [e for e in map(json.loads, lines) if "total" in e]


@pytest.fixture(scope="module")
def runs(tiny_scene, tmp_path_factory):
    import shutil

    ws = tmp_path_factory.mktemp("ddp") / "ws"
    shutil.copytree(tiny_scene, ws)
    assert run_train(_cfg(ws, 1)) == 0
    assert run_train(_cfg(ws, 2)) == 0  # launches torchrun --nproc-per-node 2 (gloo)
    return ws


def test_two_ranks_follow_the_single_process_loss_curve(runs):
    """Both runs start from the same weights and take the same number of rays per step
    (512 globally; the fast field's batch adapts from there), but the ranks draw their
    own rays, so the curves differ by batch noise only. Tolerance: 4 standard errors of
    the difference of two 10-step means, the noise estimated from each curve's
    step-to-step scatter around its linear trend."""
    one, two = _log(runs, "r1"), _log(runs, "r2")
    assert [e["step"] for e in one] == [e["step"] for e in two] == list(range(1, STEPS + 1))
    a = np.array([e["total"] for e in one])
    b = np.array([e["total"] for e in two])
    t = np.arange(STEPS)
    late = slice(STEPS // 2, STEPS)

    def noise(y):
        return np.std(y[late] - np.polyval(np.polyfit(t[late], y[late], 1), t[late]), ddof=2)

    sigma = np.sqrt(noise(a) ** 2 + noise(b) ** 2)
    assert abs(a[late].mean() - b[late].mean()) < 4 * sigma / np.sqrt(STEPS // 2) + 1e-3 * a[late].mean()
    assert a[late].mean() < 0.8 * a[0] and b[late].mean() < 0.8 * b[0]  # both learn
    assert abs(a[0] - b[0]) < 0.25 * a[0]  # same initial weights, different rays
    # the global batch: summed over the ranks
    assert abs(np.mean([e["rays"] for e in two[:3]]) - np.mean([e["rays"] for e in one[:3]])) < 0.1 * one[0]["rays"]


def test_rank_zero_writes_and_the_checkpoint_holds_every_rank_stream(runs):
    state = read_checkpoint(runs / "nerf" / "r2" / CHECKPOINT_NAME)
    assert state["step"] == STEPS
    streams = state["rng"]["ray_generators"]
    assert len(streams) == 2 and not torch.equal(streams[0], streams[1])
    entry = json.loads((runs / "manifest.json").read_text())["stages"]["train"]["runs"]["r2"]
    assert entry["ranks"] == 2 and entry["steps"] == STEPS
    assert len((runs / "nerf" / "r2" / "log.jsonl").read_text().splitlines()) == STEPS  # one writer


def test_resume_with_two_ranks_continues(runs):
    """torchrun directly (`-m mvgnerf.nerf.train`), resuming the 2-rank run to 30 steps: it
    continues from step 20, and the ranks stay in sync (checked at the end of the run)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2", "-m", "mvgnerf.nerf.train",
           str(runs), "--run-name", "r2", "--resume", "--steps", "30", "--batch-rays", "256",
           "--target-samples", "8192", "--max-batch-rays", "256", "--samples", "64", "--log2-table", "12",
           "--eval-every", "0", "--eval-views", "0", "--log-every", "1", "--no-progress", "--threads", "1"]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    steps = [e["step"] for e in _log(runs, "r2")]
    assert steps == list(range(1, 31))
    assert read_checkpoint(runs / "nerf" / "r2" / CHECKPOINT_NAME)["step"] == 30


def test_rank_streams_differ_and_are_seeded():
    assert rank_seed(0, 0) != rank_seed(0, 1) and rank_seed(0, 1) == rank_seed(0, 1)
