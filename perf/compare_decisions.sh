#!/usr/bin/env bash
#! Whether two builds decide alike: `geoloc localize --top-n 3` of each on every evaluation set of
#! perf/eval_sets.sh (plus the oblique flight of eval_uncertainty.sh), with the flights' attitude and
#! without, and poses.csv compared in every column but latency.
# Usage: perf/compare_decisions.sh OLD_GEOLOC NEW_GEOLOC [WORK_DIR] [SHARED_DIR]
# (the databases and flights are built on the first run by target/release/geoloc, as in eval_sets.sh).
# Exit 1 when any set differs.
set -euo pipefail
cd "$(dirname "$0")/.."
old=$(realpath "$1"); new=$(realpath "$2"); shift 2
. perf/eval_sets.sh "$@"
fly autzen-10m.toml "$W/autzen-oblique" --altitude 70 --altitude-swing 0.3 --tilt-min 40 --tilt-max 55 --frames 40 --seed 21
work=$(mktemp -d)
differ=0
for set in "caliterra:$W/cal.db:$CQ" "caliterra-hard:$W/calh.db:$CQ" "autzen-off-nominal:$W/autzen10.db:$W/autzen-off" \
  "autzen-oblique:$W/autzen10.db:$W/autzen-oblique" "autzen-low-steep:$W/autzenlow.db:$W/autzen-low-flight" \
  "autzen-outside-db-area:$W/autzen10.db:$W/outside-flight" "caliterra-low-nadir:$W/cal.db:$W/caliterra-low-nadir" \
  "autzen-wide-camera:$W/autzen10.db:$W/autzen-wide"; do
  IFS=: read -r name db q <<<"$set"
  for att in "" "--no-attitude"; do
    for b in old new; do
      bin=$old; [ "$b" = new ] && bin=$new
      rm -rf "$work/$b"
      "$bin" localize --db "$db" --queries "$q" --out "$work/$b" --top-n 3 $M $att > /dev/null
    done
    # Every column but latency_ms (the 11th).
    if diff <(cut -d, -f1-10,12- "$work/old/poses.csv") <(cut -d, -f1-10,12- "$work/new/poses.csv") > /dev/null; then
      verdict=identical
    else
      verdict=DIFFERENT; differ=1
    fi
    echo "$name ${att:-(attitude as the flight has it)}: poses $verdict"
  done
done
rm -rf "$work"
exit "$differ"
