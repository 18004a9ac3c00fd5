#!/usr/bin/env bash
#! The GNSS spoofing and jamming alarm of the mavlink bridge on replayed flights (`gnss-alarm`): the
#! fixes of real localize runs replayed in real time through geoloc-mavlink while a pymavlink autopilot
#! streams GPS_RAW_INT from the truth, truthful, then dragged at 0.5/1/2/5 m/s, then jammed.
#! Sets: the built-in demo (geoloc demo, no downloads) and, when perf/eval_sets.sh has built them in
#! WORK, the Autzen off-nominal and oblique flights.
#!
#! usage: perf/eval_spoofing.sh [WORK]   (WORK defaults to /tmp/w; about 4 minutes a set)
set -euo pipefail
cd "$(dirname "$0")/.."
W="${1:-/tmp/w}"
G="$PWD/target/release/geoloc"
A="$PWD/target/release/gnss-alarm"
[ -x "$G" ] && [ -x "$A" ] && [ -x "$PWD/target/release/geoloc-mavlink" ] || { echo "build first: cargo build --release --workspace" >&2; exit 2; }
[ -x .venv/bin/python ] || { echo "run ./scripts/setup.sh first (pymavlink)" >&2; exit 2; }
mkdir -p "$W"
if [ ! -f "$W/demo-out/localization/poses.csv" ]; then
  "$G" demo --out "$W/demo-out" >/dev/null
fi
run() { # name db flight poses rate
  echo "## $1 (replayed at $5 Hz)"
  "$A" --db "$2" --flight "$3" --poses "$4" --rate "$5" --out "$W/gnss-alarm-$1"
  echo
}
run demo "$W/demo-out/demo.db" "$W/demo-out/flight" "$W/demo-out/localization/poses.csv" 1
for s in "autzen-off-nominal:autzen-off:u-autzen_off_nominal_none__" "autzen-oblique:autzen-oblique:u-autzen_oblique_none___query_keypoints_256___early_accept_60_"; do
  IFS=: read -r name flight run <<<"$s"
  if [ -f "$W/$run/poses.csv" ]; then
    run "$name" "$W/autzen10.db" "$W/$flight" "$W/$run/poses.csv" 1
  else
    echo "## $name: skipped ($W/$run/poses.csv missing: perf/eval_uncertainty.sh $W builds it)"
  fi
done
