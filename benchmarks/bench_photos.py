"""Real photos end to end, as a user runs them: ``mvgnerf run`` with estimated poses.

    .venv/bin/python benchmarks/bench_photos.py --data ../shared/data                   # kermit, temple_ring, dtu_scan24
    .venv/bin/python benchmarks/bench_photos.py --data ../shared/data --sets kermit
    .venv/bin/python benchmarks/bench_photos.py --sets dtu_scan24 --poses known --meshes   # every mesh's IoU

Each set runs ``mvgnerf run PHOTOS -o WORK/SET --poses estimate`` in a fresh process
with the command's defaults (extra options with ``--run-args``), and the table records
the wall time of each stage (the manifest's own record), the whole command's wall
time, the held-out views' PSNR / SSIM (from the run's report), and:

* every set with calibration (temple_ring, dtu_scan24): the SfM poses against it
  (``mvgnerf eval poses``: rotation and centre errors after Sim(3) alignment);
* dtu_scan24: the silhouette IoU of the mesh against DTU's foreground masks on the
  held-out views. The mesh is moved into the calibrated frame by the Sim(3) of the
  camera centres, clipped to the box of DTU's object sphere (``scale_mat``; the
  background is outside it, the table near the object is not), and ray-cast from the
  calibrated cameras of the held-out views (:mod:`mvgnerf.eval.silhouette`).

``--meshes`` scores instead, on dtu_scan24, every mesh the workspace can give beside the
run's own (RESULTS ``photos-dtu-meshes``, ``photos-dtu-meshes-estimated-poses`` with ``--poses
estimate``): marching cubes at the paper's tau = 50, TSDF
fusion of the field's depth renders of the training views (rendered at 1/4 size:
DTU's 44 training views at full size would take about 20 minutes on 2 cores) and COLMAP fusion + Poisson of the same MVS maps
(``mvgnerf baseline``), each timed. Beside the score, diagnostics of where each mesh's
errors lie: the pixels it covers off the masks and the mask pixels it misses; the IoU
with the meshes also clipped above the table (a plane fitted to the MVS depths off the
training masks); and the IoU with the faces outside the training masks' visual hull
dropped. The held-out masks only score.

The photos and everything made from them stay in the work folder (their licences
forbid copying them into the repository).
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table  # noqa: E402

SETS = {"kermit": "kermit/images", "temple_ring": "temple_ring", "dtu_scan24": "dtu_scan24/image"}
STAGES = ("sfm", "mvs", "confidence", "train", "render", "mesh")


def reference_workspace(data: Path, name: str, work: Path) -> Path | None:
    """The calibrated cameras, imported once (``--poses known``) for the pose and IoU checks."""
    from mvgnerf.sfm import SfmConfig, run_sfm

    if name == "kermit":
        return None
    root = work / f"{name}-calibrated"
    if not (root / "manifest.json").exists():
        run_sfm(SfmConfig(images=data / name, output=root, poses="known", triangulate=False, overwrite=True))
    return root


def dtu_frame(data: Path, run: Path, calibrated: Path) -> dict:
    """What scoring in DTU's calibrated frame needs: the Sim(3) from the run's frame, the
    object sphere, and the calibrated views of the split with their masks."""
    import numpy as np

    from bench_mvs import dtu_mask
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.eval.poses import evaluate_poses
    from mvgnerf.eval.region import MaskRegion

    ws, ref = Workspace(run), Workspace(calibrated)
    a = evaluate_poses(ws.views(), ref.views())["alignment"]
    cams = np.load(data / "dtu_scan24" / "cameras_sphere.npz")
    scale = cams["scale_mat_0"]  # unit sphere -> world: centre and radius of the object
    split = ws.split()
    views = {v.name: v for v in ref.views()}
    test = [views[n] for n in split.test if n in views]
    train = [views[n] for n in split.train if n in views]
    train_masks = {v.name: dtu_mask(str(data / "dtu_scan24"), v.name) for v in train}
    return {
        "cal_from_run": (a["scale"], np.array(a["rotation"]), np.array(a["translation"])),
        "centre": scale[:3, 3], "radius": scale[0, 0], "test": test, "train": train,
        "test_masks": {v.name: dtu_mask(str(data / "dtu_scan24"), v.name) for v in test},
        "train_masks": train_masks,
        "train_hull": MaskRegion(train, train_masks, dilate_px=HULL_DILATE_PX),
    }


TABLE_TOLERANCE = 0.01  # of the object sphere's radius: the table plane's RANSAC inlier band, and its clip's margin
HULL_DILATE_PX = 4  # the training masks' dilation for the hull column (forgives their border)


def table_plane(data: Path, run: Path, frame: dict) -> tuple:
    """The table DTU's object stands on, in the calibrated frame: Open3D's RANSAC plane of
    the training views' MVS depths (geometric maps, shared by every mesh) off the object's
    masks and inside its sphere's box, its normal turned towards the sphere's centre.
    Returns ``(point, normal, inliers, candidates)``."""
    import numpy as np
    import open3d as o3d
    import torch

    from bench_mvs import dtu_mask
    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.camera import backproject_depth
    from mvgnerf.data.workspace import Workspace

    ws = Workspace(run)
    s, R, t = frame["cal_from_run"]
    centre, radius = frame["centre"], frame["radius"]
    views = {v.name: v for v in ws.views()}
    points = []
    for v in frame["train"]:
        depth = read_array(ws.depth_map_path(v.name, "geometric"))  # [h, w]
        h, w = depth.shape
        cam = views[v.name].camera.resized(w, h)
        xyz = backproject_depth(torch.as_tensor(depth, dtype=torch.float64), torch.as_tensor(cam.K),
                                torch.as_tensor(views[v.name].cam_from_world)).numpy()  # [h, w, 3] run frame
        off = (depth > 0) & ~dtu_mask(str(data / "dtu_scan24"), v.name, shape=(h, w))
        points.append(xyz[off] @ (s * R).T + t)
    pts = np.concatenate(points)
    pts = pts[np.all(np.abs(pts - centre) <= radius, axis=1)]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.utility.random.seed(0)
    (a, b, c, d), inliers = cloud.segment_plane(TABLE_TOLERANCE * radius, 3, 2000)
    normal = np.array([a, b, c]) / np.linalg.norm([a, b, c])
    point = -d * np.array([a, b, c]) / np.dot([a, b, c], [a, b, c])
    if (centre - point) @ normal < 0:
        normal = -normal
    return point, normal, len(inliers), len(pts)


def dtu_iou(data: Path, run: Path, calibrated: Path, mesh_path: Path | None = None, frame: dict | None = None,
            table: tuple | None = None) -> dict:
    """The mesh's silhouette IoU on the held-out views (module doc), clipped to the object
    sphere's box; with ``table`` (:func:`table_plane`) also above the table, and with the
    training masks' visual hull, inside it (both diagnostics: the first column is the score)."""
    import numpy as np
    import trimesh

    from mvgnerf.data.workspace import Workspace
    from mvgnerf.eval.geometry import load_mesh
    from mvgnerf.eval.silhouette import box_clip_planes, silhouette_iou

    ws = Workspace(run)
    frame = frame or dtu_frame(data, run, calibrated)
    s, R, t = frame["cal_from_run"]
    mesh = load_mesh(mesh_path or run / ws.stage("mesh")["outputs"]["mesh"])
    mesh.vertices = np.asarray(mesh.vertices) @ (s * R).T + t
    centre, radius = frame["centre"], frame["radius"]
    box = box_clip_planes(centre - radius, centre + radius)
    views, masks = frame["test"], frame["test_masks"]
    res = silhouette_iou(mesh, views, masks, stride=2, clip=box)
    out = {"iou": res["iou"], "per_view": res["per_view"], "views": len(views), "faces_in_box": res["faces_after_clip"],
           "extra": res["extra"], "missing": res["missing"]}
    if table is not None:
        point, normal = table[0], table[1]
        above = silhouette_iou(mesh, views, masks, stride=2, clip=box + [(point + normal * TABLE_TOLERANCE * radius, normal)])
        out.update(iou_above_table=above["iou"], extra_above_table=above["extra"])
        faces = np.asarray(mesh.faces)
        carved = trimesh.Trimesh(mesh.vertices, faces[frame["train_hull"].contains(np.asarray(mesh.vertices))[faces].all(axis=1)],
                                 process=False)
        out["iou_in_hull"] = silhouette_iou(carved, views, masks, stride=2, clip=box)["iou"]
    return out


