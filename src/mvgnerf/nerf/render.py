"""``mvgnerf render``: render a trained run at the test views and along a camera path.

Writes ``WS/nerf/<run>/renders/<set>/`` with, per view ``STEM``::

    STEM_rgb.png         colour
    STEM_depth.png       z-depth, near = bright, scaled per image (for looking at)
    STEM_depth.bin       z-depth in world units (COLMAP array, 0 = nothing rendered)
    STEM_normal.png      camera-frame normals facing the camera, (n + 1) / 2
    STEM_normal.bin      the same normals (COLMAP array, 3 channels)

``<set>`` is ``test`` (or ``train``/``all``) and ``path`` (an orbit). Test views with
a photo also get their PSNR in ``renders/<set>/metrics.json``.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro
from tqdm import tqdm

from mvgnerf.data.arrays import write_array
from mvgnerf.data.atomic import atomic_write_text
from mvgnerf.data.camera import View
from mvgnerf.data.images import write_png
from mvgnerf.data.normalization import Normalization
from mvgnerf.data.workspace import Workspace, render_path
from mvgnerf.errors import MvgnerfError
from mvgnerf.nerf.checkpoint import load_model, resolve_run_dir
from mvgnerf.nerf.data import ViewRays, orbit_path, resize_view, view_rays
from mvgnerf.nerf.losses import psnr
from mvgnerf.nerf.model import RadianceModel
from mvgnerf.nerf.train import keep_freed_memory, resolve_device


@dataclass
class RenderConfig:
    """Render a trained NeRF at the test views and along an orbit."""

    workspace: tyro.conf.Positional[Path]
    """Workspace with a trained run in WS/nerf/."""
    run: str | None = None
    """Run name under WS/nerf/ (default: the latest `mvgnerf train` run)."""
    views: Literal["test", "train", "all", "none"] = "test"
    """Which of the workspace's views to render."""
    path_frames: int = 0
    """Frames of an orbit around the scene at the cameras' mean distance and height (0: none)."""
    downscale: int = 1
    """Render at 1/N resolution."""
    chunk: int = 8192
    """Rays rendered at once."""
    normals: bool = True
    """Also render normal maps (central-difference density gradients: about a third of a view's time); without, the normal outputs are zero."""
    depth: Literal["expected", "median"] = "expected"
    """Depth maps: expected, Σ w t / Σ w (the rendered depth D̂ the paper's loss supervises, normalised by opacity); median, t where a ray's accumulated weight reaches 0.5 (nerfacto's depth: a half-transparent thin surface is not averaged with what lies behind it)."""
    device: str = "auto"
    """torch device: auto, cpu, cuda, ..."""


@torch.no_grad()
def render_view(model: RadianceModel, vr: ViewRays, device, chunk: int = 8192,
                normals: bool = True, depth: str = "expected") -> dict[str, np.ndarray]:
    """``rgb [H, W, 3]``, ``depth [H, W]`` (NeRF z-depth: expected, normalised by opacity, or median),
    ``normal [H, W, 3]`` (camera frame, unit; zeros without ``normals``), ``opacity [H, W]``."""
    o, d = vr.rays(device)
    R = vr.cam_from_nerf[:, :3].to(device)
    out = model.render_chunked(o, d, chunk=chunk, normals=normals, R_cam=R, median=depth == "median")
    h, w = vr.height, vr.width
    acc = out["opacity"].clamp_min(1e-6)
    normal = out["normal"] if normals else torch.zeros(h * w, 3)
    normal = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    return {
        "rgb": out["rgb"].reshape(h, w, 3).clamp(0, 1).numpy(),
        "depth": (out["depth_median"] if depth == "median" else out["depth"] / acc).reshape(h, w).numpy(),
        "normal": normal.reshape(h, w, 3).numpy(),
        "opacity": out["opacity"].reshape(h, w).numpy(),
    }


