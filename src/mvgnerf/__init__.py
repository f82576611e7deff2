"""mvgnerf: photos to poses, MVS depth/normal/confidence maps, a geometry-supervised
NeRF (MVG-NeRF), meshes and an evaluation report.

The package is split by stage (``sfm``, ``mvs``, ``nerf``, ``mesh``, ``eval``) plus
``data`` (cameras, workspace, readers; imports no stage), ``ext`` (the one builder of
the stages' C++ kernels; imports no stage) and ``scenes`` (the built-in synthetic
scenes). Stages talk through files in a workspace directory.
"""

from mvgnerf.errors import MvgnerfError

__version__ = "0.1.0"
__all__ = ["MvgnerfError", "__version__"]