TSDF_DOWNSCALE = 4


def dtu_meshes(data: Path, run: Path, calibrated: Path) -> list[list]:
    """Rows (mesh, seconds, IoU, per-view IoU range) for every mesh of the DTU workspace ``run``."""
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.mesh import BaselineConfig, MeshConfig, run_baseline, run_mesh
    from mvgnerf.nerf import RenderConfig, run_render

    ws = Workspace(run)
    method = None  # the workspace's latest run: `mvgnerf run` trains one
    own = ws.stage("mesh")
    source = own["config"].get("source", "density")
    made = [(f"the run's mesh ({source}" + (f", threshold {own['threshold']:.1f}" if source == "density" else "") + ")",
             own["seconds"], run / own["outputs"]["mesh"])]
    t = time.perf_counter()
    run_mesh(MeshConfig(workspace=run, run=method, threshold=50.0, output=run / "mesh" / "tau50.ply"))
    made.append(("density, tau = 50 (the paper's)", time.perf_counter() - t, run / "mesh" / "tau50.ply"))
    t = time.perf_counter()
    run_render(RenderConfig(workspace=run, run=method, views="train", downscale=TSDF_DOWNSCALE, normals=False,
                            depth="median"))
    render_s = time.perf_counter() - t
    t = time.perf_counter()
    run_mesh(MeshConfig(workspace=run, run=method, source="renders", output=run / "mesh" / "renders.ply"))
    made.append((f"TSDF of renders of {len(ws.split().train)} training views at 1/{TSDF_DOWNSCALE} size",
                 render_s + time.perf_counter() - t, run / "mesh" / "renders.ply"))
    t = time.perf_counter()
    run_baseline(BaselineConfig(workspace=run))
    made.append(("COLMAP fusion + Poisson (same maps)", time.perf_counter() - t,
                 run / ws.stage("baseline")["outputs"]["mesh"]))
    extra = {k: v for k, v in own.items() if k not in ("finished", "config", "outputs", "seconds")}
    ws.record_stage("mesh", own["config"], own["outputs"], own["seconds"], **extra)  # the run's mesh stays its record
    frame = dtu_frame(data, run, calibrated)
    table = table_plane(data, run, frame)
    print(f"table plane: {table[2]} of {table[3]} off-mask MVS points within the band", flush=True)
    rows = []
    for label, seconds, path in made:
        r = dtu_iou(data, run, calibrated, path, frame, table)
        per_view = list(r["per_view"].values())
        rows.append([label, f"{seconds:.0f}", f"{r['iou']:.3f}", f"{min(per_view):.3f}-{max(per_view):.3f}",
                     f"{r['extra']:.3f} / {r['missing']:.3f}", f"{r['iou_above_table']:.3f}",
                     f"{r['extra_above_table']:.3f}", f"{r['iou_in_hull']:.3f}", r["faces_in_box"]])
        print(label, rows[-1], flush=True)
    return rows, table