def depth_to_world(depth_nerf: np.ndarray, opacity: np.ndarray, norm: Normalization, min_opacity: float = 0.5) -> np.ndarray:
    """NeRF z-depth to world z-depth; 0 where the ray is mostly empty."""
    return np.where(opacity > min_opacity, depth_nerf / norm.scale, 0.0).astype(np.float32)


def _depth_png(depth: np.ndarray) -> np.ndarray:
    valid = depth > 0
    if not valid.any():
        return np.zeros(depth.shape)
    lo, hi = np.percentile(depth[valid], [1, 99])
    img = 1.0 - (depth - lo) / max(hi - lo, 1e-9)
    return np.where(valid, np.clip(0.1 + 0.9 * img, 0, 1), 0.0)


def write_outputs(run_dir: Path, subset: str, stem: str, res: dict, norm: Normalization) -> None:
    def path(what: str) -> Path:
        return render_path(run_dir, subset, stem, what)

    depth = depth_to_world(res["depth"], res["opacity"], norm)
    write_png(path("rgb.png"), res["rgb"])
    write_png(path("depth.png"), _depth_png(depth))
    write_array(path("depth.bin"), depth)
    normal = np.where((res["opacity"] > 0.5)[..., None], res["normal"], 0.0)
    write_png(path("normal.png"), np.where((res["opacity"] > 0.5)[..., None], (normal + 1) / 2, 0.0))
    write_array(path("normal.bin"), normal)


def run_render(config: RenderConfig) -> int:
    start = time.perf_counter()
    keep_freed_memory()
    ws = Workspace(config.workspace)
    ws.read_manifest()
    device = resolve_device(config.device)
    run_dir = resolve_run_dir(ws.root, config.run)
    model, state = load_model(run_dir, device)
    norm = Normalization.from_dict(state["normalization"])
    views = {v.name: v for v in ws.views()}
    split = ws.split()
    names = {"test": list(split.test), "train": list(split.train), "all": sorted(views), "none": []}[config.views]
    outputs, metrics = {}, {}
    jobs: list[tuple[str, str, ViewRays]] = []
    for name in names:
        if name not in views:
            raise MvgnerfError(f"view {name} of the split has no pose in sparse/")
        jobs.append((config.views, Path(name).stem, resize_view(view_rays(views[name], norm, True, ws), config.downscale)))
    if config.path_frames > 0:
        if not views:
            raise MvgnerfError("the workspace has no cameras to place an orbit around")
        ref = next(iter(views.values()))
        for k, pose in enumerate(orbit_path(list(views.values()), norm, config.path_frames)):
            v = View(f"frame_{k:04d}", ref.camera, pose)
            jobs.append(("path", v.name, resize_view(view_rays(v, norm, False), config.downscale)))
    for subset, stem, vr in tqdm(jobs, desc="rendering", unit="view"):
        folder = run_dir / "renders" / subset
        res = render_view(model, vr, device, config.chunk, config.normals, config.depth)
        write_outputs(run_dir, subset, stem, res, norm)
        outputs[subset] = str(folder.relative_to(ws.root))
        if vr.rgb is not None:
            mse = float(((torch.from_numpy(res["rgb"]) - vr.rgb) ** 2).mean())
            metrics.setdefault(subset, {})[stem] = {"psnr": round(psnr(mse), 3)}
    for subset, per_view in metrics.items():
        mean = float(np.mean([m["psnr"] for m in per_view.values()]))
        atomic_write_text(run_dir / "renders" / subset / "metrics.json",
                          json.dumps({"mean_psnr": round(mean, 3), "views": per_view}, indent=2) + "\n")
        print(f"{subset}: {len(per_view)} views, mean PSNR {mean:.2f} dB")
    cfg = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()}
    ws.record_stage("render", cfg, outputs=outputs, seconds=time.perf_counter() - start, run=run_dir.name)
    print(f"rendered {len(jobs)} views of {run_dir.name} into {run_dir / 'renders'}")
    return 0
