#!/usr/bin/env bash
#! Pipeline throughput against the single-process loop on the same frames, in one run:
#! bench_pipeline.sh DB QUERYSET [MODELS_DIR] [THREADS]
#! Prints frames/s of both, and how close the pipeline comes to its slowest stage's own rate.
set -euo pipefail
db=$(realpath "$1"); qs=$(realpath "$2"); models=${3:-}; threads=${4:-1}
bin=$(dirname "$(realpath "$0")")/../target/release/geoloc
work=$(mktemp -d)
n=$(ls "$qs/images" | wc -l)
margs=(); [ -n "$models" ] && margs=(--models-dir "$(realpath "$models")")
t0=$(date +%s.%N)
"$bin" localize --db "$db" --queries "$qs" --out "$work/single" --no-tracking --threads "$threads" "${margs[@]}" > "$work/single.log"
t1=$(date +%s.%N)
cat > "$work/pipeline.toml" <<TOML
[pipeline]
db = "$db"
source = "$qs"
out = "$work/pipe"
instance = "bench$$"
max_in_flight = 4
$( [ -n "$models" ] && echo "models_dir = \"$(realpath "$models")\"" )
[stages.capture]
[stages.global-encode]
threads = $threads
[stages.retrieve]
[stages.local-match]
threads = $threads
[stages.pnp]
[stages.sink]
TOML
"$bin" launch --config "$work/pipeline.toml" > "$work/pipe.log" 2>&1
single=$(python3 -c "import json;d=json.load(open('$work/single/summary.json'));print(f\"{1000/d['mean_latency_ms']:.2f} frames/s (mean {d['mean_latency_ms']:.1f} ms per frame; wall incl. start-up {$n/($t1-$t0):.2f} frames/s)\")")
echo "frames: $n, ONNX/compute threads per stage: $threads, machine: $(nproc) cores"
echo "single process (geoloc localize --no-tracking): $single"
grep -E "throughput|^  (capture|global-encode|retrieve|local-match|pnp) |end to end|accepted" "$work/pipe.log"
python3 - "$work/pipe.log" <<'PY'
import re, sys
t = open(sys.argv[1]).read()
thr = float(re.search(r"throughput ([0-9.]+) Hz", t).group(1))
p50 = {m.group(1): float(m.group(2)) for m in re.finditer(r"^  (global-encode|retrieve|local-match|pnp|capture)\s+([0-9.]+)", t, re.M)}
slow = max(p50, key=p50.get)
rate = 1000.0 / p50[slow]
print(f"pipeline throughput {thr:.2f} frames/s; slowest stage {slow} p50 {p50[slow]:.1f} ms = {rate:.2f} frames/s on its own; pipeline reaches {100*thr/rate:.0f} % of it")
PY
rm -rf "$work"
