"""The paper's binary ablation: ``c = 1`` where a pixel contributed to the fused cloud.

pycolmap's ``stereo_fusion`` does not say which pixels it fused (its ``.vis`` file
lists images per point, not pixels), so contribution is recovered geometrically:
every fused point ``P`` is projected into the image, ``(q, z_P) = project(P)``, and
pixel ``(i, j)`` is marked when it lies within ``radius`` pixels (Chebyshev distance,
in whole pixels) of the pixel containing ``q`` and its MVS depth agrees with the
point's z-depth::

    |z_P - D[i, j]| <= tol * D[i, j]        (tol = 0.01: COLMAP fusion's max_depth_error)

The depth test rejects points hidden behind the pixel's surface and points floating in
front of it. The radius (1 by default: a 3x3 block) covers the jitter between a fused
point (the median of its contributing points) and the pixels that made it, which would
otherwise leave holes where fewer points than pixels project into a view.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from mvgnerf.data.camera import project_points
from mvgnerf.data.ply import read_point_ply
from mvgnerf.errors import MvgnerfError


def fused_support_mask(
    points: torch.Tensor,  # [N, 3] fused points, world frame
    depth: torch.Tensor,  # [H, W] the image's MVS z-depth, <= 0 = none
    K: torch.Tensor,  # [3, 3]
    cam_from_world: torch.Tensor,  # [3, 4]
    depth_tol: float = 0.01,
    radius: int = 1,
    chunk: int = 1 << 20,
) -> torch.Tensor:  # [H, W] bool
    """Pixels whose depth agrees with a fused point projecting within ``radius`` pixels.

    See the module docstring. Runs on the device of ``depth``.
    """
    H, W = depth.shape
    dtype, device = depth.dtype, depth.device
    K = K.to(device=device, dtype=dtype)
    cam_from_world = cam_from_world.to(device=device, dtype=dtype)
    mask = torch.zeros(H * W, dtype=torch.bool, device=device)  # flat [H*W]
    offsets = range(-int(radius), int(radius) + 1)
    for s in range(0, points.shape[0], chunk):
        P = points[s : s + chunk].to(device=device, dtype=dtype)  # [n, 3]
        uv, z = project_points(P, K, cam_from_world)  # [n, 2], [n]
        front = (z > 0) & torch.isfinite(uv).all(dim=-1)
        uv, z = uv[front], z[front]
        j = torch.floor(uv[:, 0].clamp(-radius - 2.0, W + radius + 1.0)).long()  # [n]
        i = torch.floor(uv[:, 1].clamp(-radius - 2.0, H + radius + 1.0)).long()
        for di in offsets:
            for dj in offsets:
                ii, jj = i + di, j + dj
                inb = (ii >= 0) & (ii < H) & (jj >= 0) & (jj < W)
                flat = ii.clamp(0, H - 1) * W + jj.clamp(0, W - 1)
                d = depth.reshape(-1)[flat]
                ok = inb & (d > 0) & ((z - d).abs() <= depth_tol * d)
                mask[flat[ok]] = True
    return mask.reshape(H, W)


def read_fused_points(path: str | os.PathLike) -> np.ndarray:
    """The ``x, y, z`` of a fused point cloud as ``[N, 3]`` float64.

    Reads what fusion writes: COLMAP's binary little-endian PLY (vertex element only:
    ``x y z nx ny nz red green blue``), :func:`mvgnerf.data.ply.write_point_ply`'s, or an
    ASCII PLY (whose other elements, e.g. faces, are ignored).
    """
    path = Path(path)
    try:
        fmt, elements = _ply_header(path)
        vertex = next((props for name, _, props in elements if name == "vertex"), None)
        if vertex is None:
            raise MvgnerfError(f"{path} has no vertex element")
        if fmt == "ascii":
            props = _read_ascii_vertices(path, elements)
        elif fmt == "binary_little_endian" and len(elements) == 1 and all(t != "list" for _, t in vertex):
            props = read_point_ply(path)
        else:
            raise MvgnerfError(
                f"{path}: unsupported PLY layout ({fmt}, elements {[e[0] for e in elements]})",
                hint="write the fused cloud as COLMAP does: binary little-endian, vertices only",
            )
    except (OSError, ValueError, KeyError, UnicodeDecodeError) as exc:
        raise MvgnerfError(f"cannot read the fused point cloud {path}: {exc}") from exc
    if not all(a in props for a in "xyz"):
        raise MvgnerfError(f"{path} has no x, y, z vertex properties")
    return np.stack([np.asarray(props[a], dtype=np.float64) for a in "xyz"], axis=1)


def _ply_header(path: Path) -> tuple[str, list[tuple[str, int, list[tuple[str, str]]]]]:
    """Format and elements ``(name, count, [(property, type)])`` of a PLY header."""
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise MvgnerfError(f"{path} is not a PLY file")
        fmt, elements = "", []
        for line in f:
            parts = line.decode("ascii").split()
            if not parts:
                continue
            if parts[0] == "format":
                fmt = parts[1]
            elif parts[0] == "element":
                elements.append((parts[1], int(parts[2]), []))
            elif parts[0] == "property" and elements:
                elements[-1][2].append((parts[-1], parts[1]))
            elif parts[0] == "end_header":
                return fmt, elements
    raise MvgnerfError(f"{path}: PLY header has no end_header")


def _read_ascii_vertices(path: Path, elements) -> dict[str, np.ndarray]:
    """Vertex properties of an ASCII PLY (the vertex element must come first)."""
    name, n, props = elements[0]
    if name != "vertex":
        raise MvgnerfError(f"{path}: the vertex element must come first in an ASCII PLY")
    with open(path, "rb") as f:
        while f.readline().strip() != b"end_header":
            pass
        table = np.loadtxt(f, max_rows=n, ndmin=2) if n else np.zeros((0, len(props)))
    return {p: table[:, k] for k, (p, _) in enumerate(props)}
