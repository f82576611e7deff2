"""Build and load the package's C++ CPU kernels: one builder for every stage.

Conventions, the same for every kernel:

* A kernel is one or more C++ files beside its stage (``<stage>/csrc/*.cpp``, with the
  headers beside them) that register its ops with ``TORCH_LIBRARY(<namespace>, m)``;
  :func:`load` returns ``torch.ops.<namespace>``. It is compiled by the system C++
  compiler (``$CXX`` or ``g++``): one file straight into a shared library, several into
  objects at once (one compiler per core) and then linked; the library is loaded with
  ``torch.ops.load_library``. No ninja and no Python headers, which
  ``torch.utils.cpp_extension`` needs.
* Flags: :data:`BASE_FLAGS` plus the kernel's own ``extra_flags`` (which fix its
  numerics: a kernel that must match its torch path bit for bit leaves out ``-mfma``).
* The cache: ``$MVGNERF_CACHE`` or ``~/.cache/mvgnerf``, subfolder ``ext/``, one file
  ``<name>_<key>.so`` per key, a hash of the sources and the headers beside them, the torch
  version, the flags and the machine. A build runs under a file lock in that folder and appears by an atomic rename,
  so concurrent processes compile once and never load a half-written library.
* Every kernel has a pure-torch path computing the same maths (tested to agree).
  ``MVGNERF_NO_EXT=1`` disables every kernel. Disabled, without a compiler, or when the
  build or load fails, :func:`load` returns ``None`` and says so loudly, once per kernel
  and process: a ``warnings.warn`` and one line on stderr naming the kernel, the reason
  and that the slower pure-torch path is used.
* :func:`status` is a kernel's one-line description for logs and results.

This module imports no stage; the stages' kernel modules (:mod:`mvgnerf.nerf.ops`,
:mod:`mvgnerf.mvs.kernel`) name their source and flags and call it.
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
from collections.abc import Sequence
from pathlib import Path

import torch

BASE_FLAGS = ("-O3", "-std=c++20", "-fPIC", "-shared")
# name -> (torch.ops namespace or None, where it came from or why it is unavailable)
_loaded: dict[str, tuple[object | None, str]] = {}


def cache_dir() -> Path:
    """``$MVGNERF_CACHE`` or ``~/.cache/mvgnerf`` (the libraries go in its ``ext/``)."""
    root = os.environ.get("MVGNERF_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "mvgnerf"


def disabled() -> bool:
    """``MVGNERF_NO_EXT`` set (to anything but ``0``): every kernel is off."""
    return os.environ.get("MVGNERF_NO_EXT", "") not in ("", "0")


def compiler() -> str:
    return os.environ.get("CXX", "g++")


def compile_flags(extra_flags: Sequence[str] = ()) -> list[str]:
    return [*BASE_FLAGS, *extra_flags]


Sources = Path | Sequence[Path]


def _sources(sources: Sources) -> list[Path]:
    return [Path(sources)] if isinstance(sources, (str, Path)) else [Path(p) for p in sources]


def library_path(name: str, sources: Sources, extra_flags: Sequence[str] = ()) -> Path:
    """Where the build of ``sources`` with these flags, for this torch and machine, lives."""
    files = _sources(sources)
    headers = sorted({h for f in files for h in f.parent.glob("*.h")})
    key = hashlib.sha256()
    for f in [*files, *headers]:
        key.update(f.name.encode())
        key.update(f.read_bytes())
    key.update(torch.__version__.encode())
    key.update(" ".join(compile_flags(extra_flags)).encode())
    key.update(platform.machine().encode())
    return cache_dir() / "ext" / f"{name}_{key.hexdigest()[:16]}.so"


def _torch_flags() -> tuple[list[str], list[str]]:
    """(compile, link) flags of torch's headers and libraries."""
    from torch.utils.cpp_extension import include_paths, library_paths

    abi = int(torch._C._GLIBCXX_USE_CXX11_ABI)
    inc = [f"-D_GLIBCXX_USE_CXX11_ABI={abi}", *(f"-I{p}" for p in include_paths())]
    link = [f for p in library_paths() for f in (f"-L{p}", f"-Wl,-rpath,{p}")]
    return inc, [*link, "-lc10", "-ltorch_cpu", "-ltorch"]


