"""Data-parallel training with ``torch.distributed``: ``torchrun`` or ``mvgnerf train --nproc N``.

Conventions (every rank runs the same training loop):

* **Process group** from torchrun's environment (``RANK``, ``WORLD_SIZE``,
  ``LOCAL_RANK``): gloo on the CPU, NCCL on CUDA (rank ``r`` on ``cuda:LOCAL_RANK``).
* **Same model everywhere.** Every rank initialises from the same seed, and after each
  backward the gradients of every parameter (the hash table's included) are averaged
  over the ranks in one flat all-reduce, so the Adam steps, and hence the parameters,
  stay identical: checked at the end of the run (:func:`assert_in_sync`).
* **Own rays per rank.** Ray batches and sample jitter come from a rank-seeded stream
  (:func:`rank_seed`), so the global batch is ``N`` times the per-rank batch. The
  occupancy grid's updates draw from the shared stream seeded with the run's seed, so
  the grid is the same on every rank. With one process the shared stream serves both,
  exactly as without this module.
* **Rank 0 writes**: the log, the checkpoints (with every rank's stream state, so
  ``--resume`` continues each rank's stream with the same ``N``), the manifest, and
  the progress bar. The stop decision (steps, or ``--max-minutes`` of the slowest
  rank) is taken on values all ranks share, so they stop at the same step.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist

from mvgnerf.errors import MvgnerfError


@dataclass(frozen=True)
class Group:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


SINGLE = Group()


def from_env(device: str) -> tuple[Group, str]:
    """The process group torchrun describes in the environment (joined here), and this
    rank's device; ``(SINGLE, device)`` outside torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return SINGLE, device
    if "RANK" not in os.environ:
        raise MvgnerfError(f"WORLD_SIZE is {world} but RANK is not set", hint="start the ranks with torchrun")
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    cuda = device.startswith("cuda") or (device == "auto" and torch.cuda.is_available())
    if cuda and local >= torch.cuda.device_count():
        raise MvgnerfError(f"local rank {local} needs a GPU of its own; this machine has {torch.cuda.device_count()}",
                           hint="give --nproc (or --nproc-per-node) at most the number of GPUs, or --device cpu")
    if cuda:
        device = f"cuda:{local}"
        torch.cuda.set_device(local)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if cuda else "gloo")
    return Group(rank, world, local), device


def shutdown(barrier: bool = True) -> None:
    """Leave the process group, if this process joined one; with ``barrier`` (a run that
    ended normally) only once every rank is done, so none exits while another still
    talks to it (gloo aborted a rank that left early)."""
    if dist.is_available() and dist.is_initialized():
        if barrier:
            dist.barrier()
        dist.destroy_process_group()


def rank_seed(seed: int, rank: int) -> int:
    """The seed of rank ``rank``'s ray stream."""
    return int.from_bytes(hashlib.sha256(f"rays|{seed}|{rank}".encode()).digest()[:8], "little") & (2**63 - 1)


def average_gradients(params: list[torch.nn.Parameter], group: Group) -> None:
    """Every parameter's gradient averaged over the ranks, in one flat all-reduce. A
    parameter without a gradient on some rank counts as zero there; one without a
    gradient on every rank keeps none (as a single process would)."""
    if not group.active:
        return
    has = torch.tensor([p.grad is not None for p in params], dtype=torch.float64)
    has = torch.tensor(reduce_values(has.tolist(), group, "max")) > 0
    used = [p for p, h in zip(params, has.tolist()) if h]
    if not used:
        return
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in used]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= group.world
    offset = 0
    for p, g in zip(used, grads):
        n = g.numel()
        p.grad = flat[offset : offset + n].view_as(p).clone()
        offset += n


def reduce_values(values: list[float], group: Group, op: str = "mean") -> list[float]:
    """``values`` reduced over the ranks (``mean`` or ``max``), in float64."""
    if not group.active:
        return list(values)
    t = torch.tensor(values, dtype=torch.float64)
    if dist.get_backend() == "nccl":
        t = t.cuda()
    dist.all_reduce(t, op=dist.ReduceOp.MAX if op == "max" else dist.ReduceOp.SUM)
    if op == "mean":
        t /= group.world
    return t.cpu().tolist()


def gather(obj, group: Group) -> list:
    """``obj`` of every rank, in rank order (every rank gets the list)."""
    if not group.active:
        return [obj]
    out = [None] * group.world
    dist.all_gather_object(out, obj)
    return out


def checksum(params: list[torch.nn.Parameter]) -> str:
    h = hashlib.sha256()
    for p in params:
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def assert_in_sync(params: list[torch.nn.Parameter], group: Group) -> None:
    """Raise when the ranks' parameters differ (they must stay bit-identical)."""
    sums = gather(checksum(params), group)
    if len(set(sums)) > 1:
        raise MvgnerfError(f"data-parallel ranks diverged: parameter checksums differ across {group.world} ranks")


def launch(config: dict, nproc: int, workdir: Path) -> None:
    """Run ``python -m mvgnerf.nerf.rank CONFIG.json`` on ``nproc`` local ranks, as
    ``torchrun --standalone`` does, in this process's elastic agent (a rank's failure is a
    clear error here, and Ctrl-C stops the ranks before this returns)."""
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.launcher.api import LaunchConfig, elastic_launch

    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / "distributed-config.json"
    path.write_text(json.dumps(config, indent=1))
    launch_config = LaunchConfig(min_nodes=1, max_nodes=1, nproc_per_node=nproc, run_id=f"mvgnerf-{os.getpid()}",
                                 rdzv_backend="c10d", rdzv_endpoint="localhost:0", max_restarts=0)
    try:
        elastic_launch(launch_config, sys.executable)("-m", "mvgnerf.nerf.rank", str(path))
    except ChildFailedError as exc:
        failures = "; ".join(f"rank {f.local_rank}: exit status {f.exitcode}" for f in exc.failures.values())
        raise MvgnerfError(f"data-parallel training with {nproc} ranks failed ({failures})",
                           hint="the ranks' messages are above") from None
