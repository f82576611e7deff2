"""The SfM stage: photos (or photos with known poses) to an undistorted COLMAP workspace.

``mvgnerf sfm`` is :class:`SfmConfig` + :func:`run_sfm`; see
:mod:`mvgnerf.sfm.pipeline` for what is written where. This package imports
:mod:`mvgnerf.data` only, never another stage.
"""

from mvgnerf.sfm.config import SfmConfig
from mvgnerf.sfm.pipeline import run_sfm

__all__ = ["SfmConfig", "run_sfm"]
