"""Executors of per-image work: in this process, or as tasks on a Ray cluster.

A stage hands :meth:`Executor.map` a module-level function and its jobs (picklable
objects, one per reference image) and gets ``(job, result)`` pairs back as they finish,
with a progress bar over finished images; it writes and registers each result itself,
so an interrupted run keeps what finished and a rerun skips it.

* ``local`` (the default): the jobs in order, in this process. Needs no Ray.
* ``ray``: each job is one Ray task with declared resources (``num_cpus``,
  ``num_gpus``); a task whose worker dies (killed, node lost) is retried by Ray up to
  ``max_retries`` times, so the run completes. ``address``: ``auto`` (a running cluster,
  e.g. ``ray start --head``), ``ray://HOST:10001`` (Ray Client) or ``local`` (start a
  throw-away cluster on this machine). Ray is an optional extra:
  ``pip install -e .[cluster]``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from tqdm import tqdm

from mvgnerf.errors import MvgnerfError

ExecutorName = Literal["local", "ray"]
CLUSTER_HINT = "install the cluster extra: pip install -e .[cluster] (or pip install ray)"


@dataclass
class ClusterOptions:
    """Where the per-image work runs (shared by `mvgnerf mvs` and `mvgnerf confidence`)."""

    executor: ExecutorName = "local"
    """local: in this process; ray: one Ray task per image on a cluster (needs the cluster extra)."""
    address: str = "auto"
    """With --executor ray: auto (the running cluster, e.g. `ray start --head`), ray://HOST:10001 (Ray Client), or local (start one on this machine)."""
    shared_workspace: Path | None = None
    """With --executor ray: the workspace's path as every worker sees it (a shared file system); workers read their inputs and write their maps there. Without it the driver reads the inputs, ships them and writes the maps."""
    num_cpus: float = 1.0
    """With --executor ray: CPUs each task declares (and the torch threads it uses)."""
    num_gpus: float = 0.0
    """With --executor ray: GPUs each task declares (e.g. 1 for one task per GPU, 0.5 for two)."""
    max_retries: int = 3
    """With --executor ray: times Ray re-runs a task whose worker died (killed, node lost)."""


class Executor:
    def map(self, fn: Callable[[Any], Any], jobs: Iterable, total: int, desc: str,
            unit: str = "image") -> Iterator[tuple[Any, Any]]:
        """``(job, fn(job))`` for every job of ``jobs`` (``total`` of them), as they finish."""
        raise NotImplementedError

    def close(self) -> None:
        pass


class LocalExecutor(Executor):
    """The jobs in order, in this process."""

    def map(self, fn, jobs, total, desc, unit="image"):
        for job in tqdm(jobs, total=total, desc=desc, unit=unit):
            yield job, fn(job)


def _with_threads(fn: Callable, threads: int, job):
    """Run ``fn(job)`` with ``threads`` torch threads (a Ray worker's declared CPUs)."""
    import torch

    torch.set_num_threads(max(1, threads))
    return fn(job)


class RayExecutor(Executor):
    """One Ray task per job; results as they finish. Jobs are made lazily and at most
    ``2 x`` the cluster's CPUs (per task) are in flight, so the driver holds a bounded
    number of inputs."""

    def __init__(self, options: ClusterOptions) -> None:
        try:
            import ray
        except ImportError as exc:
            raise MvgnerfError("--executor ray needs Ray, which is not installed", hint=CLUSTER_HINT) from exc
        self.ray, self.options = ray, options
        self.started = False
        if not ray.is_initialized():
            if options.address == "local":
                # Ray starts workers at nice 15 by default: on a busy machine they starved
                # behind ordinary processes (an import of torch took 90 s instead of 4)
                os.environ.setdefault("RAY_worker_niceness", "0")
            env = {"PYTHONPATH": os.environ["PYTHONPATH"]} if os.environ.get("PYTHONPATH") else {}
            try:
                ray.init(address=None if options.address == "local" else options.address, include_dashboard=False,
                         log_to_driver=False, runtime_env={"env_vars": env} if env else None)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise MvgnerfError(
                    f"could not connect to the Ray cluster at {options.address!r}: {exc}",
                    hint="start one with `ray start --head` (then --address auto), pass --address ray://HOST:10001, "
                    "or --address local for a cluster on this machine",
                ) from exc
            self.started = True

    def map(self, fn, jobs, total, desc, unit="image"):
        ray, o = self.ray, self.options
        task = ray.remote(_with_threads).options(num_cpus=o.num_cpus, num_gpus=o.num_gpus, max_retries=o.max_retries,
                                                 retry_exceptions=False)
        resources = ray.cluster_resources()
        for kind, want in (("CPU", o.num_cpus), ("GPU", o.num_gpus)):
            if want > resources.get(kind, 0.0):
                raise MvgnerfError(f"each task asks for {want:g} {kind}s, the Ray cluster has {resources.get(kind, 0.0):g}",
                                   hint="lower --num-cpus / --num-gpus, or add nodes with them")
        window = max(2, int(2 * resources.get("CPU", 1.0) / max(o.num_cpus, 1e-3)))
        jobs = iter(jobs)
        pending: dict = {}
        try:
            with tqdm(total=total, desc=f"{desc} (ray)", unit=unit) as bar:
                while True:
                    while len(pending) < window and (job := next(jobs, None)) is not None:
                        pending[task.remote(fn, max(1, int(o.num_cpus)), job)] = job
                    if not pending:
                        break
                    done, _ = ray.wait(list(pending), num_returns=1)
                    for ref in done:
                        job = pending.pop(ref)
                        yield job, self._result(ref)
                        bar.update(1)
        finally:  # an error or Ctrl-C here: the tasks still queued or running are dropped
            for ref in pending:
                ray.cancel(ref, force=True)

    def _result(self, ref):
        """A task's result; its failure (after Ray's retries) as a clear error."""
        try:
            return self.ray.get(ref)
        except self.ray.exceptions.RayTaskError as exc:
            cause = exc.cause if isinstance(getattr(exc, "cause", None), Exception) else exc
            if isinstance(cause, MvgnerfError):
                raise MvgnerfError(str(cause), hint=cause.hint) from None
            raise MvgnerfError(f"a Ray task failed: {type(cause).__name__}: {cause}".splitlines()[0],
                               hint="its worker's log is in the Ray session folder (/tmp/ray/session_latest/logs)") from exc
        except self.ray.exceptions.RayError as exc:
            raise MvgnerfError(f"a Ray task was lost after {self.options.max_retries} retries: {type(exc).__name__}",
                               hint="check the cluster's nodes (`ray status`), or raise --max-retries") from exc

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()


def make_executor(options: ClusterOptions) -> Executor:
    if options.executor == "local":
        return LocalExecutor()
    if options.executor == "ray":
        return RayExecutor(options)
    raise MvgnerfError(f"unknown executor {options.executor!r}", hint="use local or ray")
