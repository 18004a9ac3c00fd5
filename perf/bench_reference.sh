#!/usr/bin/env bash
#! The published method's sequential Python loop (perf/reference_loop.py: same ONNX models, 1024
#! keypoints, top-3, 2 threads) against geoloc's single process and pipeline, in one run on the same
#! database and frames: bench_reference.sh DB QUERYSET MODELS_DIR
#! ROUNDS=N (default 1) alternates the reference and geoloc N times, each ratio taken against the
#! reference of its own round, and ends with the median ratio of each configuration (the reference loop
#! alone varies by ~10 % from run to run on a noisy machine). Other variables go to bench_pipeline.sh
#! (ENCODE_REPLICAS, EP, ...). Needs the project's .venv (scripts/setup.sh) and installs
#! opencv-python-headless into it.
set -euo pipefail
cd "$(dirname "$0")/.."
db=$(realpath "$1"); qs=$(realpath "$2"); models=$(realpath "$3")
rounds=${ROUNDS:-1}
.venv/bin/python -c "import cv2" 2>/dev/null || .venv/bin/pip install -q "opencv-python-headless==4.10.0.84"
work=$(mktemp -d)
: > "$work/ratios.txt"
for round in $(seq "$rounds"); do
  [ "$rounds" -gt 1 ] && echo "# round $round of $rounds"
  echo "## reference: the published loop in Python (sequential)"
  .venv/bin/python perf/reference_loop.py "$db" "$qs" "$models" --threads 2 --keypoints 1024 --top-n 3 --out "$work/ref.json" \
    | python3 -c "import json,sys; s=json.load(sys.stdin); print(f\"{s['frames_per_s']:.2f} frames/s ({s['mean_ms']:.0f} ms per frame); correct {s['correct_accepts']}, 5-10 m {s['marginal_accepts']}, false accepts {s['false_accepts']}, rejected {s['rejected']} of {s['frames']}\")"
  ref=$(python3 -c "import json; print(json.load(open('$work/ref.json'))['frames_per_s'])")
  for r in 1 2; do
    echo "## geoloc, local-match replicas $r"
    REPLICAS=$r perf/bench_pipeline.sh "$db" "$qs" "$models" 1 | tee "$work/pipe$r.log"
    python3 - "$work/pipe$r.log" "$ref" "$r" "$work/ratios.txt" <<'PY'
import re, sys
t = open(sys.argv[1]).read()
thr = float(re.search(r"pipeline throughput ([0-9.]+) frames/s", t).group(1))
single = float(re.search(r"single process \(geoloc localize --no-tracking\): ([0-9.]+) frames/s", t).group(1))
ref = float(sys.argv[2])
print(f"=> pipeline {thr / ref:.2f}x the Python reference loop; single process {single / ref:.2f}x")
with open(sys.argv[4], "a") as f:
    f.write(f"{sys.argv[3]} {thr / ref:.4f} {single / ref:.4f} {thr:.3f}\n")
PY
  done
done
if [ "$rounds" -gt 1 ]; then
  python3 - "$work/ratios.txt" <<'PY'
import statistics, sys
rows = [l.split() for l in open(sys.argv[1]) if l.strip()]
single = [float(r[2]) for r in rows]
print(f"## median of {len(rows) // 2} rounds: single process {statistics.median(single):.2f}x the reference loop")
for rep in ("1", "2"):
    mine = [r for r in rows if r[0] == rep]
    x = sorted(float(r[1]) for r in mine)
    fps = statistics.median(float(r[3]) for r in mine)
    print(f"   pipeline, local-match replicas {rep}: median {statistics.median(x):.2f}x (range {x[0]:.2f}-{x[-1]:.2f}x), {fps:.2f} frames/s")
PY
fi
rm -rf "$work"
