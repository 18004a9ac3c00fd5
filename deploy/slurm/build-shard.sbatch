#!/usr/bin/env bash
#! One shard of a database build, as one task of a Slurm job array (submitted by submit.sh).
# Environment (set by submit.sh through --export): GEOLOC_BIN, GEOLOC_CONFIG, GEOLOC_OUT,
# GEOLOC_SHARD_COUNT, optional GEOLOC_MAX_RETRIES (default 3). The shard index is the array task id
# (`build-db --shard auto`); shard I writes only GEOLOC_OUT.shards/part-I.db (and its .partial checkpoints).
# Exit codes: those of `geoloc build-db` (0 done, 2 bad input: not retried, 75 transient I/O: requeued up
# to GEOLOC_MAX_RETRIES times, 143 stopped by SIGTERM with checkpoints kept: a requeue or resubmission
# resumes). Preemption and scancel send SIGTERM; the build stops at its next checkpoint (seconds).
#SBATCH --job-name=geoloc-build
#SBATCH --requeue
#SBATCH --open-mode=append
set -uo pipefail
for v in GEOLOC_BIN GEOLOC_CONFIG GEOLOC_OUT GEOLOC_SHARD_COUNT; do
  [ -n "${!v:-}" ] || { echo "build-shard.sbatch: $v is not set (submit with deploy/slurm/submit.sh)" >&2; exit 2; }
done
# Feature extraction and rendering use the CPUs Slurm gave this task, no more.
export RAYON_NUM_THREADS="${SLURM_CPUS_PER_TASK:-1}"
echo "geoloc-build: array task ${SLURM_ARRAY_TASK_ID:-?} of ${GEOLOC_SHARD_COUNT} on $(hostname -s), restart ${SLURM_RESTART_COUNT:-0}, ${RAYON_NUM_THREADS} CPUs"
# The area's codebook, trained once by submit.sh's codebook job (none for an EffNet config).
codebook=(); [ -f "$GEOLOC_OUT.shards/codebook.bin" ] && codebook=(--codebook "$GEOLOC_OUT.shards/codebook.bin")
"$GEOLOC_BIN" build-db --config "$GEOLOC_CONFIG" --out "$GEOLOC_OUT.shards/part-{index}.db" \
  --shard auto --resume "${codebook[@]}" &
pid=$!
# Pass SIGTERM/SIGINT on and keep waiting: the builder needs a moment to close its checkpoint.
trap 'kill -TERM "$pid" 2>/dev/null' TERM INT
while :; do
  wait "$pid"; rc=$?
  kill -0 "$pid" 2>/dev/null || break
done
echo "geoloc-build: exit $rc"
if [ "$rc" -eq 75 ] && [ "${SLURM_RESTART_COUNT:-0}" -lt "${GEOLOC_MAX_RETRIES:-3}" ]; then
  echo "geoloc-build: transient I/O error: requeueing (the checkpoints are kept)"
  scontrol requeue "${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"
fi
exit "$rc"
