"""``mvgnerf compare``: Table 1 of the paper on one workspace (see :mod:`mvgnerf.compare.command`).

:mod:`~mvgnerf.compare.config` holds the options, the preset and the caption;
:mod:`~mvgnerf.compare.rows` one function per kind of row; :mod:`~mvgnerf.compare.figures`
and :mod:`~mvgnerf.compare.estimates` the figures and the plan.
"""

from mvgnerf.compare.command import run_compare
from mvgnerf.compare.config import (
    COMPARE_TRAIN,
    DEFAULT_FROM_RENDERS,
    BASELINE_LABEL,
    PAPER_COMPARE,
    CompareConfig,
    mvs_backend_for,
    protocol_caption,
    train_config,
)

__all__ = ["COMPARE_TRAIN", "DEFAULT_FROM_RENDERS", "BASELINE_LABEL", "PAPER_COMPARE", "CompareConfig", "mvs_backend_for",
           "protocol_caption", "run_compare", "train_config"]
