#!/usr/bin/env bash
#! One run on a machine with an NVIDIA GPU: set-up (with the onnxruntime-gpu wheel), release build,
#! then the single-process and pipeline benchmarks on the CPU, CUDA and TensorRT execution providers
#! of ONNX Runtime, the retrieval benchmark, and one results file.
# Usage: perf/gpu.sh [WORK_DIR] [SHARED_DIR] [RESULTS_FILE]
#   WORK_DIR     databases, flights and logs (default /tmp/geoloc-gpu; reused when run again)
#   SHARED_DIR   the shared folder with models/ and data/ (default ../shared)
#   RESULTS_FILE default perf/results/DATE-gpu.md
# Environment: GPU_ORT_VERSION (onnxruntime-gpu wheel, default the CPU wheel's version),
#   FRAMES (flight length, default 48), SKIP_TRT=1 (no TensorRT rows).
# Every benchmark runs in this one invocation, so the rows of the results file are comparable.
set -euo pipefail
cd "$(dirname "$0")/.."
W="${1:-/tmp/geoloc-gpu}"
SHARED="$(cd "${2:-../shared}" && pwd)"
R="${3:-perf/results/$(date +%F)-gpu.md}"
FRAMES="${FRAMES:-48}"
mkdir -p "$W"
command -v nvidia-smi >/dev/null || { echo "gpu.sh: no nvidia-smi: this is not a GPU machine" >&2; exit 2; }

# 1. Set-up: the project's own (apt packages, the CPU onnxruntime), then the GPU wheel in its own venv.
bash scripts/setup.sh
ORT_VERSION="${GPU_ORT_VERSION:-$(.venv/bin/python -c 'import onnxruntime; print(onnxruntime.__version__)')}"
[ -x "$W/venv-gpu/bin/python" ] || python3 -m venv "$W/venv-gpu"
"$W/venv-gpu/bin/pip" install -q "onnxruntime-gpu==$ORT_VERSION"
# CUDA/cuDNN/TensorRT libraries from the NVIDIA wheels (if the machine has no system CUDA).
"$W/venv-gpu/bin/pip" install -q "nvidia-cudnn-cu12" "nvidia-cublas-cu12" "nvidia-cuda-runtime-cu12" \
  "nvidia-cufft-cu12" "nvidia-curand-cu12" "tensorrt-cu12-libs" 2>/dev/null || echo "gpu.sh: NVIDIA wheels not installed; using the system's CUDA"
ORT_GPU_LIB=$(find "$W/venv-gpu/lib" -path '*onnxruntime/capi/libonnxruntime.so*' -type f | head -n 1)
[ -n "$ORT_GPU_LIB" ] || { echo "gpu.sh: libonnxruntime.so not in the onnxruntime-gpu wheel" >&2; exit 1; }
NV_LIBS=$(find "$W/venv-gpu/lib" -path '*nvidia*/lib' -type d -o -path '*tensorrt_libs' -type d | tr '\n' ':')
export ORT_DYLIB_PATH="$ORT_GPU_LIB"
export LD_LIBRARY_PATH="$(dirname "$ORT_GPU_LIB"):$NV_LIBS${LD_LIBRARY_PATH:-}"

# 2. Build.
cargo build --release --workspace
G="$PWD/target/release/geoloc"

# 3. Data: the Autzen database at the published 10 m density and its off-nominal flight.
[ -d "$W/autzen10.db" ] || (cd perf/areas && "$G" build-db --config autzen-10m.toml --out "$W/autzen10.db" \
  --execution-provider cuda | tail -2)
[ -d "$W/autzen-off" ] || (cd perf/areas && "$G" simulate-flight --config autzen-10m.toml --off-nominal \
  --frames "$FRAMES" --seed 7 --out "$W/autzen-off")

# 4. Benchmarks.
eps="cpu cuda"; [ "${SKIP_TRT:-0}" = 1 ] || eps="$eps tensorrt tensorrt-fp16"
{
  echo "# GPU run $(date -u +%FT%TZ)"
  echo
  echo "Machine: $(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | head -1);"
  echo "$(nproc) CPU cores; onnxruntime-gpu $ORT_VERSION; commit $(git rev-parse --short HEAD)."
  echo "Command: \`perf/gpu.sh $*\`. Database: autzen-10m (published 10 m density), flight: $FRAMES off-nominal frames."
  echo
  echo "## Single process (\`geoloc localize --no-tracking --top-n 3\`) and pipeline (\`perf/bench_pipeline.sh\`)"
  echo
  for row in $eps; do
    # tensorrt-fp16: TensorRT with fp16 kernels (--trt-fp16, [stages.X] trt_fp16), its own engines.
    ep=${row%-fp16}; fp16=0; [ "$row" = "$ep" ] || fp16=1
    export GEOLOC_TRT_FP16=$([ $fp16 = 1 ] && echo true || echo false) TRT_FP16=$fp16
    export GEOLOC_TRT_CACHE="$W/trt-cache-$row"
    mkdir -p "$GEOLOC_TRT_CACHE"
    # Warm-up (TensorRT builds its engines once; the cache makes later runs fair).
    "$G" localize --db "$W/autzen10.db" --queries "$W/autzen-off" --out "$W/warm-$row" --no-tracking \
      --models-dir "$SHARED/models" --execution-provider "$ep" > /dev/null 2>&1 || { echo "- $ep: did not run (see $W/warm-$row)"; continue; }
    "$G" localize --db "$W/autzen10.db" --queries "$W/autzen-off" --out "$W/single-$row" --no-tracking \
      --models-dir "$SHARED/models" --execution-provider "$ep" > "$W/single-$row.log"
    python3 - "$W/single-$row/summary.json" "$row" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
t = s.get("mean_stage_ms", {})
print(f"- **{sys.argv[2]}** single process: {s['mean_latency_ms']:.1f} ms per frame ({1000/s['mean_latency_ms']:.2f} Hz); "
      f"correct {s['correct_accepts']}, 5-10 m {s['marginal_accepts']}, false accepts {s['false_accepts']}, rejected {s['rejected']} of {s['queries']}; "
      f"stages {json.dumps(t)}")
PY
    for rep in 1 2; do
      echo "- $row pipeline, local-match replicas $rep:"
      EP=$ep REPLICAS=$rep GEOLOC="$G" perf/bench_pipeline.sh "$W/autzen10.db" "$W/autzen-off" "$SHARED/models" 4 \
        | sed 's/^/    /'
    done
  done
  echo
  echo "## Retrieval (\`bench-retrieval\`, CPU)"
  echo
  ./target/release/bench-retrieval --sizes 20000,200000,2000000 --queries 200
} | tee "$R"
echo "results: $R"
