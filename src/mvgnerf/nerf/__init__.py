"""The NeRF stage: geometry-supervised radiance fields (MVG-NeRF).

Public API:

* :class:`TrainConfig`, :func:`run_train` — ``mvgnerf train WS``
* :class:`RenderConfig`, :func:`run_render` — ``mvgnerf render WS``
* :func:`load_field` — ``(field, normalization, metadata)`` of a trained run, for the
  mesh stage: ``field.density(x_nerf [N, 3]) -> [N]``
* :func:`load_priors` — the MVS depth / normal / confidence maps of one image

Conventions are those of :mod:`mvgnerf.data.camera` (OpenCV axes, z-depth, normals
facing the camera) in the NeRF frame of :mod:`mvgnerf.data.normalization`; the
rendering maths is in :mod:`mvgnerf.nerf.rendering`, the loss in
:mod:`mvgnerf.nerf.losses`. This package imports only ``mvgnerf.data`` and
``mvgnerf.errors``.
"""

from mvgnerf.nerf.checkpoint import load_field, load_model
from mvgnerf.nerf.fields import FastField, Field, VanillaField
from mvgnerf.nerf.losses import METHODS, mvg_losses
from mvgnerf.nerf.priors import Priors, load_priors
from mvgnerf.nerf.render import RenderConfig, run_render
from mvgnerf.nerf.train import TrainConfig, run_train

__all__ = [
    "METHODS",
    "FastField",
    "Field",
    "Priors",
    "RenderConfig",
    "TrainConfig",
    "VanillaField",
    "load_field",
    "load_model",
    "load_priors",
    "mvg_losses",
    "run_render",
    "run_train",
]
