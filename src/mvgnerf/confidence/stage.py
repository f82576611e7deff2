"""``mvgnerf confidence WS``: per-pixel confidence of the MVS depth maps, as in MVG-NeRF.

Reads ``stereo/depth_maps/NAME.geometric.bin`` (or ``.photometric.bin``) of the training
images (manifest split; test images are never read), the poses in ``sparse/`` and the
source views in ``stereo/patch-match.cfg``; writes ``stereo/confidence_maps/NAME.bin`` (``--mode binary``: ``stereo/confidence_maps_binary/``),
one float32 COLMAP array per training image with a depth map, same ``NAME`` (image name
with its extension, e.g. ``view_000.png.bin``) and same size as its depth map.

``--mode reprojection`` (default, the paper's)
    For every pixel with depth, the forward-backward reprojection error ``e_s`` against
    each source view ``s`` (back-project with its depth, project into ``s``, read ``s``'s
    depth there, back-project, project back; squared pixel distance; see
    :mod:`mvgnerf.confidence.reprojection`); ``e = mean of the k = 4 smallest valid
    e_s``; ``ē = mean of e over every pixel of every image where e is defined``; and
    ``c = exp(-(e / ē)^2)``. Two passes: pass 1 computes ``e`` image by image (to a
    temporary folder beside the output, so memory stays at one image and its sources);
    pass 2 normalises by ``ē`` and writes the maps.

    * ``ē`` is floored at ``--e-bar-floor`` (1e-4 px²). The formula is scale-free, so
      without a floor exact depth maps (``e`` = float rounding, ~1e-10 px²) would get
      confidences spread over (0, 1]; real MVS errors are orders of magnitude above the
      floor, where it changes nothing. ``--e-bar-floor 0`` is the paper verbatim.

    * A source observation is *invalid* (not an error, just absent) when the point is
      behind the source camera, falls outside the source image, or lands where the
      source has no depth.
    * Source depth is read by bilinear interpolation of inverse depth (exact on planes;
      all four neighbours must have depth), or ``--sampling nearest``.
    * Fewer than ``k`` valid source views: ``e`` is the mean of those available if there
      are at least ``--min-valid`` (default 1), else ``c = 0``. ``--min-valid k`` makes
      it strict.
    * Missing depth (``D <= 0``) gives ``c = 0``; a training image without a depth map
      gets no confidence map (listed as skipped in the manifest).
    * Source views: those listed for the image in ``patch-match.cfg`` that have a depth
      map; all other training views with a depth map when the file is missing, does not
      list the image, says ``__auto__``/``__all__``, or none of the listed ones has one.
    * Depth maps smaller than their image (PatchMatch's ``max_image_size``) use the
      camera scaled to the depth map's size.

``--mode binary`` (the paper's ablation)
    ``c = 1`` where the pixel contributed to the fused point cloud ``stereo/fused.ply``,
    else ``0``; contribution is recovered by projecting the fused points into the image
    and marking pixels within ``--binary-radius`` px whose depth agrees within
    ``--binary-depth-tol`` (see :mod:`mvgnerf.confidence.binary`).

``--previews`` writes ``stereo/previews/NAME.png`` per confidence map: image | depth |
normal | confidence (the paper's Fig. 5), at the depth map's size; it replaces the
three-panel preview of ``mvgnerf mvs --previews`` of the same name.

The manifest's ``confidence`` entry records ``ē`` (px², ``e_bar``; ``e_bar_used`` after
the floor), counts and the mean confidence, overall and per image. Read a map with
:func:`read_confidence`.
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import tyro
from tqdm import tqdm

from mvgnerf.data.device import resolve_device as _resolve_device
from mvgnerf.data.executor import ClusterOptions, make_executor
from mvgnerf.confidence.binary import fused_support_mask, read_fused_points
from mvgnerf.confidence.inputs import resolve_depth_kind, source_views
from mvgnerf.data.stereo import read_patch_match_cfg
from mvgnerf.confidence.reprojection import confidence_from_error, pixel_errors
from mvgnerf.data.arrays import array_shape, read_array, write_array
from mvgnerf.data.atomic import atomic_directory
from mvgnerf.data.camera import View, compose_rigid, invert_rigid
from mvgnerf.data.images import read_image, resize_image
from mvgnerf.data.preview import confidence_panel, write_preview
from mvgnerf.data.workspace import Workspace, jsonable
from mvgnerf.errors import MvgnerfError

STAGE = {"reprojection": "confidence", "binary": "confidence-binary"}  # the manifest's record of each mode
PREVIEW_DIR = "previews"


@dataclass
class ConfidenceConfig:
    """Per-pixel confidence of the MVS depth maps (MVG-NeRF): c = exp(-(e/ē)^2)."""

    workspace: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="WS")]
    """Workspace with MVS depth maps in stereo/depth_maps/ (from `mvgnerf mvs`); maps go to stereo/confidence_maps/NAME.bin (--mode binary: stereo/confidence_maps_binary/)."""
    mode: Literal["reprojection", "binary"] = "reprojection"
    """'reprojection': c = exp(-(e/ē)^2) from the forward-backward reprojection error e (the paper); 'binary': c = 1 where the pixel agrees with stereo/fused.ply, else 0 (the paper's ablation)."""
    k: int = 4
    """e is the mean of the k smallest reprojection errors over the source views (the paper's K = 4); sources are those in stereo/patch-match.cfg, else all other training views with depth."""
    min_valid: int = 1
    """Pixels with fewer valid source views than this get c = 0; with at least this many but fewer than k, e is the mean of those available (1 <= min_valid <= k; missing depth always gives c = 0)."""
    depth_kind: Literal["auto", "geometric", "photometric"] = "auto"
    """Read stereo/depth_maps/NAME.geometric.bin or NAME.photometric.bin; 'auto': geometric if any exist, else photometric."""
    sampling: Literal["bilinear", "nearest"] = "bilinear"
    """How the source depth is read where a point projects: 'bilinear' interpolates inverse depth between the 4 nearest pixel centres (all must have depth); 'nearest' takes the pixel containing it."""
    e_bar_floor: float = 1e-4
    """Normalise by max(ē, this) px², so that exact depth maps (e = rounding noise) give c ≈ 1; real MVS errors are far above it (0 = the paper's formula verbatim)."""
    binary_depth_tol: float = 0.01
    """--mode binary: a pixel agrees with a fused point when their z-depths differ by at most this fraction of the pixel's depth (COLMAP fusion's max_depth_error)."""
    binary_radius: int = 1
    """--mode binary: pixels up to this many pixels (Chebyshev) from a fused point's projection can be marked (1 = a 3x3 block)."""
    previews: bool = False
    """Write stereo/previews/NAME.png per image: image | depth | normal | confidence (Fig. 5 of the paper)."""
    overwrite: bool = False
    """Replace existing confidence maps of this --mode (only once the new maps are complete)."""
    device: str = "auto"
    """Torch device to compute on ('auto': cuda if available, else cpu)."""
    cluster: tyro.conf.OmitArgPrefixes[ClusterOptions] = field(default_factory=ClusterOptions)
    """Where the per-image reprojection errors are computed: here, or one Ray task per image (--executor ray); ē and the maps are made here."""


# ------------------------------------------------------------------ reading the output


def confidence_path(ws: Workspace | str | Path, name: str, mode: str = "reprojection") -> Path:
    """The confidence map of image ``NAME`` (with its extension) made in ``mode`` (:meth:`Workspace.confidence_map_path`)."""
    ws = ws if isinstance(ws, Workspace) else Workspace(ws)
    return ws.confidence_map_path(name, mode)


def read_confidence(ws: Workspace | str | Path, name: str, mode: str = "reprojection") -> np.ndarray:
    """The confidence map of image ``name`` as float32 ``[H, W]`` in ``[0, 1]`` (0 = no depth).

    ``[H, W]`` is the size of the image's depth map: the image size unless PatchMatch
    ran at a reduced ``max_image_size``. Only training images with a depth map have one.
    """
    path = confidence_path(ws, name, mode)
    if not path.exists():
        root = ws.root if isinstance(ws, Workspace) else Path(ws)
        raise MvgnerfError(
            f"no confidence map for image {name} ({path} does not exist)",
            hint=f"run `mvgnerf confidence {root}`; only training images with an MVS depth map have one",
        )
    c = read_array(path)
    if c.ndim != 2:
        raise MvgnerfError(f"{path} is not a one-channel confidence map (shape {c.shape})")
    return c


# ------------------------------------------------------------------ the stage




def _check_config(config: ConfidenceConfig) -> None:
    if config.k < 1:
        raise MvgnerfError(f"--k must be at least 1, got {config.k}")
    if not 1 <= config.min_valid <= config.k:
        raise MvgnerfError(f"--min-valid must be between 1 and --k ({config.k}), got {config.min_valid}")
    if not config.e_bar_floor >= 0:
        raise MvgnerfError(f"--e-bar-floor must be >= 0, got {config.e_bar_floor}")
    if config.binary_depth_tol <= 0:
        raise MvgnerfError(f"--binary-depth-tol must be positive, got {config.binary_depth_tol}")
    if config.binary_radius < 0:
        raise MvgnerfError(f"--binary-radius must be >= 0, got {config.binary_radius}")


def scaled_intrinsics(view: View, shape: tuple[int, int]) -> np.ndarray:
    """``K`` of ``view`` for a depth map of ``shape = (H, W)`` (:meth:`Camera.resized`)."""
    return view.camera.resized(shape[1], shape[0]).K


def read_depth(path: Path) -> np.ndarray:
    """A depth map ``[H, W]`` float32 with non-finite values as 0 (no depth)."""
    depth = read_array(path)
    if depth.ndim != 2:
        raise MvgnerfError(f"{path} is not a one-channel depth map (shape {depth.shape})")
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)


