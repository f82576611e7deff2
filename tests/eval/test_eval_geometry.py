"""Geometry metrics on analytic cases: concentric spheres, a shifted plane, a region crop."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
import tyro

from mvgnerf.data.camera import Camera, View, look_at
from mvgnerf.data.ply import write_point_ply
from mvgnerf.errors import MvgnerfError
from mvgnerf.eval.geometry import (
    EvalMeshConfig,
    PointSet,
    chamfer,
    evaluate_geometry,
    load_ground_truth,
    object_classes,
    per_class_scores,
    run_eval_mesh,
    sample_surface,
)
from mvgnerf.eval.region import BoxRegion, MaskRegion


def sphere_points(radius: float, count: int, center=(0.0, 0.0, 0.0), seed: int = 0) -> PointSet:
    d = np.random.default_rng(seed).normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return PointSet(np.asarray(center) + radius * d, d)


def icosphere(radius: float, center=(0.0, 0.0, 0.0), subdivisions: int = 6) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    m.apply_translation(center)
    return m


def grid_plane(half: float, z: float, cells: int) -> trimesh.Trimesh:
    xs = np.linspace(-half, half, cells + 1)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    v = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1)
    idx = np.arange((cells + 1) ** 2).reshape(cells + 1, cells + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return trimesh.Trimesh(v, f, process=False)


@pytest.fixture(scope="module")
def spheres():
    r1, r2 = 1.0, 1.1
    return r1, r2, icosphere(r1), sphere_points(r2, 40_000)


def test_concentric_spheres(spheres):
    r1, r2, mesh, gt = spheres
    res = evaluate_geometry(mesh, gt, tau=0.12, cap=0.5, num_samples=40_000)
    gap = r2 - r1
    # every mesh vertex is at distance r2 - r1 from the GT sphere and vice versa (plus the
    # finite sampling: nearest neighbours are up to half a spacing off to the side)
    assert res["chamfer"] == pytest.approx(2 * gap**2, rel=0.04)  # the paper's sum
    assert res["chamfer_mean"] == pytest.approx(gap**2, rel=0.04)
    assert res["chamfer_gt_to_mesh"] == pytest.approx(gap**2, rel=0.05)
    assert res["chamfer_mesh_to_gt"] == pytest.approx(gap**2, rel=0.04)
    assert res["accuracy"] == pytest.approx(gap, rel=0.02)
    assert res["completeness"] == pytest.approx(gap, rel=0.02)
    assert res["overall"] == pytest.approx(gap, rel=0.02)
    assert res["fscore"] == 1.0 and res["precision"] == 1.0 and res["recall"] == 1.0
    assert res["normal_consistency"] == pytest.approx(1.0, abs=2e-3)
    below = evaluate_geometry(mesh, gt, tau=0.08, cap=0.5, num_samples=20_000)
    assert below["fscore"] == 0.0 and below["precision"] == 0.0 and below["recall"] == 0.0


def test_outlier_cap_leaves_distances_out(spheres):
    _, _, mesh, gt = spheres
    res = evaluate_geometry(mesh, gt, tau=0.05, cap=0.09, num_samples=20_000)  # every distance ~0.1 > cap
    assert res["accuracy"] is None and res["accuracy_outlier_fraction"] == 1.0
    assert res["completeness"] is None and res["overall"] is None


def test_chamfer_identical_and_swapped():
    p = np.random.default_rng(1).random((500, 3))
    assert chamfer(p, p)["chamfer"] == 0.0
    q = p + np.array([0.0, 0.0, 0.01])
    assert chamfer(p, q)["chamfer"] == pytest.approx(2e-4, rel=1e-6)


def test_chamfer_is_the_papers_sum_by_hand():
    # G = {0, e_x}, V = {0.1 e_z}: d(G->V)^2 = 0.01, 1.01 (mean 0.51); d(V->G)^2 = 0.01
    gt = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    verts = np.array([[0.0, 0.0, 0.1]])
    res = chamfer(gt, verts)
    assert res["chamfer_gt_to_mesh"] == pytest.approx(0.51)
    assert res["chamfer_mesh_to_gt"] == pytest.approx(0.01)
    assert res["chamfer"] == pytest.approx(0.52)
    assert res["chamfer_mean"] == pytest.approx(0.26)


def test_shifted_plane():
    delta = 0.03
    mesh = grid_plane(1.0, 0.0, cells=100)  # vertices every 0.02
    xs = np.linspace(-1.0, 1.0, 201)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    gt = PointSet(np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, delta)], axis=1), np.tile([0.0, 0.0, -1.0], (gx.size, 1)))
    res = evaluate_geometry(mesh, gt, tau=0.035, cap=0.2, num_samples=100_000)
    assert res["accuracy"] == pytest.approx(delta, rel=0.03)
    assert res["completeness"] == pytest.approx(delta, rel=0.01)  # over the plane's samples: exactly above
    # vertex-based Chamfer depends on the tessellation: mesh vertices (every 0.02) sit right
    # under GT points (every 0.01), but half the GT points per axis are 0.01 beside a vertex
    assert res["chamfer_mesh_to_gt"] == pytest.approx(delta**2)
    assert res["chamfer_gt_to_mesh"] == pytest.approx(delta**2 + 2 * 0.5 * 0.01**2, rel=0.02)
    assert res["chamfer"] == pytest.approx(2 * delta**2 + 0.01**2, rel=0.02)
    assert res["fscore"] > 0.99
    assert res["normal_consistency"] == pytest.approx(1.0)  # |n . n|: orientation-free
    assert evaluate_geometry(mesh, gt, tau=0.025, cap=0.2, num_samples=20_000)["fscore"] < 0.01


def test_region_crop_ignores_background():
    obj = icosphere(0.5, subdivisions=5)
    junk = grid_plane(1.5, -2.0, cells=30)  # a big "ground" far below the object
    mesh = trimesh.util.concatenate([obj, junk])
    gt = sphere_points(0.5, 50_000, seed=3)
    region = BoxRegion(np.full(3, -0.6), np.full(3, 0.6))
    kept = evaluate_geometry(mesh, gt, region, tau=0.03, num_samples=100_000)
    everything = evaluate_geometry(mesh, gt, None, tau=0.03, num_samples=100_000)
    assert kept["precision"] > 0.99 and kept["fscore"] > 0.99 and kept["chamfer"] < 1e-4
    area_obj, area_all = obj.area, mesh.area
    assert everything["precision"] == pytest.approx(area_obj / area_all, abs=0.02)
    assert everything["chamfer"] > 100 * kept["chamfer"]
    assert kept["region"]["type"] == "box" and kept["num_mesh_vertices"] == len(obj.vertices)
    assert kept["tau"] == 0.03 and kept["outlier_cap"] == pytest.approx(0.15)


def test_default_tau_scales_with_the_box():
    mesh = icosphere(0.5, subdivisions=4)
    gt = sphere_points(0.5, 5000)
    res = evaluate_geometry(mesh, gt, BoxRegion(np.full(3, -2.0), np.full(3, 2.0)), num_samples=5000)
    assert res["tau"] == pytest.approx(0.04) and res["outlier_cap"] == pytest.approx(0.2)


def test_mask_region():
    cam = Camera.pinhole(40, 30, 30.0, 30.0, 20.0, 15.0)
    view = View("a.png", cam, look_at(np.array([0.0, 0.0, 5.0]), np.zeros(3), np.array([0.0, 1.0, 0.0])))
    mask = np.zeros((30, 40), dtype=bool)
    mask[:, :20] = True  # the left half of the image
    region = MaskRegion([view], {"a.png": mask})
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 10.0], [50.0, 0.0, 0.0]])
    uv, _ = view.project(pts[:2])
    pts[0] = pts[0] + np.array([0.3, 0.0, 0.0]) * (1 if uv[0, 0] < 20 else -1)  # push a point to each side
    pts[1] = -pts[0]
    inside = region.contains(pts)
    left = view.project(pts[:2])[0][:, 0] < 20
    assert inside[:2].tolist() == left.tolist() and inside[2:].tolist() == [False, False]  # behind / outside
    with pytest.raises(MvgnerfError, match="mask of a.png"):
        MaskRegion([view], {"a.png": np.zeros((10, 10), bool)})


def test_command_on_files(tmp_path, capsys):
    obj = icosphere(0.5, subdivisions=4)
    obj.export(tmp_path / "pred.ply")
    gt = sphere_points(0.5, 20_000)
    write_point_ply(
        tmp_path / "gt.ply",
        {"x": gt.points[:, 0], "y": gt.points[:, 1], "z": gt.points[:, 2],
         "nx": gt.normals[:, 0].astype(np.float32), "ny": gt.normals[:, 1].astype(np.float32),
         "nz": gt.normals[:, 2].astype(np.float32), "object_id": np.ones(len(gt), np.uint8)},
    )
    loaded, kind = load_ground_truth(tmp_path / "gt.ply")
    assert kind == "points" and loaded.normals is not None and len(loaded) == 20_000
    assert np.array_equal(loaded.object_ids, np.ones(20_000))
    icosphere(0.5, subdivisions=4).export(tmp_path / "gt_mesh.ply")
    assert load_ground_truth(tmp_path / "gt_mesh.ply", num_samples=1000)[1] == "mesh"

    cfg = tyro.cli(EvalMeshConfig, args=[str(tmp_path / "pred.ply"), "--gt", str(tmp_path / "gt.ply"),
                                         "--region", "none", "--num-samples", "20000", "--tau", "0.03"])
    assert run_eval_mesh(cfg) == 0
    report = json.loads((tmp_path / "pred.eval.json").read_text())
    assert report["gt_kind"] == "points" and report["fscore"] > 0.95
    assert "F-score" in capsys.readouterr().out

    with pytest.raises(MvgnerfError, match="no workspace"):
        run_eval_mesh(EvalMeshConfig(tmp_path / "pred.ply", gt=tmp_path / "gt.ply"))  # region box, no workspace
    box = EvalMeshConfig(tmp_path / "pred.ply", gt=tmp_path / "gt_mesh.ply", box_min=(-1, -1, -1), box_max=(1, 1, 0),
                         num_samples=5000, output=tmp_path / "half.json")
    run_eval_mesh(box)
    assert json.loads((tmp_path / "half.json").read_text())["region"]["box_max"] == [1.0, 1.0, 0.0]


def test_bad_inputs(tmp_path):
    with pytest.raises(MvgnerfError, match="does not exist"):
        run_eval_mesh(EvalMeshConfig(tmp_path / "missing.ply", gt=tmp_path / "gt.ply", region="none"))
    trimesh.Trimesh(np.random.rand(5, 3), np.zeros((0, 3), int)).export(tmp_path / "empty.ply")
    with pytest.raises(MvgnerfError, match="no triangles"):
        run_eval_mesh(EvalMeshConfig(tmp_path / "empty.ply", gt=tmp_path / "empty.ply", region="none"))
    icosphere(0.5, subdivisions=2).export(tmp_path / "pred.ply")
    with pytest.raises(MvgnerfError, match="ground truth"):
        run_eval_mesh(EvalMeshConfig(tmp_path / "pred.ply", gt=tmp_path / "nope.ply", region="none"))
    with pytest.raises(MvgnerfError, match="region"):
        evaluate_geometry(icosphere(0.5, subdivisions=2), sphere_points(0.5, 100, center=(5, 5, 5)),
                          BoxRegion(-np.ones(3), np.ones(3)))


def test_surface_samples_are_uniform_and_on_the_mesh():
    mesh = icosphere(1.0, subdivisions=3)
    s = sample_surface(mesh, 20_000, seed=0)
    assert np.allclose(np.linalg.norm(s.points, axis=1), 1.0, atol=0.02)
    # uniform by area: the upper hemisphere gets half of the samples
    assert np.mean(s.points[:, 2] > 0) == pytest.approx(0.5, abs=0.02)


def test_workspace_regions_on_the_synthetic_scene(small_scene, tmp_path):
    ws, _ = small_scene
    reports = {}
    for region in ("box", "masks"):
        out = tmp_path / f"{region}.json"
        cfg = EvalMeshConfig(ws.gt_dir / "mesh.ply", gt=ws.gt_dir / "points.ply", region=region, num_samples=100_000,
                             tau=0.02, output=out)
        assert run_eval_mesh(cfg) == 0  # the workspace is found from --gt
        reports[region] = json.loads(out.read_text())
    box, masks = reports["box"], reports["masks"]
    total = len(load_ground_truth(ws.gt_dir / "points.ply")[0])
    # the box drops the ground beyond it; the masks' visual hull drops the ground altogether
    assert masks["num_gt_points"] < box["num_gt_points"] < total
    assert box["region"]["type"] == "box" and masks["region"]["type"] == "masks"
    # the GT mesh against its own visible samples: every visible point is on it; but its hidden
    # surfaces (undersides, occluded sides) have no GT point, which costs precision/accuracy
    for r in (box, masks):
        assert r["recall"] > 0.99 and r["completeness"] < 0.01
        assert r["precision"] > 0.7
        # the scene's object classes come from its manifest: every class is there, and whole
        assert set(r["per_class"]) <= {"textured", "textureless", "shiny", "thin", "ground"}
        assert "textured" in r["per_class"] and all(c["recall"] > 0.99 for c in r["per_class"].values())


def test_object_classes_from_tags():
    objects = {"1": {"name": "floor", "tags": ["ground", "textureless"]}, "2": {"name": "bunny", "tags": []},
               "3": {"name": "pole", "tags": ["thin"]}, "4": {"name": "ball", "tags": ["shiny"]}}
    assert object_classes(objects) == {1: "textureless", 2: "textured", 3: "thin", 4: "shiny"}


def test_per_class_scores_match_brute_force():
    rng = np.random.default_rng(3)
    gt, ids = rng.random((300, 3)), rng.integers(1, 4, 300)
    pred = np.concatenate([gt[:150] + rng.normal(scale=0.02, size=(150, 3)), rng.random((40, 3)) + 2.0])
    classes, tau, cap = {1: "shiny", 2: "thin", 3: "textured"}, 0.03, 0.15
    dist = np.linalg.norm(pred[:, None] - gt[None], axis=2)  # [P, G] brute force
    d_p2g, i_p2g = dist.min(1), dist.argmin(1)
    d_g2p = dist.min(0)
    far = d_p2g > cap  # as the k-d tree query leaves them: no neighbour within the cap
    out = per_class_scores(np.where(far, np.inf, d_p2g), np.where(far, len(gt), i_p2g), d_g2p, ids, classes, tau)
    assert set(out) == {"shiny", "thin", "textured"}
    for k, c in classes.items():
        g = ids == k
        p = ~far & (ids[i_p2g] == k)
        assert out[c]["recall"] == pytest.approx(np.mean(d_g2p[g] < tau))
        assert out[c]["precision"] == pytest.approx(np.mean(d_p2g[p] < tau))
        assert out[c]["num_gt_points"] == g.sum() and out[c]["num_mesh_samples"] == p.sum()


def test_per_class_recall_sees_a_missing_object():
    """GT on two spheres of different classes, the mesh only on the first: recall 1 and 0."""
    a, b = sphere_points(0.5, 20_000, (-1.0, 0, 0)), sphere_points(0.5, 20_000, (1.0, 0, 0), seed=1)
    gt = PointSet(np.concatenate([a.points, b.points]), np.concatenate([a.normals, b.normals]),
                  np.repeat([1, 2], 20_000))
    r = evaluate_geometry(icosphere(0.5, (-1.0, 0, 0)), gt, tau=0.02, num_samples=20_000,
                          classes={1: "textured", 2: "shiny"})
    assert r["per_class"]["textured"]["recall"] > 0.99 and r["per_class"]["textured"]["precision"] > 0.99
    assert r["per_class"]["shiny"]["recall"] == 0.0 and r["per_class"]["shiny"]["num_mesh_samples"] == 0
    assert r["recall"] == pytest.approx(r["per_class"]["textured"]["recall"] / 2, abs=0.01)
    assert "per_class" not in evaluate_geometry(icosphere(0.5, (-1.0, 0, 0)), gt, tau=0.02, num_samples=2000)


def test_masks_region_falls_back_to_the_imported_masks(small_scene, tmp_path):
    """A workspace without gt/masks but with masks/NAME.png (an RGBA or masked import) gets
    the same visual hull from them; one with neither is told so."""
    import shutil

    from mvgnerf.data.workspace import Workspace
    from mvgnerf.eval.geometry import build_region

    ws, _ = small_scene
    copy = Workspace(tmp_path / "ws")
    shutil.copytree(ws.root, copy.root, ignore=shutil.ignore_patterns("nerf", "compare", "stereo"))
    gt_region = build_region(EvalMeshConfig(copy.gt_dir / "mesh.ply", gt=copy.gt_dir / "points.ply", workspace=copy.root, region="masks"))
    copy.masks_dir.mkdir()
    for v in copy.views():
        (copy.gt_dir / "masks" / f"{Path(v.name).stem}.png").rename(copy.mask_path(v.name))
    imported = build_region(EvalMeshConfig(copy.gt_dir / "mesh.ply", gt=copy.gt_dir / "points.ply", workspace=copy.root, region="masks"))
    pts = load_ground_truth(ws.gt_dir / "points.ply")[0].points
    assert np.array_equal(gt_region.contains(pts), imported.contains(pts)) and 0 < imported.contains(pts).mean() < 1
    shutil.rmtree(copy.masks_dir)
    with pytest.raises(MvgnerfError, match="neither gt/masks nor masks/"):
        build_region(EvalMeshConfig(copy.gt_dir / "mesh.ply", gt=copy.gt_dir / "points.ply", workspace=copy.root, region="masks"))
