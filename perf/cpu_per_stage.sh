#!/usr/bin/env bash
#! Where a frame's CPU goes in the pipeline, two builds side by side: OLD and NEW `geoloc launch`
#! (each with its stage binaries beside it) alternated ROUNDS times on the same query set in fast
#! mode, one replica per stage; `perf record -a` over 5 s of steady state (from 4 s after the start:
#! give a query set long enough, e.g. a flight's images repeated) and each stage process's CPU per
#! frame (its samples over the frames the pipeline made in that window).
#! Usage: perf/cpu_per_stage.sh OLD_GEOLOC NEW_GEOLOC DB QUERYSET MODELS_DIR [ROUNDS]   (needs root and
#! perf: Debian's linux-perf package, not installed by scripts/setup.sh; not part of the tests)
set -euo pipefail
old=$(realpath "$1"); new=$(realpath "$2"); db=$(realpath "$3"); qs=$(realpath "$4"); models=$(realpath "$5")
rounds=${6:-3}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
[ -n "${KEEP_WORK:-}" ] && trap - EXIT && echo "work: $work"
# One line per run: each stage process's CPU ms per frame from `perf report --sort comm -n`.
SUMMARY='
import sys
rows = {}
for l in open(sys.argv[1]):
    p = l.split()
    rows[p[2]] = int(p[1])
thr, rnd, b = float(sys.argv[2]), sys.argv[3], sys.argv[4]
frames = thr * 5
hz = 4000  # perf record default cpu-clock rate
stages = ["geoloc-capture", "geoloc-global-e", "geoloc-retrieve", "geoloc-local-ma", "geoloc-pnp", "geoloc-sink"]
ms = {s: rows.get(s, 0) / hz / frames * 1000 for s in stages}
cells = " ".join(f"{s[7:]}={v:.1f}" for s, v in ms.items())
idle = rows.get("swapper", 0) / max(sum(rows.values()), 1) * 100
print(f"round {rnd} {b}: {thr:.2f} fps; CPU ms per frame {cells} total={sum(ms.values()):.1f}; idle {idle:.0f} %")
'
for round in $(seq "$rounds"); do
  for b in old new; do
    bin=$new; [ "$b" = old ] && bin=$old
    cat > "$work/p.toml" <<TOML
[pipeline]
db = "$db"
source = "$qs"
out = "$work/out-$b"
instance = "cpu$$"
mode = "fast"
max_in_flight = 4
[localize]
models_dir = "$models"
[stages.capture]
[stages.global-encode]
threads = 1
[stages.retrieve]
[stages.local-match]
threads = 1
[stages.pnp]
[stages.sink]
TOML
    rm -rf "$work/out-$b"
    "$bin" launch --config "$work/p.toml" > "$work/$b.log" 2>&1 &
    lp=$!
    sleep 4
    perf record -a -o "$work/$b.data" sleep 5 > /dev/null 2>&1
    wait "$lp"
    thr=$(grep -oE "throughput [0-9.]+ Hz" "$work/$b.log" | grep -oE "[0-9.]+")
    perf report -i "$work/$b.data" --no-children --sort comm -n 2>/dev/null | grep '%' > "$work/$b.comm" || true
    python3 -c "$SUMMARY" "$work/$b.comm" "$thr" "$round" "$b"
  done
done
