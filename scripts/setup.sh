#!/usr/bin/env bash
# Create .venv with the CPU build of torch and meter-edge (host install: [torch,dev] extras).
# The CPU torch is installed first and pinned: a bare `torch` requirement resolved where torch is
# not installed pulls a multi-GB CUDA build. The pin picks the version; the build comes from
# pip's index. On this project's build machines pip's configured wheel folder holds the CPU
# wheel. Elsewhere PyPI's torch for Linux x86-64 is the CUDA build, so name PyTorch's CPU index:
#   TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu bash scripts/setup.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -c "import torch" 2>/dev/null || \
  .venv/bin/python -m pip install -q "torch==2.13.0" ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"}
.venv/bin/python -m pip install -q -e ".[torch,dev]"
