"""Geometry of a reconstructed mesh against ground truth (points or a mesh), in world units.

Inputs
------
* The **prediction** is a triangle mesh. Two point sets are taken from it: its
  *vertices* ``V`` (for the paper's Chamfer distance) and ``N`` points *sampled
  uniformly by area* on its triangles ``P``, with their face normals (for the robust
  metrics, which then do not depend on how finely the mesh is triangulated).
* The **ground truth** ``G`` is a point cloud (PLY; ``nx, ny, nz`` used when present),
  or a mesh, which is sampled uniformly like the prediction.
* Everything is restricted to an **evaluation region** (:mod:`mvgnerf.eval.region`):
  points of ``V``, ``P`` and ``G`` outside it are dropped before any distance is
  taken, so background geometry neither helps nor hurts.

Definitions (``d(x, Y) = min_{y in Y} |x - y|``, nearest neighbours by ``cKDTree``)
-------------------------------------------------------------------------------
* **Chamfer distance (the paper's equation)**, squared distances, GT points against mesh
  vertices, the **sum** of the two directions as MVG-NeRF writes it:

      CD_{G->V} = mean_{g in G} d(g, V)^2,   CD_{V->G} = mean_{v in V} d(v, G)^2
      CD        = CD_{G->V} + CD_{V->G}                       (``chamfer``)

  Their mean, ``(CD_{G->V} + CD_{V->G}) / 2``, is kept as ``chamfer_mean`` (what Table 1
  showed before it followed the paper), with both directions. Units: world units squared.
* **Accuracy / completeness (DTU style)**, unsquared, with an outlier cap ``c``:

      accuracy     = mean { d(p, G) : p in P, d(p, G) <= c }
      completeness = mean { d(g, P) : g in G, d(g, P) <= c }
      overall      = (accuracy + completeness) / 2

  Distances above ``c`` are *left out* of the mean, as DTU's evaluation does (its
  ``max_dist`` = 20 mm); the fractions left out are reported
  (``accuracy_outlier_fraction``, ``completeness_outlier_fraction``), and a mesh missing
  half the object shows there and in recall, not in completeness.
* **Precision / recall / F-score (Tanks and Temples style)** at a distance ``tau``:

      precision = |{p in P : d(p, G) < tau}| / |P|
      recall    = |{g in G : d(g, P) < tau}| / |G|
      F         = 2 precision recall / (precision + recall)      (0 when both are 0)

* **Per object class** (synthetic scenes, whose GT points carry the object they lie on,
  with the classes of :func:`object_classes`): recall of class ``C`` over the GT points
  of ``C``; precision of ``C`` over the mesh samples whose nearest GT point (within the
  outlier cap) lies on ``C``; samples with none within the cap belong to no class.

      recall_C    = |{g in G_C : d(g, P) < tau}| / |G_C|
      precision_C = |{p in P_C : d(p, G) < tau}| / |P_C|,   P_C = {p : nearest(p, G) in G_C}

* **Normal consistency**: mean over ``P`` of ``|n_p . n_g|`` with ``g`` the nearest GT
  point, and the same from ``G`` to ``P``, averaged, over the pairs closer than ``c``
  (absolute value: orientation-free, so a mesh with flipped faces is not punished).
  Needs GT normals; ``None`` otherwise.

Sampling ``P`` replaces point-to-surface distances by distances to the nearest sample;
with ``N`` samples over area ``A`` the spacing is ``s ~ sqrt(A / N)`` and the added
error for a distance ``d >> s`` is about ``s^2 / (2 d)``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import trimesh
import tyro
from scipy.spatial import cKDTree

from mvgnerf.data.atomic import atomic_write_text
from mvgnerf.data.ply import read_point_ply
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.eval.region import BoxRegion, MaskRegion

DEFAULT_SAMPLES = 200_000


# object classes, most specific tag first (untagged objects are "textured")
CLASS_TAGS = ("shiny", "textureless", "thin", "ground")


@dataclass
class PointSet:
    """Points ``[N, 3]`` with optional unit normals ``[N, 3]`` and object ids ``[N]``."""

    points: np.ndarray
    normals: np.ndarray | None = None
    object_ids: np.ndarray | None = None

    def select(self, keep: np.ndarray) -> "PointSet":
        return PointSet(self.points[keep], None if self.normals is None else self.normals[keep],
                        None if self.object_ids is None else self.object_ids[keep])

    def __len__(self) -> int:
        return len(self.points)


# --------------------------------------------------------------------------- loading


def load_mesh(path: str | os.PathLike) -> trimesh.Trimesh:
    """A triangle mesh from any format trimesh reads; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise MvgnerfError(f"mesh {path} does not exist", hint="check the path")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for broken files
        raise MvgnerfError(f"mesh {path} cannot be read: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MvgnerfError(f"mesh {path} has no triangles", hint="an empty mesh cannot be evaluated")
    return mesh


def sample_surface(mesh: trimesh.Trimesh, count: int, seed: int = 0) -> PointSet:
    """``count`` points uniform by area on the triangles, with their face normals.

    A point in triangle ``(a, b, c)`` is ``a + s (1 - r2) (b - a) + s r2 (c - a)`` with
    ``s = sqrt(r1)``, ``r1, r2 ~ U(0, 1)``: uniform within the triangle.
    """
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    if not area.sum() > 0:
        raise MvgnerfError("the mesh has zero surface area")
    rng = np.random.default_rng(seed)
    face = rng.choice(len(area), size=count, p=area / area.sum())
    tri = np.asarray(mesh.triangles, dtype=np.float64)[face]  # [N, 3, 3]
    s, r2 = np.sqrt(rng.random(count)), rng.random(count)
    w = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)  # [N, 3] barycentric
    points = np.einsum("nk,nkd->nd", w, tri)
    return PointSet(points, np.asarray(mesh.face_normals, dtype=np.float64)[face])