def stage_seconds(log: str) -> dict[str, float]:
    """The "time per stage (estimated -> actual)" block `mvgnerf run` prints, in seconds."""
    out = {}
    block = log[log.rindex("time per stage (estimated -> actual):"):]
    for m in re.finditer(r"^  (\w+) +\S+(?: \w+)? -> ([\d.]+) (s|min|h)$", block, re.M):
        out[m.group(1)] = float(m.group(2)) * {"s": 1, "min": 60, "h": 3600}[m.group(3)]
    return out


def run_set(data: Path, name: str, work: Path, run_args: list[str], reuse: bool, poses: str = "estimate") -> dict:
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.eval.poses import evaluate_poses

    out = work / name
    photos = data / (name if poses == "known" else SETS[name])  # known: the folder that holds the calibration
    cmd = [str(Path(sys.executable).with_name("mvgnerf")), "run", str(photos), "-o", str(out),
           "--poses", poses, "--overwrite", *run_args]
    log_path = work / f"{name}.log"
    if reuse and log_path.is_file() and "run finished in" in log_path.read_text():
        log = log_path.read_text()
        wall = float(re.search(r"run finished in (\d+) s", log).group(1))
    else:
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        log = proc.stdout + proc.stderr
        log_path.write_text(log)
        if proc.returncode != 0:
            return {"error": log[-2000:], "wall_s": wall, "command": shlex.join(cmd)}
    ws = Workspace(out)
    result = {"wall_s": wall, "command": shlex.join(cmd), "stages": stage_seconds(log)}
    page = (out / "report.html").read_text()
    m = re.search(r"<td>test PSNR / SSIM</td><td>([\d.]+) dB / ([\d.]+)</td>", page)
    result["psnr"], result["ssim"] = (float(m.group(1)), float(m.group(2))) if m else (None, None)
    result["registered"] = len(ws.views())
    result["maps"] = (ws.stage("mvs") or {}).get("image_size", {}).get("map_sizes")
    calibrated = reference_workspace(data, name, work)
    if calibrated is not None:
        p = evaluate_poses(ws.views(), Workspace(calibrated).views())
        result["rotation_deg_median"] = p["rotation_error_deg"]["median"]
        result["center_error_median"] = p["center_error"]["median"]
        result["photos"] = p["num_reference"]
    if name == "dtu_scan24":
        result["dtu"] = dtu_iou(data, out, calibrated)
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    ap.add_argument("--work", type=Path, default=Path("/tmp/mvgnerf-bench-photos"))
    ap.add_argument("--sets", nargs="+", default=list(SETS), choices=list(SETS))
    ap.add_argument("--run-args", default="", help="extra options of `mvgnerf run`, one string")
    ap.add_argument("--reuse", nargs="*", default=[], choices=list(SETS),
                    help="sets whose finished run in --work is scored again instead of rerun")
    ap.add_argument("--poses", default="estimate", choices=["estimate", "known"],
                    help="`mvgnerf run --poses`: estimate (SfM, the default) or known (the sets' calibration)")
    ap.add_argument("--meshes", action="store_true",
                    help="dtu_scan24: score tau = 50, TSDF of renders and COLMAP fusion + Poisson beside the run's mesh (photos-dtu-meshes[-estimated-poses]) instead of recording photos-end-to-end")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    rows, details = [], {}
    for name in args.sets:
        r = run_set(args.data, name, args.work, shlex.split(args.run_args), name in args.reuse, args.poses)
        details[name] = r
        print(name, json.dumps(r)[:600], flush=True)
        if "error" in r:
            rows.append([name, "failed", "", "", "", "", "", "", "", f"{r['wall_s'] / 60:.1f}", "", "", r["error"][-120:]])
            continue
        st = r["stages"]
        rows.append([name, f"{r['registered']}" + (f"/{r['photos']}" if "photos" in r else ""),
                     "x".join(map(str, r["maps"][0])) if r.get("maps") else "-",
                     *[f"{st[s]:.0f}" if st.get(s) is not None else "-" for s in STAGES], f"{r['wall_s'] / 60:.1f}",
                     f"{r['psnr']:.2f} / {r['ssim']:.3f}" if r["psnr"] is not None else "-",
                     (f"{r['rotation_deg_median']:.2f} deg / {r['center_error_median']:.4f}"
                      if "rotation_deg_median" in r else "-"),
                     f"{r['dtu']['iou']:.3f}" if "dtu" in r else "-"])
    body = table(["set", "registered", "MVS maps", *[f"{s} s" for s in STAGES], "total min", "test PSNR / SSIM",
                  "poses: median rot / centre (of scene size)", "DTU mesh IoU (held-out masks)"], rows)
    (args.work / "results.json").write_text(json.dumps(details, indent=2))
    if args.meshes and "dtu_scan24" in details and "error" not in details["dtu_scan24"]:
        r = details["dtu_scan24"]
        shown = shlex.join(["mvgnerf", *shlex.split(r["command"])[1:]]).replace(str(args.data), "DATA")
        mesh_rows, plane = dtu_meshes(args.data, args.work / "dtu_scan24",
                                      reference_workspace(args.data, "dtu_scan24", args.work))
        record("DTU scan 24: every mesh's silhouette IoU", table(
            ["mesh", "seconds", "IoU (held-out masks)", "per view", "extra / missing", "IoU above the table",
             "extra above the table", "IoU in the training masks' hull", "faces in box"], mesh_rows)
            + f"\n\n`{shown}` ({r['wall_s'] / 60:.1f} min; held-out PSNR / SSIM {r['psnr']} / {r['ssim']}), "
            "then every other mesh of its workspace, scored as `photos-end-to-end` scores the run's (the module doc). "
            "Seconds: the mesh's own work (for the TSDF, the renders of the training views and the fusion). "
            "IoU (held-out masks) is the score; the other columns say where its errors are. Extra / missing: "
            "covered pixels off the masks and mask pixels not covered, as fractions of the masks' area. "
            "Above the table: the same, the meshes also clipped "
            f"{TABLE_TOLERANCE:g} radius above the table plane (Open3D's RANSAC plane of the training views' MVS "
            f"depths off the masks, {plane[2]} of {plane[3]} points within {TABLE_TOLERANCE:g} radius). "
            "In the training masks' hull: the faces outside the visual hull of the training views' masks "
            f"(dilated {HULL_DILATE_PX} px) dropped first; the held-out masks are not used for either.",
            id="photos-dtu-meshes" + ("" if args.poses == "known" else "-estimated-poses"))
    if args.poses != "estimate" or args.meshes:
        return  # photos-end-to-end is the record of the runs alone, with estimated poses
    record("Real photos end to end: `mvgnerf run` with estimated poses", body, id="photos-end-to-end")


if __name__ == "__main__":
    main()
