"""Meshes: marching cubes on a trained density field, and the classical baseline.

* :func:`extract_mesh` -- level set of any density function, on any torch device,
  memory-bounded (slabs); :mod:`mvgnerf.mesh.extract` documents the density units.
* :func:`auto_threshold` -- the threshold where camera rays become half opaque.
* ``mvgnerf mesh`` (:class:`MeshConfig`, :func:`run_mesh`) -- mesh a trained NeRF,
  loaded through ``mvgnerf.nerf.load_field`` (the one import of another stage).
* ``mvgnerf baseline`` (:class:`BaselineConfig`, :func:`run_baseline`) -- COLMAP stereo
  fusion of the MVS maps + Poisson meshing.
"""

from mvgnerf.mesh.baseline import BaselineConfig, run_baseline
from mvgnerf.mesh.command import MeshConfig, load_trained_field, run_mesh
from mvgnerf.mesh.extract import (
    crop_to_box,
    extract_mesh,
    grid_shape,
    keep_largest_component,
    vertex_colors,
    vertex_normals,
    write_mesh_ply,
)
from mvgnerf.mesh.threshold import auto_threshold

__all__ = [
    "BaselineConfig",
    "MeshConfig",
    "auto_threshold",
    "crop_to_box",
    "extract_mesh",
    "grid_shape",
    "keep_largest_component",
    "load_trained_field",
    "run_baseline",
    "run_mesh",
    "vertex_colors",
    "vertex_normals",
    "write_mesh_ply",
]
