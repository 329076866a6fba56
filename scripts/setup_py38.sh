#!/usr/bin/env bash
# Create .venv38: the device runtime as JetPack 4.6 runs it, on Python 3.8 with Dockerfile.jetson's
# runtime pins and no torch (onnxruntime's CPU build stands in for the board's GPU wheel, whose last
# Python 3.8 release on PyPI is 1.19). tests/test_python38.py runs the device commands with it on an
# ONNX file the host exported: infer, bench and eval (infer's depth and eval's metrics compared with
# the host's), and check --save-io, whose saved inputs and outputs the host then compares with
# check --load-io (the device -> host check). Best effort: without a Python 3.8 (PYTHON38, python3.8
# on PATH, or pyenv's) or without the package index, it says so and the suite skips those tests.
set -uo pipefail
cd "$(dirname "$0")/.."
find_py38() {
  local c
  for c in "${PYTHON38:-}" python3.8 "$(pyenv root 2>/dev/null)"/versions/3.8*/bin/python3.8 \
           "$HOME"/.pyenv/versions/3.8*/bin/python3.8; do
    [ -n "$c" ] && "$c" -c 'import sys; assert sys.version_info[:2] == (3, 8)' >/dev/null 2>&1 && { echo "$c"; return; }
  done
}
PY38=$(find_py38)
if [ -z "$PY38" ]; then
  echo "note: no Python 3.8 here: the Python 3.8 runtime tests will be skipped (set PYTHON38 to one)" >&2
  exit 0
fi
# The same strings as Dockerfile.jetson's runtime install (tests/test_dockerfile.py checks them).
RUNTIME_PINS=("numpy>=1.19,<1.25" "opencv-python-headless>=4.5,<4.9" "typer>=0.17.5,<0.21" "rich>=12,<14"
              "tomli>=1.1")
PINS="${RUNTIME_PINS[*]} onnxruntime>=1.11,<1.20"
if [ -x .venv38/bin/python ] && [ "$(cat .venv38/pins.txt 2>/dev/null)" != "$PINS" ]; then
  rm -rf .venv38  # made with other pins: build it again
fi
if [ ! -x .venv38/bin/python ]; then
  "$PY38" -m venv .venv38 &&
    .venv38/bin/python -m pip install -q "${RUNTIME_PINS[@]}" "onnxruntime>=1.11,<1.20" &&
    echo "$PINS" > .venv38/pins.txt ||
    { echo "note: could not set up .venv38 (no package index?): the Python 3.8 runtime tests will be skipped" >&2
      rm -rf .venv38; exit 0; }
fi
# A plain (not editable) install of this checkout, as the Dockerfile's `pip install --no-deps .`.
# (its build's deprecation chatter goes to a log, shown only if the install fails)
.venv38/bin/python -m pip install -q --no-deps --force-reinstall . > .venv38/install.log 2>&1 ||
  { cat .venv38/install.log >&2
    echo "note: could not install meter-edge into .venv38: the Python 3.8 runtime tests will be skipped" >&2
    rm -rf .venv38; exit 0; }
