"""Named presets of a config dataclass: a preset supplies defaults, explicit options win.

A config class lists its presets as ``PRESETS = {name: {field: value}}`` and has a
``preset`` field that records which one it was built from. A preset is applied once,
when the config is built: by :func:`from_preset` in library code, and by the command
line, where ``--preset NAME`` makes the preset's values the defaults that tyro parses
the other options against (:func:`cli_default`). Either way every option given
explicitly wins, also one that happens to equal the class default.

A nested config (a dataclass field with a ``default_factory``, such as
``CompareConfig.train``, which tyro shows as ``--train.steps`` ...) takes a dict of its
own fields in a preset, on top of the class's default of it; ``from_preset`` also takes
such a dict, whose fields win over the preset's one by one (a dataclass instance there
replaces the whole nested config).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TypeVar

C = TypeVar("C")

# stands for a required field in a preset's default instance (the CLI checks it was given)
REQUIRED = Path("<required>")


def preset_fields(cls, name: str) -> dict:
    """The fields that preset ``name`` of ``cls`` sets (``default``: none)."""
    if name == "default":
        return {}
    presets = getattr(cls, "PRESETS", {})
    if name not in presets:
        raise ValueError(f"{cls.__name__} has no preset {name!r} (presets: default, {', '.join(presets)})")
    by_name = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(presets[name]) - set(by_name)
    unknown |= {f"{k}.{sub}" for k, v in presets[name].items() if k in by_name and isinstance(v, dict)
                and (nested := _nested_default(by_name[k])) is not None
                for sub in set(v) - {f.name for f in dataclasses.fields(nested)}}
    if unknown:
        raise ValueError(f"preset {name!r} names unknown fields {sorted(unknown)} of {cls.__name__}")
    return dict(presets[name])


def _nested_default(field: dataclasses.Field):
    """The default of a nested config field (the dataclass its ``default_factory`` makes), else None."""
    if field.default_factory is dataclasses.MISSING:  # type: ignore[misc]
        return None
    value = field.default_factory()  # type: ignore[misc]
    return value if dataclasses.is_dataclass(value) else None


def from_preset(cls: type[C], name: str, **fields) -> C:
    """``cls`` built from preset ``name`` with ``fields`` on top of it (a nested config's
    fields merged one by one when given as a dict, see the module's doc)."""
    values = preset_fields(cls, name)
    for f in dataclasses.fields(cls):
        nested, preset, given = _nested_default(f), values.get(f.name), fields.get(f.name)
        if nested is None or dataclasses.is_dataclass(given) or not (isinstance(preset, dict) or isinstance(given, dict)):
            continue  # not a nested config, one given whole, or nothing to merge
        values[f.name] = dataclasses.replace(nested, **{**(preset or {}), **(given or {})})
        fields.pop(f.name, None)
    return cls(**{**values, **fields, "preset": name})


def cli_default(cls: type[C], name: str) -> C:
    """The default instance of the command line's ``--preset NAME``: required fields hold
    :data:`REQUIRED` until parsed (:func:`missing_required`)."""
    required = {f.name: REQUIRED for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}  # type: ignore[misc]
    return from_preset(cls, name, **required)


def option_value(argv: list[str], option: str) -> str | None:
    """The value of ``option`` in ``argv`` (``--opt V`` or ``--opt=V``; the last one wins)."""
    value = None
    for i, a in enumerate(argv):
        if a == option and i + 1 < len(argv):
            value = argv[i + 1]
        elif a.startswith(option + "="):
            value = a.split("=", 1)[1]
    return value


def parse(cls: type[C], argv: list[str], prog: str, description: str | None = None) -> C:
    """``cls`` parsed from command-line ``argv`` by tyro, with ``--preset NAME``'s values
    as the defaults (explicit options win); a clear error when a required argument is
    missing under a preset."""
    import tyro

    from mvgnerf.errors import MvgnerfError

    name = option_value(argv, "--preset")
    default = cli_default(cls, name) if name not in (None, "default") and name in getattr(cls, "PRESETS", {}) else None
    config = tyro.cli(cls, args=argv, prog=prog, description=description, default=default)
    missing = missing_required(config) if default is not None else []
    if missing:
        raise MvgnerfError(f"`{prog}` needs {', '.join(m.upper() for m in missing)}",
                           hint=f"`{prog} --help` lists the arguments")
    return config


def missing_required(config) -> list[str]:
    """Fields of a parsed ``config`` still holding :data:`REQUIRED`."""
    return [f.name for f in dataclasses.fields(config) if getattr(config, f.name) is REQUIRED
            or getattr(config, f.name) == REQUIRED]
