"""``mvgnerf mvs``: depth and normal maps for every training image, in COLMAP's layout.

Written (``NAME`` is the image file name with its extension, as COLMAP names maps)::

    stereo/patch-match.cfg                      reference, then its sources (comma-separated)
    stereo/fusion.cfg                           the training images, one per line
    stereo/depth_maps/NAME.photometric.bin      z-depth (COLMAP array), 0 = no estimate
    stereo/normal_maps/NAME.photometric.bin     camera-frame unit normals facing the camera
    stereo/depth_maps/NAME.geometric.bin        the same after the geometric pass (filtered)
    stereo/normal_maps/NAME.geometric.bin
    stereo/planar_masks/NAME.png                pixels of the geometric maps the planar fill gave a depth
    stereo/previews/NAME.png                    with --previews: image | depth | normal
    stereo/fused.ply                            with --fuse (or :func:`fuse`)
    manifest.json  stages.mvs                   settings, timings, per-image statistics

Both kinds of map are filtered (pixels without enough support have depth 0 and normal
0). The geometric maps then get the planar fill of :mod:`mvgnerf.mvs.planar`
(textureless holes, where other views agree), listed in the masks; the photometric maps
never do. The geometric pass starts from the photometric maps (new random planes where they
are empty) and checks against the sources' photometric maps. Keeping the photometric
maps filtered in every mode means a map's meaning never depends on which mode wrote
it, so a resumed run can mix modes safely. Test images never take part. Images are processed one at a time (memory does not grow with their
number) and each map is written atomically, so an interrupted run resumes where it
stopped: images whose maps exist are skipped unless ``--overwrite``.

Pixel convention. mvgnerf's maps follow :mod:`mvgnerf.data.camera`: map pixel
``(row, col)`` holds the depth along the ray through ``(col + 0.5, row + 0.5)``.
COLMAP's dense code (PatchMatch and fusion) instead puts map pixel ``(row, col)`` at
image point ``(col, row)``. So that COLMAP computes in our convention, pycolmap runs on
:func:`colmap_dense_view`, a temporary view of the workspace whose cameras have the
principal point moved by ``-0.5`` px: ``K' [col, row, 1] = K [col + 0.5, row + 0.5, 1]``.
Maps that stock COLMAP computed on its own (``--backend existing``) keep COLMAP's
convention, half a pixel off ours; the manifest says so.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from mvgnerf.data.arrays import array_shape, read_array, write_array
from mvgnerf.data.atomic import atomic_path
from mvgnerf.data.camera import View, capped_size, resized_view
from mvgnerf.data.executor import Executor, make_executor
from mvgnerf.data import stereo
from mvgnerf.data.colmap_log import colmap_log
from mvgnerf.data.colmap import SparsePoints, to_colmap_dense_pixels, write_model
from mvgnerf.data.images import read_image, read_mask, resize_image, write_png
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.mvs.config import COLMAP_MAPPED, MvsConfig
from mvgnerf.mvs.geometry import src_from_ref
from mvgnerf.data.device import resolve_device
from mvgnerf.mvs.inputs import KINDS, load_gray, load_viewset
from mvgnerf.mvs.patchmatch import PatchMatchOptions, ViewSet, patch_match, resolve_kernel
from mvgnerf.mvs.planar import PlanarOptions, consistent_candidates, planar_candidates, window_variance
from mvgnerf.data.preview import write_preview
from mvgnerf.mvs.views import SourceChoice, depth_range, observed_points, select_sources

SFM_HINT = "run `mvgnerf sfm PHOTOS -o WS` (or `mvgnerf scene -o WS`) first"


# --------------------------------------------------------------------------- workspace


def open_workspace(path: Path) -> tuple[Workspace, list[View], SparsePoints, list[str]]:
    """The workspace, its views and sparse points, and the training image names; clear errors otherwise."""
    path = Path(path)
    if not path.is_dir():
        raise MvgnerfError(f"workspace {path} does not exist or is not a folder", hint=SFM_HINT)
    ws = Workspace(path)
    ws.read_manifest()  # raises "not an mvgnerf workspace (no manifest.json)"
    if not ws.sparse_dir.is_dir():
        raise MvgnerfError(f"workspace {path} has no sparse/ model: structure from motion has not run", hint=SFM_HINT)
    views, points = ws.model()
    if not views:
        raise MvgnerfError(f"the model in {ws.sparse_dir} has no registered image", hint=SFM_HINT)
    train = list(ws.split().train)
    if len(points.xyz) == 0:
        raise MvgnerfError(
            f"the model in {ws.sparse_dir} has no 3-D points; MVS chooses source views and depth ranges from them",
            hint="re-run `mvgnerf sfm` with triangulation (the default)",
        )
    return ws, views, points, train


def choose_sources(ws: Workspace, views: list[View], points: SparsePoints, train: list[str],
                   max_src: int) -> dict[str, SourceChoice]:
    """Select the sources and write ``patch-match.cfg`` and ``fusion.cfg``."""
    choices = select_sources(views, points, train, max_src)
    stereo.write_stereo_configs(ws.stereo_dir, {n: list(c.sources) for n, c in choices.items()})
    return choices


def depth_ranges(views: list[View], points: SparsePoints, ws: Workspace, names: list[str],
                 depth_min: float | None, depth_max: float | None) -> dict[str, tuple[float, float, str]]:
    """Per image ``(near, far, how)``; ``depth_min`` / ``depth_max`` override either end."""
    index = {v.name: i for i, v in enumerate(views)}
    observed = observed_points(points, len(views))
    try:
        norm = ws.normalization()
    except MvgnerfError:
        norm = None
    out = {}
    for name in names:
        i = index[name]
        if depth_min is not None and depth_max is not None:
            lo, hi, how = float(depth_min), float(depth_max), "--depth-min/--depth-max"
        else:
            lo, hi, how = depth_range(views[i], points.xyz[observed[i]], points.xyz, norm)
            lo = float(depth_min) if depth_min is not None else lo
            hi = float(depth_max) if depth_max is not None else hi
        if not 0 < lo < hi:
            raise MvgnerfError(f"depth range of {name} is empty or not positive: [{lo}, {hi}]",
                               hint="check --depth-min / --depth-max")
        out[name] = (lo, hi, how)
    return out


def maps_exist(ws: Workspace, name: str, kind: str) -> bool:
    return ws.depth_map_path(name, kind).exists() and ws.normal_map_path(name, kind).exists()


def maps_sized(ws: Workspace, view: View, kind: str, max_image_size: int) -> bool:
    """Whether the existing depth map of ``view`` has the size ``max_image_size`` gives (a
    resumed run with another size recomputes it, rather than mixing sizes)."""
    size = capped_size(view.camera.width, view.camera.height, max_image_size)
    return array_shape(ws.depth_map_path(view.name, kind)) == size[::-1]


def write_maps(ws: Workspace, name: str, kind: str, depth: np.ndarray, normal: np.ndarray) -> None:
    # Normal first: a map pair counts as present only once the depth (checked too) is written.
    write_array(ws.normal_map_path(name, kind), normal)
    write_array(ws.depth_map_path(name, kind), depth)


def image_size_report(views: list[View], names: list[str], max_image_size: int) -> dict:
    """The manifest's record of the maps' size: the cap and the sizes it gave."""
    by_name = {v.name: v for v in views}
    sizes = sorted({capped_size(by_name[n].camera.width, by_name[n].camera.height, max_image_size) for n in names})
    images = sorted({(by_name[n].camera.width, by_name[n].camera.height) for n in names})
    return {"max_image_size": max_image_size, "map_sizes": [list(x) for x in sizes],
            "image_sizes": [list(x) for x in images]}


def map_sizes(ws: Workspace, names: list[str], kind: str) -> dict[str, tuple[int, int]]:
    """``(width, height)`` of each image's depth map of ``kind`` (from the file headers)."""
    return {n: array_shape(ws.depth_map_path(n, kind))[::-1] for n in names}


