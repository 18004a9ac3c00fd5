#!/usr/bin/env bash
#! check-map's co-registration judged as a classifier: every real map pair of ../shared (Caliterra at
#! its 0.1 m ortho and averaged to 0.5 m, Autzen in both CRSs, and Autzen's ortho over its dense
#! LiDAR strip) unshifted and with the ortho shifted by
#! 0.5, 1, 2, 3, 5 and 8 m in four directions ([map] ortho_shift_m); prints one row per case (exit
#! code, the co-registration finding) and a summary: false alarms on the unshifted pairs, detections
#! of the >= 3 m shifts.
# Usage: perf/eval_check_map.sh [GEOLOC] [SHARED_DIR]  (default: target/release/geoloc, ../shared)
set -euo pipefail
cd "$(dirname "$0")/.."
bin=$(realpath "${1:-target/release/geoloc}")
shared=$(realpath "${2:-../shared}")
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
# name | ortho | surface model | extra [map] line | search area (the perf/areas configs')
cal='{ min_lat = 30.17065, min_lon = -98.09044, max_lat = 30.17166, max_lon = -98.08889 }'
autz='{ min_lat = 44.05582, min_lon = -123.07030, max_lat = 44.05798, max_lon = -123.06730 }'
# Over Autzen's dense 1 m LiDAR strip (its highest returns: roofs, trees and banks resolved).
strip='{ min_lat = 44.05014, min_lon = -123.07308, max_lat = 44.05131, max_lon = -123.06934 }'
pairs=(
  "caliterra|$shared/data/caliterra/ortho.tif|$shared/data/caliterra/dsm.tif||$cal"
  "caliterra-0.5m|$shared/data/caliterra/ortho.tif|$shared/data/caliterra/dsm.tif|ortho_resolution_m = 0.5|$cal"
  "autzen-utm|$shared/data/autzen/ortho_0.3m_utm10n.tif|$shared/data/autzen/dsm_1m_utm10n.tif||$autz"
  "autzen-lambert-ft|$shared/data/autzen/ortho_1ft_oregon_lambert.tif|$shared/data/autzen/dsm_1m_utm10n.tif||$autz"
  "autzen-lidar-strip|$shared/data/autzen/ortho_0.3m_utm10n.tif|$shared/data/autzen/dsm_lidar_strip_1m_utm10n.tif||$strip"
)
printf '%-28s %6s %5s %4s  %s\n' pair shift dir exit finding
fa=0; unshifted=0; det=0; big=0
for p in "${pairs[@]}"; do
  IFS='|' read -r name ortho dem extra a <<<"$p"
  for shift in 0 0.5 1 2 3 5 8; do
    for dir in 0 90 225 315; do
      [ "$shift" = 0 ] && [ "$dir" != 0 ] && continue
      read -r e n < <(python3 -c "import math; s=$shift; d=math.radians($dir); print(f'{s*math.sin(d):.3f} {s*math.cos(d):.3f}')")
      cfg="$work/$name-$shift-$dir.toml"
      cat > "$cfg" <<TOML
[map]
ortho = "$ortho"
dem = "$dem"
$extra
$( [ "$shift" != 0 ] && echo "ortho_shift_m = [$e, $n]" )
[camera]
width = 640
height = 480
hfov_deg = 66.0
[grid]
area = $a
altitudes_agl_m = [50.0]
tilts_deg = [90.0]
spacing_m = 10.0
heading_step_deg = 90.0
[features]
local = "sift"
global = "vlad"
TOML
      set +e
      out=$("$bin" check-map --config "$cfg" --preview "$work/p.png" 2>&1); rc=$?
      set -e
      line=$( (grep -i "coregistration" <<<"$out" || echo "$out") | head -1 | cut -c1-160)
      printf '%-28s %6s %5s %4s  %s\n' "$name" "$shift" "$dir" "$rc" "$line"
      if [ "$shift" = 0 ]; then unshifted=$((unshifted + 1)); [ "$rc" = 3 ] && fa=$((fa + 1)); fi
      if python3 -c "import sys; sys.exit(0 if $shift >= 3 else 1)"; then
        big=$((big + 1)); [ "$rc" = 3 ] && det=$((det + 1))
      fi
    done
  done
done
echo "false alarms on unshifted pairs: $fa of $unshifted; shifts >= 3 m detected (exit 3): $det of $big"
