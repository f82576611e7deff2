#!/usr/bin/env bash
# The prepared GPU check: one script, about 8 minutes on one GPU.
#   1. the device-marked tests on CUDA (pytest -m device --device cuda)
#   2. MVS: COLMAP's PatchMatch (pycolmap-cuda12) and the builtin PatchMatch on CUDA,
#      side by side against the exact ground truth
#   3. fast and vanilla field throughput on CUDA
#   4. a short --preset paper comparison
# Parts 2-4 append their sections to benchmarks/RESULTS.md (benchmarks/gpu_check.py).
#
# Environment:
#   PYTHON   interpreter with mvgnerf installed (default: .venv/bin/python, else python3)
#   DEVICE   torch device (default cuda)
#   WHEELS   a folder of wheels to install first, without an index (e.g. pycolmap-cuda12
#            for the COLMAP backend on a machine that cannot reach PyPI)
#   QUICK=1  tiny sizes (seconds on a CPU: how the test suite checks this script)
#   RESULTS  file the sections are appended to (default benchmarks/RESULTS.md)
#   SKIP_TESTS=1  leave out part 1
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-$([ -x .venv/bin/python ] && echo .venv/bin/python || echo python3)}
DEVICE=${DEVICE:-cuda}

if [ -n "${WHEELS:-}" ]; then
  "$PYTHON" -m pip install -q --no-index --find-links "$WHEELS" "$WHEELS"/*.whl
fi
"$PYTHON" - "$DEVICE" <<'PY'
import sys, torch, pycolmap
dev = sys.argv[1]
print(f"torch {torch.__version__}, CUDA available: {torch.cuda.is_available()}"
      + (f" ({torch.cuda.get_device_name(0)})" if torch.cuda.is_available() else ""))
print(f"pycolmap {pycolmap.__version__}, has CUDA: {getattr(pycolmap, 'has_cuda', False)}")
if dev.startswith("cuda") and not torch.cuda.is_available():
    sys.exit(f"--device {dev}: torch sees no CUDA device")
PY

if [ -z "${SKIP_TESTS:-}" ]; then
  echo "== 1. device tests on $DEVICE"
  "$PYTHON" -m pytest -q -m device --device "$DEVICE" -p no:cacheprovider
fi
echo "== 2-4. MVS backends, field throughput, --preset paper comparison on $DEVICE"
args=(--device "$DEVICE")
[ -n "${QUICK:-}" ] && args+=(--quick --root "${TMPDIR:-/tmp}/mvgnerf-gpu-check-quick")
[ -n "${RESULTS:-}" ] && args+=(--results "$RESULTS")
PYTHONUNBUFFERED=1 "$PYTHON" benchmarks/gpu_check.py "${args[@]}"
