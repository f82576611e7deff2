"""The MVS priors a command needs, made with the stages' defaults when the workspace lacks them."""

from __future__ import annotations

import time

from mvgnerf.data.workspace import Workspace
from mvgnerf.nerf.losses import METHODS


def ensure_priors(ws: Workspace, methods, need_maps: bool, mvs_backend: str, device: str, timings: dict) -> None:
    """MVS maps (``need_maps``, or a method with priors among ``methods``) and the
    confidence modes ``methods`` read, made with the stages' defaults when missing
    (COLMAP's PatchMatch at its own defaults for ``mvs_backend`` colmap); each stage's
    seconds go into ``timings``."""
    from mvgnerf.confidence import STAGE
    from mvgnerf.mvs import MvsConfig, run_mvs

    if not (need_maps or any(METHODS[m].geometric for m in methods)):
        return
    if ws.stage("mvs") is None:
        print("\n[compare] mvs: PatchMatch depth and normal maps of the training views", flush=True)
        t = time.perf_counter()
        run_mvs(MvsConfig(workspace=ws.root, backend=mvs_backend, colmap_defaults=mvs_backend == "colmap",
                          device=device))
        timings["mvs"] = time.perf_counter() - t
    for mode in missing_confidence(ws, methods):
        print(f"\n[compare] confidence: {'forward-backward reprojection' if mode == 'reprojection' else mode} "
              "confidence", flush=True)
        t = time.perf_counter()
        make_confidence(ws, mode, device)
        timings[STAGE[mode]] = time.perf_counter() - t


def missing_confidence(ws: Workspace, methods) -> list[str]:
    """The confidence modes ``methods`` read whose maps ``ws`` lacks (reprojection first)."""
    from mvgnerf.confidence import STAGE

    modes = {METHODS[m].confidence_mode for m in methods} - {None}
    return [m for m in sorted(modes, key=list(STAGE).index) if ws.stage(STAGE[m]) is None]


def make_confidence(ws: Workspace, mode: str, device: str, previews: bool = False, overwrite: bool = False) -> int:
    """``mvgnerf confidence`` in ``mode``; the binary ablation marks the pixels that agree
    with the fused cloud, so it fuses the maps first when ``stereo/fused.ply`` is missing."""
    from mvgnerf.confidence import ConfidenceConfig, run_confidence
    from mvgnerf.mvs import fuse

    if mode == "binary" and not (ws.stereo_dir / "fused.ply").is_file():
        fuse(ws)
    return run_confidence(ConfidenceConfig(workspace=ws.root, mode=mode, previews=previews, device=device,
                                           overwrite=overwrite))
