"""Scene descriptions: textured objects on a textured ground plane, and the presets.

World axes: z is up and the ground plane is ``z = 0``. Every object is a triangle
mesh; the union of the meshes *is* the ground-truth surface, so rendered depth and
normals are exact for it. Materials are solid (3-D) procedural textures, so texture
is consistent across views without UV maps.

Each of ``object`` and ``truck`` includes the cases where MVS is known to fail, so
that confidence matters: a textureless object, a shiny (view-dependent, mirror-like)
one, thin structures, and objects occluding each other. ``turntable`` is the hard case
for SfM instead: one weakly textured object on a dark, featureless turntable, a black
background, and a narrow field of view, as a real turntable capture.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import trimesh

from mvgnerf.errors import MvgnerfError


@dataclass(frozen=True)
class Material:
    """Shading parameters. Colours are linear RGB in [0, 1]."""

    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    texture_scale: float = 8.0  # base frequency of the solid noise, cycles per world unit
    textured: bool = True  # False: constant colour_a (textureless)
    specular: float = 0.05  # Blinn-Phong highlight strength
    shininess: float = 16.0
    mirror: float = 0.0  # weight of the reflected environment: view-dependent appearance
    contrast: float = 1.0  # amplitude of the brightness noise; < 1 is weak texture
    seed: int = 0


@dataclass
class SceneObject:
    name: str
    mesh: trimesh.Trimesh
    material: Material
    tags: tuple[str, ...] = ()  # "ground", "textureless", "shiny", "thin"


@dataclass(frozen=True)
class Capture:
    """A preset's default photos (``mvgnerf scene`` options left unset take these)."""

    num_views: int = 30
    width: int = 320
    height: int = 240
    fov_deg: float = 56.0  # horizontal


@dataclass
class SceneSpec:
    """Objects, the region of interest and the camera rig of one scene."""

    name: str
    objects: list[SceneObject]
    box_min: np.ndarray  # [3] region that holds the objects (the NeRF's box)
    box_max: np.ndarray  # [3]
    rig_center: np.ndarray  # [3] point the cameras look at
    rig_radius: float
    rig_elevations_deg: tuple[float, ...]  # cameras cycle through these elevations
    light_dir: np.ndarray = field(default_factory=lambda: np.array([0.4, -0.3, 0.85]))  # towards the light
    background: tuple[float, float, float] | None = None  # constant environment colour; None: sky and floor

    def object_ids(self) -> dict[int, SceneObject]:
        """Object ids as written in ``gt/object_ids``: 0 is background, objects count from 1."""
        return {i + 1: o for i, o in enumerate(self.objects)}


def _translate(mesh: trimesh.Trimesh, offset) -> trimesh.Trimesh:
    mesh.apply_translation(np.asarray(offset, dtype=np.float64))
    return mesh


def _rot_z(deg: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(np.radians(deg), [0, 0, 1])


def ground_plane(half_size: float, cells: int = 8) -> trimesh.Trimesh:
    """A square at z = 0, split into cells so smooth-shading normals stay flat."""
    xs = np.linspace(-half_size, half_size, cells + 1)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    vertices = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    idx = np.arange((cells + 1) ** 2).reshape(cells + 1, cells + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return trimesh.Trimesh(vertices, faces, process=False)


def box(extents, center, yaw_deg: float = 0.0) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=extents, transform=_rot_z(yaw_deg))
    return _translate(m, center)


def cylinder(radius: float, height: float, base_center, sections: int = 64) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    return _translate(m, np.asarray(base_center) + [0.0, 0.0, height / 2])


def sphere(radius: float, center, subdivisions: int = 5) -> trimesh.Trimesh:
    return _translate(trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius), center)


def torus(major: float, minor: float, center, axis_deg: float = 90.0) -> trimesh.Trimesh:
    """A torus standing upright (its axis tilted ``axis_deg`` from z, about x)."""
    tilt = trimesh.transformations.rotation_matrix(np.radians(axis_deg), [1, 0, 0])
    m = trimesh.creation.torus(major, minor, major_sections=96, minor_sections=32, transform=tilt)
    return _translate(m, center)


def bar(p0, p1, radius: float) -> trimesh.Trimesh:
    """A thin cylinder between two points."""
    return trimesh.creation.cylinder(radius=radius, segment=np.array([p0, p1], dtype=np.float64), sections=16)


