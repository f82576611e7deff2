"""Figures of the comparison: labelled image grids and meshes rendered from one camera.

Everything here reads finished results (PNG, COLMAP arrays, PLY) and writes pictures;
it imports no stage. Images are float RGB ``[H, W, 3]`` in ``[0, 1]``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from PIL import Image, ImageDraw, ImageFont

from mvgnerf.data.camera import View
from mvgnerf.data.workspace import Workspace

BACKGROUND = 1.0  # white behind meshes and between panels


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one fixed-size bitmap font
        return ImageFont.load_default()


def label_strip(text: str, width: int, height: int = 18, align: str = "center") -> np.ndarray:
    """A white strip ``[height, width, 3]`` with ``text`` in black."""
    img = Image.new("RGB", (max(width, 1), height), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    font = _font(max(height - 6, 8))
    box = draw.textbbox((0, 0), text, font=font)
    x = 4 if align == "left" else max((width - (box[2] - box[0])) // 2, 0)
    draw.text((x, (height - (box[3] - box[1])) // 2 - box[1]), text, fill=(0, 0, 0), font=font)
    return np.asarray(img, dtype=np.float64) / 255.0


def _fit(image: np.ndarray | None, height: int, width: int) -> np.ndarray:
    """``image`` resized to ``[height, width]`` (nearest), or a light grey "missing" tile."""
    if image is None:
        return np.full((height, width, 3), 0.85)
    image = image[..., :3] if image.ndim == 3 else np.repeat(image[..., None], 3, axis=-1)
    if image.shape[:2] == (height, width):
        return image
    rows = (np.arange(height) * image.shape[0] / height).astype(int)
    cols = (np.arange(width) * image.shape[1] / width).astype(int)
    return image[rows][:, cols]


def grid(
    cells: list[list[np.ndarray | None]],
    row_labels: list[str] | None = None,
    col_labels: list[str] | None = None,
    gap: int = 4,
    label_height: int = 18,
    row_label_width: int = 96,
) -> np.ndarray:
    """Cells ``[rows][cols]`` (``None`` = missing) in one image with white gaps and labels.

    Every cell is drawn at the size of the first one that exists.
    """
    first = next(c for row in cells for c in row if c is not None)
    h, w = first.shape[:2]
    ncols = max(len(r) for r in cells)
    rows_out = []
    if col_labels:
        head = [np.ones((label_height, row_label_width if row_labels else 0, 3))]
        for j in range(ncols):
            head += [np.ones((label_height, gap, 3)), label_strip(col_labels[j] if j < len(col_labels) else "", w, label_height)]
        rows_out.append(np.concatenate(head, axis=1))
    for i, row in enumerate(cells):
        parts = []
        if row_labels:
            lab = np.ones((h, row_label_width, 3))
            lh = min(label_height, h)
            top = (h - lh) // 2
            lab[top : top + lh] = label_strip(row_labels[i], row_label_width, lh, align="left")
            parts.append(lab)
        for j in range(ncols):
            parts += [np.ones((h, gap, 3)), _fit(row[j] if j < len(row) else None, h, w)]
        rows_out += [np.ones((gap, sum(p.shape[1] for p in parts), 3)), np.concatenate(parts, axis=1)]
    width = max(r.shape[1] for r in rows_out)
    rows_out = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=1.0) for r in rows_out]
    return np.concatenate(rows_out, axis=0)


def render_mesh(
    mesh: trimesh.Trimesh,
    view: View,
    light_dir_cam: tuple[float, float, float] = (-0.3, -0.5, 1.0),
    use_colors: bool = False,
) -> np.ndarray:
    """Ray-cast ``mesh`` (world units) through every pixel centre of ``view``: Lambert
    shading with a light fixed to the camera, ``[H, W, 3]``, white where no face is hit.

    Faces are lit from both sides, so inside-out or open meshes still read clearly.
    With ``use_colors`` the vertex colours of the mesh (if any) modulate the shading.
    """
    cam = view.camera
    H, W = cam.height, cam.width
    j, i = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    pix = np.stack([j.ravel(), i.ravel(), np.ones(H * W)], axis=-1)  # [HW, 3]
    dirs_cam = pix @ np.linalg.inv(cam.K).T
    R = view.R
    dirs = dirs_cam @ R  # R.T @ d per row
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    origins = np.broadcast_to(view.center, dirs.shape)
    image = np.full((H * W, 3), BACKGROUND)
    if len(mesh.faces) == 0:
        return image.reshape(H, W, 3)
    try:
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        caster = RayMeshIntersector(mesh)
    except Exception:  # embreex missing: trimesh's pure-numpy caster (slow, same answer)
        caster = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    tri = caster.intersects_first(origins, dirs)  # [HW], -1 = miss
    hit = tri >= 0
    if not hit.any():
        return image.reshape(H, W, 3)
    normals_cam = np.asarray(mesh.face_normals)[tri[hit]] @ R.T
    light = np.asarray(light_dir_cam, dtype=np.float64)
    light = -light / np.linalg.norm(light)  # direction from the surface towards the light
    shade = 0.25 + 0.75 * np.abs(normals_cam @ light)
    base = np.full((int(hit.sum()), 3), 0.82)
    if use_colors and mesh.visual.kind == "vertex":
        vc = np.asarray(mesh.visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
        base = vc[np.asarray(mesh.faces)[tri[hit]]].mean(axis=1)
    image[hit] = np.clip(base * shade[:, None], 0.0, 1.0)
    return image.reshape(H, W, 3)


def load_mesh_for_figure(path: Path) -> trimesh.Trimesh | None:
    """The mesh at ``path`` or ``None`` when it is missing or has no faces."""
    if not Path(path).is_file():
        return None
    mesh = trimesh.load(path, force="mesh", process=False)
    return mesh if isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) else None


def cameras_figure(
    centers: np.ndarray,  # [C, 3] camera centres, world
    axes: np.ndarray,  # [C, 3] unit viewing directions, world
    xyz: np.ndarray,  # [P, 3] sparse points, world
    rgb: np.ndarray | None = None,  # [P, 3] uint8
    size: int = 420,
    max_points: int = 20000,
) -> np.ndarray:
    """The cameras and sparse points in two orthographic panels, ``[size, 2 size + 4, 3]``
    in ``[0, 1]``: from "above" (the plane of the two main directions of the camera
    centres, where a ring or turntable capture lies) and from the side. Cameras are red
    dots with a line along their optical axis."""
    centers, axes, xyz = (np.asarray(a, np.float64).reshape(-1, 3) for a in (centers, axes, xyz))
    mean = centers.mean(0)
    _, _, vt = np.linalg.svd(centers - mean) if len(centers) >= 3 else (None, None, np.eye(3))
    if len(xyz) > max_points:
        keep = np.random.default_rng(0).choice(len(xyz), max_points, replace=False)
        xyz, rgb = xyz[keep], None if rgb is None else np.asarray(rgb)[keep]
    colours = np.full((len(xyz), 3), 90, np.uint8) if rgb is None else np.asarray(rgb, np.uint8)
    everything = np.concatenate([centers, xyz]) if len(xyz) else centers
    reach = float(np.linalg.norm(centers - mean, axis=1).max()) if len(centers) > 1 else 1.0
    panels = []
    for a, b in ((0, 1), (0, 2)):
        basis = vt[[a, b]]  # [2, 3]
        p2 = (everything - mean) @ basis.T
        lo, hi = p2.min(0), p2.max(0)
        scale = 0.9 * size / max(float((hi - lo).max()), 1e-9)
        mid = (lo + hi) / 2

        def px(p, basis=basis, scale=scale, mid=mid):
            q = ((np.asarray(p) - mean) @ basis.T - mid) * scale
            return np.stack([size / 2 + q[..., 0], size / 2 - q[..., 1]], -1)

        im = Image.new("RGB", (size, size), (255, 255, 255))
        draw = ImageDraw.Draw(im)
        for (u, v), c in zip(px(xyz), colours):
            draw.point((float(u), float(v)), fill=tuple(int(x) for x in c))
        tips = px(centers + axes * 0.25 * reach)
        for (u, v), (tu, tv) in zip(px(centers), tips):
            draw.line((float(u), float(v), float(tu), float(tv)), fill=(200, 40, 40), width=1)
            draw.ellipse((u - 2.5, v - 2.5, u + 2.5, v + 2.5), fill=(200, 40, 40))
        panels.append(np.asarray(im, np.float32) / 255.0)
    gap = np.ones((size, 4, 3), np.float32)
    return np.concatenate([panels[0], gap, panels[1]], axis=1)


def priors_figure(ws: Workspace, names: list[str], path: Path) -> tuple[str, Path, str] | None:
    """image | MVS depth | normal | confidence of ``names`` (those with maps), or None."""
    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.images import read_image, resize_image, write_png
    from mvgnerf.data.preview import confidence_panel, depth_panel, normal_panel

    rows, labels = [], []
    for name in names:
        kind = next((k for k in ("geometric", "photometric") if ws.depth_map_path(name, k).is_file()), None)
        if kind is None:
            continue
        d_path, n_path = ws.depth_map_path(name, kind), ws.normal_map_path(name, kind)
        c_path = ws.confidence_map_path(name)
        depth = read_array(d_path)
        rows.append([resize_image(read_image(ws.images_dir / name), depth.shape[1], depth.shape[0]), depth_panel(depth),
                     normal_panel(read_array(n_path)) if n_path.is_file() else None,
                     confidence_panel(read_array(c_path)) if c_path.is_file() else None])
        labels.append(Path(name).stem)
    if not rows:
        return None
    write_png(path, grid(rows, labels, ["image", "MVS depth", "MVS normal", "confidence"]))
    return ("MVS priors of training views", path, "PatchMatch depth and normals with the reprojection "
            "confidence c = exp(-(e/e_bar)^2) (white = 1); black = no estimate. The paper's Fig. 5.")
