"""Ray-cast rendering of a :class:`SceneSpec` with exact depth, normals and masks.

Primary rays are cast with embree (through trimesh) to find the hit triangle; the hit
distance is then recomputed in float64 against that triangle (Möller–Trumbore), so
depth is exact for the mesh rather than embree's float32.

Shading is Lambertian plus Blinn-Phong highlights, hard shadows from one directional
light, and a mirror term that reflects a procedural environment: the last two depend
on the view, which is what makes the shiny objects hard for MVS. Colour is averaged
over ``ss x ss`` sub-pixel rays; depth, normal and object id come from the ray through
the pixel centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import trimesh

from mvgnerf.data.camera import Camera, generate_rays, rays_from_pixels
from mvgnerf.scenes.objects import Material, SceneSpec

try:  # embree is much faster; trimesh's pure-python intersector is the fallback
    from trimesh.ray.ray_pyembree import RayMeshIntersector as _Intersector
except ImportError:  # pragma: no cover - depends on the platform
    from trimesh.ray.ray_triangle import RayMeshIntersector as _Intersector


@dataclass
class Buffers:
    """One rendered view."""

    rgb: np.ndarray  # [H, W, 3] float32 in [0, 1]
    depth: np.ndarray  # [H, W] float32 z-depth, 0 where no surface
    normal: np.ndarray  # [H, W, 3] float32 camera-frame normal facing the camera, 0 where none
    object_id: np.ndarray  # [H, W] uint8, 0 = background (sky), see SceneSpec.object_ids


class SceneMesh:
    """The union of a scene's meshes with per-face object ids, ready for ray casting."""

    def __init__(self, spec: SceneSpec) -> None:
        # Split vertices at creases so smooth shading keeps box edges sharp.
        meshes = [o.mesh.smooth_shaded for o in spec.objects]
        self.mesh = trimesh.util.concatenate(meshes)
        self.face_object = np.concatenate(
            [np.full(len(m.faces), i + 1, dtype=np.uint8) for i, m in enumerate(meshes)]
        )
        self.materials = [o.material for o in spec.objects]
        self.triangles = np.asarray(self.mesh.triangles, dtype=np.float64)  # [F, 3, 3]
        self.face_normals = np.asarray(self.mesh.face_normals, dtype=np.float64)  # [F, 3]
        self.vertex_normals = np.asarray(self.mesh.vertex_normals, dtype=np.float64)
        self.faces = np.asarray(self.mesh.faces)
        self.intersector = _Intersector(self.mesh)
        self.light_dir = spec.light_dir / np.linalg.norm(spec.light_dir)
        self.background = spec.background

    def environment(self, d: np.ndarray) -> np.ndarray:
        """Colour ``[N, 3]`` seen along unit directions ``[N, 3]`` that meet no surface."""
        if self.background is None:
            return environment(d)
        return np.broadcast_to(np.asarray(self.background, dtype=np.float64), d.shape).copy()

    def first_hit(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hit triangle per ray (-1 for a miss), float64 ray parameter ``t`` and barycentrics.

        ``origins``, ``dirs``: ``[N, 3]``; ``t`` is in units of ``|dirs|``.
        """
        n = len(origins)
        tri = np.full(n, -1, dtype=np.int64)
        hit_tri, hit_ray = self.intersector.intersects_id(origins, dirs, multiple_hits=False)[:2]
        tri[hit_ray] = hit_tri
        t = np.zeros(n)
        bary = np.zeros((n, 2))
        ok = tri >= 0
        t[ok], bary[ok] = _ray_triangle(origins[ok], dirs[ok], self.triangles[tri[ok]])
        return tri, t, bary

    def occluded(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        if len(origins) == 0:
            return np.zeros(0, dtype=bool)
        return np.asarray(self.intersector.intersects_any(origins, dirs), dtype=bool)


def _ray_triangle(o: np.ndarray, d: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Möller–Trumbore in float64 for rays known to hit their triangle ``[N, 3, 3]``."""
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    inv = 1.0 / np.where(np.abs(det) < 1e-300, 1e-300, det)
    s = o - v0
    b1 = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    b2 = np.einsum("ij,ij->i", d, q) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    return t, np.stack([b1, b2], axis=1)


# textures ------------------------------------------------------------------------


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic value in [0, 1) per integer lattice point (splitmix64 finaliser)."""
    with np.errstate(over="ignore"):
        h = (
            ix.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
            ^ iy.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
            ^ iz.astype(np.uint64) * np.uint64(0x165667B19E3779F9)
            ^ np.uint64(seed * 0x27D4EB2F165667C5 % 2**64)
        )
        h ^= h >> np.uint64(30)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(27)
        h *= np.uint64(0x94D049BB133111EB)
        h ^= h >> np.uint64(31)
    return (h >> np.uint64(11)).astype(np.float64) / float(2**53)


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 3-D value noise in [0, 1] at points ``[N, 3]`` (lattice spacing 1)."""
    i = np.floor(p)
    f = p - i
    w = f * f * (3.0 - 2.0 * f)
    i = i.astype(np.int64)
    out = np.zeros(len(p))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                weight = (
                    (w[:, 0] if dx else 1 - w[:, 0])
                    * (w[:, 1] if dy else 1 - w[:, 1])
                    * (w[:, 2] if dz else 1 - w[:, 2])
                )
                out += weight * _hash01(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return out


def albedo(material: Material, x: np.ndarray) -> np.ndarray:
    """Solid-texture colour ``[N, 3]`` at world points ``[N, 3]``.

    Five octaves of value noise (persistence 0.7, so fine detail keeps contrast for
    MVS) blend the two colours; a second noise field modulates brightness by
    ``±0.3 contrast``.
    """
    a = np.asarray(material.color_a)
    if not material.textured:
        return np.broadcast_to(a, (len(x), 3)).copy()
    b = np.asarray(material.color_b)
    s = np.zeros(len(x))
    amp, total = 1.0, 0.0
    for octave in range(5):
        s += amp * value_noise(x * material.texture_scale * 2.0**octave, material.seed * 7 + octave)
        total += amp
        amp *= 0.7
    s = np.clip((s / total - 0.5) * 3.0 + 0.5, 0.0, 1.0)  # stretch contrast
    c = material.contrast
    shade = (1.0 - 0.3 * c) + 0.6 * c * value_noise(x * material.texture_scale * 4.0 + 17.0, material.seed * 7 + 5)
    return (a + (b - a) * s[:, None]) * shade[:, None]


def environment(d: np.ndarray) -> np.ndarray:
    """Sky and reflected environment by direction ``[N, 3]`` (unit): a gradient with bands."""
    z = np.clip(d[:, 2], -1.0, 1.0)
    azimuth = np.arctan2(d[:, 1], d[:, 0])
    sky = np.array([0.55, 0.70, 0.95]) * (0.6 + 0.4 * z[:, None])
    horizon = np.array([0.90, 0.85, 0.75])
    floor = np.array([0.30, 0.25, 0.20])
    c = np.where(z[:, None] > 0, sky + horizon * np.exp(-8.0 * z)[:, None] * 0.4, floor)
    bands = 0.5 + 0.5 * np.sign(np.sin(6.0 * azimuth) * np.cos(9.0 * z))
    return np.clip(c * (0.75 + 0.35 * bands[:, None]), 0.0, 1.0)


def shade(scene: SceneMesh, origins: np.ndarray, dirs: np.ndarray, shadows: bool = True) -> np.ndarray:
    """Colour ``[N, 3]`` of rays ``[N, 3]``."""
    tri, t, bary = scene.first_hit(origins, dirs)
    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    rgb = scene.environment(unit)
    hit = np.nonzero(tri >= 0)[0]
    if len(hit) == 0:
        return rgb
    f = tri[hit]
    x = origins[hit] + t[hit, None] * dirs[hit]
    vn = scene.vertex_normals[scene.faces[f]]  # [M, 3, 3] smooth shading normals
    b1, b2 = bary[hit, 0:1], bary[hit, 1:2]
    n = (1 - b1 - b2) * vn[:, 0] + b1 * vn[:, 1] + b2 * vn[:, 2]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    v = -unit[hit]
    n = np.where((np.einsum("ij,ij->i", n, v) < 0)[:, None], -n, n)  # two-sided
    lit = np.ones(len(hit))
    if shadows:
        lit = 1.0 - scene.occluded(x + 1e-4 * n, np.broadcast_to(scene.light_dir, x.shape)).astype(np.float64)
    ndotl = np.clip(n @ scene.light_dir, 0.0, None) * lit
    h = scene.light_dir + v
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    ndoth = np.clip(np.einsum("ij,ij->i", n, h), 0.0, None)
    obj = scene.face_object[f] - 1
    out = np.empty((len(hit), 3))
    for k in np.unique(obj):
        sel = obj == k
        m = scene.materials[k]
        diffuse = albedo(m, x[sel]) * (0.25 + 0.85 * ndotl[sel, None])
        spec = m.specular * (ndoth[sel] ** m.shininess) * lit[sel]
        c = diffuse + spec[:, None]
        if m.mirror > 0:
            r = -v[sel] + 2.0 * np.einsum("ij,ij->i", n[sel], v[sel])[:, None] * n[sel]
            c = (1.0 - m.mirror) * c + m.mirror * scene.environment(r)
        out[sel] = c
    rgb[hit] = out
    return np.clip(rgb, 0.0, 1.0)


def render_view(
    scene: SceneMesh, camera: Camera, cam_from_world: np.ndarray, ss: int = 2, shadows: bool = True
) -> Buffers:
    """Render one pinhole view with ``ss x ss`` supersampling of the colour."""
    if not camera.is_pinhole:
        raise ValueError("the synthetic renderer takes undistorted pinhole cameras")
    H, W = camera.height, camera.width
    K = torch.from_numpy(camera.K)
    pose = torch.from_numpy(cam_from_world)
    o, d = (a.reshape(-1, 3).numpy() for a in generate_rays(K, pose, H, W))
    tri, t, _ = scene.first_hit(o, d)
    hit = tri >= 0
    depth = np.where(hit, t, 0.0)  # |d_cam.z| = 1, so t is z-depth
    normal = np.zeros((H * W, 3))
    n_world = scene.face_normals[tri[hit]]
    n_cam = n_world @ cam_from_world[:, :3].T
    n_cam = np.where((np.einsum("ij,ij->i", n_cam, d[hit] @ cam_from_world[:, :3].T) > 0)[:, None], -n_cam, n_cam)
    normal[hit] = n_cam
    object_id = np.where(hit, scene.face_object[np.maximum(tri, 0)], 0).astype(np.uint8)

    # colour: sub-pixel offsets in (0, 1) of each pixel, averaged
    offsets = (np.arange(ss) + 0.5) / ss
    rgb = np.zeros((H * W, 3))
    base = np.stack(np.meshgrid(np.arange(W), np.arange(H), indexing="xy"), -1).reshape(-1, 2).astype(np.float64)
    for oy in offsets:
        for ox in offsets:
            uv = torch.from_numpy(base + [ox, oy])
            so, sd = (a.numpy() for a in rays_from_pixels(uv, K, pose))
            rgb += shade(scene, so, sd, shadows)
    rgb /= ss * ss
    return Buffers(
        rgb.reshape(H, W, 3).astype(np.float32),
        depth.reshape(H, W).astype(np.float32),
        normal.reshape(H, W, 3).astype(np.float32),
        object_id.reshape(H, W),
    )