def load_ground_truth(path: str | os.PathLike, num_samples: int = DEFAULT_SAMPLES, seed: int = 0) -> tuple[PointSet, str]:
    """GT points: a point PLY (vertices only), or a mesh sampled uniformly. Returns the kind too."""
    path = Path(path)
    if not path.is_file():
        raise MvgnerfError(f"ground truth {path} does not exist", hint="pass a point cloud PLY or a mesh with --gt")
    if path.suffix.lower() == ".ply" and not _ply_has_faces(path):
        try:
            props = read_point_ply(path)
        except MvgnerfError:
            cloud = trimesh.load(path, process=False)  # ASCII or other PLY flavours
            props = {k: np.asarray(cloud.vertices)[:, i] for i, k in enumerate("xyz")}
        if not all(k in props for k in "xyz") or len(props["x"]) == 0:
            raise MvgnerfError(f"ground truth {path} holds no points")
        points = np.stack([props[k] for k in "xyz"], axis=1).astype(np.float64)
        normals = None
        if all(f"n{k}" in props for k in "xyz"):
            normals = np.stack([props[f"n{k}"] for k in "xyz"], axis=1).astype(np.float64)
            normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        ids = props["object_id"].astype(np.int64) if "object_id" in props else None
        return PointSet(points, normals, ids), "points"
    return sample_surface(load_mesh(path), num_samples, seed + 1), "mesh"


def _ply_has_faces(path: Path) -> bool:
    with open(path, "rb") as f:
        for _ in range(200):
            line = f.readline()
            if not line or line.strip() == b"end_header":
                break
            parts = line.split()
            if parts[:2] == [b"element", b"face"]:
                return int(parts[2]) > 0
    return False


# --------------------------------------------------------------------------- metrics


def nearest(
    src: np.ndarray, dst: np.ndarray, tree: cKDTree | None = None, upper: float = np.inf
) -> tuple[np.ndarray, np.ndarray]:
    """Distances ``[N]`` from each of ``src [N, 3]`` to its nearest of ``dst [M, 3]``, and indices.

    Beyond ``upper`` the distance is ``inf`` and the index ``M``. A bound matters for
    speed: a k-d tree answers a query far from every point by visiting most of the tree
    (70 k points 2 units off a 50 k point sphere: 5 s unbounded, 0.03 s bounded).
    """
    if len(dst) == 0:
        return np.full(len(src), np.inf), np.full(len(src), 0)
    tree = tree if tree is not None else cKDTree(dst)
    d, i = tree.query(src, k=1, distance_upper_bound=upper)
    return np.asarray(d, dtype=np.float64), np.asarray(i)


def nearest_exact(src: np.ndarray, dst: np.ndarray, tree: cKDTree | None = None, first: float = np.inf) -> np.ndarray:
    """Exact nearest distances: a bounded pass, then an unbounded one for the points beyond ``first``."""
    tree = tree if tree is not None else (cKDTree(dst) if len(dst) else None)
    d, _ = nearest(src, dst, tree, first)
    far = ~np.isfinite(d)
    if far.any() and len(dst):
        d[far] = nearest(src[far], dst, tree)[0]
    return d


