"""The fused CPU kernel of the fast field (``csrc/fast_field.cpp``, ``torch.ops.mvgnerf_nerf``).

Built, cached and loaded by :mod:`mvgnerf.ext` (its conventions: cache, ``MVGNERF_NO_EXT``,
the loud fallback). Where the CPU has AVX2 and FMA the kernel uses them;
``MVGNERF_EXT_NO_AVX2=1`` builds its portable scalar paths instead (tested against
the AVX2 ones). Without the kernel the fields use their pure-torch path (same maths).
"""

from __future__ import annotations

import functools
import os
import platform
from pathlib import Path

from mvgnerf import ext

NAME = "fast_field"
NAMESPACE = "mvgnerf_nerf"
SOURCE = Path(__file__).resolve().parent / "csrc" / f"{NAME}.cpp"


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
    """``torch.ops.mvgnerf_nerf`` with the fused kernel, or ``None`` (pure-torch fallback)."""
    return ext.load(NAME, SOURCE, NAMESPACE, extra_flags())


def kernel_status() -> str:
    """A one-line description of which implementation is in use."""
    load_kernel()
    return ext.status(NAME)
