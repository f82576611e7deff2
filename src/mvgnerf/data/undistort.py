"""Undistortion to pinhole cameras, and writing a pinhole workspace from posed photos.

Conventions
-----------
* Pixels follow COLMAP (:mod:`mvgnerf.data.camera`): the centre of pixel ``(i, j)`` is
  ``(u, v) = (j + 0.5, i + 0.5)``.
* Resampling uses torch ``grid_sample`` with ``align_corners=False``, whose pixel
  convention is COLMAP's: a normalised coordinate ``g = 2 u / W - 1`` lands on pixel
  coordinate ``u`` exactly (``g = -1`` is the left edge of the image, ``+1`` the
  right). It runs in float64 so that sampling at pixel centres is exact.
* Samples are bilinear; a sample inside the image rectangle ``[0, W] x [0, H]`` but
  beyond the outermost pixel centres takes the edge pixel's value, and a sample
  outside the rectangle is 0 (black).
* Each target pixel centre is a ray through the (pinhole) target camera, projected
  with the source camera (:meth:`Camera.project`: skew and OpenCV distortion).
* Downscaling to ``max_image_size`` (longest side) rounds the size and scales ``K``
  by ``s_x = new_w / w`` and ``s_y = new_h / h`` (with COLMAP's convention scaling
  the image by ``s`` maps ``u -> s u``, so ``fx, skew, cx`` scale by ``s_x`` and
  ``fy, cy`` by ``s_y``); images are resized with an anti-aliased bilinear filter of
  the same pixel convention (``torch.nn.functional.interpolate``).

Output names: an image that needs no resampling (pinhole camera, no resize) and has no
alpha is copied byte for byte under its own name. A resampled image, or one with alpha,
is re-encoded as 8-bit RGB PNG and its extension becomes ``.png`` (``0001.jpg`` ->
``0001.png``); if that would collide with another name, the old extension is kept in
front (``0001.jpg.png``).

Alpha and masks: an image with an alpha channel is composited over the chosen
background (:func:`mvgnerf.data.images.composite`) before it is resampled (the blend
is linear in the premultiplied colour, so this equals resampling first), and its alpha,
resampled the same way, gives the mask ``masks/NAME.png``: foreground where it is
above :data:`~mvgnerf.data.images.FOREGROUND_ALPHA`. A source's own mask file
(:attr:`PosedImages.masks`) is resampled as a 0/1 image and thresholded at 0.5, and
wins over the alpha.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from mvgnerf.data.atomic import atomic_directory
from mvgnerf.data.camera import Camera, View
from mvgnerf.data.colmap import SparsePoints, write_model
from mvgnerf.data.images import FOREGROUND_ALPHA, composite, encode_png, has_alpha, read_mask, read_rgba
from mvgnerf.data.readers.base import PosedImages, closest_rigid, image_size
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError


def same_camera(a: Camera, b: Camera) -> bool:
    return (a.width, a.height) == (b.width, b.height) and np.array_equal(a.K, b.K) and np.array_equal(a.dist, b.dist)


def scale_camera(camera: Camera, width: int, height: int) -> Camera:
    """The camera of the image resized to ``width x height`` (COLMAP pixel convention)."""
    S = np.diag([width / camera.width, height / camera.height, 1.0])
    return Camera(width, height, S @ camera.K, camera.dist)


def fit_size(width: int, height: int, max_image_size: int | None) -> tuple[int, int]:
    """The size with the longest side at most ``max_image_size`` (never upscaled)."""
    if max_image_size is None or max(width, height) <= max_image_size:
        return width, height
    if max_image_size < 1:
        raise MvgnerfError(f"max_image_size must be positive, got {max_image_size}")
    s = max_image_size / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def pinhole_rays(camera: Camera) -> np.ndarray:
    """Camera-frame rays ``[H, W, 3]`` (z = 1) through every pixel centre of a pinhole camera."""
    if not camera.is_pinhole:
        raise MvgnerfError("the target camera of undistortion must be pinhole (no skew, no distortion)")
    u = (np.arange(camera.width) + 0.5 - camera.cx) / camera.fx  # [W]
    v = (np.arange(camera.height) + 0.5 - camera.cy) / camera.fy  # [H]
    x, y = np.meshgrid(u, v)  # [H, W]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def sample_image(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image [H, W, C]`` at pixel coordinates ``uv [h, w, 2]`` -> ``[h, w, C]``.

    ``uv`` is in COLMAP's convention; samples outside ``[0, W] x [0, H]`` are 0.
    """
    H, W = image.shape[:2]
    src = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float64))
    src = src.reshape(H, W, -1).permute(2, 0, 1)[None]  # [1, C, H, W]
    grid = torch.from_numpy(np.ascontiguousarray(uv, dtype=np.float64))  # [h, w, 2]
    grid = grid / torch.tensor([W, H], dtype=torch.float64) * 2.0 - 1.0  # align_corners=False
    out = F.grid_sample(src, grid[None], mode="bilinear", padding_mode="border", align_corners=False)
    out = out[0].permute(1, 2, 0).numpy()  # [h, w, C]
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= W) & (uv[..., 1] >= 0) & (uv[..., 1] <= H)  # [h, w]
    out = out * inside[..., None]
    return out.reshape(uv.shape[:2] + image.shape[2:]).astype(image.dtype, copy=False)


