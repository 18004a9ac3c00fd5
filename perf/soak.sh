#!/usr/bin/env bash
# The long soak of the onboard pipeline (issue 11): a simulated flight looped through `geoloc launch`
# in realtime mode for MINUTES while SEEDed faults hit it (see perf/src/soak/inject.rs for the kinds), then
# restart times, frames lost per fault, poses of another frame, memory/fd growth, orphans and leftover
# shared memory in WORK/soak.json and WORK/soak.md.
#
#   perf/soak.sh [WORK] [MINUTES] [FAULTS] [SEED] [MODELS_DIR]   (defaults: /tmp/geoloc-soak 20 120 7)
#
# With MODELS_DIR (e.g. ../shared/models) the database and the stages use XFeat + LighterGlue (the
# learned-model stages) instead of SIFT. Needs root for the full-disk fault (a 2 MiB tmpfs as the
# output folder); without it that fault is reported as not injected (and not counted). The binaries are copied to WORK/bin first, so a
# rebuild during the run cannot mix builds (stages of two builds refuse to connect by design).
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-/tmp/geoloc-soak}
MINUTES=${2:-20}
FAULTS=${3:-120}
SEED=${4:-7}
MODELS=()
if [ -n "${5:-}" ]; then MODELS=(--models "$(realpath "$5")"); fi
cargo build --release --workspace
mkdir -p "$WORK/bin"
for b in geoloc geoloc-capture geoloc-global-encode geoloc-retrieve geoloc-local-match geoloc-pnp geoloc-sink geoloc-mavlink soak; do
  cp "target/release/$b" "$WORK/bin/"
done
exec "$WORK/bin/soak" --bin-dir "$WORK/bin" --work "$WORK" --minutes "$MINUTES" --faults "$FAULTS" --seed "$SEED" "${MODELS[@]}"
