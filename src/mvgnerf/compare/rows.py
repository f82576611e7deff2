"""One row of Table 1 each: a NeRF variant, its mesh from renders, the COLMAP baseline; the claim."""

from __future__ import annotations

import time
from pathlib import Path

from mvgnerf.data.workspace import Workspace, relative_path, render_path
from mvgnerf.errors import MvgnerfError
from mvgnerf.nerf.losses import METHODS
from mvgnerf.compare.config import BASELINE_LABEL, CompareConfig, train_config


def _image_and_map_metrics(ws: Workspace, run_dir: Path, config: CompareConfig) -> dict:
    from mvgnerf.data.arrays import read_array
    from mvgnerf.eval.images import evaluate_images
    from mvgnerf.eval.maps import map_errors, pool_map_errors

    test = list(ws.split().test)
    def render(stem: str, what: str) -> Path:
        return render_path(run_dir, "test", stem, what)

    pairs = [(render(Path(n).stem, "rgb.png"), ws.images_dir / n) for n in test]
    images = evaluate_images(pairs, device="cpu", use_lpips=config.lpips)
    out = {"psnr": images["psnr"], "ssim": images["ssim"],
           "lpips": images["lpips"]["mean"] if images["lpips"]["available"] else None,
           "lpips_status": images["lpips"], "per_view": images["per_image"]}
    per_view = []
    for n in test:
        gt_depth = ws.gt_depth_map_path(n)
        if not gt_depth.is_file():
            return out
        gt_normal = ws.gt_normal_map_path(n)
        stem = Path(n).stem
        per_view.append(map_errors(
            read_array(render(stem, "depth.bin")), read_array(gt_depth),
            read_array(render(stem, "normal.bin")), read_array(gt_normal) if gt_normal.is_file() else None,
        ))
    out.update(pool_map_errors(per_view))
    return out


def _geometry(mesh_path: Path, gt, region, tau: float | None, classes: dict[int, str] | None = None) -> dict:
    from mvgnerf.eval.geometry import evaluate_geometry, load_mesh

    r = evaluate_geometry(load_mesh(mesh_path), gt, region, tau=tau, classes=classes)
    keys = ("chamfer", "chamfer_mean", "chamfer_gt_to_mesh", "chamfer_mesh_to_gt", "accuracy", "completeness", "precision", "recall",
            "fscore", "tau", "normal_consistency", "num_mesh_faces", "per_class")
    return {k: r[k] for k in keys if k in r}


def nerf_row(ws: Workspace, method: str, config: CompareConfig, out: Path, gt, region, classes,
              trained=None) -> dict:
    """``trained(method)`` is called between the training and the renders (the plan's)."""
    from mvgnerf.mesh import MeshConfig, run_mesh
    from mvgnerf.nerf import RenderConfig, run_render, run_train

    seconds: dict[str, float] = {}
    t = time.perf_counter()
    run_train(train_config(ws.root, method, config))
    seconds["train"] = time.perf_counter() - t
    if trained is not None:
        trained(method)
    run_dir = ws.run_dir(method)
    t = time.perf_counter()
    run_render(RenderConfig(workspace=ws.root, run=method, views="test", device=config.device))
    seconds["render"] = time.perf_counter() - t
    t = time.perf_counter()
    result = _image_and_map_metrics(ws, run_dir, config)
    seconds["eval_images"] = time.perf_counter() - t
    mesh_path = out / "meshes" / f"{method}.ply"
    t = time.perf_counter()
    try:
        run_mesh(MeshConfig(workspace=ws.root, run=method, resolution=config.mesh_resolution, threshold=config.threshold,
                            output=mesh_path, device=config.device))
        result["threshold"] = (ws.stage("mesh") or {}).get("threshold")
    except MvgnerfError as exc:  # e.g. a density that never reaches tau: an empty mesh is this method's result
        result["error"] = f"no mesh: {exc}"
        result["threshold"] = config.threshold if config.threshold != "auto" else None
    seconds["mesh"] = time.perf_counter() - t
    if gt is not None and "error" not in result:
        t = time.perf_counter()
        result.update(_geometry(mesh_path, gt, region, config.fscore_tau, classes))
        seconds["eval_mesh"] = time.perf_counter() - t
    train_stage = (ws.stage("train") or {}).get("runs", {}).get(method, {})
    result.update({
        "name": method, "label": METHODS[method].label, "kind": "nerf", "field": config.train.field,
        "steps": train_stage.get("steps"), "train_seconds": train_stage.get("train_seconds", seconds["train"]),
        "mesh": relative_path(mesh_path, out), "run": relative_path(run_dir, ws.root), "seconds": seconds,
        "total_seconds": sum(seconds.values()),
    })
    return result


# Depth of the training-view renders a TSDF fuses: median, not the expected D̂. On the same fields it gave the
# higher F and lower CD on both presets at 2 and 10 minutes (object 2 min: F 0.876 -> 0.883; truck: 0.897 -> 0.909,
# thin recall 0.39 -> 0.71): a half-transparent pole's expected depth lies behind it.
TSDF_DEPTH = "median"


