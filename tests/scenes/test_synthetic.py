"""The synthetic scene's outputs checked against each other and against analytic shapes."""

import hashlib

import numpy as np
import PIL.Image
import pycolmap
import pytest
import torch
import trimesh

from mvgnerf.data.arrays import read_array
from mvgnerf.data.camera import backproject_depth, generate_rays
from mvgnerf.data.images import read_image, read_mask
from mvgnerf.data.ply import read_point_ply
from mvgnerf.errors import MvgnerfError
from mvgnerf.scenes.synthetic import SceneConfig, generate_scene


@pytest.fixture(scope="module")
def scene(small_scene):
    ws, cfg = small_scene
    mesh = trimesh.load(ws.gt_dir / "mesh.ply", process=False)
    manifest = ws.read_manifest()
    ids = {int(k): v for k, v in manifest["scene"]["objects"].items()}
    return ws, cfg, mesh, ids


def tensors(view):
    return torch.tensor(view.camera.K), torch.tensor(view.cam_from_world)


def test_workspace_opens_in_pycolmap_with_exact_cameras(scene):
    ws, cfg, _, _ = scene
    rec = pycolmap.Reconstruction(str(ws.sparse_dir))
    assert rec.num_reg_images() == cfg.num_views and rec.num_points3D() > 100
    cam = next(iter(rec.cameras.values()))
    assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (96, 72)
    fx = 48 / np.tan(np.radians(cfg.fov_deg) / 2)
    assert np.allclose(cam.params, [fx, fx, 48, 36])
    for image in rec.images.values():
        assert read_image(ws.images_dir / image.name).shape == (72, 96, 3)
    manifest = ws.read_manifest()
    assert set(manifest["split"]["train"]) | set(manifest["split"]["test"]) == {i.name for i in rec.images.values()}
    assert manifest["stages"]["scene"]["config"]["num_views"] == 8


