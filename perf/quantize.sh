#!/usr/bin/env bash
#! Int8 models from onnxruntime's quantisation tools timed against the fp32 ones (perf/quantize.py):
#! quantize.sh MODELS_DIR [OUT_DIR] [THREADS]. Installs the `onnx` package into the project's .venv.
set -euo pipefail
cd "$(dirname "$0")/.."
models=$(realpath "$1"); out="${2:-/tmp/geoloc-int8}"; threads="${3:-1}"
[ -x .venv/bin/python ] || { echo "run scripts/setup.sh first (.venv)" >&2; exit 2; }
.venv/bin/python -c "import onnx" 2>/dev/null || .venv/bin/pip install -q "onnx==1.19.1"
.venv/bin/python perf/quantize.py "$models" "$out" --threads "$threads"
