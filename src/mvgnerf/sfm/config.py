"""Settings of ``mvgnerf sfm`` (tyro turns every field's docstring into ``--help``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

CameraModel = Literal["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"]

# `--matcher auto` matches every pair up to this many photos (COLMAP's advice for
# exhaustive matching is "up to a few hundred"); beyond it pairs come from a
# vocabulary tree (with --vocab-tree) or from the capture order.
AUTO_EXHAUSTIVE_MAX_IMAGES = 250


@dataclass
class SfmConfig:
    """Photos (or photos with known poses) to a calibrated, undistorted COLMAP workspace."""

    images: tyro.conf.Positional[Path]
    """Folder of photos (when it holds none directly, its images/ or image/ subfolder). With --poses auto, a folder that also holds camera poses (a COLMAP model, transforms.json, cameras_sphere.npz or a Middlebury *_par.txt) is imported without re-estimating them."""
    output: Annotated[Path, tyro.conf.arg(aliases=("-o",))]
    """Workspace folder to write (images/, sparse/, stereo/, manifest.json)."""
    poses: Literal["auto", "estimate", "known"] = "auto"
    """'estimate': run SfM on the photos; 'known': import the poses found in the folder (an error when there are none); 'auto': 'known' when the folder holds poses, else 'estimate'."""
    matcher: Literal["auto", "exhaustive", "sequential", "vocabtree"] = "auto"
    """Which image pairs are matched. 'exhaustive': all pairs (best for up to a few hundred photos); 'sequential': neighbours in file-name order (video frames); 'vocabtree': pairs retrieved by a vocabulary tree (large unordered sets; see --vocab-tree); 'auto': exhaustive up to 250 photos, else vocabtree with --vocab-tree or sequential without."""
    vocab_tree: Path | None = None
    """Vocabulary tree file for --matcher vocabtree (COLMAP's faiss flickr100K trees, .bin); required, since this machine may not reach the internet to download pycolmap's default."""
    mapper: Literal["incremental", "global"] = "incremental"
    """'incremental': COLMAP's incremental mapper (robust, the reference); 'global': GLOMAP's global SfM (rotation averaging + global positioning; faster on large sets)."""
    camera_model: CameraModel = "SIMPLE_RADIAL"
    """COLMAP camera model estimated for the photos (the workspace is always undistorted to PINHOLE). SIMPLE_RADIAL (f, cx, cy, k) suits most photos and was the most accurate in benchmarks/RESULTS.md, `sfm-camera-models`; with more distortion terms (RADIAL, OPENCV) templeRing's narrow field of view failed to register and with separate fx, fy (PINHOLE) it drifted. SIMPLE_PINHOLE for already undistorted images."""
    single_camera: bool = True
    """All photos come from one camera with fixed zoom: estimate one shared set of intrinsics (much better constrained). Falls back to one camera per photo when the photos differ in size."""
    refine_principal_point: bool = True
    """Refine the principal point in the final global bundle adjustment (after mapping with it fixed at the image centre). Measured on DTU and templeRing against calibration: it removes a constant rotation bias of a real lens's off-centre principal point (see benchmarks/RESULTS.md, `sfm-camera-models`). Applies to --single-camera only; per-photo principal points are too weakly constrained and stay fixed."""
    refine_focal_length: bool = True
    """Refine the focal length(s) in bundle adjustment."""
    refine_extra_params: bool = True
    """Refine the distortion parameters in bundle adjustment."""
    max_image_size: int = 1600
    """Longest image side (pixels) for feature extraction and for the undistorted workspace images; larger photos are downscaled (-1: full size)."""
    max_num_features: int = 8192
    """Most SIFT features kept per image."""
    num_threads: int = -1
    """CPU threads for COLMAP (-1: all cores)."""
    retry: bool = True
    """When the first model leaves out photos that have verified matches, retry as an expert would in COLMAP, keeping the best model: continue mapping with relaxed registration thresholds, then more and affine-covariant SIFT features with guided matching, then merge partial models; a changed model is re-triangulated and bundle-adjusted. Each retry is logged and recorded in the manifest (stages.sfm.registration.retries)."""
    min_registered: int = 3
    """Fail when fewer photos than this register (absolute floor)."""
    min_registered_fraction: float = 0.5
    """Fail when fewer than this fraction of the readable photos register."""
    triangulate: bool = True
    """For known poses without sparse points (every format but COLMAP's): extract and match features and triangulate points with the poses held fixed. Later stages use the points for view selection and scene bounds."""
    seed: int = 0
    """Seed of COLMAP's RANSAC and mapper and of the train/test split. Multi-threaded COLMAP is not bit-for-bit reproducible; use --num-threads 1 for that."""
    test_fraction: float = 0.1
    """Fraction of the registered photos held out for testing (never used by MVS or training)."""
    split: Literal["auto", "random"] = "auto"
    """auto: a capture's own train/test split where it has one (nerf-synthetic's transforms_train.json + transforms_test.json; transforms_val.json is left out), else a seeded random split of --test-fraction; random: always the random split."""
    alpha_background: Literal["auto", "white", "black"] = "auto"
    """--poses known: photos with an alpha channel (RGBA PNGs) are composited over this colour at import, so every later stage sees the same opaque photo, and their alpha (> 0.5) is kept as the mask WS/masks/NAME.png, as are a source's own masks (DTU's mask/, nerfstudio's mask_path); `mvgnerf train` drops the MVS priors of their background pixels, and `mvgnerf eval mesh --region masks` uses them where the workspace has no gt/masks. auto: white for transforms.json captures (the NeRF/Blender format, whose synthetic scenes are scored over white), else black. With estimated poses the photos are composited before SfM and get no masks."""
    keep_database: bool = False
    """Keep COLMAP's database.db and the raw (distorted) models under WS/sfm/ for inspection (by default they live in a temporary folder that is deleted)."""
    verbose: bool = False
    """Show COLMAP's own log lines in the terminal (they always go to OUTPUT/logs/colmap-sfm.*; otherwise only its errors show)."""
    overwrite: bool = False
    """Replace an existing workspace at --output (only once the new one is complete; later stages' results are dropped, since they belong to the old poses)."""

    def to_dict(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}
