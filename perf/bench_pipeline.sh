#!/usr/bin/env bash
#! Pipeline throughput against the single-process loop on the same frames, in one run:
#! bench_pipeline.sh DB QUERYSET [MODELS_DIR] [THREADS]
#! Environment: EP=cpu|cuda|tensorrt (execution provider of the network stages and of the single
#! process), REPLICAS=N (processes of local-match; the one knob integrators turn first),
#! ENCODE_REPLICAS=N, MAX_IN_FLIGHT=N (fast mode; default 4), TRT_FP16=1 (TensorRT's fp16 kernels in the pipeline; GEOLOC_TRT_FP16=true for the
#! single process), MODE=fast|realtime (realtime: capture at RATE_HZ, default 2), GEOLOC=path,
#! QUERY_KEYPOINTS=N (keypoints per frame, both runs; default the database's), VIEW_KEYPOINTS=N
#! (stored keypoints per view given to the matcher, both runs; default all), EARLY_ACCEPT=N (early
#! exit at N inliers, both runs), KEEP=DIR (keep the pipeline's poses.csv and the single process's as
#! DIR/pipeline-poses.csv and DIR/single-poses.csv, e.g. to compare two builds' poses).
#! Prints frames/s of both, how close the pipeline comes to its slowest stage's own rate, and the
#! capture-to-pose latency against the single process's per-frame latency.
set -euo pipefail
db=$(realpath "$1"); qs=$(realpath "$2"); models=${3:-}; threads=${4:-1}
ep=${EP:-cpu}; replicas=${REPLICAS:-1}; encode_replicas=${ENCODE_REPLICAS:-1}; mode=${MODE:-fast}
bin=${GEOLOC:-$(dirname "$(realpath "$0")")/../target/release/geoloc}
case "$bin" in */debug/*) echo "warning: $bin is a dev-profile build (this workspace at opt-level 1): time the release build" >&2 ;; esac
# The launcher runs the stage binaries beside geoloc, and `cargo build -p geoloc` alone leaves them as they
# were: this workspace's own build is brought up to date, both; another build (GEOLOC=) must have them.
if [ -z "${GEOLOC:-}" ]; then
  (cd "$(dirname "$(realpath "$0")")/.." && CARGO_TARGET_DIR=target cargo build --release -q -p geoloc -p geoloc-services)
fi
for stage in capture global-encode retrieve local-match pnp sink; do
  if [ ! -x "$(dirname "$bin")/geoloc-$stage" ]; then
    echo "error: $(dirname "$bin")/geoloc-$stage is missing: build it with geoloc (cargo build --release -p geoloc -p geoloc-services)" >&2
    exit 2
  fi
done
work=$(mktemp -d)
n=$(ls "$qs/images" | wc -l)
margs=(); [ -n "$models" ] && margs=(--models-dir "$(realpath "$models")")
[ -n "${QUERY_KEYPOINTS:-}" ] && margs+=(--query-keypoints "$QUERY_KEYPOINTS")
[ -n "${VIEW_KEYPOINTS:-}" ] && margs+=(--view-keypoints "$VIEW_KEYPOINTS")
[ -n "${EARLY_ACCEPT:-}" ] && margs+=(--early-accept "$EARLY_ACCEPT")
t0=$(date +%s.%N)
"$bin" localize --db "$db" --queries "$qs" --out "$work/single" --no-tracking --threads "$threads" \
  --execution-provider "$ep" "${margs[@]}" > "$work/single.log"
t1=$(date +%s.%N)
cat > "$work/pipeline.toml" <<TOML
[pipeline]
db = "$db"
source = "$qs"
out = "$work/pipe"
instance = "bench$$"
mode = "$mode"
$( [ "$mode" = realtime ] && echo "rate_hz = ${RATE_HZ:-2}" )
max_in_flight = ${MAX_IN_FLIGHT:-4}
[localize]
$( [ -n "${QUERY_KEYPOINTS:-}" ] && echo "query_keypoints = $QUERY_KEYPOINTS" )
$( [ -n "${VIEW_KEYPOINTS:-}" ] && echo "view_keypoints = $VIEW_KEYPOINTS" )
$( [ -n "${EARLY_ACCEPT:-}" ] && echo "early_accept = $EARLY_ACCEPT" )
$( [ -n "$models" ] && echo "models_dir = \"$(realpath "$models")\"" )
[stages.capture]
[stages.global-encode]
threads = $threads
replicas = $encode_replicas
execution_provider = "$ep"
$( [ "${TRT_FP16:-0}" = 1 ] && echo "trt_fp16 = true" )
[stages.retrieve]
[stages.local-match]
threads = $threads
replicas = $replicas
execution_provider = "$ep"
$( [ "${TRT_FP16:-0}" = 1 ] && echo "trt_fp16 = true" )
[stages.pnp]
[stages.sink]
TOML
"$bin" launch --config "$work/pipeline.toml" > "$work/pipe.log" 2>&1
single=$(python3 -c "import json;d=json.load(open('$work/single/summary.json'));print(f\"{1000/d['mean_latency_ms']:.2f} frames/s (mean {d['mean_latency_ms']:.1f} ms per frame; wall incl. start-up {$n/($t1-$t0):.2f} frames/s)\")")
echo "frames: $n, query keypoints: ${QUERY_KEYPOINTS:-as the database}, view keypoints: ${VIEW_KEYPOINTS:-all}, early exit: ${EARLY_ACCEPT:-off}, ONNX/compute threads per stage: $threads, local-match replicas: $replicas, global-encode replicas: $encode_replicas, provider: $ep, mode: $mode, machine: $(nproc) cores"
echo "single process (geoloc localize --no-tracking): $single"
grep -E "throughput|^  (capture|global-encode|retrieve|local-match|pnp|  local-match#[0-9]|  global-encode#[0-9]) |end to end|accepted" "$work/pipe.log" || true
grep -E "copied .* payload bytes per frame|early exit at" "$work/pipe.log" || true
python3 - "$work/pipe.log" "$work/single/summary.json" "$replicas" "$encode_replicas" <<'PY'
import json, re, sys
t = open(sys.argv[1]).read()
single = json.load(open(sys.argv[2]))["mean_latency_ms"]
reps = {"local-match": int(sys.argv[3]), "global-encode": int(sys.argv[4])}
thr = float(re.search(r"throughput ([0-9.]+) Hz", t).group(1))
p50 = {m.group(1): float(m.group(2)) for m in re.finditer(r"^  (global-encode|retrieve|local-match|pnp|capture)\s+([0-9.]+)", t, re.M)}
# A stage's own rate: its replicas over its time per frame.
own = {k: reps.get(k, 1) * 1000.0 / v for k, v in p50.items() if v > 0}
slow = min(own, key=own.get)
rate = own[slow]
e2e = re.search(r"end to end \(capture->pnp\)\s+([0-9.]+)", t)
print(f"pipeline throughput {thr:.2f} frames/s = {thr * single / 1000:.2f}x the single process; slowest stage {slow} p50 {p50[slow]:.1f} ms x {reps.get(slow, 1)} replica(s) = {rate:.2f} frames/s on its own; pipeline reaches {100*thr/rate:.0f} % of it")
if e2e:
    print(f"capture-to-pose p50 {float(e2e.group(1)):.0f} ms = {float(e2e.group(1)) / single:.2f}x the single process's {single:.0f} ms per frame")
PY
if [ -n "${KEEP:-}" ]; then
  mkdir -p "$KEEP" && cp "$work/pipe/poses.csv" "$KEEP/pipeline-poses.csv" && cp "$work/single/poses.csv" "$KEEP/single-poses.csv"
fi
rm -rf "$work"