# materials ---------------------------------------------------------------------
WOOD = Material((0.35, 0.18, 0.07), (0.90, 0.72, 0.45), texture_scale=10.0, seed=1)
STONE = Material((0.25, 0.30, 0.38), (0.80, 0.78, 0.70), texture_scale=10.0, seed=2)
GRASS = Material((0.15, 0.35, 0.12), (0.70, 0.75, 0.35), texture_scale=5.0, seed=3)
BRICK = Material((0.50, 0.12, 0.10), (0.90, 0.60, 0.40), texture_scale=12.0, seed=4)
PLAIN = Material((0.80, 0.80, 0.78), (0.80, 0.80, 0.78), textured=False, specular=0.0)
CHROME = Material((0.60, 0.60, 0.65), (0.60, 0.60, 0.65), textured=False, specular=0.8, shininess=96.0, mirror=0.75)
METAL = Material((0.20, 0.20, 0.22), (0.75, 0.72, 0.60), texture_scale=14.0, specular=0.3, seed=5)


def object_preset() -> SceneSpec:
    """An object-centred tabletop: about 2 units across, cameras on a ring around it."""
    objects = [
        SceneObject("ground", ground_plane(1.6), GRASS, ("ground",)),
        SceneObject("box", box([0.5, 0.4, 0.45], [-0.45, -0.3, 0.225], yaw_deg=20.0), WOOD),
        SceneObject("cylinder", cylinder(0.2, 0.6, [0.45, -0.35, 0.0]), BRICK),
        SceneObject("chrome_sphere", sphere(0.28, [0.35, 0.42, 0.28]), CHROME, ("shiny",)),
        SceneObject("plain_box", box([0.34, 0.34, 0.34], [-0.42, 0.45, 0.17], yaw_deg=-15.0), PLAIN, ("textureless",)),
        SceneObject("torus", torus(0.22, 0.06, [0.0, 0.02, 0.30]), STONE),
    ]
    for k, (x, y) in enumerate([(0.05, -0.72), (-0.85, 0.05), (0.82, 0.08)]):
        objects.append(SceneObject(f"pole_{k}", bar([x, y, 0.0], [x, y, 0.9], 0.015), METAL, ("thin",)))
    objects.append(SceneObject("rail", bar([-0.85, 0.05, 0.9], [0.05, -0.72, 0.9], 0.012), METAL, ("thin",)))
    return SceneSpec(
        "object",
        objects,
        box_min=np.array([-1.0, -1.0, -0.05]),
        box_max=np.array([1.0, 1.0, 1.0]),
        rig_center=np.array([0.0, 0.0, 0.3]),
        rig_radius=3.0,
        rig_elevations_deg=(20.0, 35.0, 50.0),
    )


def truck_preset() -> SceneSpec:
    """A wider outdoor-like scene: a truck of boxes and wheels, barrels, a wall, a fence."""
    objects = [
        SceneObject("ground", ground_plane(5.0, cells=16), STONE, ("ground",)),
        SceneObject("cargo", box([2.2, 1.1, 1.1], [-0.5, 0.0, 0.75]), WOOD),
        SceneObject("cabin", box([0.8, 1.0, 0.8], [1.05, 0.0, 0.6]), BRICK),
        SceneObject("windshield", box([0.05, 0.8, 0.35], [1.47, 0.0, 0.75]), CHROME, ("shiny",)),
    ]
    for k, (x, y) in enumerate([(-1.2, 0.58), (-1.2, -0.58), (0.95, 0.58), (0.95, -0.58)]):
        wheel = trimesh.creation.cylinder(
            radius=0.22, height=0.14, sections=48, transform=trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])
        )
        objects.append(SceneObject(f"wheel_{k}", _translate(wheel, [x, y, 0.22]), METAL))
    objects += [
        SceneObject("barrel_0", cylinder(0.25, 0.8, [-1.0, -1.8, 0.0]), METAL),
        SceneObject("barrel_1", cylinder(0.25, 0.8, [-0.4, -1.9, 0.0]), BRICK),
        SceneObject("ball", sphere(0.35, [1.2, -1.6, 0.35]), CHROME, ("shiny",)),
        SceneObject("wall", box([2.4, 0.2, 1.0], [0.0, 1.9, 0.5]), PLAIN, ("textureless",)),
    ]
    for k, x in enumerate(np.linspace(-2.2, 2.2, 6)):
        objects.append(SceneObject(f"post_{k}", bar([x, -2.6, 0.0], [x, -2.6, 1.0], 0.03), METAL, ("thin",)))
    objects.append(SceneObject("fence_rail", bar([-2.2, -2.6, 0.9], [2.2, -2.6, 0.9], 0.025), METAL, ("thin",)))
    return SceneSpec(
        "truck",
        objects,
        box_min=np.array([-2.8, -2.8, -0.05]),
        box_max=np.array([2.8, 2.8, 1.6]),
        rig_center=np.array([0.0, 0.0, 0.5]),
        rig_radius=6.5,
        rig_elevations_deg=(12.0, 20.0, 28.0),
    )