def map_stats(depth: np.ndarray) -> dict:
    valid = depth > 0
    stats = {"valid_fraction": round(float(valid.mean()), 4)}
    if valid.any():
        stats["depth_p5_p95"] = [round(float(x), 4) for x in np.percentile(depth[valid], [5.0, 95.0])]
    return stats


def image_seed(seed: int, name: str, kind: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{seed}|{name}|{kind}".encode()).digest()[:8], "little") & (2**63 - 1)


# --------------------------------------------------------------------------- builtin


@dataclass
class PatchMatchJob:
    """One reference image's PatchMatch pass: what a worker needs to compute its maps."""

    name: str
    kind: str  # photometric | geometric
    seed: int
    options: PatchMatchOptions
    device: str
    sources: list[str]
    depth_range: tuple[float, float]
    shared: str | None  # workspace path as the worker sees it: it reads inputs and writes maps there
    max_image_size: int = 0  # longest side of the maps (0: the images' size)
    viewset: ViewSet | None = None  # else: inputs read by the driver (CPU tensors)
    init: tuple[np.ndarray, np.ndarray] | None = None  # photometric depth, normal for the geometric pass


def _with_inputs(job: PatchMatchJob, ws: Workspace, by_name: dict[str, View]) -> PatchMatchJob:
    """``job`` carrying its inputs, read here (the workers share no folder with the driver)."""
    geometric = job.kind == "geometric"
    vs = load_viewset(ws, by_name[job.name], [by_name[s] for s in job.sources], job.depth_range, torch.device("cpu"),
                      "photometric" if geometric else None, job.max_image_size)
    init = (tuple(read_array(p(job.name, "photometric")) for p in (ws.depth_map_path, ws.normal_map_path))
            if geometric else None)
    return replace(job, viewset=vs, init=init)


def patchmatch_job(job: PatchMatchJob) -> dict:
    """Compute one image's maps (in this process or on a Ray worker). With ``job.shared``
    the inputs are read from and the maps written (atomically) to that workspace, and
    only the statistics are returned; otherwise the maps come back as ``depth`` and
    ``normal`` arrays for the driver to write."""
    t0, c0 = time.perf_counter(), time.process_time()
    device = resolve_device(job.device)
    geometric = job.kind == "geometric"
    if job.shared is not None:
        ws = Workspace(job.shared)
        by_name = {v.name: v for v in ws.views()}
        job = _with_inputs(job, ws, by_name)
    vs = job.viewset.to(device)
    init = tuple(torch.from_numpy(x).to(device) for x in job.init) if job.init is not None else None
    gen = torch.Generator(device=device).manual_seed(job.seed)
    res = patch_match(vs, job.options, gen, init=init, geometric=geometric)
    depth, normal = res.depth.cpu().numpy(), res.normal.cpu().numpy()
    stats = {"seconds": round(time.perf_counter() - t0, 3), "cpu_seconds": round(time.process_time() - c0, 3),
             **map_stats(depth)}
    if job.shared is not None:
        write_maps(ws, job.name, job.kind, depth, normal)
        return stats
    return {**stats, "depth": depth, "normal": normal}


def run_builtin(ws: Workspace, views: list[View], choices: dict[str, SourceChoice],
                ranges: dict[str, tuple[float, float, str]], config: MvsConfig, executor: Executor,
                shared: str | None) -> dict:
    """Photometric (and geometric) PatchMatch over the training images, one job per image on
    ``executor``; ``shared``: the workspace as the workers see it (None: the driver reads
    inputs and writes maps). Returns the manifest report."""
    device = resolve_device(config.device)
    options = config.patchmatch
    kernel = resolve_kernel(options.kernel, device)
    by_name = {v.name: v for v in views}
    names = sorted(choices)
    per_image: dict[str, dict] = {
        n: {"sources": list(choices[n].sources), "depth_range": [round(ranges[n][0], 5), round(ranges[n][1], 5)],
            "depth_range_from": ranges[n][2]}
        for n in names
    }
    timings: dict[str, float] = {}
    passes = ["photometric", "geometric"] if config.geometric else ["photometric"]
    for kind in passes:
        start = time.perf_counter()
        geometric = kind == "geometric"
        # a reference whose photometric map is new gets a new geometric map too
        fresh = {n for n in names if "seconds" in per_image[n].get("photometric", {})}
        todo = [n for n in names if config.overwrite or not maps_exist(ws, n, kind) or (geometric and n in fresh)
                or not maps_sized(ws, by_name[n], kind, config.max_image_size)]
        if len(todo) < len(names):
            print(f"mvs {kind}: {len(names) - len(todo)} of {len(names)} images already have maps, "
                  "skipping them (--overwrite recomputes)", flush=True)
        for name in names:
            if name not in todo:
                per_image[name][kind] = {"resumed": True, **map_stats(read_array(ws.depth_map_path(name, kind)))}
        jobs = (PatchMatchJob(name, kind, image_seed(config.seed, name, kind), options, config.device,
                              list(choices[name].sources), ranges[name][:2], shared, config.max_image_size)
                for name in todo)
        if shared is None:  # the driver reads the inputs and ships them; it writes what comes back
            jobs = (_with_inputs(job, ws, by_name) for job in jobs)
        for job, result in executor.map(patchmatch_job, jobs, len(todo), desc=f"mvs {kind}"):
            if "depth" in result:
                write_maps(ws, job.name, kind, result.pop("depth"), result.pop("normal"))
            if geometric:  # a new map: an earlier fill's mask no longer applies
                ws.planar_mask_path(job.name).unlink(missing_ok=True)
            per_image[job.name][kind] = result
        timings[kind] = round(time.perf_counter() - start, 3)
    final = passes[-1]
    if final == "geometric":  # photometric maps stay PatchMatch's own (the geometric pass starts from them)
        start = time.perf_counter()
        for name, stats in fill_planar(ws, by_name, choices, ranges, config.max_image_size, config.planar).items():
            per_image[name]["planar"] = stats
        timings["planar"] = round(time.perf_counter() - start, 3)
    if config.previews:
        start = time.perf_counter()
        for name in names:
            depth = read_array(ws.depth_map_path(name, final))
            normal = read_array(ws.normal_map_path(name, final))
            image = resize_image(read_image(ws.images_dir / name), depth.shape[1], depth.shape[0])
            write_preview(ws.stereo_dir / "previews" / f"{name}.png", image, depth, normal)
        timings["previews"] = round(time.perf_counter() - start, 3)
    return {
        "backend": "builtin",
        "kind": final,
        "image_size": image_size_report(views, names, config.max_image_size),
        "device": str(device),
        "cost_implementation": "cpp" if kernel is not None else "torch",
        "timings": timings,
        "per_image": per_image,
    }


def fill_planar(ws: Workspace, by_name: dict[str, View], choices: dict[str, SourceChoice],
                ranges: dict[str, tuple[float, float, str]], max_image_size: int,
                options: PlanarOptions) -> dict[str, dict]:
    """The planar fill (:mod:`mvgnerf.mvs.planar`) of every image's geometric maps, in place.

    The filled pixels of each image are written to ``stereo/planar_masks/NAME.png``. An
    earlier fill is taken out first (its mask's pixels emptied), so the fill starts from
    PatchMatch's own maps whether or not they were resumed, and ``enable=False`` undoes
    it; maps that come out the same are not rewritten. Returns per image the candidate
    and filled pixel counts (none when disabled).
    """
    kind = "geometric"
    names = sorted(choices)
    disk, maps, masks = {}, {}, {}
    for name in names:
        depth = read_array(ws.depth_map_path(name, kind))
        normal = read_array(ws.normal_map_path(name, kind))
        disk[name] = (depth, normal)
        mask_path = ws.planar_mask_path(name)
        if mask_path.exists():
            masks[name] = read_mask(mask_path)
            if masks[name].shape == depth.shape:
                depth, normal = np.where(masks[name], 0.0, depth), np.where(masks[name][..., None], 0.0, normal)
        maps[name] = (depth.astype(np.float32), normal.astype(np.float32))
    results, out = {}, {}
    if options.enable:
        cams = {n: resized_view(by_name[n], max_image_size) for n in names}
        candidates = {}
        for name in tqdm(names, desc="mvs planar fill", unit="image", leave=False):
            gray = torch.from_numpy(load_gray(ws, by_name[name], max_image_size))
            var = window_variance(gray, options.window_radius).numpy()
            candidates[name] = planar_candidates(maps[name][0], var, cams[name].camera.K, ranges[name][:2], options)
        for name in names:
            cand_d, cand_n = candidates[name]
            sources = [s for s in choices[name].sources if s in maps]
            if sources:
                keep = consistent_candidates(
                    cand_d, cams[name].camera.K, np.stack([cams[s].camera.K for s in sources]),
                    np.stack([src_from_ref(cams[name], cams[s]) for s in sources]),
                    [np.where(maps[s][0] > 0, maps[s][0], candidates[s][0]) for s in sources], options)
            else:
                keep = np.zeros(cand_d.shape, bool)
            out[name] = {"candidates": int((cand_d > 0).sum()), "filled": int(keep.sum())}
            results[name] = (keep, np.where(keep, cand_d, maps[name][0]).astype(np.float32),
                             np.where(keep[..., None], cand_n, maps[name][1]).astype(np.float32))
    for name in names:
        keep, depth, normal = results.get(name, (None, *maps[name]))
        if not (np.array_equal(depth, disk[name][0]) and np.array_equal(normal, disk[name][1])):
            write_maps(ws, name, kind, depth, normal)
        if keep is not None and keep.any():
            if name not in masks or not np.array_equal(masks[name], keep):
                write_png(ws.planar_mask_path(name), keep)
        else:
            ws.planar_mask_path(name).unlink(missing_ok=True)
    return out


# --------------------------------------------------------------------------- COLMAP


def run_colmap(ws: Workspace, config: MvsConfig, names: list[str]) -> dict:
    """``pycolmap.patch_match_stereo`` on the workspace (CUDA builds of pycolmap only)."""
    import pycolmap

    if not getattr(pycolmap, "has_cuda", False):
        raise MvgnerfError(
            f"--backend colmap needs pycolmap built with CUDA; this pycolmap {pycolmap.__version__} has no CUDA "
            "(COLMAP's PatchMatch runs on NVIDIA GPUs only)",
            hint="use --backend builtin (CPU, or GPU through PyTorch), or run COLMAP's patch_match_stereo on "
            "a CUDA machine and register its maps with `mvgnerf mvs WS --backend existing`",
        )
    opts = pycolmap.PatchMatchOptions()
    max_size = config.max_image_size
    if config.colmap_defaults:  # COLMAP's own settings, sources and map size: the paper's protocol
        max_size = 0
        ws.write_dense_layout(names)
    else:
        for ours, theirs in COLMAP_MAPPED.items():
            setattr(opts, theirs, getattr(config.patchmatch, ours))
        opts.geom_consistency = config.geometric
        opts.filter = True
        if config.depth_min is not None:
            opts.depth_min = config.depth_min
        if config.depth_max is not None:
            opts.depth_max = config.depth_max
        opts.max_image_size = max_size if max_size > 0 else -1
    views = ws.views()
    sizes = {v.name: capped_size(v.camera.width, v.camera.height, max_size) for v in views}
    ws.make_map_dirs()
    start = time.perf_counter()
    with colmap_dense_view(ws, sizes) as dense, colmap_log(ws.root, "patch-match"):  # writes into ws/stereo through the link
        pycolmap.patch_match_stereo(str(dense), workspace_format="COLMAP", pmvs_option_name="option-all",
                                    options=opts, config_path="")
    report = register_existing(ws, names, "geometric" if config.geometric else "photometric")
    report["backend"] = "colmap"
    report["pixel_convention"] = "mvgnerf (pixel centres at +0.5)"
    report["timings"] = {"patch_match_stereo": round(time.perf_counter() - start, 3)}
    return report


def register_existing(ws: Workspace, names: list[str], prefer: str = "geometric") -> dict:
    """Check that every training image has a depth and normal map of one kind (``prefer`` first)
    whose size matches its camera; returns the manifest report."""
    views = {v.name: v for v in ws.views()}
    kinds = [prefer] + [k for k in KINDS if k != prefer]
    for kind in kinds:
        missing = [n for n in names if not maps_exist(ws, n, kind)]
        if not missing:
            break
    else:
        missing = [n for n in names if not maps_exist(ws, n, prefer)]
        raise MvgnerfError(
            f"stereo/ lacks depth or normal maps for {len(missing)} of {len(names)} training images "
            f"(e.g. depth_maps/{missing[0]}.{prefer}.bin)",
            hint="compute them with COLMAP's patch_match_stereo on this workspace, or use --backend builtin",
        )
    per_image = {}
    for name in names:
        cam = views[name].camera
        depth = read_array(ws.depth_map_path(name, kind))
        normal = read_array(ws.normal_map_path(name, kind))
        w, h = capped_size(cam.width, cam.height, max(depth.shape[:2]))
        if depth.shape != (h, w) or normal.shape != (h, w, 3):
            raise MvgnerfError(
                f"maps of {name} are {depth.shape[1]}x{depth.shape[0]} (normal {normal.shape}), its image is "
                f"{cam.width}x{cam.height}: neither that size nor that image resized",
                hint="maps must have the image's size or the image's aspect ratio at a smaller max_image_size",
            )
        if not (np.isfinite(depth).all() and np.isfinite(normal).all()) or (depth < 0).any():
            raise MvgnerfError(f"depth_maps/{name}.{kind}.bin holds negative or non-finite values")
        per_image[name] = {kind: map_stats(depth), "size": [w, h]}
    sizes = sorted({tuple(p["size"]) for p in per_image.values()})
    return {"backend": "existing", "kind": kind, "per_image": per_image, "timings": {},
            "image_size": {"max_image_size": max(max(x) for x in sizes), "map_sizes": [list(x) for x in sizes],
                           "image_sizes": [list(x) for x in sorted({(views[n].camera.width, views[n].camera.height)
                                                                    for n in names})]},
            "pixel_convention": "COLMAP dense (map pixel (row, col) at image point (col, row)): half a pixel "
                                "off mvgnerf's unless computed through mvgnerf.mvs.pipeline.colmap_dense_view"}


# --------------------------------------------------------------------------- COLMAP's pixel convention


@contextlib.contextmanager
def colmap_dense_view(ws: Workspace, map_sizes: dict[str, tuple[int, int]] | None = None) -> Iterator[Path]:
    """A temporary COLMAP dense workspace on ``ws`` in which COLMAP's integer pixel centres
    are ours (see the module docstring): ``images/`` and ``stereo/`` are links to the
    workspace's, ``sparse/`` has every principal point moved by half a map pixel
    (``map_sizes``: the maps' ``(width, height)`` where smaller than the images)."""
    shifted, points = to_colmap_dense_pixels(*ws.model(), map_sizes)
    ws.stereo_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".colmap-dense.", dir=ws.stereo_dir))
    try:
        for name, target in (("images", ws.images_dir), ("stereo", ws.stereo_dir)):
            os.symlink(target.resolve(), tmp / name, target_is_directory=True)
        write_model(tmp / "sparse", shifted, points)
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# --------------------------------------------------------------------------- fusion


