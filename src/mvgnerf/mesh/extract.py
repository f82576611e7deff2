"""Marching cubes on a density field, evaluated in slabs on any device.

The grid
--------
The box ``[box_min, box_max]`` (NeRF frame) is sampled with *isotropic* voxels:
``h = max(box_max - box_min) / (resolution - 1)``, so the longest side gets
``resolution`` samples and a shorter side of length ``L`` gets
``ceil(L / h - 1e-9) + 1`` samples (a grid that may end up to one voxel past
``box_max``). Sample ``(i, j, k)`` sits at ``box_min + h * (i, j, k)``.

Memory
------
The grid is never held whole: it is evaluated and marched ``slab`` x-planes at a time
(consecutive slabs share one plane), so memory is ``O(slab * ny * nz)`` floats plus the
mesh. A vertex on a shared plane is computed by both slabs from the same two samples;
the copies are matched (to 1e-6 voxel) and become one vertex, so the result has the
topology of marching the whole volume at once, and its vertices up to rounding (tested).
Measured at 512^3 on the CPU (``benchmarks/bench_mesh.py``): 120 MiB peak above the
start with the default 2^24-sample slabs, 554 MiB marching the volume in one piece.

Orientation
-----------
The surface is the level set ``sigma = threshold`` with the inside where ``sigma >
threshold``; face normals (right-hand rule) point outwards, towards lower density.

Density units (what ``threshold`` means)
----------------------------------------
``sigma`` is an attenuation per unit length *of the frame it is queried in*: along a
ray, a segment of length ``ds`` (NeRF frame) has opacity ``1 - exp(-sigma ds)``. Our NeRF
frame maps the scene box into ``[-1, 1]^3`` with its largest half-extent scaled to 1
(:class:`~mvgnerf.data.normalization.Normalization`, ``x_nerf = scale (x_world - c)``),
so a length ``ds_world`` is ``scale * ds_world`` there and

    sigma_world = scale * sigma_nerf        (per world unit)

We read the paper's ``tau = 50`` as per NeRF-frame unit, the frame its field is
trained in: here a slab 1/50 of the box's half-extent thick stops 63 % of the light,
and one voxel of a 256^3 grid over ``[-1, 1]`` (``h = 2/255``) at ``sigma = 50`` has
opacity ``1 - exp(-50 h) = 0.32``. To reuse a threshold from another normalisation,
convert through world units: ``tau_ours = tau_theirs * scale_theirs / scale_ours``
(e.g. NeuS/IDR scale DTU's object sphere to radius 1; with our box set to that
sphere's bounding box the two frames coincide and ``tau`` carries over unchanged).
A trained field's density is only meaningful up to how sharp training made it, so
:mod:`mvgnerf.mesh.threshold` offers choosing ``tau`` from the rendered opacity.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from scipy.spatial import cKDTree

from mvgnerf.data.normalization import Normalization
from mvgnerf.errors import MvgnerfError

DensityFn = Callable[[torch.Tensor], torch.Tensor]  # x_nerf [N, 3] -> sigma [N]
ColorFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # x [N, 3], view dir [N, 3] -> rgb [N, 3]

DEFAULT_CHUNK = 1 << 18  # points per density call: 3 MiB of float32 coordinates
DEFAULT_SLAB_SAMPLES = 1 << 24  # samples held at once: 64 MiB of float32 densities


def grid_shape(box_min: np.ndarray, box_max: np.ndarray, resolution: int) -> tuple[tuple[int, int, int], float]:
    """Sample counts ``(nx, ny, nz)`` and voxel size ``h`` of the isotropic grid (module doc)."""
    box_min = np.asarray(box_min, dtype=np.float64).reshape(3)
    box_max = np.asarray(box_max, dtype=np.float64).reshape(3)
    extent = box_max - box_min
    if resolution < 2:
        raise MvgnerfError(f"mesh resolution must be at least 2, got {resolution}")
    if not np.all(extent > 0):
        raise MvgnerfError(f"mesh box is empty: min {box_min.tolist()}, max {box_max.tolist()}")
    h = float(extent.max()) / (resolution - 1)
    shape = tuple(int(math.ceil(e / h - 1e-9)) + 1 for e in extent)
    return shape, h  # type: ignore[return-value]


def _as_device(device: torch.device | str | None) -> torch.device:
    return torch.device(device) if device is not None else torch.device("cpu")


@torch.no_grad()
def query_chunked(
    fn: Callable[..., torch.Tensor],
    inputs: list[torch.Tensor],  # each [N, ...] on the device
    chunk: int,
) -> torch.Tensor:
    """``fn(*inputs)`` evaluated ``chunk`` rows at a time and concatenated."""
    n = inputs[0].shape[0]
    outs = [fn(*(a[i : i + chunk] for a in inputs)) for i in range(0, n, chunk)]
    return torch.cat(outs) if outs else inputs[0].new_zeros((0,))


def evaluate_slab(
    density_fn: DensityFn,
    box_min: np.ndarray,
    h: float,
    i0: int,
    i1: int,
    ny: int,
    nz: int,
    chunk: int,
    device: torch.device,
) -> np.ndarray:
    """Densities of x-planes ``i0 .. i1 - 1`` as float32 ``[i1 - i0, ny, nz]`` (CPU numpy).

    Coordinates are made for a few x-planes at a time (at least one plane, at most about
    ``chunk`` points), so besides the returned slab only ``O(max(chunk, ny nz))`` memory is
    used on ``device``. Non-finite densities become finite (NaN -> 0: empty; +inf ->
    float32 max) so that marching cubes sees a well-defined level set.
    """
    lo = np.asarray(box_min, dtype=np.float64)
    xs = torch.as_tensor(lo[0] + h * np.arange(i0, i1), dtype=torch.float32, device=device)
    ys = torch.as_tensor(lo[1] + h * np.arange(ny), dtype=torch.float32, device=device)
    zs = torch.as_tensor(lo[2] + h * np.arange(nz), dtype=torch.float32, device=device)
    yz = torch.stack(torch.meshgrid(ys, zs, indexing="ij"), dim=-1).reshape(1, ny * nz, 2)  # [1, ny*nz, 2]
    per_group = max(1, chunk // (ny * nz))  # planes per coordinate block
    out = np.empty((i1 - i0, ny * nz), dtype=np.float32)
    fmax = float(np.finfo(np.float32).max)
    with torch.no_grad():
        for p0 in range(0, i1 - i0, per_group):
            p1 = min(i1 - i0, p0 + per_group)
            x = torch.cat([xs[p0:p1, None, None].expand(p1 - p0, ny * nz, 1), yz.expand(p1 - p0, -1, -1)], dim=-1)
            x = x.reshape(-1, 3)  # [(p1-p0) ny nz, 3], ordered like the volume
            block = out[p0:p1].reshape(-1)
            for a in range(0, x.shape[0], chunk):
                xc = x[a : a + chunk]
                sigma = density_fn(xc).reshape(-1).float()
                if sigma.shape[0] != xc.shape[0]:
                    raise MvgnerfError(f"density function returned {sigma.shape[0]} values for {xc.shape[0]} points")
                block[a : a + xc.shape[0]] = torch.nan_to_num(sigma, nan=0.0, posinf=fmax, neginf=0.0).cpu().numpy()
    return out.reshape(i1 - i0, ny, nz)


def _march(volume: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    try:
        import mcubes
    except ImportError as exc:
        raise MvgnerfError("marching cubes needs PyMCubes", hint="pip install PyMCubes") from exc

    vertices, faces = mcubes.marching_cubes(volume, float(threshold))
    return np.asarray(vertices, dtype=np.float64).reshape(-1, 3), np.asarray(faces, dtype=np.int64).reshape(-1, 3)


def drop_degenerate(faces: np.ndarray) -> np.ndarray:
    """Faces whose three vertex indices differ."""
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return faces[keep]


class _SlabStitcher:
    """Accumulates slab meshes, giving a vertex on a shared plane one index.

    A vertex on the plane shared by two slabs lies on an edge within that plane; both
    slabs compute it from the same two samples, but PyMCubes may walk the edge from
    either end, so the two copies can differ in the last bits. They are matched by
    their (y, z) on the plane within ``tol`` voxels (far below any real vertex spacing:
    distinct vertices on a plane lie on distinct grid edges).
    """

    def __init__(self, tol: float = 1e-6) -> None:
        self.tol = tol
        self.vertices: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.count = 0
        self.plane_ids = np.zeros(0, dtype=np.int64)  # global ids of the vertices on the open plane
        self.plane_yz = np.zeros((0, 2))

    def add(self, v: np.ndarray, f: np.ndarray, i0: int, last: int) -> None:
        """Slab mesh ``v [V, 3]`` (local index units), ``f [F, 3]``; its planes are ``i0 .. i0 + last``."""
        ids = np.full(len(v), -1, dtype=np.int64)
        first = np.nonzero(np.abs(v[:, 0]) < 1e-9)[0]
        if len(first) and len(self.plane_ids):
            d, j = cKDTree(self.plane_yz).query(v[first, 1:], distance_upper_bound=self.tol)
            found = np.isfinite(d)
            ids[first[found]] = self.plane_ids[j[found]]
        new = ids < 0
        ids[new] = self.count + np.arange(int(new.sum()))
        self.count += int(new.sum())
        moved = v[new].copy()
        moved[:, 0] += i0
        self.vertices.append(moved)
        self.faces.append(ids[f])
        on_last = np.nonzero(np.abs(v[:, 0] - last) < 1e-9)[0]
        self.plane_ids, self.plane_yz = ids[on_last], v[on_last, 1:]

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.faces:
            return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
        return np.concatenate(self.vertices), drop_degenerate(np.concatenate(self.faces))


def march_slabs(
    density_fn: DensityFn,
    box_min: np.ndarray,
    box_max: np.ndarray,
    resolution: int,
    threshold: float,
    chunk: int = DEFAULT_CHUNK,
    device: torch.device | str | None = None,
    slab_samples: int = DEFAULT_SLAB_SAMPLES,
) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of ``density_fn`` over the box, slab by slab.

    Returns vertices ``[V, 3]`` in *grid index* units (``x = box_min + h * v``) and
    faces ``[F, 3]``. ``slab_samples`` bounds the samples held at once (at least two
    planes are always held).
    """
    (nx, ny, nz), h = grid_shape(box_min, box_max, resolution)
    dev = _as_device(device)
    planes = max(2, slab_samples // (ny * nz))  # planes per slab, shared plane included
    stitcher = _SlabStitcher()
    i0 = 0
    while i0 < nx - 1:
        i1 = min(nx, i0 + planes)
        volume = evaluate_slab(density_fn, box_min, h, i0, i1, ny, nz, chunk, dev)  # [i1-i0, ny, nz]
        v, f = _march(volume, threshold)
        del volume
        stitcher.add(v, f, i0, i1 - i0 - 1)
        i0 = i1 - 1  # the last plane is the next slab's first: cells between slabs are marched
    return stitcher.result()


def keep_largest_component(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The connected component (faces sharing vertices) with the most faces."""
    if len(faces) == 0:
        return vertices, faces
    import scipy.sparse
    from scipy.sparse.csgraph import connected_components

    n = len(vertices)
    rows = np.concatenate([faces[:, 0], faces[:, 1]])
    cols = np.concatenate([faces[:, 1], faces[:, 2]])
    graph = scipy.sparse.coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    face_label = labels[faces[:, 0]]  # [F]
    best = np.bincount(face_label).argmax()
    return compact(vertices, faces[face_label == best])


def compact(vertices: np.ndarray, faces: np.ndarray, *per_vertex: np.ndarray) -> tuple[np.ndarray, ...]:
    """Drop vertices no face uses and renumber the faces; ``per_vertex`` arrays (``[V, ...]``,
    e.g. colours) are kept in step: ``(vertices, faces, *per_vertex)``."""
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return (vertices[used], remap[faces], *(a[used] for a in per_vertex))


def crop_to_box(
    vertices: np.ndarray, faces: np.ndarray, box_min: np.ndarray, box_max: np.ndarray, *per_vertex: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Keep the faces whose three vertices lie inside ``[box_min, box_max]`` (same frame);
    returns ``(vertices, faces, *per_vertex)`` as :func:`compact`."""
    inside = np.all((vertices >= np.asarray(box_min)) & (vertices <= np.asarray(box_max)), axis=1)  # [V]
    return compact(vertices, faces[inside[faces].all(axis=1)], *per_vertex)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted, unit vertex normals ``[V, 3]`` (outwards, see module doc)."""
    tri = vertices[faces]  # [F, 3, 3]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # [F, 3], |fn| = 2 area
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], fn)
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.maximum(norm, 1e-30)


@torch.no_grad()
def vertex_colors(
    color_fn: ColorFn,
    vertices_nerf: np.ndarray,  # [V, 3]
    normals: np.ndarray,  # [V, 3]
    chunk: int = DEFAULT_CHUNK,
    device: torch.device | str | None = None,
) -> np.ndarray:
    """uint8 RGB ``[V, 3]`` from ``color_fn(x, d)``, seen head-on: ``d = -normal``.

    A radiance field's colour depends on the viewing direction; looking straight at
    the surface is the one direction every vertex has.
    """
    dev = _as_device(device)
    x = torch.as_tensor(vertices_nerf, dtype=torch.float32, device=dev)
    d = torch.as_tensor(-normals, dtype=torch.float32, device=dev)
    rgb = query_chunked(lambda a, b: color_fn(a, b).reshape(-1, 3).float(), [x, d], chunk)
    rgb = torch.nan_to_num(rgb, nan=0.0).clamp(0.0, 1.0).cpu().numpy()
    return np.round(rgb * 255.0).astype(np.uint8).reshape(-1, 3)


def sdf_level(density_fn: DensityFn, beta: float, floor: float = 1e-30) -> DensityFn:
    """``-s / β = log σ + log 2β`` of an mvg-sdf field (``s = -β (log σ + log 2β)``, VolSDF's
    Laplace density outside a surface), positive inside: its level 0 is the surface
    ``s = 0``. Marching it interpolates ``s`` linearly along the grid edges, exact for a
    planar surface, where interpolating ``σ`` (exponential in ``s``) would bias the
    vertices outwards."""
    shift = math.log(2.0 * beta)

    def level(x: torch.Tensor) -> torch.Tensor:
        return torch.log(density_fn(x).clamp_min(floor)) + shift

    return level


def extract_mesh(
    density_fn: DensityFn,
    box_min: np.ndarray,
    box_max: np.ndarray,
    resolution: int = 256,
    threshold: float = 50.0,
    chunk: int = DEFAULT_CHUNK,
    device: torch.device | str | None = None,
    normalization: Normalization | None = None,
    largest_component: bool = False,
    crop: tuple[np.ndarray, np.ndarray] | None = None,
    slab_samples: int = DEFAULT_SLAB_SAMPLES,
) -> tuple[np.ndarray, np.ndarray]:
    """The level set ``density_fn = threshold`` as ``(vertices [V, 3], faces [F, 3])``.

    ``density_fn`` maps NeRF-frame points ``[N, 3]`` (float32, on ``device``) to
    densities ``[N]``; it is called under ``torch.no_grad()`` with at most ``chunk``
    points. ``box_min, box_max`` are in the NeRF frame. Vertices come back in world
    units when ``normalization`` is given (``x_world = x_nerf / scale + center``), else
    in the NeRF frame. ``crop`` is a ``(min, max)`` box in the *output* frame. Returns
    empty arrays when the level set does not cross the box.
    """
    box_min = np.asarray(box_min, dtype=np.float64).reshape(3)
    box_max = np.asarray(box_max, dtype=np.float64).reshape(3)
    idx_v, faces = march_slabs(density_fn, box_min, box_max, resolution, threshold, chunk, device, slab_samples)
    _, h = grid_shape(box_min, box_max, resolution)
    vertices = box_min + h * idx_v  # [V, 3] NeRF frame
    if normalization is not None:
        vertices = normalization.world_from_nerf_points(vertices)
    if crop is not None and len(faces):
        vertices, faces = crop_to_box(vertices, faces, crop[0], crop[1])
    if largest_component and len(faces):
        vertices, faces = keep_largest_component(vertices, faces)
    return vertices, faces


def write_mesh_ply(
    path,
    vertices: np.ndarray,  # [V, 3]
    faces: np.ndarray,  # [F, 3]
    colors: np.ndarray | None = None,  # [V, 3] uint8
) -> None:
    """Binary PLY via trimesh, written atomically."""
    import trimesh

    from mvgnerf.data.atomic import atomic_path

    mesh = trimesh.Trimesh(vertices, faces, vertex_colors=colors, process=False)
    with atomic_path(path) as tmp:
        # trimesh picks the format from the suffix; the temporary name ends in .ply too
        mesh.export(tmp, file_type="ply")
