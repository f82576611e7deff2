"""Views of a workspace as rays in the NeRF frame, with their colours and priors.

Every ray goes through a pixel centre (COLMAP convention) of a pinhole camera; its
direction has camera-frame z = 1 (``rays_from_pixels`` with ``cam_from_nerf``), so the
ray parameter is the NeRF-frame z-depth. Prior depths are converted to NeRF units
(``scale`` times the world z-depth); prior normals stay in the camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mvgnerf.data.camera import View, rays_from_pixels, pixel_centers
from mvgnerf.data.images import read_image
from mvgnerf.data.normalization import Normalization
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.nerf.priors import load_priors


@dataclass
class ViewRays:
    """One view: camera, pose in the NeRF frame and, when loaded, its pixels."""

    name: str
    K: torch.Tensor  # [3, 3]
    cam_from_nerf: torch.Tensor  # [3, 4]
    height: int
    width: int
    rgb: torch.Tensor | None = None  # [H, W, 3]

    def rays(self, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``origins, directions`` ``[H*W, 3]`` (row-major pixel order)."""
        uv = pixel_centers(self.height, self.width).reshape(-1, 2)
        o, d = rays_from_pixels(uv, self.K, self.cam_from_nerf)
        return o.contiguous().to(device), d.to(device)


def view_rays(view: View, norm: Normalization, with_image: bool, ws: Workspace | None = None) -> ViewRays:
    cam = view.camera
    if not cam.is_pinhole:
        raise MvgnerfError(
            f"view {view.name} has a distorted camera; the NeRF needs undistorted pinhole images",
            hint="run `mvgnerf sfm` (it undistorts the workspace)",
        )
    K = torch.tensor(cam.K, dtype=torch.float32)
    c2n = torch.tensor(norm.cam_from_nerf(view.cam_from_world), dtype=torch.float32)
    rgb = None
    if with_image:
        img = read_image(ws.images_dir / view.name)
        if img.shape[:2] != (cam.height, cam.width):
            raise MvgnerfError(
                f"image {view.name} is {img.shape[1]}x{img.shape[0]} but its camera is {cam.width}x{cam.height}"
            )
        rgb = torch.from_numpy(img)
    return ViewRays(view.name, K, c2n, cam.height, cam.width, rgb)


@dataclass
class RayBank:
    """All training rays, flattened: ``[M, ...]`` tensors and per-view rotations."""

    origins: torch.Tensor  # [M, 3]
    directions: torch.Tensor  # [M, 3]
    rgb: torch.Tensor  # [M, 3]
    depth: torch.Tensor  # [M] NeRF units, 0 = no prior
    normal: torch.Tensor  # [M, 3] camera frame
    confidence: torch.Tensor  # [M]
    view: torch.Tensor  # [M] long
    rotations: torch.Tensor  # [V, 3, 3] cam_from_nerf rotations

    def __len__(self) -> int:
        return self.origins.shape[0]

    def batch(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        return {
            "origins": self.origins[idx],
            "directions": self.directions[idx],
            "rgb": self.rgb[idx],
            "depth": self.depth[idx],
            "normal": self.normal[idx],
            "confidence": self.confidence[idx],
            "R_cam": self.rotations[self.view[idx]],
        }

    def to(self, device) -> "RayBank":
        return RayBank(*(getattr(self, f).to(device) for f in self.__dataclass_fields__))


def view_maps(
    values: torch.Tensor,  # [M] per ray of a RayBank, its views' pixels in row-major order
    view: torch.Tensor,  # [M] long
    sizes: list[tuple[int, int]],  # (height, width) per view
) -> torch.Tensor:  # [V, H, W], H, W the largest; zero outside a smaller view
    out = torch.zeros(len(sizes), max(h for h, _ in sizes), max(w for _, w in sizes), dtype=values.dtype)
    for v, (h, w) in enumerate(sizes):
        out[v, :h, :w] = values[view == v].reshape(h, w)
    return out


def build_ray_bank(ws: Workspace, views: list[View], norm: Normalization, priors: bool,
                   confidence_mode: str = "reprojection") -> tuple[RayBank, dict]:
    """Rays of ``views`` with colours and (if ``priors``) MVS priors, the confidence maps of
    ``confidence_mode``; plus statistics."""
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in ("o", "d", "rgb", "depth", "normal", "conf", "view")}
    rotations, stats = [], {"rays": 0, "rays_with_depth": 0, "rays_with_normal": 0, "conf_nonbinary": 0, "conf_values": 0}
    for v_idx, view in enumerate(views):
        vr = view_rays(view, norm, True, ws)
        o, d = vr.rays()
        n = o.shape[0]
        depth = torch.zeros(n)
        normal = torch.zeros(n, 3)
        conf = torch.zeros(n)
        if priors:
            p = load_priors(ws, view.name, (vr.height, vr.width), confidence_mode)
            if p.depth is not None:
                depth = torch.from_numpy(p.depth).reshape(-1) * norm.scale
            if p.normal is not None:
                normal = torch.from_numpy(p.normal).reshape(-1, 3)
            has_normal = normal.norm(dim=-1) > 0.5
            # a ray needs both a depth and a normal to be usable by mvg-nerf; depth 0 means none
            if p.confidence is not None:
                conf = torch.from_numpy(p.confidence).reshape(-1).clamp(0, 1)
                stats["conf_values"] += int((depth > 0).sum())
                stats["conf_nonbinary"] += int(((conf > 0) & (conf < 1) & (depth > 0)).sum())
            else:
                conf = torch.ones(n)
            stats["rays_with_depth"] += int((depth > 0).sum())
            stats["rays_with_normal"] += int(((depth > 0) & has_normal).sum())
        parts["o"].append(o)
        parts["d"].append(d)
        parts["rgb"].append(vr.rgb.reshape(-1, 3))
        parts["depth"].append(depth)
        parts["normal"].append(normal)
        parts["conf"].append(conf)
        parts["view"].append(torch.full((n,), v_idx, dtype=torch.long))
        rotations.append(vr.cam_from_nerf[:, :3])
        stats["rays"] += n
    bank = RayBank(
        torch.cat(parts["o"]), torch.cat(parts["d"]), torch.cat(parts["rgb"]), torch.cat(parts["depth"]),
        torch.cat(parts["normal"]), torch.cat(parts["conf"]), torch.cat(parts["view"]), torch.stack(rotations),
    )
    return bank, stats


