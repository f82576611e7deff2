"""``mvgnerf train``: fit a NeRF to the training split, with the MVG-NeRF loss.

Reads ``images/``, ``sparse/`` (poses), the manifest's split and normalisation and,
for geometric methods, ``stereo/`` (see :mod:`mvgnerf.nerf.priors`). Test views are
never used for fitting; a few of them are rendered for the periodic evaluation.
Writes ``WS/nerf/<run-name>/`` (see :mod:`mvgnerf.nerf.checkpoint`) and records the
``train`` stage in the manifest.

Optimiser: Adam; the learning rate decays exponentially from ``lr`` to
``lr * lr_final`` over the run (``progress = step / steps``, or the elapsed fraction
of ``--max-minutes`` when that is larger).

Budget: ``--max-minutes`` is the whole stage's. The elapsed time counts the set-up
(ray bank, priors), every step, the periodic evaluations and checkpoints, and the loop
stops early by what the final evaluation and checkpoint will take (the last measured
ones, or before any, the evaluation's rays at the training rate), so the stage ends at
the budget rather than past it. Seeded: the same config, seed and thread
count give the same run on the CPU (the fused kernel reduces in a fixed order).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar, Literal

import torch
import tyro
from tqdm import tqdm

from mvgnerf.data.device import resolve_device
from mvgnerf.data.normalization import Normalization
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.nerf import distributed, ops
from mvgnerf.nerf.checkpoint import (
    CHECKPOINT_NAME,
    model_config_dict,
    model_config_from,
    read_checkpoint,
    save_checkpoint,
)
from mvgnerf.nerf.data import RayBank, build_ray_bank, resize_view, view_maps, view_rays
from mvgnerf.nerf.losses import METHODS, MethodName, mvg_losses, psnr, ray_confidence
from mvgnerf.nerf.model import ModelConfig, RadianceModel
from mvgnerf.nerf.priors import check_priors
from mvgnerf.presets import from_preset
from mvgnerf.presets import parse as parse_config


DEFAULT_STEPS = 5000  # --steps auto without a time budget
UNBOUNDED_STEPS = 10**12  # --steps auto with one: the budget ends the run

# `--preset paper`: the paper's NeRF (vanilla 8x256 MLP, 64 + 128 samples, which are the
# vanilla field's own), 1,024 rays per step, lr 5e-4 decaying to 5e-5 over 250k steps,
# the loss as written (normals over every sample), and no background model (a ray that
# leaves its samples gets NeRF's composite: black, or the photos' own composite colour);
# every field is one of TrainOptions'
PAPER_TRAIN = {"field": "vanilla", "batch_rays": 1024, "steps": 250_000, "max_minutes": 0.0, "lr": 5e-4,
               "lr_final": 0.1, "lambda_geom": 0.1, "lambda_dist": 0.0, "normal_points": "all", "background": "composite"}


# `mvgnerf train`'s options are split in three dataclasses so that `mvgnerf compare` can
# nest the settings its NeRF variants share (`--train.steps`, ...) without the ones it
# sets per variant itself (TrainTarget's, and resume, overwrite, device, nproc).
# TrainConfig(TrainOptions, TrainTarget) has TrainTarget's fields first (dataclasses
# collect them in reverse MRO order), so the workspace is still its first positional
# argument and `--help` keeps its flags, in nearly their old order.
@dataclass
class TrainTarget:
    """What one `mvgnerf train` run trains and where: workspace, the preset it was built from, method and run folder."""

    workspace: tyro.conf.Positional[Path]
    """Workspace with images, poses, split and (for geometric methods) MVS maps in stereo/."""
    preset: Literal["default", "paper"] = "default"
    """default: the settings below; paper: the paper's protocol as the defaults (README, Reproducing the paper), options given explicitly winning. Meant for a GPU: on 2 CPU cores a vanilla step takes tens of seconds."""
    method: MethodName = "mvg-nerf"
    """nerf: colour only; nerf-depth: + confidence-weighted depth; mvg-nerf: + depth and normals; -noconf: c = 1; -binary: 0/1 confidence maps."""
    run_name: str | None = None
    """Name of the run folder WS/nerf/RUN_NAME (default: METHOD-FIELD)."""