def undistort_image(
    image: np.ndarray,  # [H, W, C] float32
    camera: Camera,
    target: Camera | None = None,
) -> tuple[np.ndarray, Camera]:
    """Resample ``image`` seen by ``camera`` into the pinhole ``target`` camera.

    ``target`` defaults to ``camera.as_pinhole()`` (same ``fx, fy, cx, cy`` and size,
    no skew or distortion). Returns the image ``[h, w, C]`` and the target camera.
    Samples are bilinear with no prefilter: to shrink, undistort at full size and
    then :func:`resize_image`.
    """
    image = np.asarray(image)
    target = camera.as_pinhole() if target is None else target
    if image.shape[:2] != (camera.height, camera.width):
        raise MvgnerfError(
            f"image of size {image.shape[1]}x{image.shape[0]} does not match its camera "
            f"({camera.width}x{camera.height})"
        )
    if same_camera(camera, target) and camera.is_pinhole:
        return image.copy(), target  # nothing to do; resampling would give the same image
    rays = pinhole_rays(target)  # [h, w, 3]
    uv = camera.project(rays.reshape(-1, 3)).reshape(rays.shape[:2] + (2,))  # [h, w, 2]
    return sample_image(image, uv), target


def resize_image(image: np.ndarray, camera: Camera, width: int, height: int) -> tuple[np.ndarray, Camera]:
    """Anti-aliased resize of ``image [H, W, C]`` to ``[height, width, C]`` with its scaled camera."""
    if (width, height) == (camera.width, camera.height):
        return image, camera
    src = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float64))
    src = src.reshape(image.shape[0], image.shape[1], -1).permute(2, 0, 1)[None]  # [1, C, H, W]
    antialias = width < camera.width or height < camera.height
    out = F.interpolate(src, size=(height, width), mode="bilinear", align_corners=False, antialias=antialias)
    out = out[0].permute(1, 2, 0).numpy().reshape((height, width) + image.shape[2:])
    return out.astype(image.dtype, copy=False), scale_camera(camera, width, height)


