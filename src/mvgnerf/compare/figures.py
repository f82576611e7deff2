"""The comparison's figures: test renders, priors with confidence, meshes from one camera."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mvgnerf.data.workspace import Workspace, render_path
from mvgnerf.report.figures import priors_figure
from mvgnerf.compare.config import CompareConfig


def comparison_figures(ws: Workspace, config: CompareConfig, out: Path, methods: list[dict], gt_mesh: Path | None) -> list[tuple[str, Path, str]]:
    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.images import read_image, write_png
    from mvgnerf.data.preview import depth_panel, normal_panel
    from mvgnerf.report.figures import grid, load_mesh_for_figure, render_mesh

    figs: list[tuple[str, Path, str]] = []
    fig_dir = out / "figures"
    split = ws.split()
    nerfs = [m for m in methods if m["kind"] == "nerf"]
    views = {v.name: v for v in ws.views()}

    def depth_range(d: np.ndarray) -> tuple[float, float] | tuple[None, None]:
        v = d[d > 0]
        return tuple(np.percentile(v, [2, 98])) if len(v) else (None, None)

    for name in list(split.test)[: config.figure_views]:
        stem = Path(name).stem
        gt_d, gt_n = ws.gt_depth_map_path(name), ws.gt_normal_map_path(name)
        ref_depth = read_array(gt_d) if gt_d.is_file() else None
        lo, hi = depth_range(ref_depth) if ref_depth is not None else (None, None)
        cells, labels = [], []
        cells.append([read_image(ws.images_dir / name),
                      depth_panel(ref_depth, lo, hi) if ref_depth is not None else None,
                      normal_panel(read_array(gt_n)) if gt_n.is_file() else None])
        labels.append("ground truth")
        for m in nerfs:
            run_dir = ws.root / m["run"]
            d = read_array(render_path(run_dir, "test", stem, "depth.bin"))
            if lo is None:
                lo, hi = depth_range(d)
            cells.append([read_image(render_path(run_dir, "test", stem, "rgb.png")), depth_panel(d, lo, hi),
                          normal_panel(read_array(render_path(run_dir, "test", stem, "normal.bin")))])
            labels.append(m["name"])
        path = fig_dir / f"renders_{stem}.png"
        write_png(path, grid(cells, labels, ["rgb", "depth", "normal"]))
        figs.append((f"Test view {name}", path, "Rows: the photo with the exact depth and normals, then each method's "
                     "render. Depth: inverse depth, near = red, one colour scale per view; normals in the camera frame."))

    prior = priors_figure(ws, list(split.train)[: config.figure_views], fig_dir / "priors.png")
    if prior is not None:
        figs.append(prior)

    cam_name = next(iter(split.test), None) or next(iter(views), None)
    if cam_name in views:
        view = views[cam_name]
        items = ([("ground truth", gt_mesh)] if gt_mesh is not None else []) + [(m["name"], out / m["mesh"]) for m in methods]
        renders = [render_mesh(mesh, view) if (mesh := load_mesh_for_figure(p)) is not None else None for _, p in items]
        if any(r is not None for r in renders):
            path = fig_dir / "meshes.png"
            write_png(path, grid([renders], None, [n for n, _ in items]))
            figs.append(("Meshes from one camera", path, f"Every mesh ray-cast from test camera {cam_name}; grey = missing mesh."))
    return figs