@dataclass
class TrainOptions:
    """How a NeRF is trained: field, budget, batch, loss, sampler, evaluation and checkpoints (every method alike)."""

    field: Literal["fast", "vanilla"] = ModelConfig.field
    """fast: hash grid + tiny MLPs + occupancy grid (CPU default); vanilla: the paper's 8x256 NeRF MLP (for GPUs)."""
    steps: int = 0
    """Number of optimisation steps. 0 (auto): 5000 without --max-minutes, no step limit with it (the budget ends the run). Both given: whichever ends first."""
    max_minutes: float = 0.0
    """Time budget of the whole stage in minutes of --clock time (0: none): set-up, evaluations, checkpoints and the final evaluation count against it, and the learning-rate schedule follows it."""
    clock: Literal["wall", "process"] = "wall"
    """Clock of --max-minutes and the logged times: wall time, or this process's CPU time (fairer on a shared machine)."""
    batch_rays: int = 4096
    """Rays per step (the fast field adapts it to keep --target-samples samples per step)."""
    target_samples: int = 32768
    """Fast field: field samples per step that the adaptive batch size aims at (32k beat 64k and 131k at a 2.5-min budget, benchmarks/RESULTS.md)."""
    max_batch_rays: int = 16384
    """Fast field: upper bound of the adaptive batch size."""
    lr: float = 0.0
    """Initial learning rate (0: 1e-2 for fast, 5e-4 for vanilla)."""
    lr_final: float = 0.1
    """Learning rate at the end of the run, as a fraction of --lr (exponential decay)."""
    lambda_geom: float = 0.3
    """λ_geom: weight of L_depth + L_norm against L_rgb (which sums the three colour channels, as the paper writes it); the paper's 0.1 with --preset paper (README, defaults table)."""
    lambda_dist: float = 0.0
    """Weight of mip-NeRF 360's distortion loss, fast field only (beyond the paper; 0: off, the default; README, options off by default)."""
    lambda_free: float = 0.0
    """Weight of the free-space term: each confident MVS ray's weight in front of (1 - --free-margin) times its depth, times its confidence (beyond the paper; 0: off, the default; README, options off by default)."""
    free_margin: float = 0.03
    """Free-space term: the fraction of the MVS depth in front of the prior that is not counted as free (the priors' error, and the surface's own thickness)."""
    lambda_eikonal: float = 0.001
    """mvg-sdf: weight of the eikonal term mean (|∇s| - 1)² of the signed distance s the log-density stands for (beyond the paper)."""
    sdf_beta: float = 0.01
    """mvg-sdf: β of VolSDF's Laplace density, in NeRF units: s = -β (log σ + log 2β), so the surface s = 0 is the density 1/(2β) (50 at 0.01, the paper's τ) and the density falls by e every β outside it."""
    huber_delta_depth: float = 0.05
    """Huber δ of the depth term, in NeRF units (the scene box has half-size 1)."""
    huber_delta_normal: float = 0.1
    """Huber δ of the normal term, per component of the unit normal."""
    normals: Literal["finite-difference", "autograd"] = ModelConfig.normals
    """How n = -∇σ/|∇σ| is computed: central differences (paper's choice) or autograd (slower, torch path)."""
    normal_step: float = ModelConfig.normal_step
    """Step h of the central differences, in NeRF units."""
    normal_points: Literal["all", "heaviest"] = "heaviest"
    """Samples whose normals enter N̂ = Σ w n: all: every sample the renderer keeps (the paper's, --preset paper); heaviest: each ray's 8 heaviest samples with w > 0.01 (README, defaults table). Both leave out points where the density is flat or saturated, where the normal is undefined."""
    bound: float = ModelConfig.bound
    """Half-size of the field's box as a multiple of the scene box's on each axis (the scene box, from the SfM points, has largest half-size 1 NeRF unit; the rest holds the surroundings)."""
    background: Literal["auto", "learned", "envmap", "white", "black", "composite"] = "auto"
    """Colour of rays leaving the box, by direction: learned (an MLP of the direction's spherical harmonics), envmap (learned equirectangular textures), white or black, composite (no background model, --preset paper: the colour the photos' alpha was composited over at import, else black), or auto: the import's composite colour where the photos had alpha, else envmap with an MVS depth term and learned for rgb-only nerf (README, defaults table)."""
    samples: int = ModelConfig.samples
    """Fast field: stratified candidate samples per ray before occupancy filtering."""
    log2_table: int = ModelConfig.log2_table
    """Fast field: log2 of the hash table size per level."""
    occ_update_every: int = 16
    """Fast field: steps between occupancy-grid updates."""
    occ_update_fraction: float = 0.25
    """Fast field: fraction of the grid's cells re-evaluated per update (as many at random, plus as many occupied ones)."""
    occ_prior_steps: int = 0
    """Fast field, methods with MVS priors: for this many steps the occupancy grid holds empty the cells that two views' confident MVS depths see through (beyond the paper; 0: off, the default; README, options off by default)."""
    occ_hold_steps: int = 100_000_000
    """Fast field, methods with MVS priors: for this many steps the occupancy grid keeps occupied the cells that hold a confident MVS point of at least two views (beyond the paper; 0: off; the default holds them for the run; README, defaults table)."""
    eval_every: int = 1000
    """Steps between evaluations on the test views (0: only at the end)."""
    eval_views: int = 2
    """Number of test views rendered at each evaluation."""
    eval_downscale: int = 2
    """Evaluate at 1/N resolution (faster); the final render uses full resolution."""
    checkpoint_every: int = 1000
    """Steps between checkpoints (also written at the end, on Ctrl-C and before a NaN)."""
    checkpoint_minutes: float = 2.0
    """Also write a checkpoint when this many minutes of wall time have passed since the last one (0: steps only), so a kill -9 loses at most that much training."""
    log_every: int = 50
    """Steps between lines in log.jsonl."""
    seed: int = 0
    """Seed of initialisation, ray batches and sample jitter."""
    threads: int = 0
    """CPU threads for torch (0: torch's default)."""
    progress: bool = True
    """Show a progress bar."""

    def resolved_steps(self) -> int:
        """--steps, with auto (0) resolved: 5000 without a time budget, unbounded with one."""
        if self.steps < 0:
            raise MvgnerfError(f"--steps must be 0 (auto) or positive, got {self.steps}")
        if self.steps > 0:
            return self.steps
        return UNBOUNDED_STEPS if self.max_minutes > 0 else DEFAULT_STEPS

    def resolved_lr(self) -> float:
        return self.lr if self.lr > 0 else (1e-2 if self.field == "fast" else 5e-4)

    def model_config(self, extent: tuple[float, float, float]) -> ModelConfig:
        """``extent``: the scene box's half-extents in NeRF units (:func:`scene_extent`)."""
        return ModelConfig(
            field=self.field, bound=self.bound, extent=extent,
            background={"auto": ModelConfig.background, "composite": "black"}.get(self.background, self.background),
            samples=self.samples,
            log2_table=self.log2_table,
            normals=self.normals, normal_step=self.normal_step,
            # heaviest: ModelConfig's own selection of the points (its k heaviest above its weight floor)
            **({"normal_samples": ModelConfig.normal_samples, "normal_weight_min": ModelConfig.normal_weight_min}
               if self.normal_points == "heaviest" else {"normal_samples": 0, "normal_weight_min": 0.0}),
        )


