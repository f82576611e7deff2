"""Optional compiled CPU kernels of the PatchMatch cost and of the geometric term.

``plane_costs`` computes the same numbers as :func:`~mvgnerf.mvs.cost.plane_costs_torch`,
``reprojection_errors`` those of :func:`~mvgnerf.mvs.geometry.reprojection_error`.

On CPU the vectorised torch cost spends most of its time writing and reading
``[N, V, S]`` temporaries; this kernel computes each window in registers (6-19x
faster on 2 cores, see benchmarks/RESULTS.md, `mvs-stage`, `mvs-real-dtu`). Its source is
``csrc/patchmatch.cpp`` (``torch.ops.mvgnerf_mvs``, parallel over hypotheses with OpenMP,
dynamic scheduling, ``num_threads`` threads), built, cached and loaded by
:mod:`mvgnerf.ext` (its conventions: cache, ``MVGNERF_NO_EXT``, the loud fallback). Where
it is unavailable :func:`load_kernel` returns ``None`` and callers use the pure-torch path;
``MvsConfig``'s ``patchmatch.kernel`` picks the implementation per run.
"""

from __future__ import annotations

from pathlib import Path

import torch

from mvgnerf import ext
from mvgnerf.mvs.cost import RefWindow

NAME = "patchmatch"
NAMESPACE = "mvgnerf_mvs"
SOURCE = Path(__file__).resolve().parent / "csrc" / f"{NAME}.cpp"
# No -mavx2/-mfma: FMA contraction would change the costs' rounding.
EXTRA_FLAGS = ("-fopenmp", "-fno-math-errno", "-ffp-contract=off")


def load_kernel():
    """``torch.ops.mvgnerf_mvs`` (``plane_costs``, ``reprojection_errors``), or ``None`` where
    the kernel is disabled or cannot be built.

    Compiled once per source/torch/flags (about 15 s on 2 cores), then loaded from the cache
    in well under a second.
    """
    return ext.load(NAME, SOURCE, NAMESPACE, EXTRA_FLAGS)


def kernel_status() -> str:
    """A one-line description of which implementation is in use."""
    load_kernel()
    return ext.status(NAME)


def plane_costs_cpp(
    kernel,  # load_kernel()
    src: torch.Tensor,  # [V, Hm, Wm] grey sources
    src_sizes: torch.Tensor,  # [V, 2] (W, H)
    A: torch.Tensor,  # [V, 3, 3]
    b: torch.Tensor,  # [V, 3]
    K_inv: torch.Tensor,  # [3, 3] reference
    window: RefWindow,
    pix: torch.Tensor,  # [N] row-major reference pixel index
    depth: torch.Tensor,  # [N]
    normal: torch.Tensor,  # [N, 3]
    min_var: float,
    num_threads: int | None = None,
) -> torch.Tensor:
    """Costs ``[V, N]`` via the compiled kernel; same arguments as :func:`plane_costs_torch`
    (``num_threads``: default ``torch.get_num_threads()``)."""
    f32 = torch.float32
    return kernel.plane_costs(
        src.to(f32).contiguous(),
        src_sizes.to(torch.int64).contiguous(),
        A.to(f32).contiguous(),
        b.to(f32).contiguous(),
        K_inv.to(f32).contiguous(),
        window.offsets.to(f32).contiguous(),
        window.weights.contiguous(),
        window.wrc.contiguous(),
        window.var.contiguous(),
        pix.to(torch.int64).contiguous(),
        depth.to(f32).contiguous(),
        normal.to(f32).contiguous(),
        int(window.width),
        float(min_var),
        2.0,
        int(num_threads or torch.get_num_threads()),
    )


def reprojection_terms(
    K_ref: torch.Tensor,  # [3, 3]
    K_src: torch.Tensor,  # [V, 3, 3]
    src_from_ref_: torch.Tensor,  # [V, 3, 4]
):
    """``B = K_r R^T K_s^-1 [V, 3, 3]`` and ``c = K_r R^T t [V, 3]``: the way back from a source."""
    R, t = src_from_ref_[..., :3], src_from_ref_[..., 3]
    Rt = R.transpose(1, 2)
    B = K_ref @ Rt @ torch.linalg.inv(K_src)
    c = (K_ref @ Rt @ t[..., None])[..., 0]
    return B, c


def reprojection_errors_cpp(
    kernel,  # load_kernel()
    src_depth: torch.Tensor,  # [V, Hm, Wm] source depth maps, 0 = none
    src_sizes: torch.Tensor,  # [V, 2] (W, H)
    A: torch.Tensor,  # [V, 3, 3]
    b: torch.Tensor,  # [V, 3]
    B: torch.Tensor,  # [V, 3, 3]
    c: torch.Tensor,  # [V, 3]
    pix: torch.Tensor,  # [N] row-major reference pixel index
    depth: torch.Tensor,  # [N]
    width: int,
    max_error: float,
    num_threads: int | None = None,
) -> torch.Tensor:
    """Forward-backward reprojection errors ``[V, N]`` via the compiled kernel (``A, b`` from
    :func:`~mvgnerf.mvs.geometry.homography_terms`, ``B, c`` from :func:`reprojection_terms`)."""
    f32 = torch.float32
    return kernel.reprojection_errors(
        src_depth.to(f32).contiguous(), src_sizes.to(torch.int64).contiguous(), A.to(f32).contiguous(),
        b.to(f32).contiguous(), B.to(f32).contiguous(), c.to(f32).contiguous(), pix.to(torch.int64).contiguous(),
        depth.to(f32).contiguous(), int(width), float(max_error), int(num_threads or torch.get_num_threads()),
    )
