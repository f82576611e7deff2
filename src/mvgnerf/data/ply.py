"""Binary little-endian PLY point clouds with named per-vertex properties."""

from __future__ import annotations

import os

import numpy as np

from mvgnerf.data.atomic import atomic_path
from mvgnerf.errors import MvgnerfError

_PLY_TYPES = {"f4": "float", "f8": "double", "u1": "uchar", "i4": "int", "u4": "uint", "i2": "short", "u2": "ushort"}
_NP_TYPES = {v: k for k, v in _PLY_TYPES.items()} | {"float32": "f4", "float64": "f8", "uint8": "u1", "int32": "i4"}


def write_point_ply(path: str | os.PathLike, properties: dict[str, np.ndarray]) -> None:
    """Write points; ``properties`` maps a name (``x``, ``y``, ``z``, ``nx``, ``red``, …) to ``[N]``."""
    arrays = {k: np.asarray(v) for k, v in properties.items()}
    n = len(next(iter(arrays.values())))
    dtype = np.dtype([(k, "<" + v.dtype.str[1:]) for k, v in arrays.items()])
    for k, v in arrays.items():
        if v.shape != (n,) or v.dtype.str[1:] not in _PLY_TYPES:
            raise ValueError(f"property {k}: need shape [{n}] of a PLY type, got {v.shape} {v.dtype}")
    table = np.empty(n, dtype=dtype)
    for k, v in arrays.items():
        table[k] = v
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {_PLY_TYPES[v.dtype.str[1:]]} {k}" for k, v in arrays.items()]
    header.append("end_header\n")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write("\n".join(header).encode("ascii"))
            f.write(table.tobytes())


def read_point_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read the vertex element of a binary little-endian PLY written by :func:`write_point_ply`."""
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise MvgnerfError(f"{path} is not a PLY file")
        fields, n, fmt = [], 0, None
        while True:
            line = f.readline()
            if not line:
                raise MvgnerfError(f"{path}: PLY header has no end_header")
            parts = line.decode("ascii").split()
            if parts[0] == "format":
                fmt = parts[1]
            elif parts[:2] == ["element", "vertex"]:
                n = int(parts[2])
            elif parts[0] == "property":
                fields.append((parts[2], "<" + _NP_TYPES[parts[1]]))
            elif parts[0] == "end_header":
                break
        if fmt != "binary_little_endian":
            raise MvgnerfError(f"{path}: only binary little-endian PLY is supported here, got {fmt}")
        table = np.frombuffer(f.read(np.dtype(fields).itemsize * n), dtype=np.dtype(fields), count=n)
    return {name: table[name].copy() for name, _ in fields}