class _DepthCache:
    """Depth maps on the device, least recently used evicted beyond ``budget`` bytes."""

    def __init__(self, paths: dict[str, Path], views: dict[str, View], device: torch.device, budget: int = 1 << 29):
        self.paths, self.views, self.device, self.budget = paths, views, device, budget
        self.items: OrderedDict[str, tuple[torch.Tensor, torch.Tensor]] = OrderedDict()
        self.bytes = 0

    def get(self, name: str) -> tuple[torch.Tensor, torch.Tensor]:  # depth [H, W], K [3, 3]
        if name in self.items:
            self.items.move_to_end(name)
            return self.items[name]
        depth = read_depth(self.paths[name])
        K = scaled_intrinsics(self.views[name], depth.shape)
        item = (torch.from_numpy(depth).to(self.device), torch.tensor(K, dtype=torch.float32, device=self.device))
        self.items[name] = item
        self.bytes += depth.nbytes
        while self.bytes > self.budget and len(self.items) > 1:
            _, (old, _) = self.items.popitem(last=False)
            self.bytes -= old.numel() * old.element_size()
        return item


def _relative_pose(views: dict[str, View], ref: str, src: str, device: torch.device) -> torch.Tensor:
    """``src_from_ref [3, 4]``, composed in float64."""
    rel = compose_rigid(views[src].cam_from_world, invert_rigid(views[ref].cam_from_world))
    return torch.tensor(rel, dtype=torch.float32, device=device)