def resize_view(vr: ViewRays, factor: int) -> ViewRays:
    """The same view at 1/``factor`` resolution (box-filtered image, scaled intrinsics)."""
    if factor <= 1:
        return vr
    h, w = vr.height // factor, vr.width // factor
    K = vr.K.clone()
    K[:2] /= factor
    rgb = None
    if vr.rgb is not None:
        rgb = vr.rgb[: h * factor, : w * factor].reshape(h, factor, w, factor, 3).mean(dim=(1, 3))
    return ViewRays(vr.name, K, vr.cam_from_nerf, h, w, rgb)


def orbit_path(views: list[View], norm: Normalization, frames: int) -> list[np.ndarray]:
    """``cam_from_world`` poses at the cameras' mean distance and height around the scene
    centre, looking at it (the scene's up: the mean camera -y axis): a full circle when
    the cameras go all around, else the arc they span (a front-facing capture has
    nothing to show behind the scene)."""
    from mvgnerf.data.camera import look_at

    centers = np.stack([v.center for v in views])
    target = norm.center
    up = -np.mean([v.R[1] for v in views], axis=0)
    up /= np.linalg.norm(up)
    rel = centers - target
    height = float(np.mean(rel @ up))
    horiz = rel - np.outer(rel @ up, up)
    radius = float(np.mean(np.linalg.norm(horiz, axis=1)))
    a = horiz[0] / max(np.linalg.norm(horiz[0]), 1e-9)
    b = np.cross(up, a)
    azimuth = np.sort(np.arctan2(horiz @ b, horiz @ a) % (2 * np.pi))
    gaps = np.diff(np.concatenate([azimuth, azimuth[:1] + 2 * np.pi]))
    widest = int(np.argmax(gaps))
    if gaps[widest] > np.pi / 2:  # an arc: from the end of the widest gap round to its start
        start, span = azimuth[(widest + 1) % len(azimuth)], 2 * np.pi - gaps[widest]
        angles = start + span * np.arange(frames) / max(frames - 1, 1)
    else:
        angles = 2 * np.pi * np.arange(frames) / max(frames, 1)
    poses = []
    for phi in angles:
        eye = target + height * up + radius * (np.cos(phi) * a + np.sin(phi) * b)
        poses.append(look_at(eye, target, up))
    return poses