@dataclass
class TrainConfig(TrainOptions, TrainTarget):
    """Train a NeRF (nerf, nerf-depth or mvg-nerf) on the training split."""

    resume: bool = False
    """Continue the run in WS/nerf/RUN_NAME from its checkpoint."""
    overwrite: bool = False
    """Replace an existing run of the same name."""
    device: str = "auto"
    """torch device: auto (cuda if available, else cpu), cpu, cuda, cuda:1, ..."""
    nproc: int = 1
    """Data-parallel ranks on this machine: N > 1 launches torchrun with N processes (gloo on CPU, NCCL on CUDA), each with its own rays, so the global batch is N times --batch-rays. Under torchrun (`torchrun --nproc-per-node N -m mvgnerf train ...`) the ranks come from its environment instead."""

    PRESETS: ClassVar[dict[str, dict]] = {"paper": PAPER_TRAIN}

    @classmethod
    def from_preset(cls, name: str, **fields) -> "TrainConfig":
        """Built from preset ``name`` (``default``, ``paper``); ``fields`` win over it."""
        return from_preset(cls, name, **fields)

    @classmethod
    def from_options(cls, options: TrainOptions, **fields) -> "TrainConfig":
        """The run of ``options`` with ``fields`` (``workspace``, ``method``, ...) on top of them."""
        return cls(**{**{f.name: getattr(options, f.name) for f in dataclasses.fields(TrainOptions)}, **fields})

    def model_config(self, extent: tuple[float, float, float]) -> ModelConfig:
        """The options' model, with the method's background (``auto``) and mvg-sdf's β
        (the method is the run's, not an option)."""
        cfg = super().model_config(extent)
        method = METHODS[self.method]
        composited = self._composited_background() if self.background in ("auto", "composite") else None
        if composited is not None:  # the photos' own background is known exactly
            cfg = dataclasses.replace(cfg, background=composited)
        elif self.background == "auto" and not method.depth:
            cfg = dataclasses.replace(cfg, background="learned")  # the option's doc says why
        return dataclasses.replace(cfg, eikonal_beta=self.sdf_beta) if method.eikonal else cfg

    def _composited_background(self) -> str | None:
        """What the import composited the photos' alpha over (``None``: no alpha, or no workspace yet)."""
        ws = Workspace(self.workspace)
        return ws.alpha_background() if ws.manifest_path.is_file() else None

    def resolved_run_name(self) -> str:
        return self.run_name or f"{self.method}-{self.field}"

    def to_dict(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}