def _gather_inputs(config: ConfidenceConfig, ws: Workspace):
    """Training views with a depth map, their depth-map paths, and the skipped ones."""
    views = {v.name: v for v in ws.views()}
    split = ws.split()
    train = [n for n in split.train if n in views]
    if not train:
        raise MvgnerfError(f"workspace {ws.root} has no registered training image", hint="run `mvgnerf sfm` first")
    kind = resolve_depth_kind(ws, train, config.depth_kind)
    paths = {n: ws.depth_map_path(n, kind) for n in train}
    refs = [n for n in train if paths[n].exists()]
    skipped = [n for n in train if n not in refs]
    return views, kind, {n: paths[n] for n in refs}, refs, skipped


def _check_output(config: ConfidenceConfig, out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise MvgnerfError(f"{out_dir} exists and is not a folder", hint="move or delete it")
    if out_dir.exists() and any(out_dir.iterdir()) and not config.overwrite:
        raise MvgnerfError(f"{out_dir} already exists", hint="pass --overwrite to replace the confidence maps")


def _sample(values: torch.Tensor, limit: int = 20000) -> np.ndarray:
    """An evenly strided subsample (for quantiles in the manifest)."""
    step = max(1, values.numel() // limit)
    return values[::step].double().cpu().numpy()


@dataclass
class ErrorJob:
    """One reference image's reprojection errors: its depth map and its sources' (arrays
    from the driver, or paths under ``shared``, the workspace as the worker sees it)."""

    ref: str
    depth: np.ndarray | str  # [H, W], or a path relative to shared
    K: np.ndarray  # [3, 3] at the depth map's size
    sources: list[tuple[np.ndarray | str, np.ndarray, np.ndarray]]  # (depth, K_s, src_from_ref [3, 4])
    k: int
    min_valid: int
    sampling: str
    device: str
    shared: str | None = None


def error_job(job: ErrorJob) -> tuple[np.ndarray, int]:
    """``e [H, W]`` (px², nan = undefined) of one job (a Ray task), and the reference's
    number of pixels with depth."""
    device = _resolve_device(job.device)

    def load(depth):
        return torch.from_numpy(read_depth(Path(job.shared) / depth) if isinstance(depth, str) else depth).to(device)

    def t(x):
        return torch.tensor(x, dtype=torch.float32, device=device)

    with torch.no_grad():
        depth_ref = load(job.depth)
        sources = ((load(d), t(K), t(rel)) for d, K, rel in job.sources)
        e, _ = pixel_errors(depth_ref, t(job.K), sources, job.k, job.min_valid, job.sampling)
    return e.cpu().numpy(), int((depth_ref > 0).sum())


def _error_jobs(config, ws, views, paths, refs, pm_sources, shared: str | None):
    """The jobs of :func:`error_job`, made one at a time (maps read only as they are submitted)."""
    def depth(name):
        return str(paths[name].relative_to(ws.root)) if shared is not None else read_depth(paths[name])

    def K(name):
        return scaled_intrinsics(views[name], array_shape(paths[name]))

    for ref in refs:
        srcs = [(depth(s), K(s), compose_rigid(views[s].cam_from_world, invert_rigid(views[ref].cam_from_world)))
                for s in pm_sources[ref]]
        yield ErrorJob(ref, depth(ref), K(ref), srcs, config.k, config.min_valid, config.sampling, config.device, shared)


def _errors(config, ws, views, paths, refs, device, pm_sources, executor):
    """``(ref, e [H, W], pixels with depth)`` of every reference, as they finish: on the
    device here, or as Ray tasks."""
    if config.cluster.executor == "local":
        cache = _DepthCache(paths, views, device)

        def local(ref):
            depth_ref, K_ref = cache.get(ref)
            sources = ((*cache.get(s), _relative_pose(views, ref, s, device)) for s in pm_sources[ref])
            e = pixel_errors(depth_ref, K_ref, sources, config.k, config.min_valid, config.sampling)[0]
            return e, int((depth_ref > 0).sum())

        for ref, (e, has_depth) in executor.map(local, refs, len(refs), desc="reprojection errors"):
            yield ref, e, has_depth
        return
    shared = str(config.cluster.shared_workspace) if config.cluster.shared_workspace is not None else None
    jobs = _error_jobs(config, ws, views, paths, refs, pm_sources, shared)
    for job, (e, has_depth) in executor.map(error_job, jobs, len(refs), desc="reprojection errors"):
        yield job.ref, torch.tensor(e, device=device), has_depth  # Ray hands back read-only arrays


def _reprojection_maps(config, ws, views, paths, refs, out_tmp: Path, device, pm_sources, executor):
    per_image: dict[str, dict] = {}
    sums: dict[str, float] = {}  # per image, added up in image order: ē does not depend on the finishing order
    samples: dict[str, np.ndarray] = {}
    index = {ref: i for i, ref in enumerate(refs)}
    with tempfile.TemporaryDirectory(prefix=".confidence-errors.", dir=ws.stereo_dir) as scratch:
        scratch = Path(scratch)
        # Pass 1: e per image, streamed over its sources; summed for ē.
        for ref, e, has_depth in _errors(config, ws, views, paths, refs, device, pm_sources, executor):
            idx = index[ref]
            defined = torch.isfinite(e)  # [H, W]
            vals = e[defined]
            sums[ref] = float(vals.double().sum())
            samples[ref] = _sample(vals)
            per_image[ref] = {
                "sources": len(pm_sources[ref]),
                "pixels_with_depth": has_depth,
                "pixels_valid": int(vals.numel()),
                "pixels_too_few_views": has_depth - int(vals.numel()),
            }
            np.save(scratch / f"{idx}.npy", e.cpu().numpy())
        total = sum(sums[r] for r in refs)
        count = sum(per_image[r]["pixels_valid"] for r in refs)
        if count == 0:
            raise MvgnerfError(
                "no pixel has a valid reprojection error: no depth map overlaps another one",
                hint="confidence needs at least two training views whose depth maps see the same surface",
            )
        e_bar = total / count
        e_norm = max(e_bar, config.e_bar_floor)
        # Pass 2: normalise by ē and write.
        sum_c = 0.0
        for idx, ref in enumerate(tqdm(refs, desc="confidence maps", unit="image")):
            e = torch.from_numpy(np.load(scratch / f"{idx}.npy")).to(device)
            c = confidence_from_error(e, e_norm)  # [H, W]
            has_depth = per_image[ref]["pixels_with_depth"]
            s = float(c.double().sum())
            sum_c += s
            per_image[ref]["mean_confidence"] = round(s / has_depth, 6) if has_depth else 0.0
            write_array(out_tmp / f"{ref}.bin", c.cpu().numpy())
    q = np.quantile(np.concatenate([samples[r] for r in refs]), [0.1, 0.5, 0.9, 0.99])
    stats = _totals(per_image, sum_c)
    stats["e_quantiles_px2"] = {p: float(v) for p, v in zip(("p10", "p50", "p90", "p99"), q)}
    return {"e_bar": e_bar, "e_bar_used": e_norm, "stats": stats, "per_image": per_image}


def _binary_maps(config, ws, views, paths, refs, out_tmp: Path, device):
    fused = ws.stereo_dir / "fused.ply"
    if not fused.exists():
        raise MvgnerfError(
            f"--mode binary needs the fused point cloud {fused}, which does not exist",
            hint="run the fusion step: `mvgnerf mvs WS` writes stereo/fused.ply",
        )
    points = torch.from_numpy(read_fused_points(fused)).to(device=device, dtype=torch.float32)  # [N, 3]
    if points.shape[0] == 0:
        raise MvgnerfError(f"{fused} holds no points", hint="re-run `mvgnerf mvs`; fusion found nothing to fuse")
    cache = _DepthCache(paths, views, device)
    per_image: dict[str, dict] = {}
    sum_c = 0.0
    for ref in tqdm(refs, desc="binary confidence", unit="image"):
        depth, K = cache.get(ref)
        P = torch.tensor(views[ref].cam_from_world, dtype=torch.float32, device=device)
        mask = fused_support_mask(points, depth, K, P, config.binary_depth_tol, config.binary_radius)
        c = (mask & (depth > 0)).float()  # [H, W]
        has_depth = int((depth > 0).sum())
        s = float(c.double().sum())
        sum_c += s
        per_image[ref] = {
            "pixels_with_depth": has_depth,
            "pixels_valid": int(s),
            "pixels_too_few_views": 0,
            "mean_confidence": round(s / has_depth, 6) if has_depth else 0.0,
        }
        write_array(out_tmp / f"{ref}.bin", c.cpu().numpy())
    stats = _totals(per_image, sum_c)
    stats["fused_points"] = int(points.shape[0])
    return {"e_bar": None, "e_bar_used": None, "stats": stats, "per_image": per_image}


def _check_preview_images(ws: Workspace, refs: list[str]) -> None:
    """Fail before the (long) computation rather than after it."""
    missing = [n for n in refs if not (ws.images_dir / n).exists()]
    if missing:
        raise MvgnerfError(
            f"--previews needs the images, but {len(missing)} are missing from {ws.images_dir}, e.g. {missing[0]}",
            hint="restore the workspace's images/ or run without --previews",
        )


def _write_previews(ws: Workspace, refs: list[str], paths: dict[str, Path], kind: str, mode: str) -> Path:
    """image | depth | normal | confidence for every confidence map, one image at a time."""
    out = ws.stereo_dir / PREVIEW_DIR
    for name in tqdm(refs, desc="previews", unit="image"):
        depth = read_array(paths[name])
        depth = np.where(np.isfinite(depth), depth, 0.0)
        h, w = depth.shape
        normal_file = ws.normal_map_path(name, kind)
        normal = read_array(normal_file) if normal_file.exists() else None
        if normal is None or normal.shape != (h, w, 3):
            normal = np.zeros((h, w, 3), dtype=np.float32)  # black panel: no normals to show
        rgb = read_image(ws.images_dir / name)
        rgb = resize_image(rgb, w, h)  # maps at a reduced max_image_size
        write_preview(out / f"{name}.png", rgb, depth, normal, extra=[confidence_panel(read_confidence(ws, name, mode))])
    return out


def _totals(per_image: dict[str, dict], sum_c: float) -> dict:
    with_depth = sum(p["pixels_with_depth"] for p in per_image.values())
    valid = sum(p["pixels_valid"] for p in per_image.values())
    return {
        "images": len(per_image),
        "pixels_with_depth": with_depth,
        "pixels_valid": valid,
        "pixels_too_few_views": sum(p["pixels_too_few_views"] for p in per_image.values()),
        "mean_confidence": sum_c / with_depth if with_depth else 0.0,
    }


def compute_confidence(config: ConfidenceConfig) -> dict:
    """Run the stage; returns what it recorded in the manifest (``e_bar``, ``stats``, ...)."""
    start = time.perf_counter()
    _check_config(config)
    ws = Workspace(config.workspace)
    ws.read_manifest()  # a clear error if this is not a workspace
    device = _resolve_device(config.device)
    views, kind, paths, refs, skipped = _gather_inputs(config, ws)
    out_dir = ws.confidence_dir(config.mode)
    _check_output(config, out_dir)
    for name in skipped:
        print(f"warning: training image {name} has no {kind} depth map; it gets no confidence map", file=sys.stderr)
    if config.previews:
        _check_preview_images(ws, refs)

    with torch.no_grad(), atomic_directory(out_dir) as out_tmp:
        if config.mode == "reprojection":
            pm_file = ws.stereo_dir / "patch-match.cfg"
            pm = read_patch_match_cfg(pm_file) if pm_file.exists() else None
            sources = source_views(refs, set(refs), pm)
            executor = make_executor(config.cluster)
            try:
                result = _reprojection_maps(config, ws, views, paths, refs, out_tmp, device, sources, executor)
            finally:
                executor.close()
        elif config.mode == "binary":
            result = _binary_maps(config, ws, views, paths, refs, out_tmp, device)
        else:
            raise MvgnerfError(f"--mode must be reprojection or binary, got {config.mode!r}")
    outputs = {"confidence_maps": str(out_dir.relative_to(ws.root))}
    if config.previews:
        _write_previews(ws, refs, paths, kind, config.mode)
        outputs["previews"] = f"stereo/{PREVIEW_DIR}"

    config_dict = jsonable(asdict(config))
    extra = {
        "mode": config.mode,
        "depth_kind": kind,
        "e_bar": result["e_bar"],
        "e_bar_used": result["e_bar_used"],
        "stats": result["stats"],
        "skipped_images": skipped,
        "per_image": result["per_image"],
        "device": str(device),
    }
    ws.record_stage(
        STAGE[config.mode],
        config_dict,
        outputs=outputs,
        seconds=time.perf_counter() - start,
        **extra,
    )
    return {**extra, "outputs": outputs}


def run_confidence(config: ConfidenceConfig) -> int:
    """The ``mvgnerf confidence`` command."""
    result = compute_confidence(config)
    stats = result["stats"]
    out = Workspace(config.workspace).confidence_dir(config.mode)
    line = f"wrote {stats['images']} confidence maps ({config.mode}, {result['depth_kind']} depth) to {out}: "
    line += f"mean c = {stats['mean_confidence']:.3f} over pixels with depth"
    if result["e_bar"] is not None:
        few = stats["pixels_too_few_views"] / max(stats["pixels_with_depth"], 1)
        line += f", ē = {result['e_bar']:.4g} px², {100 * few:.1f}% of them with < {config.min_valid} valid source views"
    else:
        line += f", {stats['fused_points']} fused points"
    print(line)
    if config.previews:
        print(f"wrote {stats['images']} previews (image | depth | normal | confidence) to {out.parent / PREVIEW_DIR}")
    return 0
