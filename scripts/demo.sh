#!/usr/bin/env bash
# The README's main job, on a bundled default: the official METER-XXS (NYU) checkpoint ->
# ONNX behind the equivalence gate -> metric depth of the bundled sample image -> a Jetson Nano
# emulation benchmark. The outputs land in ./demo-output and ./export, the checkpoint in
# meter-edge's cache.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PATH="$PWD/.venv/bin:$PATH"
# The checkpoint goes to meter-edge's own cache ($METER_EDGE_HOME, default ~/.cache/meter-edge),
# where every later command finds it.
if [ -z "${METER_EDGE_WEIGHTS_URL:-}" ] && [ -d ../shared/weights ]; then
  # Offline build machines carry the authors' XXS files in ../shared/weights: serve them as the mirror.
  export METER_EDGE_WEIGHTS_URL="file://$(cd ../shared/weights && pwd)/"
  echo "weights mirror: $METER_EDGE_WEIGHTS_URL"
fi
set -x
meter-edge weights fetch nyu-xxs
meter-edge info --variant xxs
meter-edge export --variant xxs --dataset nyu --overwrite
meter-edge check export/meter_xxs_nyu_192x256_fp32.onnx
meter-edge infer --sample --model export/meter_xxs_nyu_192x256_fp32.onnx --output-dir demo-output --side-by-side --overwrite
meter-edge bench --profile jetson-nano --model export/meter_xxs_nyu_192x256_fp32.onnx --runs 100
