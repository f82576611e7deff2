"""``mvgnerf mesh``: a trained NeRF's surface, written as a PLY in world units.

``--from density`` (the paper's): marching cubes on the density at ``tau``.
``--from renders``: TSDF fusion (:mod:`mvgnerf.mesh.tsdf`) of the run's depth renders of
the training views, ``WS/nerf/RUN/renders/train/`` (``mvgnerf render --views train --depth median``).
``--from sdf``: an ``mvg-sdf`` run's signed distance ``s = -β (log σ + log 2β)`` marched
at ``s = 0`` (:func:`~mvgnerf.mesh.extract.sdf_level`), written as ``WS/mesh/RUN-sdf.ply``.

The trained field comes from the nerf stage through one function,
:func:`load_trained_field` (``mvgnerf.nerf.load_field``); this is the only place the
mesh stage touches another stage. Outputs::

    WS/mesh/RUN.ply       RUN: --run, else the run name load_field reports, else "nerf";
                          world units, vertex colours
    manifest.json         stages.mesh: settings, threshold used, counts
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
import tyro

from mvgnerf.data.device import resolve_device
from mvgnerf.data.camera import pixel_centers, rays_from_pixels
from mvgnerf.data.normalization import Normalization
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.mesh.extract import (
    DEFAULT_CHUNK,
    crop_to_box,
    extract_mesh,
    sdf_level,
    vertex_colors,
    vertex_normals,
    write_mesh_ply,
)
from mvgnerf.mesh.threshold import auto_threshold


@dataclass
class MeshConfig:
    """The trained field's surface as a PLY in world units: marching cubes on its density (default), or TSDF fusion of its depth renders (--from renders)."""

    workspace: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="WORKSPACE")]]
    """Workspace holding a trained NeRF (written by `mvgnerf train`)."""
    source: Annotated[Literal["density", "renders", "sdf"], tyro.conf.arg(name="from")] = "density"
    """density: marching cubes on the field's density at --threshold (the paper's); renders: TSDF fusion of the run's depth renders of the training views (make them with `mvgnerf render WS --views train --depth median`; `run` and `compare` render them so), on the scene box at --resolution (beyond the paper); sdf: an mvg-sdf run's signed distance marched at its zero level (--threshold is not used)."""
    run: str | None = None
    """Training run to mesh: a run name (WS/nerf/RUN) or a path (default: the workspace's latest run)."""
    resolution: int = 256
    """Grid samples along the longest side of the box (isotropic voxels); 512 takes about 8x as long."""
    threshold: float | Literal["auto"] = 50.0
    """Density level tau, in sigma per unit length of the NeRF frame (scene box mapped into [-1,1]^3), or 'auto': the median density where camera rays become half opaque."""
    grid: Literal["scene", "cube"] = "scene"
    """Where to march: the scene box of the workspace normalisation, or the whole NeRF cube [-1,1]^3."""
    crop: bool = True
    """Drop faces outside the scene box (only changes anything with --grid cube)."""
    largest_component: bool = False
    """Keep only the connected component with the most faces (drops floaters, and every other object)."""
    color: bool = True
    """Colour the vertices with the field's radiance seen head-on (needs field.forward(x, d))."""
    device: str = "auto"
    """Torch device for the field queries: 'auto' (CUDA if available, else CPU), 'cpu', 'cuda', 'cuda:1', 'mps'."""
    chunk: int = DEFAULT_CHUNK
    """Points per field query; lower it if the device runs out of memory."""
    auto_rays: int = 8192
    """Camera rays (random pixels of the training views) used by --threshold auto."""
    output: Path | None = None
    """Where to write the mesh (default: WORKSPACE/mesh/RUN.ply, RUN the run's name)."""




def load_trained_field(path: Path, device: torch.device) -> tuple[Any, Normalization, dict]:
    """``mvgnerf.nerf.load_field(path, device)``: the one hook into the nerf stage.

    Returns ``(field, normalization, metadata)`` with ``field.density(x_nerf [N, 3]) ->
    [N]`` and, optionally, ``field.forward(x, d) -> (sigma, rgb)``.
    """
    from mvgnerf.nerf import load_field

    return load_field(path, device)


def run_path(ws: Workspace, run: str | None) -> Path:
    """The path handed to ``load_field``: the workspace (its latest run), or the run's folder.

    ``run`` is a run name (``WS/nerf/RUN``, where `mvgnerf train` writes), a folder
    relative to the workspace, or any path.
    """
    if run is None:
        return ws.root
    for candidate in (ws.run_dir(run), ws.root / run, Path(run)):
        if candidate.exists():
            return candidate
    raise MvgnerfError(f"training run {run!r} not found in {ws.root / 'nerf'} nor as a path", hint="check --run")


