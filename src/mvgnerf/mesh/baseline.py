"""``mvgnerf baseline``: the classical pipeline's mesh, COLMAP stereo fusion + Poisson.

The MVS depth and normal maps of the training views are fused into one oriented point
cloud (COLMAP's ``stereo_fusion``), which screened Poisson reconstruction
(``poisson_meshing``) turns into a mesh; the mesh is cropped to the scene box. Both run
on the CPU through pycolmap. Outputs::

    WS/baseline/fused.ply       fused points with normals and colours (world units)
    WS/baseline/fused.ply.vis   which images saw each fused point (COLMAP's format)
    WS/baseline/mesh.ply        the Poisson mesh, cropped to the scene box

How COLMAP's fusion works, and why the settings differ from its defaults
------------------------------------------------------------------------
* Fusion starts from each pixel of each image listed in ``stereo/fusion.cfg``,
  projects its 3-D point into the *overlapping* images, and joins the pixels there
  whose depth (relative error ``max_depth_error``), normal (``max_normal_error``
  degrees) and reprojection (``max_reproj_error`` px) agree, recursively. A fused
  point needs ``min_num_pixels`` agreeing pixels. Overlapping images are those that
  share the most *sparse 3-D points* of ``sparse/``: a model without points fuses
  nothing, so that is checked first.
* ``min_num_pixels = 3`` instead of COLMAP's 5: a point is kept when three pixels
  agree. With a ring of cameras much of the surface is seen by fewer than five
  images. Exact maps of the built-in scene, 7 training views of 96x72: 922 fused
  points with 5, 1685 with 3, 3020 with 2; 22 views of 240x180: 7526 with 5 (recall
  0.976 at tau = 1 % of the box) and 9578 with 3 (recall 0.988), precision 0.99 with
  both (``benchmarks/bench_mesh.py``). 2 would also keep more noise of real MVS maps.
* Poisson ``depth = 9`` and ``trim = 5`` instead of COLMAP's 13 and 10. Trimming
  removes vertices whose sampling density (PoissonRecon's estimate of the octree depth
  the points support there) is below ``trim``; clouds of ten thousand points do not
  support depth 10 anywhere, so with the defaults *every* vertex was trimmed and the
  mesh came out empty (a 2 k point cloud of the 8-view scene and the 9.6 k one of the
  22-view scene; depth 13 also took up to 38 s instead of 2 s). Depth 9 is ~1/512 of the cloud's extent, finer than our
  fused clouds. ``trim = 0`` keeps Poisson's watertight surface, bubbles over unseen
  regions included (cropped to the box, it scored about the same here).
* **Pixel centres.** COLMAP's dense code (PatchMatch and fusion) puts the centre of
  pixel ``(row, col)`` at image coordinates ``(col, row)`` (it back-projects
  ``inv(P) (col d, row d, d, 1)``), while mvgnerf and COLMAP's sparse models put it at
  ``(col + 0.5, row + 0.5)`` (:mod:`mvgnerf.data.camera`). Maps in mvgnerf's convention
  (``gt/``, ``mvgnerf mvs``) are therefore fused with cameras whose principal point is
  moved by ``-0.5`` px (``cx - 0.5, cy - 0.5``): COLMAP's ``(col, row)`` with the moved
  ``K`` is our ``(col + 0.5, row + 0.5)`` with ``K``. Without it every fused point sits
  half a pixel off its ray: 0.017 world units at 3 units from a 96 px wide, 56 degree
  camera, which capped the precision of fused exact maps at 77 % (tau = 0.02; 92 %
  with the move), and a median error of 4e-3 (instead of 1e-7) at 240 px wide.
  ``--pixel-centers colmap`` fuses maps that COLMAP's own PatchMatch computed on the
  unmoved cameras as COLMAP would.
* With several threads COLMAP fuses images in parallel, so the clustering, and the
  fused count, varies slightly between runs (1677 vs 1684 points); ``--num-threads 1``
  is reproducible.
* ``bounding_box`` is set to the scene box of the workspace normalisation, so the
  background beyond it is not fused, and the mesh is cropped to the same box (Poisson
  extrapolates past the points).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from mvgnerf.data.arrays import array_shape
from mvgnerf.data.atomic import atomic_directory
from mvgnerf.data.colmap import to_colmap_dense_pixels, write_model
from mvgnerf.data.colmap_log import colmap_log
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError


@dataclass
class BaselineConfig:
    """Classical baseline mesh: COLMAP stereo fusion of the MVS maps, then Poisson meshing."""

    workspace: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="WORKSPACE")]]
    """Workspace with MVS maps in stereo/ (written by `mvgnerf mvs`)."""
    maps: Literal["geometric", "photometric", "gt"] = "geometric"
    """Maps to fuse: stereo/*_maps/NAME.geometric.bin or .photometric.bin, or the exact gt/ maps of a synthetic scene (an upper bound)."""
    views: Literal["train", "all"] = "train"
    """Fuse the training views only (held-out test views stay unseen), or every view."""
    min_num_pixels: int = 3
    """Fusion: agreeing pixels a fused point needs (COLMAP's default 5 drops surface seen by few views)."""
    max_reproj_error: float = 2.0
    """Fusion: largest reprojection error in pixels between agreeing pixels."""
    max_depth_error: float = 0.01
    """Fusion: largest relative depth difference between agreeing pixels."""
    max_normal_error: float = 10.0
    """Fusion: largest angle in degrees between agreeing normals."""
    poisson_depth: int = 9
    """Poisson: octree depth (COLMAP's default 13 is slow and came out empty on small clouds)."""
    poisson_trim: float = 5.0
    """Poisson: drop vertices of sampling density below this (0 keeps the watertight surface with its bubbles)."""
    pixel_centers: Literal["mvgnerf", "colmap"] = "mvgnerf"
    """Pixel-centre convention of the maps: mvgnerf's (col+0.5, row+0.5), as gt/ and `mvgnerf mvs` write them, or COLMAP PatchMatch's own (col, row)."""
    crop: bool = True
    """Fuse only inside the scene box of the workspace normalisation and crop the mesh to it."""
    num_threads: int = -1
    """CPU threads for fusion and Poisson (-1: all; on a busy machine 1 can be much faster, as Poisson's OpenMP threads spin)."""
    output: Path | None = None
    """Output folder (default: WORKSPACE/baseline), replaced only once complete."""
    verbose: bool = False
    """Show COLMAP's log lines in the terminal (they always go to WORKSPACE/logs/colmap-baseline.*)."""


MAP_SUFFIX = {"geometric": "geometric", "photometric": "photometric", "gt": "geometric"}


# pycolmap's Poisson surface trimmer crashed (SIGSEGV) on clouds of 2-5 points; 10 and 30 ran
MIN_POISSON_POINTS = 16


def fusion_names(ws: Workspace, which: str) -> list[str]:
    """Image names to fuse: the training split (or every registered view)."""
    names = [v.name for v in ws.views()]
    if which == "train":
        try:
            train = set(ws.split().train)
            names = [n for n in names if n in train]
        except MvgnerfError:
            pass  # no split: every view is a training view
    if not names:
        raise MvgnerfError(f"workspace {ws.root} has no views to fuse")
    return names


def map_paths(ws: Workspace, name: str, maps: str) -> tuple[Path, Path]:
    """Depth and normal map of image ``name`` for ``maps`` (see :class:`BaselineConfig`)."""
    if maps == "gt":
        return ws.gt_depth_map_path(name), ws.gt_normal_map_path(name)
    return ws.depth_map_path(name, MAP_SUFFIX[maps]), ws.normal_map_path(name, MAP_SUFFIX[maps])


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.symlink(src.resolve(), dst)
    except OSError:  # no symlinks (some Windows setups): copy instead
        (shutil.copytree if src.is_dir() else shutil.copyfile)(src, dst)


def stage_fusion_workspace(ws: Workspace, names: list[str], maps: str, stage: Path, move_centers: bool = True) -> None:
    """A COLMAP dense workspace at ``stage`` that fuses exactly ``names`` from ``maps``.

    ``images/`` links to the workspace's; ``sparse/`` is the workspace's model with
    the principal points moved by half a map pixel (``move_centers``, module doc) or a link to
    it; the maps are linked (or copied) under ``stereo/`` with COLMAP's names
    ``NAME.{geometric,photometric}.bin``; ``stereo/fusion.cfg`` lists ``names``. The
    workspace's own ``stereo/`` is not touched.
    """
    missing = []
    for name in names:
        for path in map_paths(ws, name, maps):
            if not path.is_file():
                missing.append(str(path.relative_to(ws.root)))
        if not (ws.images_dir / name).is_file():
            missing.append(f"images/{name}")
    if missing:
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        hint = "run `mvgnerf mvs` first" if maps != "gt" else "--maps gt needs a synthetic scene (`mvgnerf scene`)"
        raise MvgnerfError(f"missing fusion inputs: {', '.join(missing[:5])}{more}", hint=hint)
    dense = Workspace(stage)  # a COLMAP dense workspace: the same layout
    dense.make_map_dirs()
    _link_or_copy(ws.images_dir, dense.images_dir)
    if move_centers:
        sizes = {n: array_shape(map_paths(ws, n, maps)[0])[::-1] for n in names}  # maps may be smaller than images
        write_model(dense.sparse_dir, *to_colmap_dense_pixels(*ws.model(), sizes))
    else:
        _link_or_copy(ws.sparse_dir, dense.sparse_dir)
    suffix = MAP_SUFFIX[maps]
    for name in names:
        depth, normal = map_paths(ws, name, maps)
        _link_or_copy(depth, dense.depth_map_path(name, suffix))
        _link_or_copy(normal, dense.normal_map_path(name, suffix))
    dense.fusion_cfg_path.write_text("".join(f"{n}\n" for n in names))


def fuse(stage: Path, out_ply: Path, input_type: str, config: BaselineConfig, box: tuple[np.ndarray, np.ndarray] | None) -> int:
    """Run ``pycolmap.stereo_fusion`` on a staged workspace; returns the fused point count."""
    import pycolmap

    options = pycolmap.StereoFusionOptions()
    options.min_num_pixels = config.min_num_pixels
    options.max_reproj_error = config.max_reproj_error
    options.max_depth_error = config.max_depth_error
    options.max_normal_error = config.max_normal_error
    options.num_threads = config.num_threads
    if box is not None:
        options.bounding_box = (box[0].astype(np.float32), box[1].astype(np.float32))
    rec = pycolmap.stereo_fusion(
        str(out_ply), str(stage), workspace_format="COLMAP", input_type=input_type, options=options, output_type="PLY"
    )
    return int(rec.num_points3D())


def poisson(fused_ply: Path, out_ply: Path, depth: int, trim: float, num_threads: int) -> None:
    import pycolmap

    options = pycolmap.PoissonMeshingOptions()
    options.depth = depth
    options.trim = trim
    options.num_threads = num_threads
    pycolmap.poisson_meshing(str(fused_ply), str(out_ply), options)


def crop_mesh_file(path: Path, box: tuple[np.ndarray, np.ndarray] | None) -> tuple[int, int]:
    """Keep the faces with all three vertices in ``box`` (if given), rewrite ``path``; counts."""
    import trimesh

    mesh = trimesh.load(path, force="mesh", process=False)
    if not isinstance(mesh, trimesh.Trimesh):
        return 0, 0
    if box is not None and len(mesh.faces):
        inside = np.all((mesh.vertices >= box[0]) & (mesh.vertices <= box[1]), axis=1)
        mesh.update_faces(inside[mesh.faces].all(axis=1))
        mesh.remove_unreferenced_vertices()
    if len(mesh.faces):
        mesh.export(path, file_type="ply")
    return len(mesh.vertices), len(mesh.faces)


def run_baseline(config: BaselineConfig) -> int:
    """Fuse, mesh, crop; write WS/baseline atomically and record the stage."""
    start = time.perf_counter()
    ws = Workspace(config.workspace)
    ws.read_manifest()
    _, points = ws.model()
    if len(points.xyz) == 0:
        raise MvgnerfError(
            f"the model in {ws.sparse_dir} has no 3-D points: COLMAP fusion finds overlapping images through them",
            hint="run `mvgnerf sfm` (it triangulates points), or keep the points of your model",
        )
    names = fusion_names(ws, config.views)
    norm = ws.normalization() if config.crop else None
    box = (norm.box_min, norm.box_max) if norm is not None else None
    out_dir = config.output if config.output is not None else ws.root / "baseline"
    timings = {}
    with atomic_directory(out_dir) as tmp, colmap_log(ws.root, "baseline", config.verbose):
        stage = Path(tempfile.mkdtemp(prefix=".fusion-", dir=tmp))
        stage_fusion_workspace(ws, names, config.maps, stage, move_centers=config.pixel_centers == "mvgnerf")
        t0 = time.perf_counter()
        num_fused = fuse(stage, tmp / "fused.ply", MAP_SUFFIX[config.maps], config, box)
        timings["fusion"] = time.perf_counter() - t0
        shutil.rmtree(stage)
        if num_fused < MIN_POISSON_POINTS:
            raise MvgnerfError(
                f"stereo fusion of {len(names)} views produced {num_fused or 'no'} point{'s' * (num_fused != 1)}, "
                f"too few for Poisson meshing (at least {MIN_POISSON_POINTS})",
                hint="check the MVS maps, or lower --min-num-pixels / raise --max-depth-error",
            )
        t0 = time.perf_counter()
        poisson(tmp / "fused.ply", tmp / "mesh.ply", config.poisson_depth, config.poisson_trim, config.num_threads)
        timings["poisson"] = time.perf_counter() - t0
        num_vertices, num_faces = crop_mesh_file(tmp / "mesh.ply", box) if (tmp / "mesh.ply").exists() else (0, 0)
        if num_faces == 0:
            raise MvgnerfError(
                f"Poisson meshing of {num_fused} fused points gave an empty mesh (depth {config.poisson_depth}, trim {config.poisson_trim})",
                hint="lower --poisson-trim (0 keeps everything) or --poisson-depth",
            )
    try:
        rel = str(out_dir.resolve().relative_to(ws.root.resolve()))
    except ValueError:
        rel = str(out_dir)
    seconds = time.perf_counter() - start
    ws.record_stage(
        "baseline",
        {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
        outputs={"fused": f"{rel}/fused.ply", "mesh": f"{rel}/mesh.ply"},
        seconds=seconds,
        timings={k: round(v, 3) for k, v in timings.items()},
        counts={"views": len(names), "fused_points": num_fused, "vertices": num_vertices, "faces": num_faces},
    )
    print(
        f"wrote {out_dir}: {num_fused} fused points from {len(names)} views, "
        f"mesh of {num_vertices} vertices / {num_faces} faces in {seconds:.1f} s"
    )
    return 0
