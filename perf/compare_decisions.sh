#!/usr/bin/env bash
#! Whether two builds decide alike: `geoloc localize --top-n 3` of each on every evaluation set of
#! perf/eval_sets.sh (plus the oblique flight of eval_uncertainty.sh), with the flights' attitude and
#! without, and poses.csv compared in every column but latency. Where they differ, how: frames whose
#! status changed (a decision), and among the frames both accept the largest move of the fix (m) and
#! of its claimed sigma_h (%).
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
      verdict="DIFFERENT: $(python3 - "$work/old/poses.csv" "$work/new/poses.csv" <<'PY'
import csv, math, sys
old, new = ({r["image"]: r for r in csv.DictReader(open(f))} for f in sys.argv[1:3])
changed = sorted(k for k in old if k not in new or old[k]["status"] != new[k]["status"])
both = [k for k in old if k in new and old[k]["status"] == new[k]["status"] == "ok"]
def move(a, b):
    n = (float(a["lat"]) - float(b["lat"])) * 111_320.0
    e = (float(a["lon"]) - float(b["lon"])) * 111_320.0 * math.cos(math.radians(float(a["lat"])))
    return math.hypot(n, e, float(a["alt_m"]) - float(b["alt_m"]))
dm = max((move(old[k], new[k]) for k in both), default=0.0)
ds = max((abs(float(new[k]["sigma_h_m"]) / float(old[k]["sigma_h_m"]) - 1) * 100 for k in both), default=0.0)
print(f"{len(changed)} of {len(old)} decisions changed{' (' + ', '.join(changed[:5]) + ')' if changed else ''}; "
      f"of {len(both)} accepted by both, fix moved <= {dm:.3f} m, sigma_h <= {ds:.1f} %")
PY
)"; differ=1
    fi
    echo "$name ${att:-(attitude as the flight has it)}: poses $verdict"
  done
done
rm -rf "$work"
exit "$differ"