def test_depth_maps_backproject_onto_the_mesh(scene):
    ws, _, mesh, _ = scene
    size = np.linalg.norm(mesh.bounds[1] - mesh.bounds[0])
    for view in ws.views()[:3]:
        depth = read_array(ws.gt_dir / "depth_maps" / f"{view.name}.bin")
        assert (depth > 0).mean() > 0.5
        x = backproject_depth(torch.tensor(depth, dtype=torch.float64), *tensors(view)).numpy()[depth > 0]
        _, dist, _ = trimesh.proximity.closest_point(mesh, x[:: max(1, len(x) // 1500)])
        assert dist.max() < 1e-4 * size


def test_ground_plane_depth_matches_analytic_plane(scene):
    ws, _, _, ids = scene
    ground = [i for i, o in ids.items() if o["name"] == "ground"][0]
    view = ws.views()[0]
    depth = read_array(ws.gt_dir / "depth_maps" / f"{view.name}.bin")
    oid = np.asarray(read_image(ws.gt_dir / "object_ids" / f"{view.name[:-4]}.png")[..., 0] * 255).round()
    o, d = (a.numpy() for a in generate_rays(*tensors(view), 72, 96))
    t_plane = -o[..., 2] / d[..., 2]  # analytic: the ray meets z = 0
    sel = oid == ground
    assert sel.sum() > 100
    assert np.allclose(depth[sel], t_plane[sel], rtol=1e-6)


def test_normals_are_mesh_face_normals_facing_the_camera(scene):
    ws, _, mesh, _ = scene
    view = ws.views()[1]
    depth = read_array(ws.gt_dir / "depth_maps" / f"{view.name}.bin")
    normal = read_array(ws.gt_dir / "normal_maps" / f"{view.name}.bin")
    valid = depth > 0
    assert np.allclose(np.linalg.norm(normal[valid], axis=-1), 1.0, atol=1e-5)
    assert np.all(normal[~valid] == 0)
    x = backproject_depth(torch.tensor(depth, dtype=torch.float64), *tensors(view)).numpy()
    x_cam = x @ view.R.T + view.t
    assert np.all(np.einsum("ij,ij->i", normal[valid], x_cam[valid]) < 0)  # faces the camera
    idx = np.nonzero(valid.ravel())[0][::7]
    _, _, tri = trimesh.proximity.closest_point(mesh, x.reshape(-1, 3)[idx])
    n_world = normal.reshape(-1, 3)[idx] @ view.R  # camera to world
    cos = np.abs(np.einsum("ij,ij->i", n_world, mesh.face_normals[tri]))
    assert np.median(cos) > 1 - 1e-6
    assert np.mean(cos > 0.999) > 0.97  # pixels next to edges may pick a neighbouring face


def test_chrome_sphere_normals_match_the_analytic_sphere(scene):
    ws, _, _, ids = scene
    sphere_id = [i for i, o in ids.items() if o["name"] == "chrome_sphere"][0]
    center, radius = np.array([0.35, 0.42, 0.28]), 0.28  # objects.object_preset
    total = 0
    for view in ws.views():
        depth = read_array(ws.gt_dir / "depth_maps" / f"{view.name}.bin")
        normal = read_array(ws.gt_dir / "normal_maps" / f"{view.name}.bin")
        oid = np.round(read_image(ws.gt_dir / "object_ids" / f"{view.name[:-4]}.png")[..., 0] * 255)
        sel = oid == sphere_id
        total += sel.sum()
        x = backproject_depth(torch.tensor(depth, dtype=torch.float64), *tensors(view)).numpy()[sel]
        assert np.allclose(np.linalg.norm(x - center, axis=1), radius, rtol=2e-3)  # icosphere chords
        n_ref = (x - center) / np.linalg.norm(x - center, axis=1, keepdims=True)
        assert np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", normal[sel] @ view.R, n_ref), -1, 1))).max() < 3
    assert total > 50


def test_gt_points_lie_on_the_surface_and_carry_normals(scene):
    ws, cfg, mesh, _ = scene
    pts = read_point_ply(ws.gt_dir / "points.ply")
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], 1)
    assert 0.3 * cfg.num_gt_points < len(xyz) <= cfg.num_gt_points
    _, dist, tri = trimesh.proximity.closest_point(mesh, xyz[::50])
    assert dist.max() < 1e-6  # mesh.ply stores float32 vertices
    n = np.stack([pts["nx"], pts["ny"], pts["nz"]], 1)[::50]
    assert np.all(np.abs(np.einsum("ij,ij->i", n, mesh.face_normals[tri])) > 0.999)


def test_sparse_tracks_are_exact_projections(scene):
    ws, _, _, _ = scene
    views, pts = ws.model()
    assert len(pts.xyz) > 100
    agree = []
    for p, track in list(zip(pts.xyz, pts.tracks))[:100]:
        assert len(track) >= 2
        for vi, u, v in track:
            uv, z = views[vi].project(p[None])
            assert z[0] > 0 and np.allclose(uv[0], [u, v], atol=1e-9)
            depth = read_array(ws.gt_dir / "depth_maps" / f"{views[vi].name}.bin")
            agree.append(abs(depth[int(v), int(u)] - z[0]) < 0.02 * z[0])
    # visible: the depth map sees the point, up to the slope within a pixel and silhouettes
    assert np.mean(agree) > 0.9


def test_hard_cases_are_present_and_behave_as_labelled(scene):
    ws, _, _, ids = scene
    tags = {t for o in ids.values() for t in o["tags"]}
    assert {"textureless", "shiny", "thin", "ground"} <= tags
    views = ws.views()
    counts = {i: 0 for i in ids}
    grad = {i: [] for i in ids}
    for view in views:
        img = read_image(ws.images_dir / view.name)
        oid = np.round(read_image(ws.gt_dir / "object_ids" / f"{view.name[:-4]}.png")[..., 0] * 255).astype(int)
        mask = read_mask(ws.gt_dir / "masks" / f"{view.name[:-4]}.png")
        ground = [i for i, o in ids.items() if "ground" in o["tags"]]
        assert np.array_equal(mask, (oid > 0) & ~np.isin(oid, ground))
        g = np.abs(np.diff(img.mean(-1), axis=1))
        inner = (oid[:, 1:] == oid[:, :-1])
        for i in ids:
            counts[i] += (oid == i).sum()
            sel = inner & (oid[:, 1:] == i)
            if sel.sum() > 20:
                grad[i].append(np.median(g[sel]))
    assert all(c > 0 for c in counts.values()), counts
    plain = [i for i, o in ids.items() if "textureless" in o["tags"]][0]
    wood = [i for i, o in ids.items() if o["name"] == "box"][0]
    assert np.mean(grad[plain]) < 0.2 * np.mean(grad[wood])  # textureless really is


def test_shiny_object_is_view_dependent_and_lambertian_one_is_not(scene):
    """The same surface points shaded from two viewpoints: chrome changes colour, wood barely."""
    from mvgnerf.scenes.objects import object_preset
    from mvgnerf.scenes.render import SceneMesh, shade

    ws, _, _, ids = scene
    pts = read_point_ply(ws.gt_dir / "points.ply")
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], 1)
    normals = np.stack([pts["nx"], pts["ny"], pts["nz"]], 1)
    mesh = SceneMesh(object_preset())
    eyes = [view.center for view in ws.views()]

    def spread(name):
        oid = [i for i, o in ids.items() if o["name"] == name][0]
        sel = pts["object_id"] == oid
        p, n = xyz[sel][:400], normals[sel][:400]
        diffs = []
        for a, b in [(0, 2), (1, 4), (3, 6)]:
            colours, ok = [], np.ones(len(p), bool)
            for e in (eyes[a], eyes[b]):
                o = np.broadcast_to(e, p.shape).copy()
                tri, t, _ = mesh.first_hit(o, p - o)
                ok &= (tri >= 0) & (t > 1 - 1e-6)  # the point is what this eye sees
                colours.append(shade(mesh, o, p - o))
            diffs.append(np.abs(colours[0] - colours[1])[ok].mean())
        return float(np.mean(diffs))

    assert spread("chrome_sphere") > 4 * spread("box")


