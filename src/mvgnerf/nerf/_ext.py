"""Build and load the fused CPU kernel of the fast field (``csrc/fast_field.cpp``).

The kernel is compiled once per (source, torch version, CPU) into a cache folder
(``$MVGNERF_CACHE`` or ``~/.cache/mvgnerf``) with the system C++ compiler and loaded
with ``torch.ops.load_library``; it registers ``torch.ops.mvgnerf_nerf.*``. It is
built with g++ directly rather than ``torch.utils.cpp_extension.load`` because that
needs ninja and Python headers; this needs only a compiler. When no compiler is
found, the build fails, or ``MVGNERF_NO_EXT=1`` is set, :func:`load_kernel` returns
``None`` and the fields use their pure-torch path (same maths, tested to agree).
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import torch

_SOURCE = Path(__file__).resolve().parent / "csrc" / "fast_field.cpp"
_state: dict[str, object] = {}


def cache_dir() -> Path:
    root = os.environ.get("MVGNERF_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "mvgnerf"


def _cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def _compile_flags() -> list[str]:
    flags = _cpu_flags()
    arch = []
    # MVGNERF_EXT_NO_AVX2=1 builds the portable scalar paths (tested against the AVX2 ones)
    if platform.machine() in ("x86_64", "AMD64") and os.environ.get("MVGNERF_EXT_NO_AVX2", "") in ("", "0"):
        if {"avx2", "fma"} <= flags:
            arch = ["-mavx2", "-mfma", "-mf16c"]
    return ["-O3", "-std=c++20", "-fPIC", "-shared", "-fopenmp", *arch]


def _command(out: Path) -> list[str]:
    from torch.utils.cpp_extension import include_paths, library_paths

    cxx = os.environ.get("CXX", "g++")
    abi = int(torch._C._GLIBCXX_USE_CXX11_ABI)
    cmd = [cxx, str(_SOURCE), "-o", str(out), *_compile_flags(), f"-D_GLIBCXX_USE_CXX11_ABI={abi}"]
    cmd += [f"-I{p}" for p in include_paths()]
    for p in library_paths():
        cmd += [f"-L{p}", f"-Wl,-rpath,{p}"]
    cmd += ["-lc10", "-ltorch_cpu", "-ltorch"]
    return cmd


def library_path() -> Path:
    """Where the built kernel for this source, torch and CPU lives."""
    key = hashlib.sha256()
    key.update(_SOURCE.read_bytes())
    key.update(torch.__version__.encode())
    key.update(" ".join(_compile_flags()).encode())
    key.update(platform.machine().encode())
    return cache_dir() / "ext" / f"fast_field_{key.hexdigest()[:16]}.so"


def build(verbose: bool = False) -> Path:
    """Compile the kernel (under a file lock, atomically) unless it is cached."""
    lib = library_path()
    if lib.exists():
        return lib
    lib.parent.mkdir(parents=True, exist_ok=True)
    with open(lib.parent / ".build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if lib.exists():
            return lib
        tmp = lib.with_suffix(f".{os.getpid()}.tmp.so")
        cmd = _command(tmp)
        if verbose:
            print(" ".join(cmd), file=sys.stderr)
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            tmp.unlink(missing_ok=True)
            raise RuntimeError(f"building the fast-field kernel failed:\n{proc.stderr[-4000:]}")
        os.replace(tmp, lib)
    return lib


def load_kernel():
    """``torch.ops.mvgnerf_nerf`` with the fused kernel, or ``None`` (pure-torch fallback)."""
    if "ops" in _state:
        return _state["ops"]
    ops = None
    if os.environ.get("MVGNERF_NO_EXT", "") not in ("", "0"):
        _state["reason"] = "disabled by MVGNERF_NO_EXT"
    elif shutil.which(os.environ.get("CXX", "g++")) is None:
        _state["reason"] = "no C++ compiler (g++) found"
    else:
        try:
            torch.ops.load_library(str(build()))
            ops = torch.ops.mvgnerf_nerf
        except Exception as exc:  # noqa: BLE001 - any build/load failure falls back
            _state["reason"] = str(exc)
    if ops is None:
        warnings.warn(
            f"fast-field C++ kernel unavailable ({_state['reason'][:300]}); using the slower pure-torch path",
            stacklevel=2,
        )
    _state["ops"] = ops
    return ops


def kernel_status() -> str:
    """A one-line description of which implementation is in use."""
    ops = load_kernel()
    return "fused C++ kernel" if ops is not None else f"pure torch ({_state.get('reason', '')[:120]})"
