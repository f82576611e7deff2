"""Loading one reference image and its sources from a workspace onto a torch device.

Map files follow COLMAP: ``stereo/depth_maps/NAME.KIND.bin`` and
``stereo/normal_maps/NAME.KIND.bin`` with ``NAME`` the image file name including its
extension and ``KIND`` ``photometric`` or ``geometric``. With ``max_image_size`` (as
COLMAP's option of that name) the images are area-averaged so that their longest side
is at most that many pixels, and the maps have that size: map pixel ``(i, j)`` lies at
``(j + 0.5, i + 0.5)`` of the resized camera, :meth:`Camera.resized`.
"""

from __future__ import annotations

import numpy as np
import torch

from mvgnerf.data.arrays import read_array
from mvgnerf.data.camera import View, resized_view
from mvgnerf.data.images import read_image, resize_image
from mvgnerf.data.workspace import MAP_KINDS, Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.mvs.cost import pad_sources
from mvgnerf.mvs.geometry import src_from_ref
from mvgnerf.mvs.patchmatch import ViewSet

KINDS = MAP_KINDS




def gray(rgb: np.ndarray) -> np.ndarray:
    """Rec. 601 luma ``[H, W]`` of an RGB image ``[H, W, 3]`` in ``[0, 1]``."""
    return (rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114).astype(np.float32)


def load_gray(ws: Workspace, view: View, max_image_size: int = 0) -> np.ndarray:
    """The view's image as grey ``[H, W]``, checked against its camera size, then resized
    to the camera of :func:`resized_view` ``(view, max_image_size)``."""
    img = read_image(ws.images_dir / view.name)
    if img.shape[:2] != (view.camera.height, view.camera.width):
        raise MvgnerfError(
            f"images/{view.name} is {img.shape[1]}x{img.shape[0]} but its camera is "
            f"{view.camera.width}x{view.camera.height}",
            hint="the images and sparse/ do not belong together; re-run `mvgnerf sfm`",
        )
    cam = resized_view(view, max_image_size).camera
    return gray(resize_image(img, cam.width, cam.height))


def check_pinhole(view: View) -> None:
    if not view.camera.is_pinhole:
        raise MvgnerfError(
            f"camera of {view.name} has distortion or skew; MVS needs undistorted PINHOLE images",
            hint="run `mvgnerf sfm`, which undistorts the images into the workspace",
        )


def load_viewset(
    ws: Workspace,
    ref: View,
    sources: list[View],
    depth_range: tuple[float, float],
    device: torch.device,
    source_depth_kind: str | None = None,
    max_image_size: int = 0,
) -> ViewSet:
    """Grey images, intrinsics and relative poses at ``max_image_size`` (plus the sources'
    depth maps of ``source_depth_kind`` for the geometric pass; a missing map counts as empty)."""
    for v in (ref, *sources):
        check_pinhole(v)
    f32 = torch.float32
    ref_gray = torch.from_numpy(load_gray(ws, ref, max_image_size)).to(device)
    src, sizes = pad_sources([torch.from_numpy(load_gray(ws, s, max_image_size)).to(device) for s in sources])
    ref, sources = resized_view(ref, max_image_size), [resized_view(s, max_image_size) for s in sources]
    K_src = torch.tensor(np.stack([s.camera.K for s in sources]), dtype=f32, device=device)
    T = torch.tensor(np.stack([src_from_ref(ref, s) for s in sources]), dtype=f32, device=device)
    src_depth = None
    if source_depth_kind is not None:
        maps = []
        for s in sources:
            p = ws.depth_map_path(s.name, source_depth_kind)
            d = read_array(p) if p.exists() else np.zeros((s.camera.height, s.camera.width), np.float32)
            if d.shape != (s.camera.height, s.camera.width):
                raise MvgnerfError(f"{p} is {d.shape[1]}x{d.shape[0]}, its image {s.camera.width}x{s.camera.height}")
            maps.append(torch.from_numpy(np.ascontiguousarray(d)).to(device))
        src_depth, _ = pad_sources(maps)
    return ViewSet(
        ref_gray, torch.tensor(ref.camera.K, dtype=f32, device=device), src, sizes.to(device), K_src, T,
        (float(depth_range[0]), float(depth_range[1])), src_depth,
    )
