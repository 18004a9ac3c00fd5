#!/usr/bin/env bash
#! Honest uncertainty on data the system was not tuned to: accept/reject as a classifier and the
#! calibration of the claimed sigmas (share of accepted fixes within 1/2/3 sigma_h, the largest
#! error/sigma_h, the median sigma_h), for every set and every setting of perf/README.md's "Settings we
#! stand behind", with and without the attitude prior.
# Usage: perf/eval_uncertainty.sh [WORK_DIR] [SHARED_DIR]   (release build of geoloc first; the
# databases and flights of perf/eval_trust.sh are built on the first run, plus an oblique Autzen flight)
# SETTINGS="|--no-cascade" (a |-separated list of localize options; the empty one is the default)
# chooses the settings compared. "one candidate matched": frames whose fix came from one matched
# candidate (the cascade's corroborated first match, or an early exit).
set -euo pipefail
cd "$(dirname "$0")/.."
. perf/eval_sets.sh "$@"
fly autzen-10m.toml "$W/autzen-oblique" --altitude 70 --altitude-swing 0.3 --tilt-min 40 --tilt-max 55 --frames 40 --seed 21

# The real photos' attitude prior: their truth tilt and roll plus 1 deg of Gaussian noise (what an IMU
# and a calibrated mount report), seeded.
python3 - "$CQ/truth.csv" "$W/caliterra-attitude.csv" <<'EOF'
import csv, random, sys
random.seed(1)
rows = list(csv.DictReader(open(sys.argv[1])))
with open(sys.argv[2], "w") as f:
    f.write("image,tilt_deg,roll_deg,sigma_deg\n")
    for r in rows:
        f.write(f"{r['image']},{float(r['tilt_deg']) + random.gauss(0, 1):.4f},"
                f"{float(r['roll_deg']) + random.gauss(0, 1):.4f},1.0\n")
EOF

run() { # name db queries attitude args...
  local name=$1 db=$2 q=$3 att=$4; shift 4
  local tag; tag=$(echo "$name $att $*" | tr -c 'a-zA-Z0-9' '_')
  local a=()
  case "$att" in
    none) a=(--no-attitude) ;;
    set) a=() ;;
    *) a=(--attitude "$att") ;;
  esac
  "$G" localize --db "$db" --queries "$q" --out "$W/u-$tag" --top-n 3 $M "${a[@]}" "$@" >/dev/null
  python3 - "$W/u-$tag/summary.json" "$name" "$*" "$([ "$att" = none ] && echo no || echo yes)" <<'EOF'
import collections, csv, json, os, sys
s = json.load(open(sys.argv[1]))
per = collections.Counter(r["image"] for r in csv.DictReader(open(os.path.join(os.path.dirname(sys.argv[1]), "candidates.csv"))))
one = sum(1 for v in per.values() if v == 1)
c = s.get("calibration") or {}
p = lambda v: "-" if v is None else f"{v*100:.0f} %"
w = c.get("within_sigma_h", [None] * 3)
f = lambda v: "-" if v is None else f"{v:.2f}"
print(f"| {sys.argv[2]} | `{sys.argv[3] or 'default'}` | {sys.argv[4]} | {s['correct_accepts']} | "
      f"{s['marginal_accepts']} | **{s['false_accepts']}** | {s['rejected']} | {p(w[0])} | {p(w[1])} | "
      f"{p(w[2])} | {f(c.get('max_ratio_h'))} | {f(c.get('median_sigma_h_m'))} | "
      f"{p((c.get('within_sigma_v') or [None]*3)[2])} | {one}/{len(per)} | {s['mean_latency_ms']:.0f} ms |")
EOF
}
echo "| set | options | attitude | <= 5 m | 5-10 m | false > 10 m | rejected | within 1 sigma_h | 2 sigma_h | 3 sigma_h | max err/sigma_h | median sigma_h (m) | within 3 sigma_v | one candidate matched | latency |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
for set in "caliterra:$W/cal.db:$CQ:$W/caliterra-attitude.csv" "caliterra-hard:$W/calh.db:$CQ:$W/caliterra-attitude.csv" \
  "autzen-off-nominal:$W/autzen10.db:$W/autzen-off:set" "autzen-oblique:$W/autzen10.db:$W/autzen-oblique:set" \
  "autzen-low-steep:$W/autzenlow.db:$W/autzen-low-flight:set" "autzen-outside-db-area:$W/autzen10.db:$W/outside-flight:set" \
  "caliterra-low-nadir:$W/cal.db:$W/caliterra-low-nadir:set" "autzen-wide-camera:$W/autzen10.db:$W/autzen-wide:set"; do
  IFS=: read -r name db q att <<<"$set"
  IFS='|' read -r -a settings <<<"${SETTINGS:-|--no-cascade|--rerank 0}"
  for opts in "${settings[@]}"; do
    # shellcheck disable=SC2086
    run "$name" "$db" "$q" none $opts
    # shellcheck disable=SC2086
    run "$name" "$db" "$q" "$att" $opts
  done
done
