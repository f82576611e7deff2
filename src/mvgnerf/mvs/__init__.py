"""The MVS stage: PatchMatch depth and normal maps for every training image.

``mvgnerf mvs`` is :class:`MvsConfig` + :func:`run_mvs`; :func:`fuse` runs COLMAP's
stereo fusion on the maps. See :mod:`mvgnerf.mvs.pipeline` for what is written where,
:mod:`mvgnerf.mvs.patchmatch` for the algorithm and :mod:`mvgnerf.mvs.cost` for the
matching cost. This package imports :mod:`mvgnerf.data` and :mod:`mvgnerf.errors`
only, never another stage.
"""

from mvgnerf.mvs.config import MvsConfig, colmap_differences
from mvgnerf.mvs.patchmatch import PatchMatchOptions, PatchMatchResult, ViewSet, patch_match
from mvgnerf.mvs.pipeline import fuse, register_existing, run_mvs
from mvgnerf.mvs.views import select_sources

__all__ = [
    "MvsConfig",
    "colmap_differences",
    "PatchMatchOptions",
    "PatchMatchResult",
    "ViewSet",
    "fuse",
    "patch_match",
    "register_existing",
    "run_mvs",
    "select_sources",
]
