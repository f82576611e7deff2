"""Marching cubes on analytic densities: radius, world mapping, slabs, options."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from mvgnerf.data.normalization import Normalization
from mvgnerf.errors import MvgnerfError
from mvgnerf.mesh import (
    crop_to_box,
    extract_mesh,
    grid_shape,
    keep_largest_component,
    vertex_colors,
    vertex_normals,
    write_mesh_ply,
)

BOX = (-np.ones(3), np.ones(3))


def ramp_sphere(center, radius, slope=1000.0, level=50.0):
    """sigma = level + slope (radius - |x - c|): linear in the distance, = level on the sphere."""
    c = torch.as_tensor(center, dtype=torch.float32)

    def density(x: torch.Tensor) -> torch.Tensor:
        return (level + slope * (radius - (x - c.to(x)).norm(dim=-1))).clamp_min(0.0)

    return density


def step_sphere(center, radius, height=1000.0):
    c = torch.as_tensor(center, dtype=torch.float32)

    def density(x: torch.Tensor) -> torch.Tensor:
        return torch.where((x - c.to(x)).norm(dim=-1) < radius, height, 0.0)

    return density


def test_grid_shape_is_isotropic():
    shape, h = grid_shape(np.array([-1.0, -1.0, -0.5]), np.array([1.0, 1.0, 0.5]), 65)
    assert h == pytest.approx(2.0 / 64)
    assert shape == (65, 65, 33)
    with pytest.raises(MvgnerfError):
        grid_shape(np.zeros(3), np.array([1.0, 0.0, 1.0]), 64)
    with pytest.raises(MvgnerfError):
        grid_shape(*BOX, 1)


def test_sphere_vertices_at_analytic_radius():
    c, r = np.array([0.1, -0.2, 0.05]), 0.5
    v, f = extract_mesh(ramp_sphere(c, r), *BOX, resolution=64, threshold=50.0)
    radii = np.linalg.norm(v - c, axis=1)
    # the ramp is linear in |x - c|: linear interpolation along an edge errs by O(h^2 / r)
    assert np.abs(radii - r).max() < 2e-3
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * r**3, rel=0.01)  # positive: outward normals


def test_step_density_within_one_voxel():
    c, r = np.zeros(3), 0.6
    v, _ = extract_mesh(step_sphere(c, r), *BOX, resolution=48, threshold=50.0)
    _, h = grid_shape(*BOX, 48)
    radii = np.linalg.norm(v, axis=1)
    assert np.all(np.abs(radii - r) < h)


def test_normals_point_outwards():
    c = np.array([0.2, 0.0, 0.0])
    v, f = extract_mesh(ramp_sphere(c, 0.4), *BOX, resolution=40)
    n = vertex_normals(v, f)
    radial = (v - c) / np.linalg.norm(v - c, axis=1, keepdims=True)
    assert np.min(np.sum(n * radial, axis=1)) > 0.9


def test_world_units_through_normalization():
    # scene: a sphere of radius 2 world units at (10, -3, 5); box of half-extent 4 -> scale 1/4
    norm = Normalization.from_box(np.array([6.0, -7.0, 1.0]), np.array([14.0, 1.0, 9.0]))
    c_world, r_world = np.array([10.5, -3.0, 5.0]), 2.0
    c_nerf = norm.nerf_from_world_points(c_world)
    density = ramp_sphere(c_nerf, r_world * norm.scale)
    box = (norm.nerf_from_world_points(norm.box_min), norm.nerf_from_world_points(norm.box_max))
    v, _ = extract_mesh(density, *box, resolution=64, normalization=norm)
    radii = np.linalg.norm(v - c_world, axis=1)
    assert np.abs(radii - r_world).max() < 2e-3 / norm.scale


def test_slabs_equal_one_volume():
    # (a centre off the grid: no sample equals the threshold exactly, so no vertex sits on a
    # grid point; vertices inside a slab differ from the one-volume ones by rounding only)
    density = ramp_sphere([0.0513, 0.1071, -0.0934], 0.5517)
    v1, f1 = extract_mesh(density, *BOX, resolution=41, slab_samples=10**9)  # one slab
    v2, f2 = extract_mesh(density, *BOX, resolution=41, slab_samples=41 * 41 * 3)  # 3 planes per slab
    assert len(v1) == len(v2) and len(f1) == len(f2)
    np.testing.assert_allclose(np.sort(v1, axis=0), np.sort(v2, axis=0), atol=1e-12)
    key = lambda v, f: np.sort(np.sort(v[f].reshape(len(f), -1), axis=1), axis=0)  # noqa: E731
    np.testing.assert_allclose(key(v1, f1), key(v2, f2))
    assert trimesh.Trimesh(v2, f2, process=False).is_watertight  # slabs are stitched


def test_chunks_and_device_are_respected():
    calls = []

    def density(x: torch.Tensor) -> torch.Tensor:
        calls.append((x.shape[0], x.device.type, x.dtype))
        return ramp_sphere(np.zeros(3), 0.5)(x)

    extract_mesh(density, *BOX, resolution=32, chunk=1000, device="cpu")
    assert max(n for n, _, _ in calls) <= 1000
    assert {(d, t) for _, d, t in calls} == {("cpu", torch.float32)}
    assert sum(n for n, _, _ in calls) == 32**3


def test_empty_and_nonfinite_fields():
    v, f = extract_mesh(lambda x: torch.zeros(x.shape[0]), *BOX, resolution=16)
    assert v.shape == (0, 3) and f.shape == (0, 3)
    nan_field = lambda x: torch.full((x.shape[0],), float("nan"))  # noqa: E731
    assert len(extract_mesh(nan_field, *BOX, resolution=16)[1]) == 0
    with pytest.raises(MvgnerfError, match="returned"):
        extract_mesh(lambda x: torch.zeros(3), *BOX, resolution=16)


def test_largest_component_and_crop():
    big, small = ramp_sphere([-0.4, 0, 0], 0.4), ramp_sphere([0.6, 0, 0], 0.2)
    both = lambda x: torch.maximum(big(x), small(x))  # noqa: E731
    v, f = extract_mesh(both, *BOX, resolution=48)
    v1, f1 = keep_largest_component(v, f)
    assert len(f1) < len(f)
    assert np.allclose(np.linalg.norm(v1 - [-0.4, 0, 0], axis=1), 0.4, atol=5e-3)
    assert np.array_equal(extract_mesh(both, *BOX, resolution=48, largest_component=True)[1].shape, f1.shape)

    lo, hi = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 0.1])
    v2, f2 = crop_to_box(v, f, lo, hi)
    assert len(f2) < len(f) and np.all(v2[:, 2] <= 0.1)
    # a per-vertex attribute (here the vertex itself, as a colour would be) stays with its vertex
    v4, f4, a4 = crop_to_box(v, f, lo, hi, v * 2.0)
    assert np.array_equal(v4, v2) and np.array_equal(f4, f2) and np.array_equal(a4, v2 * 2.0)
    v3, _ = extract_mesh(both, *BOX, resolution=48, crop=(lo, hi))
    assert np.all(v3[:, 2] <= 0.1)


def test_vertex_colors_seen_head_on(tmp_path):
    c = np.zeros(3)
    v, f = extract_mesh(ramp_sphere(c, 0.5), *BOX, resolution=32)
    n = vertex_normals(v, f)

    def color(x: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        inward = -x / x.norm(dim=-1, keepdim=True)
        head_on = (d * inward).sum(-1)  # 1 when d = -normal on a sphere
        return torch.stack([head_on, torch.zeros_like(head_on), torch.full_like(head_on, 2.0)], dim=-1)

    rgb = vertex_colors(color, v, n, chunk=500)
    assert rgb.dtype == np.uint8 and rgb.shape == (len(v), 3)
    assert rgb[:, 0].min() >= 250 and rgb[:, 1].max() == 0 and rgb[:, 2].min() == 255  # clamped to 1

    path = tmp_path / "m.ply"
    write_mesh_ply(path, v, f, rgb)
    back = trimesh.load(path, process=False)
    assert len(back.vertices) == len(v) and len(back.faces) == len(f)
    np.testing.assert_array_equal(back.visual.vertex_colors[:, :3], rgb)
    assert [p.name for p in tmp_path.iterdir()] == ["m.ply"]  # no temporary left behind


def laplace_sphere(center, radius, beta):
    """VolSDF's Laplace density of a sphere's signed distance s outside it, in log space as
    mvg-sdf reads it: sigma = exp(-s / beta) / (2 beta), exponential in s inside too."""
    c = torch.as_tensor(center, dtype=torch.float32)

    def density(x: torch.Tensor) -> torch.Tensor:
        s = (x - c.to(x)).norm(dim=-1) - radius
        return torch.exp((-s / beta).clamp(max=15.0)) / (2 * beta)

    return density


def test_sdf_level_of_a_laplace_sphere_lies_on_the_sphere():
    """``--from sdf``'s level function at 0 on an analytic SDF field: within a tenth of a
    voxel of the sphere (s is linear along the edges up to the curvature), where
    marching the density itself at 1/(2 beta) errs more (exponential along the edges)."""
    from mvgnerf.mesh.extract import sdf_level

    c, r, beta = np.array([0.05, -0.1, 0.0]), 0.55, 0.02
    density = laplace_sphere(c, r, beta)
    level = sdf_level(density, beta)
    x = torch.tensor([[c[0] + r, c[1], c[2]], [c[0], c[1], c[2] + r + beta]], dtype=torch.float32)
    assert level(x).tolist() == pytest.approx([0.0, -1.0], abs=1e-4)  # -s / beta
    _, h = grid_shape(*BOX, 48)
    v, f = extract_mesh(level, *BOX, resolution=48, threshold=0.0)
    err_sdf = np.abs(np.linalg.norm(v - c, axis=1) - r)
    assert len(f) > 0 and err_sdf.max() < 0.1 * h
    v_d, _ = extract_mesh(density, *BOX, resolution=48, threshold=1 / (2 * beta))
    err_density = np.abs(np.linalg.norm(v_d - c, axis=1) - r)
    assert err_density.max() < h and err_density.mean() > 2 * err_sdf.mean()