def _mean(x: np.ndarray) -> float | None:
    return float(np.mean(x)) if len(x) else None


def chamfer(gt: np.ndarray, vertices: np.ndarray, gt_tree: cKDTree | None = None, first: float = np.inf) -> dict:
    """The paper's Chamfer distance (module doc): squared NN distances, the sum of both ways.

    Exact; ``first`` only speeds it up (:func:`nearest_exact`).
    """
    if len(gt) == 0 or len(vertices) == 0:
        return {"chamfer": None, "chamfer_mean": None, "chamfer_gt_to_mesh": None, "chamfer_mesh_to_gt": None}
    g2v = float(np.mean(nearest_exact(gt, vertices, None, first) ** 2))
    v2g = float(np.mean(nearest_exact(vertices, gt, gt_tree, first) ** 2))
    return {"chamfer": g2v + v2g, "chamfer_mean": (g2v + v2g) / 2, "chamfer_gt_to_mesh": g2v, "chamfer_mesh_to_gt": v2g}


def accuracy_completeness(d_pred_to_gt: np.ndarray, d_gt_to_pred: np.ndarray, cap: float) -> dict:
    """DTU-style means of the distances up to ``cap`` and the fractions above it."""
    acc, comp = d_pred_to_gt[d_pred_to_gt <= cap], d_gt_to_pred[d_gt_to_pred <= cap]
    a, c = _mean(acc), _mean(comp)
    return {
        "accuracy": a,
        "completeness": c,
        "overall": (a + c) / 2 if a is not None and c is not None else None,
        "accuracy_outlier_fraction": float(np.mean(d_pred_to_gt > cap)) if len(d_pred_to_gt) else None,
        "completeness_outlier_fraction": float(np.mean(d_gt_to_pred > cap)) if len(d_gt_to_pred) else None,
        "outlier_cap": float(cap),
    }


def fscore(d_pred_to_gt: np.ndarray, d_gt_to_pred: np.ndarray, tau: float) -> dict:
    """Tanks-and-Temples precision, recall and F-score at ``tau`` (strict ``d < tau``)."""
    p = float(np.mean(d_pred_to_gt < tau)) if len(d_pred_to_gt) else 0.0
    r = float(np.mean(d_gt_to_pred < tau)) if len(d_gt_to_pred) else 0.0
    f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return {"precision": p, "recall": r, "fscore": f, "tau": float(tau)}


def object_classes(objects: dict) -> dict[int, str]:
    """Object id -> class, from a synthetic scene's ``{id: {"name", "tags"}}`` (manifest
    ``scene.objects``): the first of :data:`CLASS_TAGS` among its tags, else "textured"."""
    return {int(k): next((c for c in CLASS_TAGS if c in o["tags"]), "textured") for k, o in objects.items()}


def per_class_scores(
    d_pred_to_gt: np.ndarray,  # [P], inf beyond the cap
    i_pred_to_gt: np.ndarray,  # [P], len(gt) beyond the cap
    d_gt_to_pred: np.ndarray,  # [G]
    gt_ids: np.ndarray,  # [G] object ids
    classes: dict[int, str],
    tau: float,
) -> dict[str, dict]:
    """Precision, recall and F-score per object class (module doc), classes without GT
    points left out."""
    gt_class = np.array([classes.get(int(i), "other") for i in gt_ids], dtype=object)  # [G]
    found = i_pred_to_gt < len(gt_ids)
    pred_class = np.full(len(i_pred_to_gt), None, dtype=object)  # [P]
    pred_class[found] = gt_class[i_pred_to_gt[found]]
    out = {}
    for c in sorted(set(gt_class), key=lambda c: (c == "other", c)):
        g, p = gt_class == c, pred_class == c
        out[c] = {**fscore(d_pred_to_gt[p], d_gt_to_pred[g], tau), "num_gt_points": int(g.sum()),
                  "num_mesh_samples": int(p.sum())}
    return out


def normal_consistency(pred: PointSet, gt: PointSet, i_pred_to_gt: np.ndarray, i_gt_to_pred: np.ndarray) -> float | None:
    """Mean ``|n_p . n_g|`` over nearest pairs, both directions averaged (module doc).

    Indices equal to the other set's length mark points without a neighbour within the
    outlier cap; they are left out.
    """
    if pred.normals is None or gt.normals is None or len(pred) == 0 or len(gt) == 0:
        return None
    ok_a, ok_b = i_pred_to_gt < len(gt), i_gt_to_pred < len(pred)
    if not ok_a.any() or not ok_b.any():
        return None
    a = np.abs(np.sum(pred.normals[ok_a] * gt.normals[i_pred_to_gt[ok_a]], axis=1))
    b = np.abs(np.sum(gt.normals[ok_b] * pred.normals[i_gt_to_pred[ok_b]], axis=1))
    return float((a.mean() + b.mean()) / 2)


