"""The confidence stage: per-pixel confidence of the MVS depth maps (MVG-NeRF).

``c = exp(-(e / ē)^2)`` from the forward-backward reprojection error ``e`` (the mean of
the K = 4 smallest over the source views), or the paper's binary ablation. See
:mod:`mvgnerf.confidence.stage` for every choice, :mod:`mvgnerf.confidence.reprojection`
for the math (pure torch functions), :mod:`mvgnerf.confidence.binary` for the binary mode.
"""

from mvgnerf.confidence.binary import fused_support_mask, read_fused_points
from mvgnerf.confidence.inputs import source_views
from mvgnerf.confidence.reprojection import (
    aggregate_k_smallest,
    confidence_from_error,
    forward_backward_error,
    forward_backward_error_map,
    pixel_errors,
    sample_depth,
    update_k_smallest,
)
from mvgnerf.confidence.stage import (
    STAGE,
    ConfidenceConfig,
    compute_confidence,
    confidence_path,
    read_confidence,
    run_confidence,
)

__all__ = [
    "ConfidenceConfig",
    "aggregate_k_smallest",
    "compute_confidence",
    "confidence_from_error",
    "STAGE",
    "confidence_path",
    "forward_backward_error",
    "forward_backward_error_map",
    "fused_support_mask",
    "pixel_errors",
    "read_confidence",
    "read_fused_points",
    "run_confidence",
    "sample_depth",
    "source_views",
    "update_k_smallest",
]
