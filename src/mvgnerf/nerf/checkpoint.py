"""Checkpoints of a NeRF run, and :func:`load_field` for the stages after it.

A run lives in ``WS/nerf/<run-name>/``::

    checkpoint.pt     the latest state (written atomically)
    config.json       the training settings, method and field
    log.jsonl         one JSON line per logged step / evaluation

A checkpoint holds only tensors and primitive containers, so it loads with
``torch.load(path, weights_only=True)``: format, version, method, field, run name,
the model and training configs (dicts of primitives), the world-to-NeRF
normalisation, step, elapsed training seconds, model and optimiser state dicts, RNG
states and the evaluation history.
"""

from __future__ import annotations

import io
import os
from dataclasses import asdict, fields
from pathlib import Path

import torch

from mvgnerf.data.atomic import atomic_write_bytes
from mvgnerf.data.normalization import Normalization
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.nerf.fields import Field
from mvgnerf.nerf.model import ModelConfig, RadianceModel

CHECKPOINT_FORMAT = "mvgnerf-nerf-checkpoint"
CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"


def save_checkpoint(path: Path, state: dict) -> None:
    """Write ``state`` (see module doc) atomically."""
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **state}, buf)
    atomic_write_bytes(path, buf.getvalue())


def read_checkpoint(path: Path, map_location="cpu") -> dict:
    path = Path(path)
    if not path.exists():
        raise MvgnerfError(f"no NeRF checkpoint at {path}", hint="train one with `mvgnerf train WS`")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling problem is a bad file
        raise MvgnerfError(f"{path} is not a readable NeRF checkpoint: {exc}") from exc
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise MvgnerfError(f"{path} is not an mvgnerf NeRF checkpoint")
    if state.get("version", 0) > CHECKPOINT_VERSION:
        raise MvgnerfError(f"{path} was written by a newer mvgnerf", hint="upgrade mvgnerf")
    return state


def model_config_from(d: dict) -> ModelConfig:
    known = {f.name for f in fields(ModelConfig)}
    kw = {k: v for k, v in d.items() if k in known}
    if "extent" in kw:
        kw["extent"] = tuple(float(e) for e in kw["extent"])  # a list after JSON
    return ModelConfig(**kw)


def model_config_dict(cfg: ModelConfig) -> dict:
    return asdict(cfg)


def resolve_run_dir(path: str | os.PathLike, run: str | None = None) -> Path:
    """A run folder from a checkpoint file, a run folder, or a workspace (its latest
    ``train`` run, or ``run`` by name)."""
    path = Path(path)
    if path.is_file():
        return path.parent
    if (path / CHECKPOINT_NAME).exists() and run is None:
        return path
    ws = Workspace(path)
    if ws.exists():
        if run is None:
            entry = ws.stage("train")
            if entry is None or "latest" not in entry:
                runs = sorted(p.parent.name for p in (path / "nerf").glob(f"*/{CHECKPOINT_NAME}"))
                if len(runs) == 1:
                    return ws.run_dir(runs[0])
                raise MvgnerfError(
                    f"workspace {path} has no finished NeRF run" + (f" (runs: {', '.join(runs)})" if runs else ""),
                    hint="train one with `mvgnerf train WS`, or name one with --run",
                )
            run = entry["latest"]
        run_dir = ws.run_dir(run)
        if not (run_dir / CHECKPOINT_NAME).exists():
            raise MvgnerfError(f"workspace {path} has no NeRF run '{run}'", hint="see WS/nerf/ for the runs")
        return run_dir
    raise MvgnerfError(f"{path} is neither a NeRF run, a checkpoint nor a workspace")


def build_model(state: dict, device) -> RadianceModel:
    model = RadianceModel(model_config_from(state["model_config"]))
    model.load_state_dict(state["model"])
    return model.to(device).eval()


def load_model(path: str | os.PathLike, device="cpu", run: str | None = None) -> tuple[RadianceModel, dict]:
    """The whole radiance model of a run (for rendering) and its checkpoint dict."""
    run_dir = resolve_run_dir(path, run)
    state = read_checkpoint(run_dir / CHECKPOINT_NAME)
    return build_model(state, device), state


def load_field(
    path: str | os.PathLike, device="cpu", run: str | None = None
) -> tuple[Field, Normalization, dict]:
    """``(field, normalization, metadata)`` of a trained run, for the mesh stage.

    ``path``: a run folder, its checkpoint, or a workspace (its latest run, or
    ``run``). Query ``field.density(x_nerf)`` with NeRF-frame points ``[N, 3]``
    (``normalization.nerf_from_world_points`` maps world points there); the density
    is per NeRF unit of length. ``metadata`` holds method, field, run name, step,
    the model config (``bound`` etc.) and the run folder.
    """
    model, state = load_model(path, device, run)
    meta = {
        "method": state["method"],
        "field": state["field"],
        "run_name": state["run_name"],
        "step": state["step"],
        "model_config": state["model_config"],
        "run_dir": str(resolve_run_dir(path, run)),
        "occupancy_threshold": model.occupancy_threshold() if model.occupancy is not None else None,
    }
    return model.field, Normalization.from_dict(state["normalization"]), meta
