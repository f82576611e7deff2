"""Real photos end to end, as a user runs them: ``mvgnerf run`` with estimated poses.

    .venv/bin/python benchmarks/bench_photos.py --data ../shared/data                   # kermit, temple_ring, dtu_scan24
    .venv/bin/python benchmarks/bench_photos.py --data ../shared/data --sets kermit

Each set runs ``mvgnerf run PHOTOS -o WORK/SET --poses estimate`` in a fresh process
with the command's defaults (extra options with ``--run-args``), and the table records
the wall time of each stage (the manifest's own record), the whole command's wall
time, the held-out views' PSNR / SSIM (from the run's report), and:

* every set with calibration (temple_ring, dtu_scan24): the SfM poses against it
  (``mvgnerf eval poses``: rotation and centre errors after Sim(3) alignment);
* dtu_scan24: the silhouette IoU of the mesh against DTU's foreground masks on the
  held-out views. The mesh is moved into the calibrated frame by the Sim(3) of the
  camera centres, clipped to the box of DTU's object sphere (``scale_mat``; the
  table and background are outside it), and ray-cast from the calibrated cameras of
  the held-out views (:mod:`mvgnerf.eval.silhouette`).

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


def dtu_iou(data: Path, run: Path, calibrated: Path) -> dict:
    import numpy as np

    from bench_mvs import dtu_mask
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.eval.geometry import load_mesh
    from mvgnerf.eval.poses import evaluate_poses
    from mvgnerf.eval.silhouette import box_clip_planes, silhouette_iou

    ws, ref = Workspace(run), Workspace(calibrated)
    poses = evaluate_poses(ws.views(), ref.views())
    a = poses["alignment"]
    s, R, t = a["scale"], np.array(a["rotation"]), np.array(a["translation"])
    mesh = load_mesh(run / ws.stage("mesh")["outputs"]["mesh"])
    mesh.vertices = np.asarray(mesh.vertices) @ (s * R).T + t
    cams = np.load(data / "dtu_scan24" / "cameras_sphere.npz")
    scale = cams["scale_mat_0"]  # unit sphere -> world: centre and radius of the object
    centre, radius = scale[:3, 3], scale[0, 0]
    test = set(ws.split().test)
    views = [v for v in ref.views() if v.name in test]
    masks = {v.name: dtu_mask(str(data / "dtu_scan24"), v.name) for v in views}
    res = silhouette_iou(mesh, views, masks, stride=2, clip=box_clip_planes(centre - radius, centre + radius))
    return {"iou": res["iou"], "per_view": res["per_view"], "views": len(views), "faces_in_box": res["faces_after_clip"]}


def stage_seconds(log: str) -> dict[str, float]:
    """The "time per stage (estimated -> actual)" block `mvgnerf run` prints, in seconds."""
    out = {}
    block = log[log.rindex("time per stage (estimated -> actual):"):]
    for m in re.finditer(r"^  (\w+) +\S+(?: \w+)? -> ([\d.]+) (s|min|h)$", block, re.M):
        out[m.group(1)] = float(m.group(2)) * {"s": 1, "min": 60, "h": 3600}[m.group(3)]
    return out


def run_set(data: Path, name: str, work: Path, run_args: list[str], reuse: bool) -> dict:
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.eval.poses import evaluate_poses

    out = work / name
    cmd = [str(Path(sys.executable).with_name("mvgnerf")), "run", str(data / SETS[name]), "-o", str(out),
           "--poses", "estimate", "--overwrite", *run_args]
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
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    rows, details = [], {}
    for name in args.sets:
        r = run_set(args.data, name, args.work, shlex.split(args.run_args), name in args.reuse)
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
    record("Real photos end to end: `mvgnerf run` with estimated poses", body, id="photos-end-to-end")


if __name__ == "__main__":
    main()
