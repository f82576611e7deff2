"""Fixtures of the MVS tests: analytic textured planes with exact depth, and a small scene.

The analytic scenes are rendered here, independently of the code under test: a plane
``n · X = -d`` in the reference camera frame (= world) with a band-limited random
texture, seen by a few cameras; every pixel's depth and normal are known exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from mvgnerf.data.camera import look_at
from mvgnerf.mvs.patchmatch import PatchMatchOptions


@dataclass
class PlaneScene:
    K: np.ndarray  # [3, 3] shared intrinsics
    poses: list[np.ndarray]  # cam_from_world [3, 4]; poses[0] is the reference (identity)
    images: list[np.ndarray]  # grey [H, W]
    normal: np.ndarray  # [3] plane normal in the reference frame, facing it
    d: float  # plane: normal · X = -d
    depth: np.ndarray  # [H, W] exact reference z-depth

    def viewset(self, depth_range=(1.0, 4.0), src_depth: list[np.ndarray] | None = None):
        from mvgnerf.mvs.cost import pad_sources
        from mvgnerf.mvs.patchmatch import ViewSet

        f32 = torch.float32
        src, sizes = pad_sources([torch.from_numpy(im.astype(np.float32)) for im in self.images[1:]])
        T = np.stack([p for p in self.poses[1:]])  # the reference frame is the world frame
        sd = None
        if src_depth is not None:
            sd, _ = pad_sources([torch.from_numpy(x.astype(np.float32)) for x in src_depth])
        return ViewSet(
            torch.from_numpy(self.images[0].astype(np.float32)), torch.tensor(self.K, dtype=f32), src, sizes,
            torch.tensor(np.stack([self.K] * len(T)), dtype=f32), torch.tensor(T, dtype=f32), depth_range, sd,
        )


def texture(xy: np.ndarray, seed: int = 3, count: int = 40, fmin: float = 1.0, fmax: float = 4.0) -> np.ndarray:
    """Band-limited random texture in ``[0, 1]``: a sum of sinusoids of random direction."""
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0, np.pi, count)
    freq = rng.uniform(fmin, fmax, count) * 2 * np.pi
    phase = rng.uniform(0, 2 * np.pi, count)
    k = np.stack([np.cos(ang), np.sin(ang)], 1) * freq[:, None]  # [count, 2]
    s = np.sin(xy @ k.T + phase).sum(-1) / np.sqrt(count / 2.0)
    return 1.0 / (1.0 + np.exp(-1.5 * s))


def render_plane(K, cam_from_world, H, W, normal, d, ss: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Grey image (``ss x ss`` supersampled) and z-depth of the plane ``normal · X = -d``."""
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    C = -R.T @ t
    e1 = np.cross(normal, [0.0, 1.0, 0.3])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    Kinv = np.linalg.inv(K)

    def hit(u, v):
        uv1 = np.stack([u, v, np.ones_like(u)], -1)
        dirs = uv1 @ Kinv.T @ R  # world directions, camera z = 1
        tt = (-d - normal @ C) / (dirs @ normal)
        X = C + tt[..., None] * dirs
        return X, tt

    img = np.zeros((H, W))
    for a in range(ss):
        for b in range(ss):
            v, u = np.meshgrid(np.arange(H) + (a + 0.5) / ss, np.arange(W) + (b + 0.5) / ss, indexing="ij")
            X, _ = hit(u, v)
            img += texture(np.stack([X @ e1, X @ e2], -1))
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    _, z = hit(u, v)
    return img / (ss * ss), z


def make_plane_scene(normal=(0.0, 0.0, -1.0), d: float = 2.0, H: int = 48, W: int = 64,
                     centers=((0.25, 0.0, 0.0), (-0.25, 0.0, 0.0), (0.0, 0.2, 0.0), (0.0, -0.2, 0.0))) -> PlaneScene:
    n = np.asarray(normal, dtype=np.float64)
    n /= np.linalg.norm(n)
    K = np.array([[55.0, 0.0, W / 2], [0.0, 55.0, H / 2], [0.0, 0.0, 1.0]])
    target = np.array([0.0, 0.0, 2.0])
    poses = [np.concatenate([np.eye(3), np.zeros((3, 1))], 1)]
    for c in centers:
        poses.append(look_at(np.asarray(c, dtype=np.float64), target, np.array([0.0, -1.0, 0.0])))
    images, depths = [], []
    for P in poses:
        im, z = render_plane(K, P, H, W, n, d)
        images.append(im)
        depths.append(z)
    return PlaneScene(K, poses, images, n, d, depths[0])


@pytest.fixture(scope="session")
def fronto_plane() -> PlaneScene:
    """A fronto-parallel plane at z = 2 seen by the reference and four sources."""
    return make_plane_scene()


@pytest.fixture(scope="session")
def slanted_plane() -> PlaneScene:
    """A plane tilted about 30 degrees, 2 units away along its normal."""
    return make_plane_scene(normal=(0.45, -0.25, -1.0), d=2.0)


# Fast settings for the small scene (the defaults are measured in benchmarks/bench_mvs.py).
QUICK = dict(max_src=4, patchmatch=PatchMatchOptions(num_iterations=2, num_scales=1, geom_iterations=1, window_radius=4))


@pytest.fixture(scope="session")
def mvs_scene(tmp_path_factory):
    """The object preset, 12 views of 112x84 (more overlap than the shared 8-view scene)."""
    from mvgnerf.scenes.synthetic import SceneConfig, generate_scene

    out = tmp_path_factory.mktemp("mvs_scene") / "ws"
    cfg = SceneConfig(output=out, num_views=12, width=112, height=84, num_gt_points=20_000,
                      num_sparse_points=1500, supersample=2)
    return generate_scene(cfg)


@pytest.fixture(scope="session")
def quick() -> dict:
    """:data:`QUICK` as a fixture for the test modules."""
    return dict(QUICK)


@pytest.fixture(scope="session")
def mvs_done(mvs_scene, tmp_path_factory):
    """``mvgnerf mvs`` run once (QUICK settings, previews) on a copy of :func:`mvs_scene`."""
    import shutil

    from mvgnerf.data.workspace import Workspace
    from mvgnerf.mvs import MvsConfig, run_mvs

    root = tmp_path_factory.mktemp("mvs_done") / "ws"
    shutil.copytree(mvs_scene.root, root, ignore=shutil.ignore_patterns("stereo"))
    assert run_mvs(MvsConfig(workspace=root, previews=True, **QUICK)) == 0
    return Workspace(root)