def evaluate_geometry(
    mesh: trimesh.Trimesh,
    gt: PointSet,
    region: BoxRegion | MaskRegion | None = None,
    tau: float | None = None,
    cap: float | None = None,
    num_samples: int = DEFAULT_SAMPLES,
    seed: int = 0,
    classes: dict[int, str] | None = None,
) -> dict:
    """Every metric of the module doc, as a JSON-ready dict.

    ``tau`` defaults to 1 % and ``cap`` to 5 % of the region box's largest side (or of
    the GT's bounding box without a box region); both are in world units. ``classes``
    (object id -> class, :func:`object_classes`) adds ``per_class`` scores when the GT
    points carry object ids.
    """
    if len(mesh.faces) == 0:
        raise MvgnerfError("the mesh is empty: nothing to evaluate")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    pred = sample_surface(mesh, num_samples, seed)
    if region is not None:
        gt = gt.select(region.contains(gt.points))
        pred = pred.select(region.contains(pred.points))
        vertices = vertices[region.contains(vertices)]
    if len(gt) == 0:
        raise MvgnerfError("no ground-truth point lies inside the evaluation region", hint="check the region / --gt")
    size = region.size if isinstance(region, BoxRegion) else float(np.max(np.ptp(gt.points, axis=0)))
    tau = 0.01 * size if tau is None else float(tau)
    cap = 5.0 * tau if cap is None else float(cap)
    if not (tau > 0 and cap > 0):
        raise MvgnerfError(f"tau and the outlier cap must be positive, got {tau} and {cap}")

    gt_tree = cKDTree(gt.points)
    bound = max(cap, tau) * (1 + 1e-9)  # every robust metric is decided within it
    d_p2g, i_p2g = nearest(pred.points, gt.points, gt_tree, bound)  # [P], inf beyond the bound
    d_g2p, i_g2p = nearest(gt.points, pred.points, None, bound)  # [G]
    result = {
        "num_gt_points": len(gt),
        "num_mesh_samples": len(pred),
        "num_mesh_vertices": int(len(vertices)),
        "num_mesh_faces": int(len(mesh.faces)),
        "region": region.describe() if region is not None else {"type": "none"},
        **chamfer(gt.points, vertices, gt_tree, bound),
        **accuracy_completeness(d_p2g, d_g2p, cap),
        **fscore(d_p2g, d_g2p, tau),
        "normal_consistency": normal_consistency(pred, gt, i_p2g, i_g2p),
    }
    if classes is not None and gt.object_ids is not None:
        result["per_class"] = per_class_scores(d_p2g, i_p2g, d_g2p, gt.object_ids, classes, tau)
    return result


def format_table(result: dict) -> str:
    """A short human-readable summary of :func:`evaluate_geometry`'s result."""

    def f(v, pct=False) -> str:
        if v is None:
            return "n/a"
        return f"{100 * v:.2f} %" if pct else f"{v:.5g}"

    rows = [
        ("Chamfer (sum of both ways, squared; the paper's)", f(result["chamfer"])),
        ("accuracy (mean, capped)", f(result["accuracy"])),
        ("completeness (mean, capped)", f(result["completeness"])),
        ("overall", f(result["overall"])),
        (f"precision @ {result['tau']:.4g}", f(result["precision"], True)),
        (f"recall @ {result['tau']:.4g}", f(result["recall"], True)),
        (f"F-score @ {result['tau']:.4g}", f(result["fscore"], True)),
        ("normal consistency", f(result["normal_consistency"])),
        ("points (GT / mesh samples / vertices)",
         f"{result['num_gt_points']} / {result['num_mesh_samples']} / {result['num_mesh_vertices']}"),
    ]
    for name, c in result.get("per_class", {}).items():
        rows.append((f"{name}: precision / recall / F", f"{f(c['precision'], True)} / {f(c['recall'], True)} / "
                     f"{f(c['fscore'], True)}"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


# --------------------------------------------------------------------------- command


@dataclass
class EvalMeshConfig:
    """Compare a mesh with ground truth: Chamfer, accuracy/completeness, F-score, normals."""

    mesh: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="MESH")]]
    """Mesh to evaluate (PLY, OBJ, STL, OFF), in world units."""
    gt: Path
    """Ground truth: a point cloud PLY (e.g. WS/gt/points.ply) or a mesh, which is sampled uniformly."""
    workspace: Path | None = None
    """Workspace whose normalisation box (or gt/masks) bounds the region (default: the workspace holding --gt or the mesh)."""
    region: Literal["box", "masks", "none"] = "box"
    """Evaluation region: the workspace's scene box, the visual hull of the foreground masks (WS/gt/masks of a built-in scene, else WS/masks/ that `mvgnerf sfm --poses known` keeps from alpha or a capture's masks), or everything."""
    box_min: tuple[float, float, float] | None = None
    """Lower corner of the evaluation box in world units (overrides the workspace's)."""
    box_max: tuple[float, float, float] | None = None
    """Upper corner of the evaluation box in world units (overrides the workspace's)."""
    mask_dilate: int = 2
    """Pixels the masks are dilated by for --region masks."""
    tau: float | None = None
    """F-score distance threshold in world units (default: 1% of the box's largest side)."""
    outlier_cap: float | None = None
    """Distances above this are left out of accuracy/completeness (default: 5 x tau)."""
    num_samples: int = DEFAULT_SAMPLES
    """Points sampled uniformly on the mesh (and on a GT mesh)."""
    seed: int = 0
    """Seed of the surface sampling."""
    output: Path | None = None
    """Where to write the JSON report (default: beside the mesh, MESH_STEM.eval.json)."""


