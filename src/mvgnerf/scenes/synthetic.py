"""``mvgnerf scene``: render a built-in synthetic scene into a workspace with exact ground truth.

Written (see :mod:`mvgnerf.data.workspace` for the layout)::

    images/NAME.png                  rendered photos (pinhole, no distortion)
    sparse/                          exact cameras + sparse points with exact tracks
    gt/sparse/                       the same model, kept as the pose reference
    gt/depth_maps/NAME.bin           exact z-depth (COLMAP array), 0 = no surface
    gt/normal_maps/NAME.bin          exact camera-frame normals facing the camera
    gt/masks/NAME.png                foreground = any object but the ground
    gt/object_ids/NAME.png           per-pixel object id (manifest: scene.objects)
    gt/mesh.ply                      the ground-truth surface
    gt/points.ply                    dense "laser scan": area-uniform surface samples
                                     seen by at least one camera, with normals and ids
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro
from tqdm import tqdm

from mvgnerf.data.arrays import write_array
from mvgnerf.data.atomic import atomic_directory
from mvgnerf.data.camera import Camera, View, look_at
from mvgnerf.data.colmap import SparsePoints, write_model
from mvgnerf.data.images import write_png
from mvgnerf.data.normalization import Normalization
from mvgnerf.data.ply import write_point_ply
from mvgnerf.data.split import make_split
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.scenes.objects import CAPTURES, PRESETS, Capture, PresetName, SceneSpec, mesh_preset
from mvgnerf.scenes.render import SceneMesh, render_view

RENDER_THREADS = min(4, os.cpu_count() or 1)  # views rendered at once


@dataclass
class SceneConfig:
    """Render a built-in synthetic scene (or your mesh) with exact ground truth."""

    output: Annotated[Path, tyro.conf.arg(aliases=("-o",))] = Path("mvgnerf-scene")
    """Workspace folder to create."""
    preset: PresetName = "object"
    """'object': a tabletop about 2 units across seen from a ring of cameras; 'truck': a wider outdoor-like scene (truck, barrels, wall, fence) seen from further away; 'turntable': the hard case for SfM, a weakly textured figurine on a dark turntable against a black background, 48 views on one ring at 640x480 with a 30-degree field of view."""
    mesh: Path | None = None
    """Render this mesh (OBJ, PLY, STL, OFF) on a textured ground plane instead of a preset."""
    mesh_up: Literal["x", "y", "z"] = "y"
    """Which axis of --mesh points up (the Stanford meshes are y-up)."""
    num_views: int | None = None
    """Number of views on the camera ring (default: the preset's, 30; turntable 48)."""
    width: int | None = None
    """Image width in pixels (default: the preset's, 320; turntable 640)."""
    height: int | None = None
    """Image height in pixels (default: the preset's, 240; turntable 480)."""
    fov_deg: float | None = None
    """Horizontal field of view in degrees (default: the preset's, 56; turntable 30)."""
    supersample: int = 2
    """Colour is averaged over supersample x supersample rays per pixel (depth is exact at the pixel centre)."""
    shadows: bool = True
    """Cast hard shadows from the directional light."""
    num_gt_points: int = 200_000
    """Surface samples drawn for the ground-truth point cloud (before keeping visible ones)."""
    num_sparse_points: int = 5000
    """Sparse points (with exact tracks) written to sparse/ for view selection and bounds."""
    test_fraction: float = 0.1
    """Fraction of views held out for testing (never used by MVS or training)."""
    seed: int = 0
    """Seed of the train/test split and of the point sampling."""
    overwrite: bool = False
    """Replace an existing workspace at --output (only once the new one is complete)."""

    def __post_init__(self) -> None:
        # Photo options left unset take the preset's capture (a user's mesh: the default one).
        capture = CAPTURES.get(self.preset, Capture()) if self.mesh is None else Capture()
        for key in ("num_views", "width", "height", "fov_deg"):
            if getattr(self, key) is None:
                setattr(self, key, getattr(capture, key))


def make_camera(width: int, height: int, fov_deg: float) -> Camera:
    fx = (width / 2.0) / np.tan(np.radians(fov_deg) / 2.0)
    return Camera.pinhole(width, height, fx, fx, width / 2.0, height / 2.0)


def make_rig(spec: SceneSpec, camera: Camera, num_views: int) -> list[View]:
    """Cameras evenly spaced in azimuth, cycling through the preset's elevations."""
    views = []
    for k in range(num_views):
        azimuth = 2.0 * np.pi * k / num_views
        elevation = np.radians(spec.rig_elevations_deg[k % len(spec.rig_elevations_deg)])
        offset = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
        eye = spec.rig_center + spec.rig_radius * offset
        views.append(View(f"view_{k:03d}.png", camera, look_at(eye, spec.rig_center, np.array([0.0, 0.0, 1.0]))))
    return views


def visible_in_views(scene: SceneMesh, points: np.ndarray, views: list[View], rel_tol: float = 1e-6) -> np.ndarray:
    """``[N, V]`` bool: point n is inside view v's image and the first surface its ray meets."""
    visible = np.zeros((len(points), len(views)), dtype=bool)
    for j, view in enumerate(views):
        uv, z = view.project(points)
        cam = view.camera
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        idx = np.nonzero(inside)[0]
        origins = np.broadcast_to(view.center, (len(idx), 3)).copy()
        tri, t, _ = scene.first_hit(origins, points[idx] - origins)  # the point is at t = 1
        visible[idx, j] = (tri >= 0) & (t > 1.0 - rel_tol * 10)
    return visible


def sample_surface(scene: SceneMesh, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform samples ``[N, 3]`` on the scene mesh and their face indices ``[N]``."""
    rng = np.random.default_rng(seed)
    area = scene.mesh.area_faces
    faces = rng.choice(len(area), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    points = np.einsum("nk,nkd->nd", w, scene.triangles[faces])
    return points, faces


def resolve_spec(config: SceneConfig) -> SceneSpec:
    if config.mesh is not None:
        if not config.mesh.exists():
            raise MvgnerfError(f"mesh {config.mesh} does not exist", hint="check the --mesh path")
        return mesh_preset(str(config.mesh), up=config.mesh_up)
    return PRESETS[config.preset]()



def _check_output(config: SceneConfig) -> None:
    out = config.output
    if out.exists():
        if not out.is_dir():
            raise MvgnerfError(f"--output {out} exists and is not a folder")
        if any(out.iterdir()):
            if not config.overwrite:
                raise MvgnerfError(f"--output {out} already exists", hint="pass --overwrite to replace it")
            if not Workspace(out).exists():
                raise MvgnerfError(
                    f"--output {out} is not an mvgnerf workspace; refusing to replace it",
                    hint="choose a new or empty folder",
                )
    for size, name in ((config.width, "--width"), (config.height, "--height"), (config.num_views, "--num-views")):
        if size < 2:
            raise MvgnerfError(f"{name} must be at least 2, got {size}")
    if not 0 < config.fov_deg < 170:
        raise MvgnerfError(f"--fov-deg must be in (0, 170), got {config.fov_deg}")


def generate_scene(config: SceneConfig) -> Workspace:
    """Render the scene and write the workspace atomically; returns it."""
    _check_output(config)
    start = time.perf_counter()
    spec = resolve_spec(config)
    scene = SceneMesh(spec)
    camera = make_camera(config.width, config.height, config.fov_deg)
    views = make_rig(spec, camera, config.num_views)
    timings: dict[str, float] = {}
    with atomic_directory(config.output) as tmp:
        ws = Workspace(tmp)
        t0 = time.perf_counter()
        # Views in threads: the ray casts (Embree) and large numpy ops release the GIL
        # (1.6x on 2 cores); each view's pixels are the same as rendered alone.
        def render(view):
            return render_view(scene, view.camera, view.cam_from_world, ss=config.supersample, shadows=config.shadows)

        with ThreadPoolExecutor(max_workers=RENDER_THREADS) as pool:
            rendered = pool.map(render, views)  # in order
            for view, buf in tqdm(zip(views, rendered), total=len(views), desc="rendering views", unit="view"):
                stem = Path(view.name).stem
                write_png(ws.images_dir / view.name, buf.rgb)
                write_array(ws.gt_depth_map_path(view.name), buf.depth)
                write_array(ws.gt_normal_map_path(view.name), buf.normal)
                write_png(ws.gt_dir / "masks" / f"{stem}.png", _foreground(spec, buf.object_id))
                write_png(ws.gt_dir / "object_ids" / f"{stem}.png", buf.object_id)
        timings["render"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        points, faces = sample_surface(scene, config.num_gt_points, config.seed)
        seen = visible_in_views(scene, points, views)
        keep = seen.any(axis=1)
        _write_gt_points(ws.gt_dir / "points.ply", points[keep], scene.face_normals[faces[keep]], scene.face_object[faces[keep]])
        gt_mesh = scene.mesh.copy()
        gt_mesh.merge_vertices()  # undo the shading split: one connected surface
        gt_mesh.export(ws.gt_dir / "mesh.ply")
        sparse = _sparse_points(points, seen, views, config.num_sparse_points, config.seed)
        write_model(ws.sparse_dir, views, sparse)
        write_model(ws.gt_dir / "sparse", views, sparse)
        timings["ground_truth"] = time.perf_counter() - t0

        split = make_split([v.name for v in views], config.test_fraction, config.seed)
        norm = Normalization.from_box(spec.box_min, spec.box_max)
        ws.update(
            split=split.to_dict(),
            normalization=norm.to_dict(),
            scene={
                "preset": spec.name,
                "objects": {str(i): {"name": o.name, "tags": list(o.tags)} for i, o in spec.object_ids().items()},
                "rig_center": spec.rig_center,
                "rig_radius": spec.rig_radius,
            },
        )
        config_dict = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()}
        ws.record_stage(
            "scene",
            config_dict,
            outputs={
                "images": ws.relative(ws.images_dir),
                "sparse": ws.relative(ws.sparse_dir),
                "gt_sparse": "gt/sparse",
                "gt_depth_maps": "gt/depth_maps",
                "gt_normal_maps": "gt/normal_maps",
                "gt_masks": "gt/masks",
                "gt_object_ids": "gt/object_ids",
                "gt_mesh": "gt/mesh.ply",
                "gt_points": "gt/points.ply",
            },
            seconds=time.perf_counter() - start,
            timings={k: round(v, 3) for k, v in timings.items()},
            counts={"views": len(views), "gt_points": int(keep.sum()), "sparse_points": len(sparse.xyz)},
        )
    return Workspace(config.output)


def _foreground(spec: SceneSpec, object_id: np.ndarray) -> np.ndarray:
    ground = [i for i, o in spec.object_ids().items() if "ground" in o.tags]
    return (object_id > 0) & ~np.isin(object_id, ground)


def _write_gt_points(path: Path, xyz: np.ndarray, normals: np.ndarray, object_id: np.ndarray) -> None:
    props = {axis: xyz[:, i].astype(np.float64) for i, axis in enumerate("xyz")}
    props |= {f"n{axis}": normals[:, i].astype(np.float32) for i, axis in enumerate("xyz")}
    props["object_id"] = object_id.astype(np.uint8)
    write_point_ply(path, props)


def _sparse_points(points: np.ndarray, seen: np.ndarray, views: list[View], count: int, seed: int) -> SparsePoints:
    """Points seen by at least two views, with exact projections as their tracks."""
    idx = np.nonzero(seen.sum(axis=1) >= 2)[0]
    idx = np.random.default_rng(seed + 1).permutation(idx)[:count]
    xyz = points[idx]
    tracks: list[list[tuple[int, float, float]]] = [[] for _ in idx]
    for j, view in enumerate(views):
        uv, _ = view.project(xyz)
        for k in np.nonzero(seen[idx, j])[0]:
            tracks[k].append((j, float(uv[k, 0]), float(uv[k, 1])))
    return SparsePoints(xyz, np.full((len(idx), 3), 128, dtype=np.uint8), tracks)


def run_scene(config: SceneConfig) -> int:
    ws = generate_scene(config)
    manifest = ws.read_manifest()
    entry = manifest["stages"]["scene"]
    print(
        f"wrote {ws.root}: {entry['counts']['views']} views "
        f"({len(manifest['split']['train'])} train / {len(manifest['split']['test'])} test), "
        f"{entry['counts']['gt_points']} ground-truth points, in {entry['seconds']:.1f} s"
    )
    return 0
