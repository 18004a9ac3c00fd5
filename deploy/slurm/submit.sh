#!/usr/bin/env bash
#! Submits a sharded database build to Slurm: a codebook job (the area's VLAD codebook, trained once
#! and read by every shard), a job array after it (one task per shard) and a merge job that runs after
#! every task succeeded (afterok) and verifies the result. Prints the job ids.
# Usage: deploy/slurm/submit.sh --config AREA.toml --out DB [--shards N] [--cpus-per-task C] [--mem MB]
#          [--target-hours H] [--partition P] [--time T] [--only I[,J..]] [--no-merge] [--geoloc BIN]
# Without --shards (or --mem), `geoloc build-db --plan` measures a sample of views here and picks the
# shard count for --target-hours (default 2) and the memory request. --only resubmits some shards of a
# build (e.g. one that was cancelled): they resume from their checkpoints; the merge then waits for them.
# Shard outputs and logs: DB.shards/ (part-I.db, logs/). Needs sbatch on PATH (and SLURM_CONF if the
# cluster is not the system's).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
config="" out="" shards="" cpus=4 mem="" hours=2 partition="" time_limit="" only="" merge=1
geoloc="${GEOLOC_BIN:-$here/../../target/release/geoloc}"
while [ $# -gt 0 ]; do
  case "$1" in
    --config) config="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --shards) shards="$2"; shift 2 ;;
    --cpus-per-task) cpus="$2"; shift 2 ;;
    --mem) mem="$2"; shift 2 ;;
    --target-hours) hours="$2"; shift 2 ;;
    --partition) partition="$2"; shift 2 ;;
    --time) time_limit="$2"; shift 2 ;;
    --only) only="$2"; shift 2 ;;
    --no-merge) merge=0; shift ;;
    --geoloc) geoloc="$2"; shift 2 ;;
    -h|--help) sed -n 's/^# \{0,1\}//p' "$0" | sed -n '1,9p'; exit 0 ;;
    *) echo "submit.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
done
[ -n "$config" ] && [ -n "$out" ] || { echo "submit.sh: --config and --out are required (see --help)" >&2; exit 2; }
[ -f "$config" ] || { echo "submit.sh: no config at $config" >&2; exit 2; }
[ -x "$geoloc" ] || { echo "submit.sh: no geoloc binary at $geoloc (cargo build --release, or --geoloc)" >&2; exit 2; }
command -v sbatch >/dev/null || { echo "submit.sh: sbatch not found" >&2; exit 2; }
config="$(realpath "$config")"
geoloc="$(realpath "$geoloc")"
out="$(realpath -m "$out")"
if [ -e "$out" ]; then echo "submit.sh: $out already exists" >&2; exit 2; fi
if [ -z "$shards" ] || [ -z "$mem" ]; then
  plan="$("$geoloc" build-db --config "$config" --plan --json --target-hours "$hours" --cpus-per-task "$cpus" ${shards:+--shards "$shards"})"
  read -r p_shards p_mem p_hours <<<"$(python3 -c 'import json,sys; p=json.load(sys.stdin); print(p["shards"], p["mem_mb_per_task"], round(p["wall_hours_per_shard"],3))' <<<"$plan")"
  shards="${shards:-$p_shards}"; mem="${mem:-$p_mem}"
  echo "submit.sh: plan: $shards shards, ${mem} MB and $cpus CPUs per task, about $p_hours h per task" >&2
fi
[ "$shards" -ge 1 ] 2>/dev/null || { echo "submit.sh: --shards must be a positive number" >&2; exit 2; }
array="${only:-0-$((shards - 1))}"
mkdir -p "$out.shards/logs"
common=(--parsable --chdir "$out.shards" --export "ALL,GEOLOC_BIN=$geoloc,GEOLOC_CONFIG=$config,GEOLOC_OUT=$out,GEOLOC_SHARD_COUNT=$shards")
[ -n "$partition" ] && common+=(--partition "$partition")
[ -n "$time_limit" ] && common+=(--time "$time_limit")
# The codebook once (kept for resubmissions with --only); the shards wait for it.
codebook_id="" after=()
if [ ! -f "$out.shards/codebook.bin" ]; then
  codebook_id="$(sbatch "${common[@]}" --job-name geoloc-codebook --cpus-per-task "$cpus" --mem "$mem" \
    --output "$out.shards/logs/codebook-%j.log" \
    --wrap "RAYON_NUM_THREADS=$cpus '$geoloc' build-db --config '$config' --codebook-only --out '$out.shards/codebook.bin'")"
  codebook_id="${codebook_id%%;*}"
  after=(--dependency "afterok:$codebook_id" --kill-on-invalid-dep=yes)
fi
array_id="$(sbatch "${common[@]}" "${after[@]}" --array "$array" --cpus-per-task "$cpus" --mem "$mem" \
  --output "$out.shards/logs/build-%A_%a.log" "$here/build-shard.sbatch")"
array_id="${array_id%%;*}"
merge_id=""
if [ "$merge" = 1 ]; then
  merge_id="$(sbatch "${common[@]}" --dependency "afterok:$array_id" --kill-on-invalid-dep=yes \
    --cpus-per-task 1 --mem "$mem" --output "$out.shards/logs/merge-%j.log" "$here/merge.sbatch")"
  merge_id="${merge_id%%;*}"
fi
echo "codebook ${codebook_id:-kept} array $array_id merge ${merge_id:-none}"