def fuse(ws: Workspace | Path, kind: str | None = None, min_num_pixels: int = 3, max_reproj_error: float = 2.0,
         max_depth_error: float = 0.01, max_normal_error: float = 10.0) -> Path:
    """Fuse the maps into ``stereo/fused.ply`` with ``pycolmap.stereo_fusion``; returns its path.

    ``kind`` is ``geometric`` or ``photometric`` (default: geometric when every image
    in ``fusion.cfg`` has geometric maps). Fusion links images through the sparse
    points they share, so the model in ``sparse/`` must hold points. It runs on
    :func:`colmap_dense_view`, so our maps are lifted through the right pixel centres.
    """
    import pycolmap

    ws = ws if isinstance(ws, Workspace) else Workspace(ws)
    cfg = ws.stereo_dir / "fusion.cfg"
    if not cfg.exists():
        raise MvgnerfError(f"{cfg} does not exist", hint="run `mvgnerf mvs` first")
    names = [ln.strip() for ln in cfg.read_text().splitlines() if ln.strip()]
    if kind is None:
        kind = "geometric" if all(maps_exist(ws, n, "geometric") for n in names) else "photometric"
    missing = [n for n in names if not maps_exist(ws, n, kind)]
    if missing:
        raise MvgnerfError(f"no {kind} maps for {len(missing)} image(s) in fusion.cfg, e.g. {missing[0]}",
                           hint="run `mvgnerf mvs` first")
    opts = pycolmap.StereoFusionOptions()
    opts.min_num_pixels = min_num_pixels
    opts.max_reproj_error = max_reproj_error
    opts.max_depth_error = max_depth_error
    opts.max_normal_error = max_normal_error
    out = ws.stereo_dir / "fused.ply"
    with atomic_path(out) as tmp, colmap_dense_view(ws, map_sizes(ws, names, kind)) as dense, \
            colmap_log(ws.root, "fusion"):
        pycolmap.stereo_fusion(str(tmp), str(dense), workspace_format="COLMAP", pmvs_option_name="option-all",
                               input_type=kind, options=opts, output_type="PLY")
        vis = Path(f"{tmp}.vis")  # pycolmap writes which images saw each point beside its output
        if vis.exists():
            os.replace(vis, f"{out}.vis")
    return out


