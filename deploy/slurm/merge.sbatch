#!/usr/bin/env bash
#! Joins the shards of a database build once every array task succeeded (afterok), then verifies the
#! result's checksums; the shard folders are removed only after that.
# Environment (from submit.sh): GEOLOC_BIN, GEOLOC_OUT, GEOLOC_SHARD_COUNT, optional GEOLOC_KEEP_SHARDS=1.
#SBATCH --job-name=geoloc-merge
set -euo pipefail
for v in GEOLOC_BIN GEOLOC_OUT GEOLOC_SHARD_COUNT; do
  [ -n "${!v:-}" ] || { echo "merge.sbatch: $v is not set (submit with deploy/slurm/submit.sh)" >&2; exit 2; }
done
shopt -s nullglob
shards=("$GEOLOC_OUT".shards/part-*.db)
if [ "${#shards[@]}" -ne "$GEOLOC_SHARD_COUNT" ]; then
  echo "merge.sbatch: ${#shards[@]} shard databases in $GEOLOC_OUT.shards, expected $GEOLOC_SHARD_COUNT" >&2
  exit 2
fi
"$GEOLOC_BIN" merge-db --out "$GEOLOC_OUT" "${shards[@]}"
"$GEOLOC_BIN" db-info "$GEOLOC_OUT"
if [ "${GEOLOC_KEEP_SHARDS:-0}" != 1 ]; then
  rm -rf "${shards[@]}"
fi
echo "geoloc-merge: $GEOLOC_OUT verified"
