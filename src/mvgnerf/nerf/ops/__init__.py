"""The fast field's kernel ops: one module per op, each with its pure-torch reference.

Every module holds, for each op:

* the public function, which runs the C++ CPU kernel where :func:`use_kernel` says so
  and the reference otherwise;
* its pure-torch reference ``<op>_torch`` (the same maths on any device, shapes in the
  signature), which ``tests/nerf/test_ops.py`` compares the kernel against, values and
  gradients, in the AVX2 and the portable scalar build.

Modules: :mod:`.hash_mlp` (the hash-grid MLP forward and backward, its density half as
a :class:`~.hash_mlp.DensityEvaluator`), :mod:`.march` (occupancy, intervals and early
stop), :mod:`.occupancy` (the grid's point test and update), :mod:`.composite` (packed
volume rendering), :mod:`.normals` (each ray's heaviest samples, central-difference
points) and :mod:`.sampling` (stratified candidates).

Conventions, the same for every op:

* Rays ``origins``, ``directions [R, 3]`` in the NeRF frame; a ray's candidates are
  row ``r`` of ``t [R, S]`` (sorted), flat index ``k = r S + i``.
* Packed samples are ``[N]`` arrays grouped by ray, with ``ray [N]`` int64 non-decreasing
  (nerfacc's layout).
* The field's box is ``aabb [2, 3]`` (min, max); a point ``x`` is evaluated at
  ``x01 = clamp((x - aabb[0]) / (aabb[1] - aabb[0]), 0, 1)`` and has zero density outside
  the box.
* The occupancy grid ``binary [r^3]`` bool, cell ``(i, j, k)`` at ``(i r + j) r + k``.

The kernel (``csrc/``, one file per module, ``torch.ops.mvgnerf_nerf``) is built, cached
and loaded by :mod:`mvgnerf.ext` (its conventions: cache, ``MVGNERF_NO_EXT``, the loud
fallback). Where the CPU has AVX2 and FMA the kernel uses them; ``MVGNERF_EXT_NO_AVX2=1``
builds its portable scalar paths instead.
"""

from __future__ import annotations

import functools
import os
import platform
from pathlib import Path

import torch

from mvgnerf import ext

NAME = "fast_field"
NAMESPACE = "mvgnerf_nerf"
CSRC = Path(__file__).resolve().parent.parent / "csrc"
SOURCES = tuple(sorted(CSRC.glob("*.cpp")))


@functools.cache
def _cpu_flags() -> frozenset[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def extra_flags() -> list[str]:
    """The kernel's flags beyond :data:`mvgnerf.ext.BASE_FLAGS`."""
    arch = []
    if platform.machine() in ("x86_64", "AMD64") and os.environ.get("MVGNERF_EXT_NO_AVX2", "") in ("", "0"):
        if {"avx2", "fma"} <= _cpu_flags():
            arch = ["-mavx2", "-mfma", "-mf16c"]
    return ["-fopenmp", *arch]


def load_kernel():
    """``torch.ops.mvgnerf_nerf`` with the kernel, or ``None`` (pure-torch fallback)."""
    return ext.load(NAME, SOURCES, NAMESPACE, extra_flags())


def kernel_status() -> str:
    """A one-line description of which implementation is in use."""
    load_kernel()
    return ext.status(NAME)


def use_kernel(*tensors: torch.Tensor | None) -> bool:
    """The one dispatch of every op: the kernel runs when each given tensor is on the
    CPU, its floating tensors are float32, and the kernel loads (``None`` is skipped)."""
    for x in tensors:
        if x is None:
            continue
        if x.device.type != "cpu" or (x.is_floating_point() and x.dtype != torch.float32):
            return False
    return load_kernel() is not None
