"""Settings of ``mvgnerf mvs`` (tyro turns every field's docstring into ``--help``)."""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import tyro

from mvgnerf.data.executor import ClusterOptions
from mvgnerf.data.stereo import COLMAP_AUTO_SOURCES
from mvgnerf.data.workspace import jsonable
from mvgnerf.mvs.patchmatch import PatchMatchOptions
from mvgnerf.mvs.planar import PlanarOptions


# The size budget of dense work. On DTU scan 24, 480 px took 0.37x the time of the full
# 800 px and lost 1 % of the object's pixels; 320 px lost 3 % (benchmarks/RESULTS.md,
# `mvs-size-budget`).
MAX_IMAGE_SIZE = 480

# our PatchMatch options -> pycolmap.PatchMatchOptions fields of the same meaning;
# the colmap backend sets the first ones (COLMAP_MAPPED) from ours, the rest stay COLMAP's
COLMAP_MAPPED = {"window_radius": "window_radius", "window_step": "window_step", "sigma_color": "sigma_color",
                 "num_iterations": "num_iterations", "geom_weight": "geom_consistency_regularizer",
                 "filter_min_consistent": "filter_min_num_consistent",
                 "filter_geom_max_error": "filter_geom_consistency_max_cost"}
COLMAP_NAMES = {**COLMAP_MAPPED, "sigma_spatial": "sigma_spatial", "geom_max_error": "geom_consistency_max_cost",
                "filter_min_angle_deg": "filter_min_triangulation_angle"}


@dataclass
class MvsConfig:
    """PatchMatch multi-view stereo: per-image depth and normal maps in stereo/."""

    workspace: tyro.conf.Positional[Path]
    """Workspace folder written by `mvgnerf sfm` or `mvgnerf scene` (images/, sparse/, manifest.json)."""
    backend: Literal["builtin", "colmap", "existing"] = "builtin"
    """'builtin': mvgnerf's PatchMatch (PyTorch, any device); 'colmap': pycolmap.patch_match_stereo (needs a CUDA build of pycolmap); 'existing': validate and register maps COLMAP already wrote to stereo/."""
    max_image_size: int = MAX_IMAGE_SIZE
    """Longest image side of the maps in pixels (COLMAP's max_image_size; 0: the images' size). Larger images are area-averaged to it and the maps keep that size, with their cameras scaled to match. On DTU scan 24 (800x600) 480 took 0.37x the time of full size and kept 96 % of its depths, 99 % of them within 1 %; see benchmarks/RESULTS.md, `mvs-size-budget`."""
    max_src: int = 6
    """Most source views per reference image, chosen from shared sparse points, triangulation angle and scale (6 vs 4: +6 % completeness for +40 % time, see benchmarks/RESULTS.md, `mvs-sweeps`, `mvs-stage`)."""
    colmap_defaults: bool = False
    """--backend colmap: COLMAP's PatchMatch at its own defaults (every pycolmap.PatchMatchOptions() value, full-size maps, `__auto__, 20` sources), as the paper ran it, instead of this command's settings mapped onto COLMAP's."""
    geometric: bool = True
    """Run COLMAP's geometric-consistency pass after the photometric one and write NAME.geometric.bin maps."""
    patchmatch: tyro.conf.OmitArgPrefixes[PatchMatchOptions] = field(default_factory=PatchMatchOptions)
    """PatchMatch's numerical settings (the builtin backend's; the colmap backend maps the ones COLMAP has)."""
    planar: PlanarOptions = field(default_factory=PlanarOptions)
    """Planar fill of textureless holes in the geometric maps (builtin backend, with --geometric; --planar.no-enable turns it off)."""
    depth_min: float | None = None
    """Override the near end of every image's depth range (world units; default: from the sparse points)."""
    depth_max: float | None = None
    """Override the far end of every image's depth range (world units; default: from the sparse points)."""
    device: str = "auto"
    """Torch device for the builtin backend: 'auto' (CUDA if available, else CPU), 'cpu', 'cuda', 'cuda:1', ..."""
    seed: int = 0
    """Seed of the random plane initialisation and perturbations."""
    cluster: tyro.conf.OmitArgPrefixes[ClusterOptions] = field(default_factory=ClusterOptions)
    """Where the per-image PatchMatch runs: here, or one Ray task per image (--executor ray)."""
    fuse: bool = False
    """Afterwards fuse the maps into stereo/fused.ply with pycolmap.stereo_fusion."""
    previews: bool = False
    """Write stereo/previews/NAME.png per image: image | depth | normal (a confidence panel is added by `mvgnerf confidence`)."""
    overwrite: bool = False
    """Recompute maps that already exist (by default an interrupted run resumes, skipping images whose maps exist)."""

    def to_dict(self) -> dict:
        return jsonable(asdict(self))

    @classmethod
    def from_flat(cls, workspace: Path, **fields) -> "MvsConfig":
        """``MvsConfig`` from one flat set of fields, PatchMatch's (``window_radius``, ...)
        routed into :attr:`patchmatch` and ``planar_NAME`` into :attr:`planar` (for option dicts
        such as the benchmarks')."""
        names = {f.name for f in dataclasses.fields(PatchMatchOptions)}
        pm = {k: fields.pop(k) for k in list(fields) if k in names}
        planar = {k[len("planar_"):]: fields.pop(k) for k in list(fields) if k.startswith("planar_")}
        return cls(workspace=workspace, patchmatch=PatchMatchOptions(**pm), planar=PlanarOptions(**planar), **fields)


def colmap_differences(config: dict) -> list[str]:
    """Where the MVS run recorded as ``config`` (``MvsConfig.to_dict()``) is not COLMAP's
    PatchMatch at its defaults, one phrase each (``"sigma_color 0.1 (COLMAP: 0.2)"``);
    empty for ``--backend colmap --colmap-defaults``."""
    import math

    import pycolmap

    colmap = config.get("backend") == "colmap"
    if colmap and config.get("colmap_defaults"):
        return []
    ref = pycolmap.PatchMatchOptions()
    out = [] if colmap else ["its own matching cost, view selection and propagation"]
    if (config.get("max_image_size") or 0) > 0:
        out.append(f"maps of at most {config['max_image_size']} px (COLMAP: full size)")
    if not colmap and config.get("max_src") != COLMAP_AUTO_SOURCES:
        out.append(f"at most {config.get('max_src')} sources (COLMAP: {COLMAP_AUTO_SOURCES})")
    pm = config.get("patchmatch") or {}
    for ours, theirs in (COLMAP_MAPPED if colmap else COLMAP_NAMES).items():
        value, default = pm.get(ours), float(getattr(ref, theirs))
        if value is not None and not math.isclose(float(value), default, rel_tol=1e-6):
            out.append(f"{ours} {value:g} (COLMAP: {default:.3g})")
    if not config.get("geometric", True):
        out.append("no geometric-consistency pass (COLMAP: one)")
    if not colmap and config.get("geometric", True) and (config.get("planar") or {}).get("enable"):
        out.append("planar fill of textureless holes (COLMAP: none)")
    for end in ("depth_min", "depth_max"):
        if config.get(end) is not None:
            out.append(f"{end} {config[end]:g} (COLMAP: from the sparse points)")
    return out
