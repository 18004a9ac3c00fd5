#!/usr/bin/env bash
#! The filter between fixes and the mavlink bridge on replayed flights: each flight goes through the whole
#! pipeline in real time (capture at RATE Hz) with the bridge sending GPS_INPUT at 10 Hz to a pymavlink
#! peer; prints raw vs filtered horizontal RMSE (the filter's state at each fix's capture time), fixes
#! > 10 m off (raw, fused, filtered), gated fixes, RMS error / RMS claimed sigma (1 = honest), output rate,
#! longest gap,
#! and capture -> message latency.
# Usage: [ONLY=row] perf/eval_filter.sh [WORK_DIR] [SHARED_DIR]   (cargo build --release --workspace first; the
# Autzen rows need the databases and flights of perf/eval_trust.sh in WORK_DIR)
set -euo pipefail
cd "$(dirname "$0")/.."
W="${1:-/tmp/geoloc-eval}"
SHARED="$(cd "${2:-../shared}" && pwd)"
G="$PWD/target/release/geoloc"
PY="$PWD/.venv/bin/python"
[ -x "$G" ] && [ -x "$PWD/target/release/geoloc-mavlink" ] || { echo "build first: cargo build --release --workspace" >&2; exit 2; }
[ -x "$PY" ] || { echo "run ./scripts/setup.sh first (pymavlink)" >&2; exit 2; }
mkdir -p "$W"

# The small synthetic area of the tests (60 m search area) and a 40-frame flight over it.
if [ ! -d "$W/filter-small.db" ]; then
  cp perf/areas/synthetic-small.toml "$W/filter-small.toml"
  "$G" build-db --config "$W/filter-small.toml" --out "$W/filter-small.db" | tail -1
  "$G" simulate-flight --config "$W/filter-small.toml" --frames 40 --out "$W/filter-small-flight" >/dev/null
fi
# The same path in 80 frames: replayed at 4 Hz it is flown at the same speed with twice the fixes.
[ -d "$W/filter-small-flight80" ] || \
  "$G" simulate-flight --config "$W/filter-small.toml" --frames 80 --out "$W/filter-small-flight80" >/dev/null

run() { # name db flight rate_hz [extra pipeline lines]
  local name=$1 db=$2 flight=$3 rate=$4 extra=${5:-}
  local d="$W/filter-$name" port
  rm -rf "$d"; mkdir -p "$d"
  port=$("$PY" -c 'import socket; s=socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
  cat >"$d/pipeline.toml" <<EOF
[pipeline]
db = "$db"
source = "$flight"
out = "out"
instance = "filter_$$"
mode = "realtime"
rate_hz = $rate
tracking = true
$extra
[localize]
models_dir = "$SHARED/models"
[stages.capture]
[stages.global-encode]
[stages.retrieve]
[stages.local-match]
[stages.pnp]
[stages.sink]
[stages.mavlink]
[mavlink]
autopilot = "ardupilot"
endpoint = "udpout:127.0.0.1:$port"
output = "gps_input"
EOF
  "$PY" tests/mavlink_peer.py --endpoint "udpin:127.0.0.1:$port" --out "$d/peer.jsonl" --seconds 600 --quiet >/dev/null &
  local peer=$!
  "$G" launch --config "$d/pipeline.toml" >"$d/launch.log" 2>&1 || { echo "launch failed: $d/launch.log" >&2; kill $peer; return 1; }
  kill $peer 2>/dev/null || true
  "$G" profile "$d/out" >"$d/profile.txt"
  "$PY" - "$d/out/mavlink_summary.json" "$d/profile.txt" "$d/peer.jsonl" "$name" "$rate" "$d/out/summary.json" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
p = json.load(open(sys.argv[6]))
prof = open(sys.argv[2]).read().splitlines()
lat = next((l.split()[2] for l in prof if "capture->mavlink message" in l), "-")
gps = [json.loads(l) for l in open(sys.argv[3]) if '"GPS_INPUT"' in l]
ts = [g["_t"] for g in gps]
gap = max((b - a for a, b in zip(ts, ts[1:])), default=0) * 1000
f = lambda v: "-" if v is None else f"{v:.2f}"
print(f"| {sys.argv[4]} | {sys.argv[5]} Hz | {p['correct_accepts']} / {p['marginal_accepts']} / **{p['false_accepts']}** / {p['rejected']} | {s['evaluated_fixes']} | {f(s['raw_rmse_h_m'])} | {f(s['filtered_rmse_h_m'])} | "
      f"{s['raw_over_10m']} / {s['fused_over_10m']} / {s['filtered_over_10m']} | {s['gated']} | {s['resets']} | "
      f"{f(s['accuracy_ratio'])} | {f(s['output_rate_hz'])} Hz | {s['max_output_gap_ms']:.0f} ms (peer {gap:.0f} ms) | {lat} ms |")
EOF
}

# Real ortho + DSM (Caliterra): a nadir flight rendered from the full-resolution ortho, localized against
# the hard database (ortho averaged to 0.5 m, 70 m altitude): fixes with independent errors of a metre.
if [ -d "$W/calh.db" ] && [ ! -d "$W/caliterra-flight" ]; then
  (cd perf/areas && "$G" simulate-flight --config caliterra.toml --altitude 55 --tilt-min 75 --tilt-max 90 \
    --frames 40 --seed 5 --out "$W/caliterra-flight" >/dev/null)
fi

echo "| flight | capture | pipeline: <= 5 m / 5-10 m / false > 10 m / rejected | fixes | raw RMSE h (m) | filtered RMSE h (m) | > 10 m raw / fused / filtered | gated | resets | RMS error / RMS sigma | output | longest gap | capture->message p50 |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|---|"
ONLY="${ONLY:-}"
want() { [ -z "$ONLY" ] || [ "$ONLY" = "$1" ]; }
want synthetic-small && run synthetic-small "$W/filter-small.db" "$W/filter-small-flight" 2.0
want synthetic-small-4hz && run synthetic-small-4hz "$W/filter-small.db" "$W/filter-small-flight80" 4.0
if want autzen-off-nominal && [ -d "$W/autzen10.db" ] && [ -d "$W/autzen-off" ]; then
  run autzen-off-nominal "$W/autzen10.db" "$W/autzen-off" 1.0
fi
if want autzen-low-steep && [ -d "$W/autzenlow.db" ] && [ -d "$W/autzen-low-flight" ]; then
  run autzen-low-steep "$W/autzenlow.db" "$W/autzen-low-flight" 1.0
fi
if want caliterra-hard-flight && [ -d "$W/calh.db" ]; then
  run caliterra-hard-flight "$W/calh.db" "$W/caliterra-flight" 1.0
fi
# The 15 real Caliterra photos as frames (one per second), against the easy and the hard database.
CQ="$SHARED/data/caliterra/queries"
if want caliterra-photos && [ -d "$W/cal.db" ]; then
  run caliterra-photos "$W/cal.db" "$CQ" 1.0
fi
if want caliterra-photos-hard && [ -d "$W/calh.db" ]; then
  run caliterra-photos-hard "$W/calh.db" "$CQ" 1.0
fi