def keep_freed_memory() -> None:
    """Ask glibc to keep freed large blocks instead of unmapping them: torch's CPU
    allocator frees every step's big activations, and re-faulting the pages each
    step cost ~40% of a step's time on the benchmark machine."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 1 << 30)  # M_MMAP_THRESHOLD
        libc.mallopt(-1, 1 << 30)  # M_TRIM_THRESHOLD
    except (OSError, AttributeError):
        pass


MIN_EXTENT = 0.25  # of the largest axis: a flat scene box still leaves room around it


def check_budget(minutes: float, steps: int, flags: str) -> None:
    """A clear error for a negative budget; ``flags``: the command's names of the two
    options, for the message (steps 0 is auto: 5000 without a time budget, none with one)."""
    if minutes < 0 or steps < 0:
        raise MvgnerfError(f"{flags} must not be negative (got {minutes:g} and {steps})",
                           hint="0 minutes: no time budget; 0 steps: auto (5000 without a time budget, no limit with one)")


def scene_extent(norm: Normalization) -> tuple[float, float, float]:
    """The scene box's half-extents in NeRF units (the largest is 1), each at least
    ``MIN_EXTENT``."""
    return tuple(max(float(e), MIN_EXTENT) for e in norm.half_extent)


def make_optimizer(model: RadianceModel, lr: float, device: torch.device) -> torch.optim.Optimizer:
    params = [p for p in model.parameters() if p.requires_grad]
    if model.cfg.field == "fast":
        return torch.optim.Adam(params, lr=lr, betas=(0.9, 0.99), eps=1e-15, fused=True)
    return torch.optim.Adam(params, lr=lr, fused=device.type in ("cpu", "cuda"))


def lr_at(base: float, final: float, progress: float) -> float:
    return base * final ** min(max(progress, 0.0), 1.0)


def prior_maps(bank: RayBank, method, views) -> tuple[torch.Tensor, torch.Tensor]:
    """The training views' prior depth and the confidence ``method`` gives it, ``[V, H, W]`` each."""
    sizes = [(v.camera.height, v.camera.width) for v in views]
    depth, conf = bank.depth.cpu(), ray_confidence(method, bank.depth, bank.confidence).cpu()
    return view_maps(depth, bank.view.cpu(), sizes), view_maps(conf, bank.view.cpu(), sizes)


def require_priors(ws: Workspace, config: TrainConfig) -> None:
    """A clear error when the method's MVS priors are missing from ``ws``."""
    method = METHODS[config.method]
    if method.geometric:
        check_priors(ws, list(ws.split().train), config.method, method.normal, method.confidence_mode)