def _commands(files: list[Path], out: Path, extra_flags: Sequence[str]) -> tuple[list[list[str]], list[str]]:
    """The object commands (none for one file) and the command that makes ``out``."""
    inc, link = _torch_flags()
    flags = compile_flags(extra_flags)
    if len(files) == 1:
        return [], [compiler(), str(files[0]), "-o", str(out), *flags, *inc, *link]
    objs = [out.with_name(f"{out.stem}.{f.stem}.o") for f in files]
    compile_only = [f for f in flags if f != "-shared"]
    cc = [[compiler(), "-c", str(f), "-o", str(o), *compile_only, *inc] for f, o in zip(files, objs)]
    return cc, [compiler(), *map(str, objs), "-o", str(out), *flags, *link]


def _first_error(log: str) -> str:
    lines = [ln.strip() for ln in log.splitlines() if ln.strip()]
    return next((ln for ln in lines if "error" in ln.lower()), lines[-1] if lines else "no output")


def _run_all(cmds: list[list[str]]) -> tuple[int, str, list[str]]:
    """Runs ``cmds`` at most one per core at a time: (first failing code or 0, its output, its command)."""
    pending, running = list(cmds), []
    failed: tuple[int, str, list[str]] | None = None
    while pending or running:
        while pending and len(running) < max(os.cpu_count() or 1, 1) and failed is None:
            cmd = pending.pop(0)
            running.append((cmd, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)))
        cmd, proc = running.pop(0)
        out, _ = proc.communicate()
        if proc.returncode != 0 and failed is None:
            failed = (proc.returncode, out, cmd)
        if failed is not None:
            pending.clear()
    return failed if failed is not None else (0, "", [])


def build(name: str, sources: Sources, extra_flags: Sequence[str] = (), verbose: bool = False) -> Path:
    """Compile ``sources`` into the cache unless they are there already; the library's path.

    Raises ``RuntimeError`` with the compiler's first error (the full log is kept
    beside the library as ``<name>_<key>.log``)."""
    files = _sources(sources)
    lib = library_path(name, files, extra_flags)
    if lib.exists():
        return lib
    lib.parent.mkdir(parents=True, exist_ok=True)
    with open(lib.parent / ".build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if lib.exists():  # another process built it while this one waited
            return lib
        tmp = lib.with_suffix(f".{os.getpid()}.tmp.so")
        objects, link = _commands(files, tmp, extra_flags)
        print(f"mvgnerf: compiling the {name} C++ kernel (once per source, torch and flags)...",
              file=sys.stderr, flush=True)
        if verbose:
            for cmd in [*objects, link]:
                print(" ".join(cmd), file=sys.stderr)
        try:
            code, output, cmd = _run_all(objects)
            if code == 0:
                cmd = link
                proc = subprocess.run(link, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
                code, output = proc.returncode, proc.stdout
        finally:
            for o in tmp.parent.glob(f"{tmp.stem}.*.o"):
                o.unlink(missing_ok=True)
        if code != 0:
            tmp.unlink(missing_ok=True)
            log = lib.with_suffix(".log")
            log.write_text(" ".join(cmd) + "\n\n" + output)
            bad = next((f.name for f in files if str(f) in cmd), files[0].name)
            raise RuntimeError(f"{compiler()} failed on {bad}: {_first_error(output)} (full log: {log})")
        os.replace(tmp, lib)
    return lib


def load(name: str, sources: Sources, namespace: str, extra_flags: Sequence[str] = ()):
    """``torch.ops.<namespace>`` of the built kernel, or ``None`` (after the loud fallback).

    Tried once per process and kernel: a library cannot be loaded twice."""
    if name in _loaded:
        return _loaded[name][0]
    ops, note = None, ""
    if disabled():
        note = "disabled by MVGNERF_NO_EXT"
    elif shutil.which(compiler()) is None:
        note = f"no C++ compiler ({compiler()}) found"
    else:
        try:
            lib = build(name, sources, extra_flags)
            torch.ops.load_library(str(lib))
            ops, note = getattr(torch.ops, namespace), lib.name
        except Exception as exc:  # noqa: BLE001 - any build or load failure falls back
            note = " ".join(str(exc).split())[:400] or type(exc).__name__
    _loaded[name] = (ops, note)
    if ops is None:
        msg = f"mvgnerf: the {name} C++ kernel is unavailable ({note}); using the slower pure-torch path"
        print(msg, file=sys.stderr, flush=True)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
    return ops


def status(name: str) -> str:
    """One line: ``C++ kernel (<library>)``, ``pure torch (<reason>)`` or ``not loaded``."""
    if name not in _loaded:
        return "not loaded"
    ops, note = _loaded[name]
    return f"C++ kernel ({note})" if ops is not None else f"pure torch ({note[:160]})"
