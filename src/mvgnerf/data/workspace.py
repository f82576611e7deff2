"""The workspace directory every stage reads from and writes to.

Layout (COLMAP's own for ``images/``, ``sparse/`` and ``stereo/``, so COLMAP and
pycolmap open it as an undistorted dense workspace)::

    WS/
      images/              undistorted PINHOLE images (photos with alpha composited over a
                           background at import: manifest stages.sfm.alpha)
      masks/NAME.png       optional foreground masks of images/NAME (COLMAP's mask naming, 0 =
                           background): an image's alpha > 0.5, or a source's own masks
      sparse/              COLMAP model (cameras, images, points3D; .bin)
      stereo/              depth_maps/NAME.KIND.bin, normal_maps/NAME.KIND.bin (KIND photometric
                           or geometric), confidence_maps/NAME.bin (reprojection confidence),
                           confidence_maps_binary/NAME.bin (the binary ablation's), *.cfg
      nerf/RUN/            a trained run: checkpoint, renders/SUBSET/STEM_{rgb,depth,normal}.*
      gt/                  ground truth of synthetic scenes (depth_maps/, normal_maps/,
                           masks/, mesh.ply, points.ply)
      manifest.json        which stages ran, with which settings, what they wrote;
                           the train/test split; the world-to-NeRF normalisation

Every write goes through :mod:`mvgnerf.data.atomic`, so a failed or interrupted
stage leaves the previous results intact.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from pathlib import Path
from typing import Any

from mvgnerf.data.atomic import atomic_write_text
from mvgnerf.data.camera import View
from mvgnerf.data.colmap import SparsePoints, read_model
from mvgnerf.data.normalization import Normalization
from mvgnerf.data.split import Split
from mvgnerf.data.stereo import write_stereo_configs
from mvgnerf.errors import MvgnerfError

MANIFEST_FORMAT = "mvgnerf-workspace"
MAP_KINDS = ("photometric", "geometric")
CONFIDENCE_MODES = ("reprojection", "binary")
MANIFEST_VERSION = 1


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def jsonable(value: Any) -> Any:
    """``value`` with paths as strings and arrays as lists, recursively (for JSON)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, os.PathLike):
        return str(value)
    if hasattr(value, "tolist"):
        return value.tolist()
    return value


