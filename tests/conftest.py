"""Shared fixtures: the real photo sets beside the repository, and a small synthetic scene."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def pytest_addoption(parser):
    parser.addoption("--device", default="cpu",
                     help="torch device of the tests marked `device` (cpu by default; `pytest -m device --device cuda` on a GPU)")


@pytest.fixture(scope="session")
def device(request):
    """The torch device of the device-agnostic tests (marker ``device``), from ``--device``."""
    import torch

    name = request.config.getoption("--device")
    if name.startswith("cuda") and not torch.cuda.is_available():
        pytest.skip(f"--device {name}: torch sees no CUDA device")
    return torch.device(name)


@pytest.fixture(scope="session")
def ray_cluster():
    """A local Ray cluster of 2 CPUs for the whole session (the cluster extra; skipped without it)."""
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -e .[cluster])")
    os.environ.setdefault("RAY_worker_niceness", "0")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def data_root() -> Path:
    return Path(os.environ.get("MVGNERF_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    root = data_root()
    if not root.is_dir():
        pytest.skip(f"real photo sets not found at {root} (set MVGNERF_DATA)")
    return root


@pytest.fixture(scope="session")
def small_scene(tmp_path_factory):
    """The object preset at low resolution: 8 views of 96x72."""
    from mvgnerf.scenes.synthetic import SceneConfig, generate_scene

    out = tmp_path_factory.mktemp("scene") / "ws"
    cfg = SceneConfig(output=out, num_views=8, width=96, height=72, num_gt_points=30_000, num_sparse_points=800)
    return generate_scene(cfg), cfg
