"""The one place that turns a ``--device`` option into a torch device."""

from __future__ import annotations

import torch

from mvgnerf.errors import MvgnerfError


def resolve_device(name: str) -> torch.device:
    """``auto``: CUDA when available, else CPU; otherwise the named torch device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError) as exc:
        raise MvgnerfError(f"unknown torch device {name!r}", hint="use auto, cpu, cuda, cuda:N or mps") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise MvgnerfError(f"--device {name} was asked for but CUDA is not available", hint="use --device cpu or auto")
    return device
