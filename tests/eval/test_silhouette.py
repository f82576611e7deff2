"""Silhouette IoU: exact on the synthetic scene, and a visual hull on DTU's masks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from mvgnerf.data.camera import Camera, View, look_at
from mvgnerf.data.images import read_mask
from mvgnerf.data.normalization import Normalization
from mvgnerf.errors import MvgnerfError
from mvgnerf.eval.silhouette import (
    box_clip_planes,
    clip_mesh,
    ground_clip_planes,
    iou,
    silhouette_iou,
)


def scene_masks(ws, views):
    return {v.name: read_mask(ws.gt_dir / "masks" / v.name) for v in views}


def test_ground_truth_mesh_matches_ground_truth_masks(small_scene):
    ws, _ = small_scene
    views = ws.views()
    mesh = trimesh.load(ws.gt_dir / "mesh.ply", force="mesh", process=False)
    masks = scene_masks(ws, views)
    # the synthetic ground is the plane z = 0 (z up): clip it, keep a 1 mm band off the objects
    res = silhouette_iou(mesh, views, masks, clip=ground_clip_planes(0.0, margin=1e-3))
    assert res["views"] == len(views) and res["iou"] > 0.99 and res["pooled_iou"] > 0.99
    assert min(res["per_view"].values()) > 0.98
    # without the clip the ground covers most of every image
    assert silhouette_iou(mesh, views[:2], masks, stride=2)["iou"] < 0.5


def test_clip_cuts_triangles_exactly():
    box = trimesh.creation.box(extents=[1.0, 1.0, 1.0])  # 12 big triangles, z in [-0.5, 0.5]
    cut = clip_mesh(box, ground_clip_planes(0.0, margin=0.1))
    assert cut.bounds[0, 2] == pytest.approx(0.1) and cut.bounds[1, 2] == pytest.approx(0.5)
    side_area = 4 * 1.0 * 0.4 + 1.0  # four sides down to the cut, and the top
    assert cut.area == pytest.approx(side_area)
    inside = clip_mesh(box, box_clip_planes(np.full(3, -0.25), np.full(3, 2.0)))
    assert np.allclose(inside.bounds, [[-0.25] * 3, [0.5] * 3])


def test_analytic_sphere_view():
    cam = Camera.pinhole(64, 48, 40.0, 40.0, 32.0, 24.0)
    view = View("v.png", cam, look_at(np.array([0.0, -4.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0])))
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    # the mask of a sphere of radius 1 at distance 4: a disc of angular radius asin(1/4) round the centre
    j, i = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    ang = np.arctan(np.hypot((j - 32) / 40, (i - 24) / 40))
    mask = ang < np.arcsin(0.25)
    res = silhouette_iou(sphere, [view], {"v.png": mask})
    assert res["iou"] > 0.97  # a pixel or two of the polygonised rim
    assert silhouette_iou(sphere, [view], {"v.png": ~mask})["iou"] == 0.0
    # errors of each kind against a disc of half the radius: the annulus is extra, nothing missing
    inner = ang < np.arcsin(0.25) / 2
    half = silhouette_iou(sphere, [view], {"v.png": inner})
    assert half["missing"] == 0.0
    assert half["extra"] == pytest.approx((mask & ~inner).sum() / inner.sum(), rel=0.05)
    assert half["iou"] == pytest.approx(1 / (1 + half["extra"]), rel=1e-9)  # inter = |mask| when nothing is missing
    # and a mesh the mask holds whole, with an annulus left over: missing only
    res_out = silhouette_iou(trimesh.creation.icosphere(subdivisions=5, radius=0.5), [view], {"v.png": mask})
    assert res_out["extra"] == 0.0 and res_out["missing"] > 0.5
    assert iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == 1.0
    with pytest.raises(MvgnerfError, match="mask of v.png"):
        silhouette_iou(sphere, [view], {"v.png": mask[:10]})
    with pytest.raises(MvgnerfError, match="no view has a mask"):
        silhouette_iou(sphere, [view], {})


def visual_hull_density(views, masks, norm: Normalization):
    """1 inside every mask a point projects into (0 outside any), as a NeRF-frame density."""

    def density(x: torch.Tensor) -> torch.Tensor:
        world = norm.world_from_nerf_points(x.cpu().numpy())
        inside = np.ones(len(world), dtype=bool)
        for v in views:
            m = masks[v.name]
            uv, z = v.project(world)
            col, row = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
            seen = (z > 0) & (col >= 0) & (col < m.shape[1]) & (row >= 0) & (row < m.shape[0])
            fg = m[row.clip(0, m.shape[0] - 1), col.clip(0, m.shape[1] - 1)]
            inside &= ~seen | fg
        return torch.as_tensor(inside, dtype=torch.float32, device=x.device)

    return density


def test_dtu_visual_hull(shared_data):
    from mvgnerf.data.readers import read_poses
    from mvgnerf.mesh import extract_mesh

    posed = read_poses(shared_data / "dtu_scan24")
    c, r = np.array(posed.normalization["center"]), posed.normalization["radius"]
    norm = Normalization.from_box(c - r, c + r)  # NeuS' bounding sphere of the object, as a box
    carve = posed.views[::4]  # 13 views carve the hull
    held_out = [v for k, v in enumerate(posed.views) if k % 4 == 2][:4]
    masks = {v.name: read_mask(posed.masks[v.name]) for v in carve + held_out}
    density = visual_hull_density(carve, masks, norm)
    v, f = extract_mesh(density, -np.ones(3), np.ones(3), resolution=56, threshold=0.5,
                        normalization=norm, largest_component=True)
    hull = trimesh.Trimesh(v, f, process=False)
    on_carving = silhouette_iou(hull, carve[:4], masks, stride=4)
    on_held_out = silhouette_iou(hull, held_out, masks, stride=4)
    # a hull reproduces the silhouettes it was carved from, up to its voxels; other views see
    # the concavities it cannot carve, so less
    assert on_carving["iou"] > 0.9
    assert 0.75 < on_held_out["iou"] <= on_carving["iou"] + 0.02
    # the object's bounding sphere as a (bad) mesh: it runs and scores lower
    ball = trimesh.creation.icosphere(subdivisions=3, radius=r).apply_translation(c)
    assert silhouette_iou(ball, held_out, masks, stride=8)["iou"] < on_held_out["iou"]
