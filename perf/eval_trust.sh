#!/usr/bin/env bash
#! Accept/reject evaluation on data the system was not tuned to: Caliterra real photos (easy and hard
#! map), an off-nominal simulated flight over Autzen at the published 10 m density and a lower, steeper
#! one against the published harder set-up; each set under
#! the default (geometric rule, re-ranking, resolution matching), ablations, and the published rule.
# Usage: perf/eval_trust.sh [WORK_DIR] [SHARED_DIR]   (release build of geoloc first)
# Prints one table row per run (correct <= 5 m, 5-10 m, false accepts > 10 m, rejected, RMSE, latency).
set -euo pipefail
cd "$(dirname "$0")/.."
. perf/eval_sets.sh "$@"

run() { # name db queries args...
  local name=$1 db=$2 q=$3; shift 3
  "$G" localize --db "$db" --queries "$q" --out "$W/out-$name" --top-n 3 $M "$@" >/dev/null
  python3 - "$W/out-$name/summary.json" "$name" "$*" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
f = lambda v: "-" if v is None else f"{v:.2f}"
print(f"| {sys.argv[2]} | `{sys.argv[3] or 'default'}` | {s['correct_accepts']} | {s['marginal_accepts']} | "
      f"**{s['false_accepts']}** | {s['rejected']} | {s['queries']} | {f(s['rmse_3d_m'])} | "
      f"{s['retrieval']['recall_at'].get('3', 0)*100:.0f} % | {s['mean_latency_ms']:.0f} ms |")
EOF
}
echo "| set | options | <= 5 m | 5-10 m | false > 10 m | rejected | frames | RMSE 3D | retrieval@3 | latency |"
echo "|---|---|---|---|---|---|---|---|---|---|"
for set in "caliterra:$W/cal.db:$CQ" "caliterra-hard:$W/calh.db:$CQ" \
  "autzen-off-nominal:$W/autzen10.db:$W/autzen-off" "autzen-low-steep:$W/autzenlow.db:$W/autzen-low-flight" \
  "autzen-outside-db-area:$W/autzen10.db:$W/outside-flight"; do
  IFS=: read -r name db q <<<"$set"
  run "$name" "$db" "$q"
  run "$name" "$db" "$q" --rerank 0
  run "$name" "$db" "$q" --no-resolution-match
  run "$name" "$db" "$q" --acceptance published --rerank 0 --no-resolution-match
done
