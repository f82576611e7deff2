"""The C++ builder: both kernels build and load, the cache key, the switch and the loud fallback.

Fresh builds go into a temporary ``MVGNERF_CACHE``, and only of the small sources (a
toy library, the PatchMatch kernel): the NeRF kernel is loaded once per session from
the usual cache, as its own tests do. A library cannot be loaded twice into one
process, so fresh loads and the process-wide switch run in subprocesses.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from mvgnerf import ext

TESTS = Path(__file__).resolve().parent
TOY = 'extern "C" int mvgnerf_toy() { return 42; }\n'


def _compiler_or_skip():
    if ext.disabled() or shutil.which(ext.compiler()) is None:
        pytest.skip("no C++ compiler, or MVGNERF_NO_EXT is set")


def _run(code: str, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env={**os.environ, **env},
                          capture_output=True, text=True)


def test_both_kernels_build_and_load_where_a_compiler_exists():
    """The kernel tests skip without a kernel: where a compiler exists a kernel that fails
    to build must fail here instead."""
    import torch

    from mvgnerf.mvs import kernel as mvs_kernel
    from mvgnerf.nerf import ops as nerf_kernel

    _compiler_or_skip()
    for module in (nerf_kernel, mvs_kernel):
        assert module.load_kernel() is not None, module.kernel_status()
        assert module.kernel_status().startswith("C++ kernel (")
    out = mvs_kernel.load_kernel().reprojection_errors(torch.zeros(1, 2, 2), torch.tensor([[2, 2]]), torch.eye(3)[None],
                                                       torch.zeros(1, 3), torch.eye(3)[None], torch.zeros(1, 3),
                                                       torch.arange(4), torch.ones(4), 2, 3.0, 1)
    assert torch.equal(out, torch.full((1, 4), 3.0))  # no source depth anywhere: the cap


def test_cache_key_follows_source_and_flags(tmp_path, monkeypatch):
    monkeypatch.setenv("MVGNERF_CACHE", str(tmp_path / "cache"))
    src = tmp_path / "toy.cpp"
    src.write_text(TOY)
    lib = ext.library_path("toy", src, ["-fopenmp"])
    assert lib.parent == tmp_path / "cache" / "ext" and lib.name.startswith("toy_") and lib.suffix == ".so"
    assert ext.library_path("toy", src, ["-fopenmp"]) == lib
    assert ext.library_path("toy", src, ["-fopenmp", "-mfma"]) != lib
    assert ext.library_path("toy", src, []) != lib
    src.write_text(TOY + "// a change\n")
    assert ext.library_path("toy", src, ["-fopenmp"]) != lib


def test_build_compiles_once_into_the_cache(tmp_path, monkeypatch):
    """A cached build is reused (no compiler run); two processes at once compile once
    (file lock) and leave no partial file (atomic rename)."""
    _compiler_or_skip()
    monkeypatch.setenv("MVGNERF_CACHE", str(tmp_path / "cache"))
    src = tmp_path / "toy.cpp"
    src.write_text(TOY)
    code = f"from pathlib import Path; from mvgnerf import ext; print(ext.build('toy', Path({str(src)!r})))"
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate() for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    lib = ext.library_path("toy", src)
    assert {o.strip() for o, _ in outs} == {str(lib)}
    assert sum(e.count("compiling the toy C++ kernel") for _, e in outs) == 1
    assert sorted(p.name for p in lib.parent.iterdir()) == sorted([".build.lock", lib.name])

    def no_compiler(*args, **kwargs):
        raise AssertionError("compiled again")

    monkeypatch.setattr(subprocess, "run", no_compiler)
    assert ext.build("toy", src) == lib


def test_several_sources_build_into_one_library(tmp_path, monkeypatch):
    """Several files (objects compiled at once, then linked) make one library; a header
    beside them is part of the key; a compile error names its file."""
    _compiler_or_skip()
    monkeypatch.setenv("MVGNERF_CACHE", str(tmp_path / "cache"))
    (tmp_path / "toy.h").write_text("inline int toy_half() { return 21; }\n")
    a, b = tmp_path / "a.cpp", tmp_path / "b.cpp"
    a.write_text('#include "toy.h"\nint toy_other();\nextern "C" int mvgnerf_toy() { return toy_half() + toy_other(); }\n')
    b.write_text('#include "toy.h"\nint toy_other() { return toy_half(); }\n')
    lib = ext.build("toy", [a, b])
    assert lib == ext.library_path("toy", [a, b]) and sorted(p.name for p in lib.parent.iterdir()) == sorted(
        [".build.lock", lib.name])  # no objects left behind
    proc = _run(f"import ctypes; print(ctypes.CDLL({str(lib)!r}).mvgnerf_toy())")
    assert proc.stdout.strip() == "42", proc.stderr
    (tmp_path / "toy.h").write_text("inline int toy_half() { return 20; }\n")
    assert ext.library_path("toy", [a, b]) != lib
    b.write_text("int toy_other( { }\n")
    with pytest.raises(RuntimeError, match=r"failed on b\.cpp: .*error"):
        ext.build("toy", [a, b])


def test_failed_build_falls_back_loudly(tmp_path, monkeypatch, capsys):
    _compiler_or_skip()
    monkeypatch.setenv("MVGNERF_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(ext, "_loaded", {})
    src = tmp_path / "broken.cpp"
    src.write_text("int f( { return 1; }\n")
    with pytest.raises(RuntimeError, match=r"failed on broken\.cpp: .*error") as info:
        ext.build("broken", src)
    log = ext.library_path("broken", src).with_suffix(".log")
    assert str(log) in str(info.value) and "broken.cpp" in log.read_text()
    assert not list(log.parent.glob("*.so"))  # no partial library
    capsys.readouterr()
    with pytest.warns(RuntimeWarning, match="the broken C.. kernel is unavailable .*failed on broken.cpp"):
        assert ext.load("broken", src, "mvgnerf_broken") is None
    assert ext.load("broken", src, "mvgnerf_broken") is None  # tried once: no second warning
    lines = capsys.readouterr().err.splitlines()
    fallback = [ln for ln in lines if "kernel is unavailable" in ln]
    assert len(fallback) == 1 and fallback[0].endswith("using the slower pure-torch path")
    assert ext.status("broken").startswith("pure torch (") and "failed on broken.cpp" in ext.status("broken")


def test_no_compiler_falls_back(tmp_path, monkeypatch):
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-g++"))
    monkeypatch.delenv("MVGNERF_NO_EXT", raising=False)
    monkeypatch.setattr(ext, "_loaded", {})
    with pytest.warns(RuntimeWarning, match="no C.. compiler"):
        assert ext.load("toy", tmp_path / "toy.cpp", "mvgnerf_toy") is None
    assert ext.status("toy").startswith("pure torch (no C++ compiler")


def test_no_ext_disables_every_kernel_loudly(tmp_path):
    proc = _run("""
        import json, warnings
        from mvgnerf.mvs.kernel import kernel_status as mvs_status, load_kernel as mvs
        from mvgnerf.nerf.ops import kernel_status as nerf_status, load_kernel as nerf
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            kernels = [mvs(), nerf(), mvs(), nerf()]
        print(json.dumps({"none": all(k is None for k in kernels), "warnings": [str(w.message) for w in caught],
                          "status": [mvs_status(), nerf_status()]}))
    """, MVGNERF_NO_EXT="1", MVGNERF_CACHE=str(tmp_path / "cache"))
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    expected = [f"mvgnerf: the {name} C++ kernel is unavailable (disabled by MVGNERF_NO_EXT); using the slower "
                "pure-torch path" for name in ("patchmatch", "fast_field")]
    assert got["none"] and got["warnings"] == expected
    assert [ln for ln in proc.stderr.splitlines() if ln.startswith("mvgnerf:")] == expected
    assert got["status"] == ["pure torch (disabled by MVGNERF_NO_EXT)"] * 2
    assert not (tmp_path / "cache").exists()  # nothing built


def test_fresh_mvs_build_agrees_with_torch(tmp_path):
    """The PatchMatch kernel built from scratch by the builder (into an empty cache, with a
    broken ninja first on PATH: none is needed) passes the kernel-vs-torch tests."""
    _compiler_or_skip()
    from mvgnerf.mvs import kernel as mvs_kernel

    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "ninja").write_text("#!/bin/sh\nexit 1\n")
    (fake / "ninja").chmod(0o755)
    cache = tmp_path / "cache"
    env = {**os.environ, "MVGNERF_CACHE": str(cache), "PATH": f"{fake}{os.pathsep}{os.environ['PATH']}"}
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider",
                           str(TESTS / "mvs" / "test_cost.py::test_cpp_kernel_matches_torch"),
                           str(TESTS / "mvs" / "test_mvs_geometry.py::test_cpp_reprojection_matches_torch")],
                          env=env, capture_output=True, text=True)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0 and "2 passed" in out and "skipped" not in out, out[-3000:]
    assert "compiling the patchmatch C++ kernel" in out
    lib = ext.library_path(mvs_kernel.NAME, mvs_kernel.SOURCE, mvs_kernel.EXTRA_FLAGS)  # its name, here
    assert sorted(p.name for p in (cache / "ext").iterdir()) == sorted([".build.lock", lib.name])