def workspace_classes(ws: Workspace | None) -> dict[int, str] | None:
    """Object id -> class of a synthetic scene's workspace (:func:`object_classes`), else None."""
    if ws is None or not ws.exists():
        return None
    objects = ws.read_manifest().get("scene", {}).get("objects")
    return object_classes(objects) if objects else None


def find_workspace(*paths: Path) -> Workspace | None:
    """The first workspace (folder with a manifest) holding one of ``paths``."""
    for path in paths:
        for parent in Path(path).resolve().parents:
            if Workspace(parent).exists():
                return Workspace(parent)
    return None


def build_region(config: EvalMeshConfig) -> BoxRegion | MaskRegion | None:
    if config.region == "none":
        return None
    ws = Workspace(config.workspace) if config.workspace is not None else find_workspace(config.gt, config.mesh)
    if config.region == "box":
        if config.box_min is not None and config.box_max is not None:
            return BoxRegion(np.array(config.box_min), np.array(config.box_max))
        if ws is None:
            raise MvgnerfError(
                "no evaluation box: the mesh and --gt lie in no workspace",
                hint="pass --workspace, --box-min and --box-max, or --region none",
            )
        norm = ws.normalization()
        lo = np.array(config.box_min) if config.box_min is not None else norm.box_min
        hi = np.array(config.box_max) if config.box_max is not None else norm.box_max
        return BoxRegion(lo, hi)
    if ws is None:
        raise MvgnerfError("--region masks needs a workspace with gt/masks or masks/", hint="pass --workspace")
    from mvgnerf.data.images import read_mask

    views = ws.views()
    masks = {}
    for v in views:  # the exact masks of a built-in scene, else the import's (alpha or a source's masks)
        path = ws.gt_dir / "masks" / f"{Path(v.name).stem}.png"
        path = path if path.is_file() else ws.mask_path(v.name)
        if path.is_file():
            masks[v.name] = read_mask(path)
    if not masks:
        raise MvgnerfError(f"--region masks: {ws.root} has neither gt/masks nor masks/",
                           hint="import photos with alpha or masks (`mvgnerf sfm --poses known`), or use --region box")
    return MaskRegion(views, masks, dilate_px=config.mask_dilate)


def run_eval_mesh(config: EvalMeshConfig) -> int:
    """Evaluate, print a table and write the JSON report atomically."""
    mesh = load_mesh(config.mesh)
    gt, gt_kind = load_ground_truth(config.gt, config.num_samples, config.seed)
    region = build_region(config)
    ws = Workspace(config.workspace) if config.workspace is not None else find_workspace(config.gt, config.mesh)
    result = evaluate_geometry(mesh, gt, region, config.tau, config.outlier_cap, config.num_samples, config.seed,
                               classes=workspace_classes(ws))
    result |= {"mesh_path": str(config.mesh), "gt_path": str(config.gt), "gt_kind": gt_kind}
    out = config.output if config.output is not None else config.mesh.with_name(config.mesh.stem + ".eval.json")
    atomic_write_text(out, json.dumps(result, indent=2) + "\n")
    print(format_table(result))
    print(f"wrote {out}")
    return 0
