"""Cameras, poses and rays: the one convention used throughout mvgnerf.

Conventions
-----------
* Axes are OpenCV/COLMAP: camera x points right, y down, z forward (into the scene).
* Poses are named ``X_from_Y``. ``cam_from_world`` is a ``[3, 4]`` matrix ``[R | t]``
  with ``x_cam = R @ x_world + t``; the camera centre is ``-R.T @ t``.
* Pixel coordinates follow COLMAP: the top-left *corner* of the image is ``(0, 0)``,
  ``u`` grows to the right and ``v`` down, so the centre of the pixel in row ``i``
  and column ``j`` is ``(j + 0.5, i + 0.5)``. Formats whose pixel centres sit on
  integers (projection matrices of DTU and Middlebury) are shifted by +0.5 in their
  reader, and nowhere else.
* Depth is **z-depth** in the camera frame, as COLMAP's depth maps store it, not the
  distance along the ray.
* A ray through pixel ``(u, v)`` starts at the camera centre and has direction
  ``R.T @ K^-1 @ [u, v, 1]``: its camera-frame z component is 1, so the point at
  parameter ``t`` along the ray has z-depth ``t``. ``|d|`` converts ``t`` to a
  Euclidean distance.
* Normals in the camera frame face the camera (``n · x_cam < 0``), as in COLMAP.
* Distortion follows OpenCV: ``(k1, k2, p1, p2, k3)``. Undistorted cameras are
  pinhole (no skew, no distortion), COLMAP's ``PINHOLE`` model.

numpy functions here are float64 and used for I/O and tests; the torch functions
(:func:`generate_rays`, :func:`project_points`, :func:`backproject_depth`) run on the
device and dtype of their inputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from mvgnerf.errors import MvgnerfError

_PYCOLMAP_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


@dataclass(frozen=True)
class Camera:
    """Intrinsics of one camera: a full ``K`` (skew allowed) and OpenCV distortion."""

    width: int
    height: int
    K: np.ndarray  # [3, 3]
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))  # [5] k1 k2 p1 p2 k3

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        dist = np.zeros(5)
        d = np.asarray(self.dist, dtype=np.float64).ravel()
        if d.size > 5:
            raise MvgnerfError(f"at most 5 OpenCV distortion coefficients are supported, got {d.size}")
        dist[: d.size] = d
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        if self.width <= 0 or self.height <= 0:
            raise MvgnerfError(f"camera size must be positive, got {self.width}x{self.height}")

    @staticmethod
    def pinhole(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> "Camera":
        return Camera(width, height, np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]))

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def skew(self) -> float:
        return float(self.K[0, 1])

    @property
    def is_pinhole(self) -> bool:
        return self.skew == 0.0 and not np.any(self.dist)

    def as_pinhole(self) -> "Camera":
        """The same focal lengths, principal point and size without skew or distortion."""
        return Camera.pinhole(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    def resized(self, width: int, height: int) -> "Camera":
        """This camera for the image resized to ``width x height``: ``K' = diag(sx, sy, 1) K``.

        Exact with corner-origin pixels: pixel ``(j + 0.5, i + 0.5)`` of the resized image
        covers image point ``((j + 0.5) / sx, (i + 0.5) / sy)``.
        """
        if (width, height) == (self.width, self.height):
            return self
        if not self.is_pinhole:
            raise MvgnerfError("only undistorted pinhole cameras can be resized")
        K = np.diag([width / self.width, height / self.height, 1.0]) @ self.K
        return Camera(int(width), int(height), K)

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Apply OpenCV distortion to normalised image coordinates ``[N, 2]``."""
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def project(self, x_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points ``[N, 3]`` to pixel coordinates ``[N, 2]`` (with distortion)."""
        x_cam = np.asarray(x_cam, dtype=np.float64).reshape(-1, 3)
        xy = self.distort(x_cam[:, :2] / x_cam[:, 2:3])
        uv1 = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ self.K.T
        return uv1[:, :2]

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "K": self.K.tolist(), "dist": self.dist.tolist()}

    @staticmethod
    def from_dict(d: dict) -> "Camera":
        return Camera(int(d["width"]), int(d["height"]), np.array(d["K"]), np.array(d.get("dist", np.zeros(5))))

    # pycolmap conversion: the one place that knows COLMAP's camera models.
    def to_pycolmap(self, camera_id: int = 1):
        import pycolmap

        if self.skew != 0.0:
            raise MvgnerfError(
                "COLMAP camera models have no skew; undistort the images to a pinhole camera first"
            )
        k1, k2, p1, p2, k3 = self.dist
        base = [self.fx, self.fy, self.cx, self.cy]
        if not np.any(self.dist):
            model, params = "PINHOLE", base
        elif k3 == 0.0:
            model, params = "OPENCV", base + [k1, k2, p1, p2]
        else:
            model, params = "FULL_OPENCV", base + [k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]
        return pycolmap.Camera(
            model=model, width=self.width, height=self.height, params=params, camera_id=camera_id
        )

    @staticmethod
    def from_pycolmap(cam) -> "Camera":
        name = cam.model.name
        p = np.asarray(cam.params, dtype=np.float64)
        if name == "SIMPLE_PINHOLE":
            f, cx, cy = p
            fx = fy = f
            dist = np.zeros(5)
        elif name == "PINHOLE":
            fx, fy, cx, cy = p
            dist = np.zeros(5)
        elif name == "SIMPLE_RADIAL":
            f, cx, cy, k = p
            fx = fy = f
            dist = np.array([k, 0, 0, 0, 0.0])
        elif name == "RADIAL":
            f, cx, cy, k1, k2 = p
            fx = fy = f
            dist = np.array([k1, k2, 0, 0, 0.0])
        elif name == "OPENCV":
            fx, fy, cx, cy, k1, k2, p1, p2 = p
            dist = np.array([k1, k2, p1, p2, 0.0])
        elif name == "FULL_OPENCV" and not np.any(p[9:]):
            fx, fy, cx, cy, k1, k2, p1, p2, k3 = p[:9]
            dist = np.array([k1, k2, p1, p2, k3])
        else:
            raise MvgnerfError(
                f"COLMAP camera model {name} is not supported",
                hint=f"use one of {', '.join(_PYCOLMAP_MODELS)} (FULL_OPENCV without k4..k6)",
            )
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return Camera(int(cam.width), int(cam.height), K, dist)


@dataclass(frozen=True)
class View:
    """One image: its file name (relative to ``images/``), camera and pose."""

    name: str
    camera: Camera
    cam_from_world: np.ndarray  # [3, 4]

    def __post_init__(self) -> None:
        object.__setattr__(self, "cam_from_world", np.asarray(self.cam_from_world, np.float64).reshape(3, 4))

    @property
    def R(self) -> np.ndarray:
        return self.cam_from_world[:, :3]

    @property
    def t(self) -> np.ndarray:
        return self.cam_from_world[:, 3]

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates ``[3]``."""
        return -self.R.T @ self.t

    def project(self, x_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points ``[N, 3]`` to pixels ``[N, 2]`` and z-depths ``[N]``."""
        x_cam = transform_points(self.cam_from_world, x_world)
        return self.camera.project(x_cam), x_cam[:, 2]


def capped_size(width: int, height: int, max_image_size: int) -> tuple[int, int]:
    """``(width, height)`` scaled so that the longest side is at most ``max_image_size``
    (``<= 0``: no cap), rounded as COLMAP's ``max_image_size`` rounds."""
    longest = max(width, height)
    if max_image_size <= 0 or longest <= max_image_size:
        return width, height
    # COLMAP (Bitmap::Rescale callers): float scale, std::round, halves away from zero
    factor = np.float32(max_image_size) / np.float32(longest)
    return tuple(max(1, int(np.floor(float(np.float32(n) * factor) + 0.5))) for n in (width, height))


def resized_view(view: "View", max_image_size: int) -> "View":
    """``view`` with its camera resized to :func:`capped_size` (the same view if it fits)."""
    size = capped_size(view.camera.width, view.camera.height, max_image_size)
    if size == (view.camera.width, view.camera.height):
        return view
    return View(view.name, view.camera.resized(*size), view.cam_from_world)


def invert_rigid(a_from_b: np.ndarray) -> np.ndarray:
    """``[3, 4]`` rigid transform to its inverse ``b_from_a``."""
    R, t = a_from_b[:, :3], a_from_b[:, 3]
    return np.concatenate([R.T, (-R.T @ t)[:, None]], axis=1)


def compose_rigid(a_from_b: np.ndarray, b_from_c: np.ndarray) -> np.ndarray:
    """``a_from_b ∘ b_from_c`` for ``[3, 4]`` rigid transforms."""
    R = a_from_b[:, :3] @ b_from_c[:, :3]
    t = a_from_b[:, :3] @ b_from_c[:, 3] + a_from_b[:, 3]
    return np.concatenate([R, t[:, None]], axis=1)


def transform_points(a_from_b: np.ndarray, x_b: np.ndarray) -> np.ndarray:
    """Apply a ``[3, 4]`` transform to points ``[N, 3]``."""
    x_b = np.asarray(x_b, dtype=np.float64).reshape(-1, 3)
    return x_b @ a_from_b[:, :3].T + a_from_b[:, 3]


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """``cam_from_world`` of a camera at ``eye`` looking at ``target`` (OpenCV axes).

    The camera's -y axis is as close to ``up`` as possible.
    """
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    return np.concatenate([R, (-R @ eye)[:, None]], axis=1)


# --------------------------------------------------------------------------- torch


def pixel_centers(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Pixel-centre coordinates ``[H, W, 2]`` as ``(u, v) = (j + 0.5, i + 0.5)``."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype) + 0.5,
        torch.arange(width, device=device, dtype=dtype) + 0.5,
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1)


def rays_from_pixels(
    uv: torch.Tensor,  # [..., 2]
    K: torch.Tensor,  # [3, 3] pinhole
    cam_from_world: torch.Tensor,  # [3, 4]
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-frame rays through pixel coordinates ``uv`` of a pinhole camera.

    Returns ``origins [..., 3]`` and ``directions [..., 3]``; each direction has
    camera-frame z = 1, so ``origin + t * direction`` has z-depth ``t``.
    """
    K = K.to(uv)
    cam_from_world = cam_from_world.to(uv)
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * (uv[..., 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    d_cam = torch.stack([x, y, torch.ones_like(x)], dim=-1)
    directions = d_cam @ R  # R^T d for row vectors
    origins = (-(R.T @ t)).expand_as(directions)
    return origins, directions


def generate_rays(
    K: torch.Tensor,  # [3, 3]
    cam_from_world: torch.Tensor,  # [3, 4]
    height: int,
    width: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays through every pixel centre, ``origins, directions`` of shape ``[H, W, 3]``.

    Runs on the device and dtype of ``K``.
    """
    uv = pixel_centers(height, width, device=K.device, dtype=K.dtype)
    return rays_from_pixels(uv, K, cam_from_world)


def project_points(
    x_world: torch.Tensor,  # [..., 3]
    K: torch.Tensor,  # [3, 3]
    cam_from_world: torch.Tensor,  # [3, 4]
) -> tuple[torch.Tensor, torch.Tensor]:
    """World points to pixel coordinates ``[..., 2]`` and z-depths ``[...]`` (pinhole)."""
    K = K.to(x_world)
    cam_from_world = cam_from_world.to(x_world)
    x_cam = x_world @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    z = x_cam[..., 2]
    uvw = x_cam @ K.T
    return uvw[..., :2] / z[..., None], z


def backproject_depth(
    depth: torch.Tensor,  # [H, W] z-depth
    K: torch.Tensor,  # [3, 3]
    cam_from_world: torch.Tensor,  # [3, 4]
) -> torch.Tensor:
    """Lift a z-depth map to world points ``[H, W, 3]``."""
    origins, directions = generate_rays(K.to(depth), cam_from_world.to(depth), *depth.shape)
    return origins + directions * depth[..., None]