class _Run:
    """State of one training run (kept small so tests can drive it)."""

    def __init__(self, config: TrainConfig) -> None:
        self.config = config
        self.ws = Workspace(config.workspace)
        self.ws.read_manifest()
        self.method = METHODS[config.method]
        self.group, device = distributed.from_env(config.device)
        self.device = resolve_device(device)
        self.run_dir = self.ws.run_dir(config.resolved_run_name())
        self.ckpt_path = self.run_dir / CHECKPOINT_NAME

    # ---------------------------------------------------------------- set-up
    def prepare(self) -> None:
        cfg = self.config
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        elif self.group.active and self.device.type == "cpu":  # local ranks share the cores
            local = int(os.environ.get("LOCAL_WORLD_SIZE", self.group.world))
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // local))
        keep_freed_memory()
        split = self.ws.split()
        self.norm = self.ws.normalization()
        views = {v.name: v for v in self.ws.views()}
        missing = [n for n in split.train if n not in views]
        if missing:
            raise MvgnerfError(f"training images {missing[:3]} have no pose in sparse/", hint="re-run `mvgnerf sfm`")
        self.train_views = [views[n] for n in split.train]
        self.test_views = [views[n] for n in split.test if n in views]
        require_priors(self.ws, cfg)
        state = self._existing_state()
        if state is not None:
            self.model_cfg = model_config_from(state["model_config"])
        else:
            self.model_cfg = cfg.model_config(scene_extent(self.norm))
        torch.manual_seed(cfg.seed)
        self.model = RadianceModel(self.model_cfg).to(self.device)
        self.lr = cfg.resolved_lr()
        self.optimizer = make_optimizer(self.model, self.lr, self.device)
        # shared stream (occupancy updates; everything with one process) and this rank's rays
        self.generator = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self.ray_generator = self.generator
        if self.group.active:
            self.ray_generator = torch.Generator(device=self.device).manual_seed(
                distributed.rank_seed(cfg.seed, self.group.rank))
        bank, self.bank_stats = build_ray_bank(self.ws, self.train_views, self.norm, priors=self.method.geometric,
                                               confidence_mode=self.method.confidence_mode or "reprojection")
        if self.method.confidence == "binary" and self.bank_stats["conf_nonbinary"] > 0.01 * max(self.bank_stats["conf_values"], 1):
            tqdm.write(
                f"warning: --method mvg-nerf-binary expects 0/1 confidence maps (`mvgnerf confidence --mode binary`); "
                f"{self.bank_stats['conf_nonbinary']} values are in between and are used as they are"
            )
        self.bank: RayBank = bank.to(self.device)
        self.step, self.elapsed, self.history = 0, 0.0, []
        self.reserve = 0.0  # seconds of the budget kept for the final evaluation and checkpoint
        self.batch_rays = cfg.batch_rays
        if self.model.occupancy is not None:
            K = torch.stack([view_rays(v, self.norm, False).K for v in self.train_views]).to(self.device)
            cams = torch.stack([view_rays(v, self.norm, False).cam_from_nerf for v in self.train_views]).to(self.device)
            sizes = torch.tensor([[v.camera.width, v.camera.height] for v in self.train_views], device=self.device)
            self.model.occupancy.mark_unseen(K, cams, sizes)
            if self.method.geometric and (cfg.occ_prior_steps > 0 or cfg.occ_hold_steps > 0):
                depth, conf = prior_maps(self.bank, self.method, self.train_views)
                depth, conf = depth.to(self.device), conf.to(self.device)
                if cfg.occ_prior_steps > 0:
                    self.bank_stats["occ_prior_free_cells"] = self.model.occupancy.free_from_priors(K, cams, depth, conf)
                if cfg.occ_hold_steps > 0:
                    self.bank_stats["occ_held_cells"] = self.model.occupancy.hold_from_priors(K, cams, depth, conf)
        if state is not None:
            self._restore(state)
        self.eval_views = [view_rays(v, self.norm, True, self.ws) for v in self.test_views[: cfg.eval_views]]

    def _existing_state(self) -> dict | None:
        cfg = self.config
        if not self.ckpt_path.exists():
            if cfg.resume:
                raise MvgnerfError(f"--resume: no checkpoint at {self.ckpt_path}", hint="drop --resume to start a new run")
            return None
        if not cfg.resume:
            if cfg.overwrite:
                return None
            raise MvgnerfError(
                f"run {self.run_dir} already exists", hint="pass --resume to continue it, --overwrite to replace it, or --run-name"
            )
        state = read_checkpoint(self.ckpt_path, map_location=self.device)
        for key, want in (("method", cfg.method), ("field", cfg.field)):
            if state[key] != want:
                raise MvgnerfError(
                    f"cannot resume: {self.ckpt_path} is a {state['method']}/{state['field']} run, "
                    f"but --method {cfg.method} --field {cfg.field} was asked for",
                    hint=f"resume with --method {state['method']} --field {state['field']}, or choose another --run-name",
                )
        return state

    def _restore(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step, self.elapsed = int(state["step"]), float(state["elapsed"])
        self.history = list(state.get("history", []))
        self.batch_rays = int(state.get("batch_rays", self.batch_rays))
        self.generator.set_state(state["rng"]["generator"].cpu())  # RNG states are CPU byte tensors
        if self.group.active:
            ranks = state["rng"].get("ray_generators") or []
            if len(ranks) == self.group.world:
                self.ray_generator.set_state(ranks[self.group.rank].cpu())
            else:  # another number of ranks: fresh streams, seeded by the step too
                self.ray_generator.manual_seed(distributed.rank_seed(self.config.seed + self.step, self.group.rank))
        torch.set_rng_state(state["rng"]["torch"].cpu())

    # ------------------------------------------------------------ checkpoints
    def state(self, gather: bool = True) -> dict:
        """The checkpoint's contents; with several ranks ``gather`` collects every rank's
        ray stream (a collective call: every rank makes it)."""
        rng = {"torch": torch.get_rng_state(), "generator": self.generator.get_state()}
        if self.group.active and gather:
            rng["ray_generators"] = distributed.gather(self.ray_generator.get_state(), self.group)
        return {
            "method": self.config.method,
            "field": self.config.field,
            "run_name": self.config.resolved_run_name(),
            "model_config": model_config_dict(self.model_cfg),
            "train_config": self.config.to_dict(),
            "normalization": self.norm.to_dict(),
            "step": self.step,
            "elapsed": self.elapsed,
            "batch_rays": self.batch_rays,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "rng": rng,
            "history": self.history,
        }

    def save(self, gather: bool = True) -> None:
        """Write the checkpoint (rank 0); every rank calls it (see :meth:`state`)."""
        state = self.state(gather)
        if self.group.main:
            save_checkpoint(self.ckpt_path, state)

    def write_config(self) -> None:
        from mvgnerf.data.atomic import atomic_write_text

        info = {"method": self.config.method, "field": self.config.field, "train": self.config.to_dict(),
                "model": model_config_dict(self.model_cfg), "kernel": ops.kernel_status() if self.config.field == "fast" else None,
                "priors": self.bank_stats}
        atomic_write_text(self.run_dir / "config.json", json.dumps(info, indent=2) + "\n")

    def log(self, entry: dict) -> None:
        if not self.group.main:
            return
        self.history.append(entry)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with open(self.run_dir / "log.jsonl", "a") as f:
            f.write(json.dumps(entry) + "\n")

    # ------------------------------------------------------------- training
    def progress(self) -> float:
        """The run's fraction done: steps, or the time budget less the final evaluation
        and checkpoint still to come (:attr:`reserve`), whichever is further."""
        p = self.step / max(self.config.resolved_steps(), 1)
        if self.config.max_minutes > 0:
            p = max(p, (self.elapsed + self.reserve) / (60.0 * self.config.max_minutes))
        return p

    def eval_rays(self) -> int:
        """Rays an evaluation renders (its views at --eval-downscale)."""
        d = self.config.eval_downscale
        return sum((vr.width // d) * (vr.height // d) for vr in self.eval_views)  # resize_view's sizes

    def train_step(self) -> dict[str, float]:
        cfg, model, method = self.config, self.model, self.method
        for group in self.optimizer.param_groups:
            group["lr"] = lr_at(self.lr, cfg.lr_final, self.progress())
        if model.occupancy is not None and self.step % cfg.occ_update_every == 0:
            model.occupancy.update(model.field.density, model.occupancy_threshold(), warmup=self.step < 256,
                                   generator=self.generator, fraction=cfg.occ_update_fraction,
                                   hold_free=self.step < cfg.occ_prior_steps,
                                   hold_occupied=self.step < cfg.occ_hold_steps)  # prior_held is empty without priors
        idx = torch.randint(0, len(self.bank), (self.batch_rays,), device=self.device, generator=self.ray_generator)
        batch = self.bank.batch(idx)
        conf = None
        if method.geometric:
            conf = ray_confidence(method, batch["depth"], batch["confidence"])
            batch["confidence"] = conf
        # mvg-sdf's eikonal term is taken at the same points as the normals
        normal_rays = (conf > 0) & (batch["normal"].norm(dim=-1) > 0.5) if method.normal else None
        free_depth = None
        if cfg.lambda_free > 0 and method.depth:
            free_depth = torch.where(conf > 0, batch["depth"] * (1.0 - cfg.free_margin), torch.zeros_like(conf))
        out = model.render_rays(
            batch["origins"], batch["directions"], train=True, generator=self.ray_generator,
            normals=method.normal, normal_rays=normal_rays, R_cam=batch["R_cam"], distortion=cfg.lambda_dist > 0,
            free_depth=free_depth,
        )
        losses = mvg_losses(out, batch, method, cfg.lambda_geom, cfg.huber_delta_depth, cfg.huber_delta_normal,
                            cfg.lambda_dist, cfg.lambda_eikonal, cfg.lambda_free)
        total = losses["total"]
        bad = not bool(torch.isfinite(total))
        if self.group.active:  # every rank stops together
            bad = distributed.reduce_values([float(bad)], self.group, "max")[0] > 0
        if bad:
            self._non_finite(f"the loss is {total.item()} ({', '.join(f'{k}={v.item():.4g}' for k, v in losses.items())})")
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        distributed.average_gradients([p for p in model.parameters() if p.requires_grad], self.group)
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        # a NaN or inf anywhere makes the sum non-finite (one pass, no temporaries); an
        # overflowing sum of finite values is told apart by the exact test
        if grads and not torch.isfinite(torch.stack([g.sum() for g in grads]).sum()):
            if not all(torch.isfinite(g).all() for g in grads):
                self._non_finite("a gradient is not finite")
        self.optimizer.step()
        n_samples = int(out["num_samples"])
        if model.cfg.field == "fast":
            target = self.batch_rays * cfg.target_samples / max(n_samples, 1)
            self.batch_rays = int(min(max(0.5 * self.batch_rays + 0.5 * target, 256), cfg.max_batch_rays))
        result = {k: v.item() for k, v in losses.items()}
        result["samples"] = n_samples
        result["rays"] = int(idx.shape[0])
        return result

    def _non_finite(self, what: str) -> None:
        finite = all(torch.isfinite(p).all() for p in self.model.parameters())
        if finite:
            self.save(gather=False)
            where = f"the state before it (step {self.step}) is saved in {self.ckpt_path}"
        else:
            where = f"the last periodic checkpoint is {self.ckpt_path}" if self.ckpt_path.exists() else "no checkpoint was saved"
        raise MvgnerfError(
            f"training diverged at step {self.step}: {what}; {where}",
            hint="lower --lr (or --lambda-geom), check the MVS maps in stereo/, then --resume or retrain",
        )

    @torch.no_grad()
    def evaluate(self) -> dict:
        self.model.eval()
        psnrs = []
        for vr in self.eval_views:
            small = resize_view(vr, self.config.eval_downscale)
            o, d = small.rays(self.device)
            out = self.model.render_chunked(o, d, normals=False)
            mse = ((out["rgb"] - small.rgb.reshape(-1, 3)) ** 2).mean()
            psnrs.append(psnr(mse))
        self.model.train()
        return {"test_psnr": sum(psnrs) / len(psnrs)} if psnrs else {}


def run_train(config: TrainConfig) -> int:
    if config.method not in METHODS:
        raise MvgnerfError(f"unknown --method {config.method}", hint=f"choose one of {', '.join(METHODS)}")
    if config.nproc > 1 and int(os.environ.get("WORLD_SIZE", "1")) <= 1:  # launch the ranks
        ws = Workspace(config.workspace)
        ws.read_manifest()
        require_priors(ws, config)  # the common mistake, said once here rather than by every rank
        distributed.launch(config.to_dict(), config.nproc, ws.root / "nerf" / ".launch" / config.resolved_run_name())
        return 0
    ok = False
    try:
        status = _train(config)
        ok = True
        return status
    finally:
        distributed.shutdown(barrier=ok)


def _train(config: TrainConfig) -> int:
    start = time.perf_counter()
    clock = time.process_time if config.clock == "process" else time.perf_counter
    set_up = clock()
    run = _Run(config)
    run.prepare()
    main, group = run.group.main, run.group
    run.run_dir.mkdir(parents=True, exist_ok=True)
    if main:
        if not config.resume and (run.run_dir / "log.jsonl").exists():
            (run.run_dir / "log.jsonl").unlink()
        run.write_config()
    total_steps = config.resolved_steps()
    run.elapsed += clock() - set_up  # the set-up counts against the budget
    # the bar counts percent of the run: steps or the time budget, whichever ends it first
    bar = tqdm(total=100.0, initial=round(100 * min(run.progress(), 1.0), 1), disable=not (config.progress and main),
               unit="%", desc=f"{config.method}/{config.field}" + (f" x{group.world}" if group.active else ""),
               bar_format="{l_bar}{bar}| {n:.0f}% [{elapsed}<{remaining}{postfix}]")
    last_eval = {}
    last_save = time.perf_counter()
    eval_s = save_s = None  # the last measured evaluation and checkpoint (main rank)
    train_s, train_rays = 0.0, 0
    eval_rays = run.eval_rays()
    try:
        tick = clock()
        while run.step < total_steps and run.progress() < 1.0:
            t0 = clock()
            res = run.train_step()
            run.step += 1
            train_s, train_rays = train_s + clock() - t0, train_rays + res["rays"]
            # everything since the last tick: this step, and the last one's logging, evaluation and checkpoint
            now = clock()
            run.elapsed, tick = run.elapsed + now - tick, now
            due = config.checkpoint_minutes > 0 and time.perf_counter() - last_save >= 60.0 * config.checkpoint_minutes
            if main:  # the final evaluation and checkpoint, taken out of the budget beforehand
                guess = eval_rays * train_s / max(train_rays, 1)  # before one is measured: at the training rate
                run.reserve = (eval_s if eval_s is not None else guess) * bool(run.eval_views) + (save_s or 0.0)
            if group.active:  # one collective: the slowest rank's time (all stop at the same step), rank 0's clock
                run.elapsed, flag, run.reserve = distributed.reduce_values(
                    [run.elapsed, float(due and main), run.reserve], group, "max")
                due = flag > 0
            if run.step % config.log_every == 0 or run.step == 1:
                if group.active:  # the global batch: mean losses, summed rays and samples
                    keys = sorted(res)
                    res = dict(zip(keys, distributed.reduce_values([res[k] for k in keys], group)))
                    res["rays"], res["samples"] = round(res["rays"] * group.world), round(res["samples"] * group.world)
                run.log({"step": run.step, "time": round(run.elapsed, 3), **{k: round(v, 6) for k, v in res.items()},
                         "psnr": round(psnr(res["mse"]), 3)})
            if config.eval_every > 0 and run.step % config.eval_every == 0 and run.eval_views and main:
                t = clock()
                last_eval = run.evaluate()
                eval_s = clock() - t
                run.log({"step": run.step, "time": round(run.elapsed, 3), **last_eval})
            if (config.checkpoint_every > 0 and run.step % config.checkpoint_every == 0) or due:
                t = clock()
                run.save()
                save_s, last_save = clock() - t, time.perf_counter()
            bar.update(round(100 * min(run.progress(), 1.0), 1) - bar.n)
            bar.set_postfix(step=run.step, loss=f"{res['total']:.4f}", psnr=f"{psnr(res['mse']):.2f}", rays=res["rays"],
                            spr=f"{res['samples'] / max(res['rays'], 1):.0f}", **(
                                {"test": f"{last_eval['test_psnr']:.2f}"} if "test_psnr" in last_eval else {}),
                            refresh=False)  # the bar's own rate (TQDM_MININTERVAL off a terminal), not every step
    except KeyboardInterrupt:
        bar.close()
        run.save(gather=False)  # the other ranks may be gone: no collective call
        if main:
            print(f"interrupted at step {run.step}: checkpoint saved to {run.ckpt_path} (continue with --resume)")
        raise
    bar.close()
    distributed.assert_in_sync([p for p in run.model.parameters()], group)
    if run.eval_views and main:
        last_eval = run.evaluate()
    run.elapsed += clock() - tick if run.step else 0.0  # the last step's logging and the final evaluation
    if run.eval_views and main:
        run.log({"step": run.step, "time": round(run.elapsed, 3), "final": True, **last_eval})
    run.save()
    if not main:
        return 0
    seconds = time.perf_counter() - start
    prev = run.ws.stage("train") or {}
    runs = dict(prev.get("runs", {}))
    name = config.resolved_run_name()
    runs[name] = {"method": config.method, "field": config.field, "steps": run.step, "ranks": group.world,
                  "train_seconds": round(run.elapsed, 1), **{k: round(v, 3) for k, v in last_eval.items()}}
    run.ws.record_stage(
        "train", config.to_dict(),
        outputs={"run": f"nerf/{name}", "checkpoint": f"nerf/{name}/{CHECKPOINT_NAME}"},
        seconds=seconds, runs=runs, latest=name,
    )
    msg = f"trained {name} for {run.step} steps ({run.elapsed / 60:.1f} min" + (
        f", {group.world} ranks)" if group.active else ")")
    if "test_psnr" in last_eval:
        msg += f", test PSNR {last_eval['test_psnr']:.2f} dB on {len(run.eval_views)} views (1/{config.eval_downscale} res)"
    print(f"{msg}; checkpoint {run.ckpt_path}")
    return 0


def _main(argv: list[str]) -> int:
    """``python -m mvgnerf.nerf.train WS [OPTIONS]`` (what ``torchrun ... -m mvgnerf.nerf.train``
    runs on every rank), or ``... CONFIG.json`` (how ``mvgnerf train --nproc N`` launches them)."""
    try:
        if len(argv) == 1 and argv[0].endswith(".json"):
            d = json.loads(Path(argv[0]).read_text())
            config = TrainConfig(**{**d, "workspace": Path(d["workspace"])})
        else:
            config = parse_config(TrainConfig, argv, "python -m mvgnerf.nerf.train")
        return run_train(config)
    except MvgnerfError as exc:
        print(f"error: {exc}" + (f"\nhint: {exc.hint}" if exc.hint else ""), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