def camera_rays(
    ws: Workspace, norm: Normalization, count: int, seed: int, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """``count`` rays (NeRF frame, float32) through random pixel centres of the training views."""
    views = ws.views()
    try:
        train = set(ws.split().train)
        views = [v for v in views if v.name in train] or views
    except MvgnerfError:
        pass  # no split recorded: every view is a training view
    if not views:
        raise MvgnerfError(f"workspace {ws.root} has no posed views for --threshold auto")
    rng = np.random.default_rng(seed)
    per_view = np.bincount(rng.integers(0, len(views), size=count), minlength=len(views))
    origins, directions = [], []
    for view, n in zip(views, per_view):
        if n == 0:
            continue
        cam = view.camera
        uv = pixel_centers(cam.height, cam.width, dtype=torch.float64).reshape(-1, 2)
        uv = uv[torch.as_tensor(rng.choice(len(uv), size=int(n), replace=len(uv) < n))]
        K = torch.as_tensor(cam.K, dtype=torch.float64)
        o, d = rays_from_pixels(uv, K, torch.as_tensor(norm.cam_from_nerf(view.cam_from_world)))
        origins.append(o)
        directions.append(d)
    return torch.cat(origins).float().to(device), torch.cat(directions).float().to(device)


def _grid_box(norm: Normalization, grid: str) -> tuple[np.ndarray, np.ndarray]:
    if grid == "cube":
        return -np.ones(3), np.ones(3)
    return norm.nerf_from_world_points(norm.box_min), norm.nerf_from_world_points(norm.box_max)


def render_depth_views(ws: Workspace, run_dir: Path) -> list:
    """The training views' depth renders of a run as :class:`~mvgnerf.mesh.tsdf.DepthView`
    (cameras scaled to the render's size)."""
    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.images import read_image
    from mvgnerf.data.workspace import render_path
    from mvgnerf.mesh.tsdf import DepthView

    views = {v.name: v for v in ws.views()}
    names = [n for n in ws.split().train if n in views]
    out, missing = [], []
    for name in names:
        stem = Path(name).stem
        depth_file = render_path(run_dir, "train", stem, "depth.bin")
        if not depth_file.exists():
            missing.append(name)
            continue
        depth = read_array(depth_file).astype(np.float32)
        depth = depth[..., 0] if depth.ndim == 3 else depth
        rgb_file = render_path(run_dir, "train", stem, "rgb.png")
        rgb = read_image(rgb_file)[..., :3] if rgb_file.exists() else None
        cam = views[name].camera.resized(depth.shape[1], depth.shape[0])
        out.append(DepthView(cam.K, views[name].cam_from_world, depth, rgb))
    if not out or missing:
        raise MvgnerfError(
            f"--from renders needs depth renders of every training view in {run_dir / 'renders' / 'train'}; "
            f"{len(missing)} of {len(names)} are missing",
            hint=f"render them first: mvgnerf render {ws.root} --run {run_dir.name} --views train",
        )
    return out


def _mesh_from_renders(config: MeshConfig, ws: Workspace, norm: Normalization, run_dir: Path):
    from mvgnerf.mesh.tsdf import fuse_depth_maps

    views = render_depth_views(ws, run_dir)
    vertices, faces, colors = fuse_depth_maps(views, norm.box_min, norm.box_max, config.resolution)
    if config.crop and len(faces):
        vertices, faces, *rest = crop_to_box(vertices, faces, norm.box_min, norm.box_max,
                                             *([] if colors is None else [colors]))
        colors = rest[0] if rest else None
    return vertices, faces, colors, len(views)


def run_mesh(config: MeshConfig) -> int:
    """Load the field, (choose the threshold,) march, colour, write the PLY atomically."""
    start = time.perf_counter()
    ws = Workspace(config.workspace)
    ws.read_manifest()  # a clear error when this is not a workspace
    if config.source == "renders":
        return _run_mesh_from_renders(config, ws, start)
    if config.threshold != "auto" and not float(config.threshold) > 0:
        raise MvgnerfError(f"--threshold must be positive or 'auto', got {config.threshold}")
    device = resolve_device(config.device)
    field, norm, metadata = load_trained_field(run_path(ws, config.run), device)
    box_min, box_max = _grid_box(norm, config.grid)

    # what is marched, at which level, and what the manifest and messages say of it
    level_fn, suffix = field.density, ""
    if config.source == "sdf":
        beta = float((metadata.get("model_config") or {}).get("eikonal_beta", 0.0))
        if not beta > 0:
            raise MvgnerfError(
                f"run {metadata.get('run_name')} is a {metadata.get('method')} run: its density is no signed distance",
                hint="train with `mvgnerf train WS --method mvg-sdf`, or mesh with --from density",
            )
        level_fn, threshold, suffix = sdf_level(field.density, beta), 0.0, "-sdf"
        record = {"source": "sdf", "sdf_beta": beta, "density_level": 1.0 / (2.0 * beta)}
        level = f"s = 0, sigma = {record['density_level']:.4g}"
        empty_hint = "train longer, or mesh with --from density --threshold auto"
    else:
        threshold_info: dict = {}
        if config.threshold == "auto":
            origins, directions = camera_rays(ws, norm, config.auto_rays, seed=0, device=device)
            threshold_info = auto_threshold(field.density, origins, directions, box_min, box_max, chunk=config.chunk)
            threshold = threshold_info["threshold"]
            print(f"auto threshold: tau = {threshold:.4g} ({threshold_info['rays_crossing']} of {threshold_info['rays']} rays)")
        else:
            threshold = float(config.threshold)
        record = {"threshold": threshold, "threshold_auto": threshold_info or None}
        level = f"tau = {threshold:.4g}"
        empty_hint = "lower --threshold, or use --threshold auto"

    crop = (norm.box_min, norm.box_max) if config.crop else None
    vertices, faces = extract_mesh(
        level_fn, box_min, box_max, config.resolution, threshold, config.chunk, device,
        normalization=norm, largest_component=config.largest_component, crop=crop,
    )
    if len(faces) == 0:
        raise MvgnerfError(f"the field never crosses {level} inside the box: the mesh is empty", hint=empty_hint)
    colors = None
    if config.color and callable(getattr(field, "forward", None)):
        colors = vertex_colors(
            lambda x, d: field.forward(x, d)[1],
            norm.nerf_from_world_points(vertices), vertex_normals(vertices, faces), config.chunk, device,
        )
    run_name = metadata.get("run_name") if isinstance(metadata, dict) else None
    name = Path(config.run).name if config.run else (run_name or "nerf")
    out = config.output if config.output is not None else ws.root / "mesh" / f"{name}{suffix}.ply"
    seconds = _write_and_record(config, ws, out, vertices, faces, colors, start, run_path(ws, config.run), **record)
    print(f"wrote {out}: {len(vertices)} vertices, {len(faces)} faces ({level}) in {seconds:.1f} s")
    return 0


def _write_and_record(config: MeshConfig, ws: Workspace, out: Path, vertices, faces, colors, start: float,
                      field_path, **extra) -> float:
    """Write the PLY atomically and record the mesh stage (``extra``: the source's own fields); the seconds."""
    write_mesh_ply(out, vertices, faces, colors)
    seconds = time.perf_counter() - start
    try:
        output = str(out.resolve().relative_to(ws.root.resolve()))
    except ValueError:
        output = str(out)
    ws.record_stage(
        "mesh",
        {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
        outputs={"mesh": output}, seconds=seconds, **extra,
        counts={"vertices": len(vertices), "faces": len(faces)}, field_path=str(field_path),
    )
    return seconds


def _run_mesh_from_renders(config: MeshConfig, ws: Workspace, start: float) -> int:
    device = resolve_device(config.device)
    path = run_path(ws, config.run)
    _, norm, metadata = load_trained_field(path, device)  # the run's normalisation and name
    run_name = (metadata.get("run_name") if isinstance(metadata, dict) else None) or Path(path).name
    run_dir = Path(path) if config.run else ws.run_dir(run_name)  # run_path is the workspace for its latest run
    vertices, faces, colors, n_views = _mesh_from_renders(config, ws, norm, run_dir)
    if len(faces) == 0:
        raise MvgnerfError("TSDF fusion of the depth renders gave an empty mesh",
                           hint="check the renders (WS/nerf/RUN/renders/train/*_depth.png)")
    name = Path(config.run).name if config.run else run_name
    out = config.output if config.output is not None else ws.root / "mesh" / f"{name}-renders.ply"
    seconds = _write_and_record(config, ws, out, vertices, faces, colors if config.color else None, start, path,
                                views=n_views)
    print(f"wrote {out}: {len(vertices)} vertices, {len(faces)} faces (TSDF of {n_views} depth renders) "
          f"in {seconds:.1f} s")
    return 0
