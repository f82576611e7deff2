"""The prepared GPU check runs end to end on the CPU at --quick sizes (all but the CUDA calls)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_gpu_check_script_runs_on_the_cpu_and_writes_its_sections(tmp_path):
    results = tmp_path / "RESULTS.md"
    env = {**os.environ, "PYTHON": sys.executable, "DEVICE": "cpu", "QUICK": "1", "SKIP_TESTS": "1",
           "RESULTS": str(results), "TMPDIR": str(tmp_path)}
    out = subprocess.run(["bash", str(REPO / "benchmarks" / "gpu_check.sh")], env=env, capture_output=True, text=True,
                         timeout=900)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    text = results.read_text()
    for title in ("GPU check: MVS backends", "GPU check: field throughput", "GPU check: --preset paper comparison"):
        assert f": {title}\n" in text and text.count(f": {title}\n") == 1  # "## ID: TITLE", one section each
    assert "| builtin | cpu | geometric |" in text
    assert "| fast | cpu |" in text and "| vanilla | cpu |" in text
    import pycolmap

    if not getattr(pycolmap, "has_cuda", False):
        assert "skipped: this pycolmap has no CUDA" in text
    # the paper preset's caption, with the --quick field swapped in explicitly
    assert "Protocol: the paper's (--preset paper): fast field" in text and "| MVG-NeRF |" in text
