"""Geometry priors written by the MVS and confidence stages, read tolerantly.

For an image ``NAME`` (file name with extension, e.g. ``view_000.png``)::

    stereo/depth_maps/NAME.geometric.bin    z-depth, world units, 0 = no estimate
                     /NAME.photometric.bin  (used when there is no geometric map)
    stereo/normal_maps/NAME.geometric.bin   camera-frame unit normals facing the camera
                      /NAME.photometric.bin
    stereo/confidence_maps/NAME.bin         confidence in [0, 1] (`mvgnerf confidence`)
    stereo/confidence_maps_binary/NAME.bin  0/1 confidence (`mvgnerf confidence --mode binary`)

Any of them may be missing; non-finite values become "no estimate" (0). Maps made at a
smaller ``max_image_size`` (the image's aspect ratio, COLMAP's rounding) are read at the
image's pixel centres, nearest map pixel (:func:`mvgnerf.data.arrays.resample_nearest`):
z-depth and camera-frame normals do not change with the image size.

Where the workspace has a foreground mask of the image (``masks/NAME.png``, an RGBA
photo's alpha or a capture's own mask), its background pixels get no prior: they see an
empty backdrop, on which MVS depth is noise (on lego's white background 10 % of the pixels
had one), and a confident noise depth pulls density into empty space.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mvgnerf.data.arrays import read_array, resample_nearest
from mvgnerf.data.camera import capped_size
from mvgnerf.data.images import read_mask
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError


@dataclass
class Priors:
    depth: np.ndarray | None  # [H, W] world z-depth, 0 = none
    normal: np.ndarray | None  # [H, W, 3] camera frame, facing the camera
    confidence: np.ndarray | None  # [H, W] in [0, 1]
    sources: dict[str, str] = field(default_factory=dict)  # kind -> file (relative to WS)


def _first(paths: list[Path]) -> Path | None:
    return next((p for p in paths if p.exists()), None)


def prior_paths(ws: Workspace, name: str, confidence_mode: str = "reprojection") -> dict[str, Path | None]:
    return {
        "depth": _first([ws.depth_map_path(name, k) for k in ("geometric", "photometric")]),
        "normal": _first([ws.normal_map_path(name, k) for k in ("geometric", "photometric")]),
        "confidence": _first([ws.confidence_map_path(name, confidence_mode)]),
    }


def load_priors(ws: Workspace, name: str, size: tuple[int, int] | None = None,
                confidence_mode: str = "reprojection") -> Priors:
    """The priors of image ``name`` that exist; ``size = (H, W)``: the image's size, which
    maps of that size or of the image resized to a smaller longest side are read at."""
    out = Priors(None, None, None)
    for kind, path in prior_paths(ws, name, confidence_mode).items():
        if path is None:
            continue
        a = read_array(path).astype(np.float32)
        expect = 3 if kind == "normal" else 1
        channels = a.shape[2] if a.ndim == 3 else 1
        if channels != expect:
            raise MvgnerfError(f"{path}: expected {expect} channel(s), found {channels}")
        if size is not None and a.shape[:2] != tuple(size):
            h, w = size
            if capped_size(w, h, max(a.shape[:2]))[::-1] != a.shape[:2]:
                raise MvgnerfError(
                    f"{path} is {a.shape[1]}x{a.shape[0]} but the image is {w}x{h}, and not that image resized",
                    hint="re-run `mvgnerf mvs` on this workspace",
                )
            a = resample_nearest(a, h, w)
        if kind == "normal":
            bad = ~np.isfinite(a).all(axis=-1)
            a[bad] = 0.0
        else:
            a[~np.isfinite(a)] = 0.0
        if kind == "depth":
            a[a < 0] = 0.0
        setattr(out, kind, a)
        out.sources[kind] = str(path.relative_to(ws.root))
    mask_path = ws.mask_path(name)
    if out.depth is not None and mask_path.is_file():
        mask = read_mask(mask_path)
        if mask.shape != out.depth.shape:
            mask = resample_nearest(mask, *out.depth.shape)
        out.depth = np.where(mask, out.depth, 0.0).astype(np.float32)
        if out.normal is not None:
            out.normal = np.where(mask[..., None], out.normal, 0.0).astype(np.float32)
        if out.confidence is not None:
            out.confidence = np.where(mask, out.confidence, 0.0).astype(np.float32)
        out.sources["mask"] = str(mask_path.relative_to(ws.root))
    return out


def check_priors(ws: Workspace, names: list[str], method_name: str, need_normal: bool,
                 confidence_mode: str | None) -> None:
    """Raise a clear error when a geometric method finds no MVS maps for ``names``
    (``confidence_mode``: the confidence maps it needs, None: none)."""
    found = {"depth": 0, "normal": 0, "confidence": 0}
    for name in names:
        for kind, path in prior_paths(ws, name, confidence_mode or "reprojection").items():
            found[kind] += path is not None
    hint_mvs = "run `mvgnerf mvs` (and `mvgnerf confidence`) first, or train with --method nerf"
    if found["depth"] == 0:
        raise MvgnerfError(
            f"--method {method_name} needs MVS depth maps, but {ws.stereo_dir / 'depth_maps'} has none "
            f"for the {len(names)} training images",
            hint=hint_mvs,
        )
    if need_normal and found["normal"] == 0:
        raise MvgnerfError(
            f"--method {method_name} needs MVS normal maps, but {ws.stereo_dir / 'normal_maps'} has none",
            hint=hint_mvs,
        )
    if confidence_mode is not None and found["confidence"] == 0:
        flag = "" if confidence_mode == "reprojection" else f" --mode {confidence_mode}"
        raise MvgnerfError(
            f"--method {method_name} needs {confidence_mode} confidence maps, but {ws.confidence_dir(confidence_mode)} "
            "has none",
            hint=f"run `mvgnerf confidence WS{flag}` first, or use --method mvg-nerf-noconf",
        )