def undistort_points(uv: np.ndarray, camera: Camera, target: Camera | None = None) -> np.ndarray:
    """Pixels ``[N, 2]`` of ``camera`` to the pixels ``[N, 2]`` of the same rays in ``target``.

    Inverts the OpenCV distortion by fixed-point iteration (as ``cv2.undistortPoints``),
    which converges for the moderate distortion of real lenses.
    """
    target = camera.as_pinhole() if target is None else target
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    K = camera.K
    yd = (uv[:, 1] - K[1, 2]) / K[1, 1]
    xd = (uv[:, 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]  # skew: u = fx x + s y + cx
    k1, k2, p1, p2, k3 = camera.dist
    x, y = xd.copy(), yd.copy()
    for _ in range(100 if np.any(camera.dist) else 0):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        x, y = (
            (xd - (2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x))) / radial,
            (yd - (p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y)) / radial,
        )
    return target.project(np.stack([x, y, np.ones_like(x)], axis=-1))


# ----------------------------------------------------------------------- workspace


def _needs_resampling(view: View, size: tuple[int, int]) -> bool:
    return not view.camera.is_pinhole or size != (view.camera.width, view.camera.height)


def output_names(names: list[str], resampled: list[bool]) -> list[str]:
    """Workspace names: kept when copied, ``.png`` when re-encoded; unique (see module doc)."""
    wanted = [Path(n).with_suffix(".png").as_posix() if r else n for n, r in zip(names, resampled)]
    counts: dict[str, int] = {}
    for w in wanted:
        counts[w] = counts.get(w, 0) + 1
    taken = set(names)
    out = [n + ".png" if w != n and (counts[w] > 1 or w in taken) else w for n, w in zip(names, wanted)]
    if len(set(out)) != len(out):
        raise MvgnerfError("undistorted image names would not be unique", hint="rename the source images")
    return out


@dataclass
class WrittenImages:
    """What :func:`write_workspace_images` wrote: the pinhole views (in the order of the
    posed views), and the workspace names whose alpha was composited and that got a mask."""

    views: list[View]
    composited: tuple[str, ...]
    masks: tuple[str, ...]


def _source_mask(path: Path, cam: Camera) -> np.ndarray:
    """A source mask file as float ``[H, W]`` 0/1, checked against its camera's size."""
    mask = read_mask(path)
    if mask.shape != (cam.height, cam.width):
        raise MvgnerfError(f"mask {path} is {mask.shape[1]}x{mask.shape[0]}, its image {cam.width}x{cam.height}",
                           hint="a mask must have its image's size; fix or remove the mask")
    return mask.astype(np.float32)


def _write_one(view: View, src: Path, dst: Path, size: tuple[int, int], resample: bool,
               background: str, mask_src: Path | None, mask_dst: Path) -> tuple[Camera, bool, bool]:
    """Write one workspace image (and its mask); returns its pinhole camera, whether
    alpha was composited and whether a mask was written."""
    cam = view.camera
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not resample:  # no alpha either (it re-encodes): a copy
        w, h = image_size(src)
        if (w, h) != (cam.width, cam.height):
            raise MvgnerfError(f"image {src} is {w}x{h}, its camera {cam.width}x{cam.height}")
        shutil.copyfile(src, dst)
        if mask_src is not None:
            mask_dst.parent.mkdir(parents=True, exist_ok=True)
            mask_dst.write_bytes(encode_png(_source_mask(mask_src, cam) > 0.5))
        return cam, False, mask_src is not None
    rgb, alpha = read_rgba(src)  # [H, W, 3], [H, W] or None
    if rgb.shape[:2] != (cam.height, cam.width):
        raise MvgnerfError(
            f"image {src} is {rgb.shape[1]}x{rgb.shape[0]}, its camera {cam.width}x{cam.height}",
            hint="the poses do not belong to these images, or the images were resized after calibration",
        )
    planes = [composite(rgb, alpha, background) if alpha is not None else rgb]
    if mask_src is not None:
        planes.append(_source_mask(mask_src, cam)[..., None])
    elif alpha is not None:
        planes.append(alpha[..., None])
    image, pinhole = undistort_image(np.concatenate(planes, axis=-1), cam)  # resampled together
    image, pinhole = resize_image(image, pinhole, *size)
    dst.write_bytes(encode_png(image[..., :3]))
    if image.shape[-1] > 3:
        level = 0.5 if mask_src is not None else FOREGROUND_ALPHA
        mask_dst.parent.mkdir(parents=True, exist_ok=True)
        mask_dst.write_bytes(encode_png(image[..., 3] > level))
    return pinhole, alpha is not None, image.shape[-1] > 3