def renders_row(ws: Workspace, parent: dict, config: CompareConfig, out: Path, gt, region, classes) -> dict:
    """A trained variant's row beyond the paper: its mesh by TSDF fusion of its renders of
    the training views (``mvgnerf mesh --from renders``); image metrics are its parent's."""
    from mvgnerf.mesh import MeshConfig, run_mesh
    from mvgnerf.nerf import RenderConfig, run_render

    method = parent["name"]
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    run_render(RenderConfig(workspace=ws.root, run=method, views="train", normals=False, depth=TSDF_DEPTH,
                            device=config.device))
    seconds["render_train"] = time.perf_counter() - t
    mesh_path = out / "meshes" / f"{method}-renders.ply"
    result: dict = {}
    t = time.perf_counter()
    try:
        run_mesh(MeshConfig(workspace=ws.root, run=method, source="renders", resolution=config.mesh_resolution,
                            output=mesh_path, device=config.device))
    except MvgnerfError as exc:
        result["error"] = f"no mesh: {exc}"
    seconds["fusion"] = time.perf_counter() - t
    if gt is not None and "error" not in result:
        t = time.perf_counter()
        result.update(_geometry(mesh_path, gt, region, config.fscore_tau, classes))
        seconds["eval_mesh"] = time.perf_counter() - t
    result.update({
        "name": f"{method}+renders", "label": f"{parent['label']}, TSDF of renders (beyond the paper)",
        "kind": "from-renders", "parent": method, "field": parent.get("field"), "steps": parent.get("steps"),
        "train_seconds": parent.get("train_seconds"), "mesh": relative_path(mesh_path, out), "run": parent.get("run"),
        "seconds": seconds, "total_seconds": (parent.get("train_seconds") or 0.0) + sum(seconds.values()),
    })
    return result


def baseline_row(ws: Workspace, config: CompareConfig, out: Path, gt, region, classes) -> dict:
    from mvgnerf.mesh import BaselineConfig, run_baseline

    mesh_path = out / "baseline" / "mesh.ply"
    result = {"name": "colmap-poisson", "label": BASELINE_LABEL, "kind": "baseline", "mesh": relative_path(mesh_path, out),
              "fused": relative_path(out / "baseline" / "fused.ply", out)}
    t = time.perf_counter()
    try:
        run_baseline(BaselineConfig(workspace=ws.root, output=out / "baseline"))
    except MvgnerfError as exc:  # an empty Poisson mesh is a result of the baseline, not a failure of compare
        result["error"] = str(exc)
    seconds = {"fusion_poisson": time.perf_counter() - t}
    if gt is not None and "error" not in result:
        t = time.perf_counter()
        result.update(_geometry(mesh_path, gt, region, config.fscore_tau, classes))
        seconds["eval_mesh"] = time.perf_counter() - t
    result.update({"seconds": seconds, "total_seconds": sum(seconds.values())})
    return result


def claim(methods: list[dict]) -> dict | None:
    """The paper's claim on this run, each part checked on the numbers."""
    by = {m["name"]: m for m in methods}
    nerfs = [m for m in methods if m["kind"] == "nerf" and m.get("chamfer") is not None]
    if "mvg-nerf" not in by or "nerf" not in by or by["mvg-nerf"].get("chamfer") is None or by["nerf"].get("chamfer") is None:
        return None
    mvg, nerf = by["mvg-nerf"], by["nerf"]
    checks = [
        {"id": "lowest_chamfer", "holds": mvg["chamfer"] <= min(m["chamfer"] for m in nerfs),
         "text": f"MVG-NeRF has the lowest Chamfer distance of the NeRF variants ({mvg['chamfer']:.3e})"},
        {"id": "highest_fscore", "holds": mvg["fscore"] >= max(m["fscore"] for m in nerfs),
         "text": f"MVG-NeRF has the highest F-score of the NeRF variants ({mvg['fscore']:.3f})"},
        {"id": "chamfer_20pct_below_nerf", "holds": mvg["chamfer"] <= 0.8 * nerf["chamfer"],
         "text": f"its Chamfer distance is at least 20% below NeRF's ({100 * (1 - mvg['chamfer'] / nerf['chamfer']):.0f}% below)"},
        {"id": "psnr_within_half_db", "holds": mvg["psnr"] >= nerf["psnr"] - 0.5,
         "text": f"its PSNR is within 0.5 dB of NeRF's ({mvg['psnr'] - nerf['psnr']:+.2f} dB)"},
    ]
    if mvg.get("depth_mae") is not None and nerf.get("depth_mae") is not None:
        checks.append({"id": "lower_depth_error", "holds": mvg["depth_mae"] < nerf["depth_mae"],
                       "text": f"its test-view depth error is below NeRF's ({mvg['depth_mae']:.4f} vs {nerf['depth_mae']:.4f})"})
    if mvg.get("normal_deg") is not None and nerf.get("normal_deg") is not None:
        checks.append({"id": "lower_normal_error", "holds": mvg["normal_deg"] < nerf["normal_deg"],
                       "text": f"its test-view normal error is below NeRF's ({mvg['normal_deg']:.1f} vs {nerf['normal_deg']:.1f} deg)"})
    return {"holds": all(c["holds"] for c in checks), "checks": checks}

