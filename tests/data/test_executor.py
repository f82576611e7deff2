"""Executors: local and Ray give the same results; a missing Ray is a clear error."""

from __future__ import annotations

import builtins

import pytest

from mvgnerf.data.executor import ClusterOptions, LocalExecutor, RayExecutor, make_executor
from mvgnerf.errors import MvgnerfError


def _square(x: int) -> int:
    return x * x


def test_local_executor_runs_jobs_in_order():
    out = list(LocalExecutor().map(_square, iter(range(5)), 5, desc="t"))
    assert out == [(i, i * i) for i in range(5)]


def test_ray_executor_returns_every_result(ray_cluster):
    import math

    ex = make_executor(ClusterOptions(executor="ray"))  # a function the workers can import
    out = dict(ex.map(math.factorial, (i for i in range(9)), 9, desc="t"))  # more jobs than its window
    ex.close()
    assert out == {i: math.factorial(i) for i in range(9)}


def test_missing_ray_is_a_clear_error(monkeypatch):
    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(MvgnerfError, match="needs Ray") as err:
        RayExecutor(ClusterOptions(executor="ray"))
    assert ".[cluster]" in err.value.hint


def test_a_failing_ray_task_is_a_clear_error(ray_cluster):
    import math

    ex = make_executor(ClusterOptions(executor="ray"))
    with pytest.raises(MvgnerfError, match="a Ray task failed: ValueError: math domain error"):
        list(ex.map(math.sqrt, [4.0, -1.0], 2, desc="t"))
    with pytest.raises(MvgnerfError, match="asks for 1 GPUs"):
        list(make_executor(ClusterOptions(executor="ray", num_gpus=1)).map(math.sqrt, [1.0], 1, desc="t"))