# --------------------------------------------------------------------------- entry point


def run_mvs(config: MvsConfig) -> int:
    """``mvgnerf mvs``: see the module docstring."""
    start = time.perf_counter()
    ws, views, points, train = open_workspace(config.workspace)
    choices = choose_sources(ws, views, points, train, config.max_src)
    names = sorted(choices)
    if config.backend == "builtin":
        ranges = depth_ranges(views, points, ws, names, config.depth_min, config.depth_max)
        executor = make_executor(config.cluster)
        try:
            # the local executor: the driver's views and workspace (no re-reading of the model per image)
            shared = None
            if config.cluster.executor == "ray" and config.cluster.shared_workspace is not None:
                shared = str(config.cluster.shared_workspace)
            report = run_builtin(ws, views, choices, ranges, config, executor, shared)
        finally:
            executor.close()
        report["executor"] = config.cluster.executor
    else:
        # maps from elsewhere: a builtin run's fill masks do not describe them
        shutil.rmtree(ws.stereo_dir / "planar_masks", ignore_errors=True)
        if config.backend == "colmap":
            report = run_colmap(ws, config, names)
        else:
            report = register_existing(ws, names, "geometric" if config.geometric else "photometric")
    outputs = {"depth_maps": ws.relative(ws.depth_maps_dir), "normal_maps": ws.relative(ws.normal_maps_dir),
               "patch_match_cfg": ws.relative(ws.patch_match_cfg_path), "fusion_cfg": ws.relative(ws.fusion_cfg_path)}
    if config.previews and config.backend == "builtin":
        outputs["previews"] = ws.relative(ws.stereo_dir / "previews")
    if (ws.stereo_dir / "planar_masks").is_dir():
        outputs["planar_masks"] = ws.relative(ws.stereo_dir / "planar_masks")
    if config.fuse:
        t0 = time.perf_counter()
        fuse(ws, report["kind"])
        report["timings"]["fusion"] = round(time.perf_counter() - t0, 3)
        outputs["fused"] = ws.relative(ws.fused_path)
    seconds = time.perf_counter() - start
    valid = [s[report["kind"]]["valid_fraction"] for s in report["per_image"].values()]
    ws.record_stage("mvs", config.to_dict(), outputs, seconds, **report)
    print(f"mvs ({report['backend']}, {report['kind']} maps): {len(names)} images, "
          f"{np.mean(valid):.0%} of pixels with a depth on average, in {seconds:.1f} s")
    return 0
