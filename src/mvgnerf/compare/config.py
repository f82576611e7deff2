"""``mvgnerf compare``'s options, its preset and Table 1's caption."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import tyro

from mvgnerf.nerf.losses import MethodName
from mvgnerf.nerf.train import PAPER_TRAIN, TrainOptions
from mvgnerf.presets import from_preset


BASELINE_LABEL = "COLMAP fusion + Poisson"


# The comparison's training where it differs from `mvgnerf train`'s defaults: a budget in
# minutes that ends every variant's training (the steps only bound it), so that the
# variants get the same time
# eval_views 0: the comparison renders the test views itself, at full resolution; the
# trainer's own half-resolution evaluations ran outside the time budget (3-4 s per method)
COMPARE_TRAIN = {"max_minutes": 2.5, "steps": 1_000_000, "eval_views": 0}

# `--preset paper`: the paper's protocol (each NeRF at `mvgnerf train --preset paper`, on
# top of the comparison's training defaults)
PAPER_COMPARE = {"train": PAPER_TRAIN, "threshold": 50.0, "mesh_resolution": 256}


# the variants meshed from their renders too, by default (compare's rows beyond the paper)
DEFAULT_FROM_RENDERS = ("mvg-nerf",)


@dataclass
class CompareConfig:
    """Table 1 of the paper on one workspace: nerf, nerf-depth, mvg-nerf and COLMAP fusion + Poisson, with figures and an HTML report."""

    workspace: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="WORKSPACE")]]
    """Workspace with images, poses and a split (from `mvgnerf scene` or `mvgnerf sfm`); MVS priors are made if missing."""
    preset: Literal["default", "paper"] = "default"
    """default: the settings below (a fast field and a budget in minutes, beyond the paper); paper: the paper's protocol as the defaults (options given explicitly win): each NeRF at `mvgnerf train --preset paper` (vanilla 8x256 field, 1,024 rays, 64 + 128 samples, 250k steps, lr 5e-4 to 5e-5, no background model), meshes at tau = 50 on 256^3, MVS priors from COLMAP's PatchMatch at its defaults where pycolmap has CUDA, else from the builtin PatchMatch (the table's caption says which, and lists every setting that differs from COLMAP's)."""
    methods: tuple[MethodName, ...] = ("nerf", "nerf-depth", "mvg-nerf")
    """NeRF variants to train, in table order (ablations: mvg-nerf-noconf, mvg-nerf-binary)."""
    baseline: bool = True
    """Also run COLMAP stereo fusion + Poisson meshing on the same MVS maps (the paper's COLMAP row)."""
    from_renders: tuple[MethodName, ...] = DEFAULT_FROM_RENDERS
    """Variants of --methods also meshed by `mvgnerf mesh --from renders` (TSDF fusion of their depth renders of every training view), each as its own row after the paper's, METHOD+renders, beyond the paper (the default's variants are left out when --methods has none of them); --from-renders with no value: none."""
    train: TrainOptions = field(default_factory=lambda: TrainOptions(**COMPARE_TRAIN))
    """Training of every NeRF variant alike, with `mvgnerf train`'s options (see its --help) but for the budget: by default --train.max-minutes of --train.clock time ends each variant's training (the lr schedule follows it) and --train.steps only bounds it; --preset paper: `mvgnerf train --preset paper`'s."""
    mesh_resolution: int = 256
    """Marching-cubes grid along the longest side of the scene box (paper: 256)."""
    threshold: float | Literal["auto"] = 50.0
    """Density level of every NeRF mesh (the paper's protocol: one level, 50, for all methods; NeRF units), or auto: each method's own level."""
    gt: Path | None = None
    """Ground-truth points or mesh in world units (default: WORKSPACE/gt/points.ply if present)."""
    fscore_tau: float | None = None
    """Distance of precision / recall / F-score in world units (default: 1% of the scene box's largest side)."""
    figure_views: int = 2
    """Test views shown in the render figure (and training views in the priors figure)."""
    lpips: bool = True
    """Compute LPIPS (AlexNet) when its weights load; otherwise it is reported as unavailable."""
    output: Path | None = None
    """Folder of the results (default: WORKSPACE/compare)."""
    overwrite: bool = False
    """Redo methods whose results exist in the output folder (by default a rerun reuses them)."""
    device: str = "auto"
    """torch device of MVS, training, rendering and meshing: auto, cpu, cuda, cuda:1, ..."""

    def output_dir(self) -> Path:
        return self.output if self.output is not None else self.workspace / "compare"

    def renders_rows(self) -> list[str]:
        """The variants meshed from their renders: --from-renders, less the default's that --methods lacks."""
        if self.from_renders == DEFAULT_FROM_RENDERS:
            return [m for m in self.from_renders if m in self.methods]
        return list(self.from_renders)

    def with_train(self, **options) -> "CompareConfig":
        """This comparison with the training options ``options`` changed."""
        return replace(self, train=replace(self.train, **options))

    PRESETS: ClassVar[dict[str, dict]] = {"paper": PAPER_COMPARE}

    @classmethod
    def from_preset(cls, name: str, **fields) -> "CompareConfig":
        """Built from preset ``name`` (``default``, ``paper``); ``fields`` win over it."""
        return from_preset(cls, name, **fields)


def mvs_backend_for(config: CompareConfig) -> str:
    """The MVS backend that makes missing priors: COLMAP's PatchMatch (at its defaults) for
    the paper's protocol where pycolmap has CUDA, else the builtin one."""
    if config.preset == "paper":
        import pycolmap

        if getattr(pycolmap, "has_cuda", False):
            return "colmap"
    return "builtin"


def train_config(ws_root: Path, method: str, config: CompareConfig):
    """The `mvgnerf train` config of one NeRF variant of the comparison: its training
    options, the variant's method and run name, and the comparison's preset and device."""
    from mvgnerf.nerf import TrainConfig

    return TrainConfig.from_options(config.train, workspace=ws_root, preset=config.preset, method=method,
                                    run_name=method, overwrite=True, device=config.device)


def protocol_caption(config: CompareConfig, mvs: dict | None) -> str:
    """Table 1's caption: which protocol produced its numbers, and where it is not the paper's."""
    if mvs is None:
        priors = "no MVS priors"
    else:
        from mvgnerf.mvs import colmap_differences

        recorded = {**(mvs.get("config") or {}), "backend": mvs.get("backend")}
        differs = colmap_differences(recorded)
        if mvs.get("backend") == "colmap":
            priors = ("MVS priors from COLMAP's PatchMatch at its defaults (as in the paper)" if not differs else
                      "MVS priors from COLMAP's PatchMatch, not at its defaults: " + ", ".join(differs))
        else:
            priors = ("MVS priors from mvgnerf's builtin PatchMatch, not COLMAP's"
                      + (" (pycolmap has no CUDA here)" if config.preset == "paper" else "")
                      + "; where it differs from COLMAP's defaults: " + ", ".join(differs))
    mesh = f"meshes by marching cubes at tau = {config.threshold} on {config.mesh_resolution}^3"
    if config.renders_rows():
        mesh += (f" (+renders rows: TSDF fusion of the field's median-depth renders of the training views on "
                 f"{config.mesh_resolution}^3, beyond the paper)")
    train = train_config(Path(config.workspace), "mvg-nerf", config)
    normals = ("normals over every sample" if train.normal_points == "all"
               else "normals at each ray's 8 heaviest samples (beyond the paper)")
    weight = "as in the paper" if train.lambda_geom == 0.1 else "the paper: 0.1"
    loss = f"the paper's loss terms (L_rgb summed over channels; lambda_geom {train.lambda_geom:g}, {weight}; {normals})"
    nerf = ("fast field (hash grid, occupancy grid; the paper's is the vanilla 8x256 MLP), an adaptive batch of "
            f"{train.target_samples:,} samples per step (the paper: 1,024 rays)" if train.field == "fast"
            else f"vanilla NeRF (8x256 MLP, 64 + 128 samples), {train.batch_rays:,} rays per step")
    backgrounds = {m: train_config(Path(config.workspace), m, config).model_config((1.0, 1.0, 1.0)).background
                   for m in config.methods}
    names = {"learned": "an MLP of the direction", "envmap": "learned equirectangular textures",
             "black": "none (black, NeRF's composite)", "white": "none (white)"}
    if len(set(backgrounds.values())) == 1:
        b = next(iter(backgrounds.values()), "learned")
        nerf += f"; background: {names.get(b, b)}"
    else:
        nerf += "; background by method: " + ", ".join(f"{m} {names.get(b, b)}" for m, b in backgrounds.items())
    if config.preset == "paper":
        budget = f"{train.resolved_steps():,} steps" + (f" or {train.max_minutes:g} min" if train.max_minutes > 0 else "")
        return f"Protocol: the paper's (--preset paper): {nerf}, lr 5e-4 to 5e-5, {budget}; {loss}; {mesh}; {priors}."
    budget = (f"{train.max_minutes:g} min ({train.clock} clock) per NeRF" if train.max_minutes > 0
              else f"{train.resolved_steps():,} steps per NeRF") + " instead of the paper's 250k steps"
    return f"Protocol: mvgnerf's defaults, beyond the paper: {nerf}; {budget}; {loss}; {mesh}; {priors}."