def test_generation_is_deterministic(tmp_path, small_scene):
    ws, cfg = small_scene
    again = generate_scene(SceneConfig(**{**cfg.__dict__, "output": tmp_path / "again"}))

    def digest(root):
        return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file() and p.name != "manifest.json"}

    assert digest(ws.root) == digest(again.root)


def test_existing_output_is_kept_unless_overwrite_and_failure_leaves_it_intact(tmp_path, monkeypatch):
    out = tmp_path / "ws"
    cfg = SceneConfig(output=out, num_views=3, width=32, height=24, num_gt_points=2000, num_sparse_points=50, supersample=1)
    generate_scene(cfg)
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    with pytest.raises(MvgnerfError, match="already exists"):
        generate_scene(cfg)
    import mvgnerf.scenes.synthetic as synthetic

    def broken(*args, **kwargs):
        raise RuntimeError("renderer crashed")

    monkeypatch.setattr(synthetic, "render_view", broken)
    with pytest.raises(RuntimeError):
        generate_scene(SceneConfig(**{**cfg.__dict__, "overwrite": True}))
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert [p.name for p in tmp_path.iterdir()] == ["ws"]  # no temporary folder left behind


def test_refuses_to_overwrite_a_folder_that_is_not_a_workspace(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(MvgnerfError, match="not an mvgnerf workspace"):
        generate_scene(SceneConfig(output=tmp_path, overwrite=True, num_views=2, width=8, height=8))
    assert (tmp_path / "precious.txt").read_text() == "keep me"


def test_truck_preset_and_user_mesh_render(tmp_path, shared_data):
    small = dict(num_views=4, width=64, height=48, num_gt_points=5000, num_sparse_points=100, supersample=1)
    truck = generate_scene(SceneConfig(output=tmp_path / "truck", preset="truck", **small))
    assert truck.read_manifest()["scene"]["preset"] == "truck"
    masks = [read_mask(p) for p in sorted((truck.gt_dir / "masks").glob("*.png"))]
    assert all(0.05 < m.mean() < 0.9 for m in masks)
    bunny = generate_scene(SceneConfig(output=tmp_path / "bunny", mesh=shared_data / "meshes" / "bunny.obj", **small))
    mesh = trimesh.load(bunny.gt_dir / "mesh.ply", process=False)
    assert len(mesh.faces) > len(trimesh.load(shared_data / "meshes" / "bunny.obj", force="mesh").faces)
    masks = [read_mask(p) for p in sorted((bunny.gt_dir / "masks").glob("*.png"))]
    assert all(m.mean() > 0.01 for m in masks)


def test_missing_mesh_is_a_clear_error(tmp_path):
    with pytest.raises(MvgnerfError, match="does not exist"):
        generate_scene(SceneConfig(output=tmp_path / "x", mesh=tmp_path / "nope.obj"))


def test_turntable_preset_is_a_weakly_textured_object_on_black(tmp_path):
    from mvgnerf.data.images import read_image
    from mvgnerf.scenes.objects import CLAY, WOOD
    from mvgnerf.scenes.render import albedo

    default = SceneConfig(preset="turntable")
    assert (default.num_views, default.width, default.height, default.fov_deg) == (48, 640, 480, 30.0)
    assert (SceneConfig().width, SceneConfig(preset="turntable", width=100).width) == (320, 100)
    small = dict(num_views=4, width=80, height=60, num_gt_points=5000, num_sparse_points=100, supersample=1)
    ws = generate_scene(SceneConfig(output=tmp_path / "tt", preset="turntable", **small))
    objects = ws.read_manifest()["scene"]["objects"]
    ground = [i for i, o in objects.items() if "ground" in o["tags"]]
    assert [objects[i]["name"] for i in ground] == ["turntable"]
    for path in sorted(ws.images_dir.glob("*.png")):
        ids = np.asarray(PIL.Image.open(ws.gt_dir / "object_ids" / path.name))
        rgb = read_image(path)
        assert (ids == 0).mean() > 0.3  # mostly background at this field of view
        np.testing.assert_allclose(rgb[ids == 0], 0.02, atol=1 / 255)  # constant, featureless
        assert read_mask(ws.gt_dir / "masks" / path.name)[ids == int(ground[0])].sum() == 0
    # weak texture: the clay's albedo varies far less than the textured presets' wood
    x = np.random.default_rng(0).uniform(-1, 1, (20_000, 3))
    assert albedo(CLAY, x).std(0).mean() < 0.5 * albedo(WOOD, x).std(0).mean()
