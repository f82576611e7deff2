#!/usr/bin/env bash
# Create the virtual environment and install mvgnerf into it.
# PyTorch: a plain `pip install torch` pulls a multi-GB CUDA build, so install
# the CPU build first: a local wheel when pip's find-links has one, else the
# PyTorch CPU index. A torch that is already installed is kept.
set -euo pipefail
venv=${1:-.venv}
python=${2:-python3}
TORCH_VERSION=${MVGNERF_TORCH_VERSION:-2.13.0}

if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
pip=("$venv/bin/python" -m pip --disable-pip-version-check)

if ! "$venv/bin/python" -c "import torch" 2>/dev/null; then
  if "${pip[@]}" download --no-deps -q -d "$(mktemp -d)" --no-index "torch==$TORCH_VERSION+cpu" 2>/dev/null; then
    "${pip[@]}" install -q "torch==$TORCH_VERSION+cpu"
  else
    "${pip[@]}" install -q "torch==$TORCH_VERSION" --index-url https://download.pytorch.org/whl/cpu
  fi
fi
# the cluster extra (Ray) too: its tests run it
"${pip[@]}" install -q -e ".[test,cluster]"