def _map_points(points: SparsePoints | None, old: list[View], new: list[View]) -> SparsePoints | None:
    """Sparse points with their track pixels moved into the undistorted cameras."""
    if points is None:
        return None
    obs = [(k, j, vi, u, v) for k, track in enumerate(points.tracks) for j, (vi, u, v) in enumerate(track)]
    if not obs:
        return SparsePoints(points.xyz, points.rgb, [list(t) for t in points.tracks])
    table = np.array(obs, dtype=np.float64)  # [M, 5]: point, slot, view, u, v
    uv = table[:, 3:5].copy()  # [M, 2]
    for vi in np.unique(table[:, 2]).astype(int):
        sel = table[:, 2] == vi
        uv[sel] = undistort_points(table[sel, 3:5], old[vi].camera, new[vi].camera)
    tracks = [list(t) for t in points.tracks]
    for (k, j, vi, _, _), (u, v) in zip(obs, uv):
        tracks[k][j] = (vi, float(u), float(v))
    return SparsePoints(points.xyz, points.rgb, tracks)


def write_workspace_images(
    posed: PosedImages, workspace_root: str | os.PathLike, max_image_size: int | None = None,
    background: str = "black",
) -> WrittenImages:
    """Write ``WS/images/`` (pinhole images, alpha composited over ``background``),
    ``WS/masks/`` (where an image has alpha or the source a mask; absent otherwise)
    and ``WS/sparse/`` (PINHOLE COLMAP model).

    The folders are built beside their destination and swapped in when complete,
    so a failure leaves any previous ones untouched. Poses are made exactly rigid
    (:func:`~mvgnerf.data.readers.base.closest_rigid`; sources round them).
    """
    if not posed.views:
        raise MvgnerfError(f"no posed images to write ({posed.format})")
    ws = Workspace(workspace_root)
    sizes = [fit_size(v.camera.width, v.camera.height, max_image_size) for v in posed.views]
    resample = [_needs_resampling(v, s) or has_alpha(posed.image_paths[v.name]) for v, s in zip(posed.views, sizes)]
    names = output_names([v.name for v in posed.views], resample)
    new_views, composited, masked = [], [], []
    with atomic_directory(ws.images_dir) as tmp_images, atomic_directory(ws.sparse_dir) as tmp_sparse, \
            atomic_directory(ws.masks_dir) as tmp_masks:
        jobs = zip(posed.views, names, sizes, resample)
        for view, name, size, r in tqdm(jobs, total=len(names), desc="undistort", unit="image", disable=None):
            cam, blended, mask = _write_one(view, posed.image_paths[view.name], tmp_images / name, size, r,
                                            background, posed.masks.get(view.name), tmp_masks / f"{name}.png")
            new_views.append(View(name, cam, closest_rigid(view.cam_from_world)))
            composited += [name] if blended else []
            masked += [name] if mask else []
        write_model(tmp_sparse, new_views, _map_points(posed.points, posed.views, new_views))
    if not masked:
        ws.masks_dir.rmdir()  # no masks: no folder (later stages test for it)
    return WrittenImages(new_views, tuple(composited), tuple(masked))


def undistort_to_workspace(
    posed: PosedImages, workspace_root: str | os.PathLike, max_image_size: int | None = None,
    background: str = "black",
) -> list[View]:
    """:func:`write_workspace_images`, returning only the pinhole views as written, in
    the order of ``posed.views``."""
    return write_workspace_images(posed, workspace_root, max_image_size, background).views
