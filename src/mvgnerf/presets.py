"""Named presets of a config dataclass: a preset sets fields that were left at their defaults.

A preset is a dict ``{field: value}``. :func:`apply_preset` replaces each field of the
config that still holds its class default, so options given explicitly (with another
value) win over the preset, on the command line and in library calls alike.
"""

from __future__ import annotations

import dataclasses
from typing import TypeVar

C = TypeVar("C")


def field_defaults(cls) -> dict:
    """``{name: default}`` of the fields of dataclass ``cls`` that have one."""
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            out[f.name] = f.default_factory()  # type: ignore[misc]
    return out


def apply_preset(config: C, overrides: dict) -> C:
    """``config`` with ``overrides`` applied to the fields still at their defaults."""
    defaults = field_defaults(type(config))
    unknown = set(overrides) - set(defaults)
    if unknown:
        raise ValueError(f"preset names unknown fields {sorted(unknown)} of {type(config).__name__}")
    changes = {k: v for k, v in overrides.items() if getattr(config, k) == defaults[k]}
    return dataclasses.replace(config, **changes)
