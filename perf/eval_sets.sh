#! The evaluation sets of perf/eval_trust.sh and perf/eval_uncertainty.sh, sourced by both: builds the
#! Caliterra (easy and hard) and Autzen (10 m, low) databases and the simulated flights into $W once.
# Sets W (work dir), SHARED, G (the release geoloc), M (models option); usage: . perf/eval_sets.sh [WORK_DIR] [SHARED_DIR]
W="${1:-/tmp/geoloc-eval}"
SHARED="$(cd "${2:-../shared}" && pwd)"
G="$PWD/target/release/geoloc"
M="--models-dir $SHARED/models"
mkdir -p "$W"
[ -x "$G" ] || { echo "build first: cargo build --release -p geoloc" >&2; exit 2; }

build() { # config db
  [ -d "$2" ] || (cd perf/areas && "$G" build-db --config "$1" --out "$2" | tail -2)
}
fly() { # config out args...
  local c=$1 o=$2; shift 2
  [ -d "$o" ] || (cd perf/areas && "$G" simulate-flight --config "$c" --out "$o" "$@" >/dev/null)
}
build caliterra.toml "$W/cal.db"
build caliterra-hard.toml "$W/calh.db"
build autzen-10m.toml "$W/autzen10.db"
build autzen-low.toml "$W/autzenlow.db"
fly autzen-low.toml "$W/autzen-low-flight" --altitude 40 --altitude-swing 0.55 --tilt-min 33 --tilt-max 60 --frames 40 --seed 3
fly autzen-outside.toml "$W/outside-flight" --off-nominal --frames 30 --seed 11
fly autzen-10m.toml "$W/autzen-off" --off-nominal --frames 48 --seed 7
# Low over flat ground, looking straight down (the tilt/position trade-off of a flat scene: a camera
# tilted a few degrees and moved sideways sees nearly the same image): 30-40 m above the Caliterra
# database's 50 m, nadir to 84 deg, rendered from the real ortho and surface model with a real
# camera's distortion and photometric changes.
# A larger, distorted camera than the database's renders (800 x 600, 88 deg, k1 -0.11) at 50-100 m and
# 45-65 deg: integrators fly all sorts of cameras (also perf/bench_reference.sh's second flight).
fly autzen-10m.toml "$W/autzen-wide" --camera ../cameras/wide-800x600.toml --altitude 75 --altitude-swing 0.33 --tilt-min 45 --tilt-max 65 --frames 40 --seed 13
fly caliterra.toml "$W/caliterra-low-nadir" --altitude 35 --altitude-swing 0.15 --tilt-min 84 --tilt-max 90 --frames 40 --seed 5
CQ="$SHARED/data/caliterra/queries"
