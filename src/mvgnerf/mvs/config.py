"""Settings of ``mvgnerf mvs`` (tyro turns every field's docstring into ``--help``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import tyro

from mvgnerf.data.executor import ClusterOptions
from mvgnerf.data.workspace import jsonable
from mvgnerf.mvs.patchmatch import PatchMatchOptions


# The size budget of dense work. On DTU scan 24, 480 px took 0.37x the time of the full
# 800 px and lost 1 % of the object's pixels; 320 px lost 3 % (benchmarks/RESULTS.md,
# `mvs-size-budget`).
MAX_IMAGE_SIZE = 480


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
    window_radius: int = 5
    """Half size of the matching window in pixels (COLMAP's window_radius)."""
    window_step: int = 2
    """Sample every window_step-th pixel of the window (COLMAP's window_step; 2 is 3.4x faster than 1 at radius 5)."""
    sigma_color: float = 0.2
    """Colour sigma of the bilateral NCC weights (grey values in [0, 1]; COLMAP's sigma_color)."""
    num_iterations: int = 2
    """PatchMatch iterations (red + black sweeps with propagation and refinement) per scale of the photometric pass."""
    num_scales: int = 2
    """Coarse-to-fine scales (1: full resolution only; 2: half, then full)."""
    top_k: int = 2
    """Per pixel, average the costs of this many best source views (0: half of them, rounded up)."""
    geometric: bool = True
    """Run COLMAP's geometric-consistency pass after the photometric one and write NAME.geometric.bin maps."""
    geom_iterations: int = 2
    """PatchMatch iterations of the geometric pass (full resolution)."""
    geom_weight: float = 0.3
    """Weight of the forward-backward reprojection error (px) in the geometric pass's cost (COLMAP's regulariser)."""
    filter_max_cost: float = 0.6
    """Drop pixels whose aggregated cost (1 - NCC, mean of the best views) is above this."""
    filter_max_view_cost: float = 0.8
    """A source view supports a pixel only if its own cost is at most this."""
    filter_min_consistent: int = 2
    """Drop pixels supported by fewer source views than this."""
    filter_geom_max_error: float = 1.0
    """In the geometric pass a supporting view must also reproject forward-backward within this many pixels."""
    filter_min_angle_deg: float = 1.0
    """A supporting view must see the point under at least this triangulation angle (degrees)."""
    depth_min: float | None = None
    """Override the near end of every image's depth range (world units; default: from the sparse points)."""
    depth_max: float | None = None
    """Override the far end of every image's depth range (world units; default: from the sparse points)."""
    device: str = "auto"
    """Torch device for the builtin backend: 'auto' (CUDA if available, else CPU), 'cpu', 'cuda', 'cuda:1', ..."""
    kernel: Literal["auto", "cpp", "torch"] = "auto"
    """Cost implementation on CPU: 'cpp' the compiled C++ kernel (built once into ~/.cache/mvgnerf), 'torch' pure PyTorch, 'auto' cpp when it builds."""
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

    def patch_match_options(self) -> PatchMatchOptions:
        return PatchMatchOptions(
            window_radius=self.window_radius,
            window_step=self.window_step,
            sigma_color=self.sigma_color,
            num_iterations=self.num_iterations,
            num_scales=self.num_scales,
            top_k=self.top_k,
            geom_iterations=self.geom_iterations,
            geom_weight=self.geom_weight,
            filter_max_cost=self.filter_max_cost,
            filter_max_view_cost=self.filter_max_view_cost,
            filter_min_consistent=self.filter_min_consistent,
            filter_geom_max_error=self.filter_geom_max_error,
            filter_min_angle_deg=self.filter_min_angle_deg,
            kernel=self.kernel,
        )