# The presets' photos where they differ from Capture()'s (read without building a preset).
CAPTURES = {"turntable": Capture(num_views=48, width=640, height=480, fov_deg=30.0)}
# Weak enough that neighbouring views share only 100-150 verified SIFT matches, as in the
# real turntable captures this preset stands for (most unregistered photos there had 100-180).
CLAY = Material((0.58, 0.52, 0.45), (0.78, 0.72, 0.65), texture_scale=12.0, specular=0.04, contrast=0.5, seed=6)
DARK = Material((0.05, 0.05, 0.055), (0.05, 0.05, 0.055), textured=False, specular=0.0)


def _lathe(profile: list[tuple[float, float]], sections: int = 96) -> trimesh.Trimesh:
    """A closed surface of revolution about z through ``(radius, z)`` points, bottom to top."""
    points = np.array([(0.0, profile[0][1]), *profile, (0.0, profile[-1][1])])
    return trimesh.creation.revolve(points, sections=sections)


def turntable_preset() -> SceneSpec:
    """A clay figurine on a dark turntable: weak texture, no background, 30 degrees of view.

    The hard case for SfM: few, low-contrast features, all on one object, seen from a
    single ring of 48 views at 640x480.
    """
    body = _lathe([(0.20, 0.04), (0.26, 0.12), (0.22, 0.30), (0.15, 0.46), (0.17, 0.56), (0.10, 0.64)])
    objects = [
        SceneObject("turntable", cylinder(0.55, 0.04, [0.0, 0.0, 0.0]), DARK, ("ground", "textureless")),
        SceneObject("body", body, CLAY),
        SceneObject("head", sphere(0.13, [0.0, 0.02, 0.74]), CLAY),
        SceneObject("arm", box([0.34, 0.08, 0.08], [0.16, 0.0, 0.44], yaw_deg=25.0), CLAY),
        SceneObject("block", box([0.16, 0.16, 0.12], [-0.28, 0.18, 0.10], yaw_deg=10.0), CLAY),
    ]
    return SceneSpec(
        "turntable",
        objects,
        box_min=np.array([-0.6, -0.6, -0.02]),
        box_max=np.array([0.6, 0.6, 0.92]),
        rig_center=np.array([0.0, 0.0, 0.42]),
        rig_radius=3.0,
        rig_elevations_deg=(25.0,),
        background=(0.02, 0.02, 0.02),
    )


PRESETS: dict[str, Callable[[], SceneSpec]] = {
    "object": object_preset,
    "truck": truck_preset,
    "turntable": turntable_preset,
}
PresetName = Literal[tuple(PRESETS)]  # type: ignore[valid-type]


def mesh_preset(path: str, up: str = "y", height: float = 0.8) -> SceneSpec:
    """A user's mesh scaled to ``height`` and stood on the ground, textured procedurally."""
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for bad files
        raise MvgnerfError(f"cannot read mesh {path}: {exc}", hint="pass an OBJ, PLY, STL or OFF mesh") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MvgnerfError(f"mesh {path} has no triangles")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if up == "y":
        v = v[:, [0, 2, 1]] * [1, -1, 1]  # y-up to z-up, keeping a right-handed frame
    elif up == "x":
        v = v[:, [1, 2, 0]]
    lo, hi = v.min(0), v.max(0)
    scale = height / (hi[2] - lo[2])
    v = (v - [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]) * scale
    user = trimesh.Trimesh(v, np.asarray(mesh.faces), process=False)
    half = float(max(np.abs(v[:, :2]).max(), height / 2)) * 1.25
    objects = [
        SceneObject("ground", ground_plane(max(1.6, 2 * half)), GRASS, ("ground",)),
        SceneObject("mesh", user, STONE),
    ]
    return SceneSpec(
        "mesh",
        objects,
        box_min=np.array([-half, -half, -0.05]),
        box_max=np.array([half, half, height * 1.1]),
        rig_center=np.array([0.0, 0.0, height / 2]),
        rig_radius=2.5 * max(half / 1.25, height),  # the mesh fills about half the frame
        rig_elevations_deg=(15.0, 30.0, 45.0),
    )
