#!/usr/bin/env bash
#! Side-by-side build benchmark: the same area config built by two geoloc binaries (e.g. before and after a
#! change), alternately, twice each; prints views/s, CPU-s per view and the build's own step split for each,
#! and whether the databases of the two binaries are byte-identical.
# Usage: perf/bench_build_ab.sh OLD_GEOLOC NEW_GEOLOC [CONFIG] [WORK_DIR]
#   CONFIG defaults to perf/autzen.toml at 40 m spacing (1,452 views, XFeat + VLAD, real Autzen map).
set -euo pipefail
cd "$(dirname "$0")/.."
old="${1:?old geoloc binary}"; new="${2:?new geoloc binary}"
W="${4:-/tmp/geoloc-build-ab}"
mkdir -p "$W"
if [ -n "${3:-}" ]; then cfg="$(realpath "$3")"; else
  cfg="$W/autzen-40m.toml"
  sed -e 's/spacing_m = 20.0/spacing_m = 40.0/' -e "s#\"../../shared/#\"$(realpath ../shared)/#g" perf/autzen.toml >"$cfg"
fi
export ORT_DYLIB_PATH="${ORT_DYLIB_PATH:-$(find "$PWD/.venv/lib" -path '*onnxruntime/capi/libonnxruntime.so*' -type f | head -n 1)}"
for round in 1 2; do
  for which in old new; do
    bin="$old"; [ "$which" = new ] && bin="$new"
    out="$W/$which-$round.db"; rm -rf "$out" "$out.partial"
    s0=$(date +%s.%N)
    line=$(/usr/bin/time -f "cpu %U %S" "$bin" build-db --config "$cfg" --out "$out" 2>"$W/time.txt" | grep '^built')
    s1=$(date +%s.%N)
    read -r _ u s < <(grep '^cpu' "$W/time.txt")
    views=$(echo "$line" | awk '{print $2}')
    python3 -c "import sys; v,w,c=float(sys.argv[1]),float(sys.argv[2]),float(sys.argv[3]); print(f'$which round $round: {v/w:.2f} views/s, {c/v:.3f} CPU-s per view, {w:.1f} s')" "$views" "$(python3 -c "print($s1 - $s0)")" "$(python3 -c "print($u + $s)")"
    echo "  $line"
  done
done
if diff -r "$W/old-1.db" "$W/new-1.db" >/dev/null; then echo "databases: byte-identical"; else echo "databases: DIFFER"; fi