def relative_path(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` where it lies inside it (for records that move with
    the workspace), else ``path`` as it is."""
    try:
        return str(Path(path).resolve().relative_to(Path(root).resolve()))
    except ValueError:
        return str(path)


def render_path(run_dir: Path, subset: str, stem: str, what: str) -> Path:
    """``RUN_DIR/renders/SUBSET/STEM_WHAT``: ``what`` is ``rgb.png``, ``depth.png``, ``depth.bin``,
    ``normal.png`` or ``normal.bin``, ``STEM`` the image name without its extension (or a frame's)."""
    return Path(run_dir) / "renders" / subset / f"{stem}_{what}"


class Workspace:
    """A workspace rooted at ``root``. Creating the object touches no file."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)

    # layout
    @property
    def images_dir(self) -> Path:
        return self.root / "images"

    @property
    def sparse_dir(self) -> Path:
        return self.root / "sparse"

    @property
    def stereo_dir(self) -> Path:
        return self.root / "stereo"

    @property
    def gt_dir(self) -> Path:
        return self.root / "gt"

    @property
    def masks_dir(self) -> Path:
        return self.root / "masks"

    def mask_path(self, name: str) -> Path:
        """``masks/NAME.png``: the foreground mask of image ``NAME`` (with its extension, as
        COLMAP's ``mask_path`` names them), where the import wrote one."""
        return self.masks_dir / f"{name}.png"

    @property
    def manifest_path(self) -> Path:
        return self.root / "manifest.json"

    @property
    def depth_maps_dir(self) -> Path:
        return self.stereo_dir / "depth_maps"

    @property
    def normal_maps_dir(self) -> Path:
        return self.stereo_dir / "normal_maps"

    @property
    def patch_match_cfg_path(self) -> Path:
        return self.stereo_dir / "patch-match.cfg"

    @property
    def fusion_cfg_path(self) -> Path:
        return self.stereo_dir / "fusion.cfg"

    @property
    def fused_path(self) -> Path:
        return self.stereo_dir / "fused.ply"

    def make_map_dirs(self) -> None:
        """COLMAP's map folders: ``stereo/depth_maps``, ``normal_maps``, ``consistency_graphs``."""
        for d in (self.depth_maps_dir, self.normal_maps_dir, self.stereo_dir / "consistency_graphs"):
            d.mkdir(parents=True, exist_ok=True)

    def write_dense_layout(self, names: list[str]) -> None:
        """COLMAP's dense layout as its undistorter writes it: the map folders, ``patch-match.cfg``
        with ``__auto__, 20`` for each of ``names`` (PatchMatch picks the 20 images sharing
        most sparse points) and ``fusion.cfg``."""
        self.make_map_dirs()
        write_stereo_configs(self.stereo_dir, {n: None for n in names})

    def depth_map_path(self, name: str, kind: str) -> Path:
        """``stereo/depth_maps/NAME.KIND.bin`` (COLMAP's name; ``NAME`` with its extension)."""
        return self.depth_maps_dir / f"{name}.{kind}.bin"

    def normal_map_path(self, name: str, kind: str) -> Path:
        return self.normal_maps_dir / f"{name}.{kind}.bin"

    def relative(self, path: Path) -> str:
        """``path`` relative to the root, as the manifest records outputs."""
        return relative_path(path, self.root)

    def planar_mask_path(self, name: str) -> Path:
        """``stereo/planar_masks/NAME.png``: the pixels of the geometric maps that the planar fill gave a depth."""
        return self.stereo_dir / "planar_masks" / f"{name}.png"

    def confidence_dir(self, mode: str = "reprojection") -> Path:
        """The confidence maps of ``mode``: each mode has its own folder, so a method reads
        the maps it was made for."""
        if mode not in CONFIDENCE_MODES:
            raise MvgnerfError(f"confidence mode must be one of {', '.join(CONFIDENCE_MODES)}, got {mode!r}")
        return self.stereo_dir / ("confidence_maps" if mode == "reprojection" else f"confidence_maps_{mode}")

    def confidence_map_path(self, name: str, mode: str = "reprojection") -> Path:
        return self.confidence_dir(mode) / f"{name}.bin"

    def gt_depth_map_path(self, name: str) -> Path:
        """``gt/depth_maps/NAME.bin``: a synthetic scene's exact z-depth."""
        return self.gt_dir / "depth_maps" / f"{name}.bin"

    def gt_normal_map_path(self, name: str) -> Path:
        return self.gt_dir / "normal_maps" / f"{name}.bin"

    def run_dir(self, run: str) -> Path:
        """``nerf/RUN``: one training run."""
        return self.root / "nerf" / run

    def render_path(self, run: str, subset: str, stem: str, what: str) -> Path:
        """``nerf/RUN/renders/SUBSET/STEM_WHAT`` (:func:`render_path`)."""
        return render_path(self.run_dir(run), subset, stem, what)

    # manifest
    def exists(self) -> bool:
        return self.manifest_path.exists()

    def read_manifest(self) -> dict:
        if not self.manifest_path.exists():
            raise MvgnerfError(
                f"{self.root} is not an mvgnerf workspace (no manifest.json)",
                hint="create one with `mvgnerf scene -o WS` or `mvgnerf sfm IMAGES -o WS`",
            )
        try:
            manifest = json.loads(self.manifest_path.read_text())
        except json.JSONDecodeError as exc:
            raise MvgnerfError(f"{self.manifest_path} is not valid JSON: {exc}") from exc
        if manifest.get("format") != MANIFEST_FORMAT:
            raise MvgnerfError(f"{self.manifest_path} is not an mvgnerf manifest")
        if manifest.get("version", 0) > MANIFEST_VERSION:
            raise MvgnerfError(
                f"{self.manifest_path} was written by a newer mvgnerf (version {manifest['version']})",
                hint="upgrade mvgnerf",
            )
        return manifest

    def _write_manifest(self, manifest: dict) -> None:
        atomic_write_text(self.manifest_path, json.dumps(jsonable(manifest), indent=2) + "\n")

    def init(self) -> None:
        """Create an empty manifest if there is none."""
        if not self.exists():
            self._write_manifest({"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "stages": {}})

    def update(self, **entries: Any) -> None:
        """Set top-level manifest entries (e.g. ``split=...``) atomically."""
        self.init()
        manifest = self.read_manifest()
        manifest.update(entries)
        self._write_manifest(manifest)

    def record_stage(
        self, stage: str, config: dict, outputs: dict, seconds: float, **extra: Any
    ) -> None:
        """Record that ``stage`` finished, with its settings, outputs (paths relative to
        the workspace) and wall time."""
        self.init()
        manifest = self.read_manifest()
        manifest.setdefault("stages", {})[stage] = {
            "finished": _now(),
            "seconds": round(float(seconds), 3),
            "config": config,
            "outputs": outputs,
            **extra,
        }
        self._write_manifest(manifest)

    def stage(self, stage: str) -> dict | None:
        return self.read_manifest().get("stages", {}).get(stage)

    def require_stage(self, stage: str, hint: str) -> dict:
        entry = self.stage(stage)
        if entry is None:
            raise MvgnerfError(f"workspace {self.root} has no '{stage}' results", hint=hint)
        return entry

    # content
    def views(self) -> list[View]:
        return read_model(self.sparse_dir)[0]

    def model(self) -> tuple[list[View], SparsePoints]:
        return read_model(self.sparse_dir)

    def split(self) -> Split:
        manifest = self.read_manifest()
        if "split" not in manifest:
            raise MvgnerfError(f"workspace {self.root} has no train/test split", hint="run `mvgnerf sfm` first")
        return Split.from_dict(manifest["split"])

    def alpha_background(self) -> str | None:
        """``"white"`` or ``"black"``: what the import composited the photos' alpha over, or
        ``None`` when no image had alpha (or the workspace predates the record)."""
        entry = self.stage("sfm") or {}
        alpha = entry.get("alpha") or {}
        return alpha.get("background") if alpha.get("composited") else None

    def normalization(self) -> Normalization:
        manifest = self.read_manifest()
        if "normalization" not in manifest:
            raise MvgnerfError(f"workspace {self.root} has no scene normalisation", hint="run `mvgnerf sfm` first")
        return Normalization.from_dict(manifest["normalization"])
