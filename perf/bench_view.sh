#!/usr/bin/env bash
#! What the live view costs the pipeline: bench_view.sh DB QUERYSET [PAIRS] [FRAMES]
#! Runs the same fast-mode pipeline PAIRS times (default 3) without and with `--view`, in turn
#! (A B A B ...: the machine's drift hits both alike), each over FRAMES frames (default 200; the
#! query set replays from its start), with a client reading the event stream the whole time (curl,
#! as a browser on another machine would). Prints each run's throughput (the pipeline's own
#! frames/s from its timings, start-up excluded) and the ratio with/without pair by pair.
#! Environment: GEOLOC=path (default the release build), CLIENT=curl|none.
set -euo pipefail
db=$(realpath "$1"); qs=$(realpath "$2"); pairs=${3:-3}; frames=${4:-200}
bin=${GEOLOC:-$(dirname "$(realpath "$0")")/../target/release/geoloc}
client=${CLIENT:-curl}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
cat > "$work/pipeline.toml" <<TOML
[pipeline]
db = "$db"
source = "$qs"
out = "$work/out"
instance = "benchview$$"
mode = "fast"
repeat = true
max_frames = $frames
[stages.capture]
[stages.global-encode]
[stages.retrieve]
[stages.local-match]
[stages.pnp]
[stages.sink]
TOML
throughput() { grep -oE 'throughput [0-9.]+ Hz' "$1" | grep -oE '[0-9.]+' | head -1; }
run() { # $1 = off|on; prints the throughput
  local log="$work/$1.log"
  if [ "$1" = on ]; then
    "$bin" launch --config "$work/pipeline.toml" --view "127.0.0.1:$port" > "$log" 2>&1 &
    local pid=$!
    if [ "$client" = curl ]; then
      for _ in $(seq 200); do curl -s -o /dev/null "http://127.0.0.1:$port/" && break; sleep 0.1; done
      curl -sN "http://127.0.0.1:$port/events" > "$work/events.txt" 2>/dev/null &
    fi
    wait "$pid"
    [ "$client" = curl ] && echo "  (the client received $(grep -c '^event: fix' "$work/events.txt" || true) fix events)" >&2
  else
    "$bin" launch --config "$work/pipeline.toml" > "$log" 2>&1
  fi
  throughput "$log"
}
echo "pipeline: $frames frames per run, fast mode, $(nproc) cores; client: $client"
printf '%-6s %16s %16s %10s\n' pair "without (Hz)" "with view (Hz)" ratio
ratios=()
for i in $(seq "$pairs"); do
  a=$(run off); b=$(run on)
  r=$(python3 -c "print(f'{$b/$a:.3f}')")
  ratios+=("$r")
  printf '%-6s %16s %16s %10s\n' "$i" "$a" "$b" "$r"
done
python3 - "${ratios[@]}" <<'PY'
import statistics, sys
r = [float(x) for x in sys.argv[1:]]
print(f"median ratio with/without {statistics.median(r):.3f} (min {min(r):.3f}, max {max(r):.3f}): "
      f"the view costs {100 * (1 - statistics.median(r)):.1f} % of throughput")
PY
