#!/usr/bin/env bash
#! The published method's sequential Python loop (perf/reference_loop.py: same ONNX models, 1024
#! keypoints, top-3, 2 threads) against geoloc's single process and pipeline, in one run on the same
#! database and frames: bench_reference.sh DB QUERYSET MODELS_DIR
#! Needs the project's .venv (scripts/setup.sh) and installs opencv-python-headless into it.
set -euo pipefail
cd "$(dirname "$0")/.."
db=$(realpath "$1"); qs=$(realpath "$2"); models=$(realpath "$3")
.venv/bin/python -c "import cv2" 2>/dev/null || .venv/bin/pip install -q "opencv-python-headless==4.10.0.84"
work=$(mktemp -d)
echo "## reference: the published loop in Python (sequential)"
.venv/bin/python perf/reference_loop.py "$db" "$qs" "$models" --threads 2 --keypoints 1024 --top-n 3 --out "$work/ref.json" \
  | python3 -c "import json,sys; s=json.load(sys.stdin); print(f\"{s['frames_per_s']:.2f} frames/s ({s['mean_ms']:.0f} ms per frame); correct {s['correct_accepts']}, 5-10 m {s['marginal_accepts']}, false accepts {s['false_accepts']}, rejected {s['rejected']} of {s['frames']}\")"
ref=$(python3 -c "import json; print(json.load(open('$work/ref.json'))['frames_per_s'])")
for r in 1 2; do
  echo "## geoloc, local-match replicas $r"
  REPLICAS=$r perf/bench_pipeline.sh "$db" "$qs" "$models" 1 | tee "$work/pipe$r.log"
  python3 - "$work/pipe$r.log" "$ref" <<'PY'
import re, sys
t = open(sys.argv[1]).read()
thr = float(re.search(r"pipeline throughput ([0-9.]+) frames/s", t).group(1))
single = float(re.search(r"single process \(geoloc localize --no-tracking\): ([0-9.]+) frames/s", t).group(1))
ref = float(sys.argv[2])
print(f"=> pipeline {thr / ref:.2f}x the Python reference loop; single process {single / ref:.2f}x")
PY
done
rm -rf "$work"
