#!/usr/bin/env bash
# Start N PX4 SITL instances with Gazebo (gz_x500) from your own PX4-Autopilot build, placed at the
# homes utm4d expects, then wait; Ctrl-C stops them all.
#
#   sitl/px4_gz_multi.sh -p ~/PX4-Autopilot --world-origin 47.397971,8.546164,0 PLANS...
#
# In Gazebo the geodetic home comes from the world's <spherical_coordinates>, not from
# PX4_HOME_*: each vehicle is spawned at PX4_GZ_MODEL_POSE = the ENU offset (m) of its plan's
# home from --world-origin, which must be the world's spherical coordinates (default: PX4's
# default world). utm4d fly converts through the home each PX4 reports, so the flights are right
# as long as the plans' origins are near the world (offsets over 10 km are refused).
# Instance 0 starts the Gazebo server (HEADLESS=1 for no GUI); the others join it
# (PX4_GZ_STANDALONE=1). Instance i sends MAVLink to UDP 14540+i with sysid i+1.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
# shellcheck source=sitl/common.sh
. "$here/common.sh"

usage() {
    sed -n '2,15p' "$0" | sed 's/^# \{0,1\}//'
    echo "options: -p PX4_DIR  or  --build BUILD_DIR (bin/px4 + etc/)  -n N  --home LAT,LON,ALT"
    echo "         --world-origin LAT,LON,ALT  --model gz_x500  --world default  PLANS..."
}

px4_dir="" build="" count=1 home="" model=gz_x500 world=default
world_origin=${WORLD_ORIGIN:-47.397971057728974,8.546163739800146,0}
plans=()
while [ "$#" -gt 0 ]; do
    case $1 in
        -p) px4_dir=${2:?-p needs a folder}; shift 2 ;;
        -b | --build) build=${2:?--build needs a folder}; shift 2 ;;
        -n) count=${2:?-n needs a number}; shift 2 ;;
        --home) home=${2:?--home needs LAT,LON,ALT}; shift 2 ;;
        --world-origin) world_origin=${2:?--world-origin needs LAT,LON,ALT}; shift 2 ;;
        --model) model=${2:?--model needs a name}; shift 2 ;;
        --world) world=${2:?--world needs a name}; shift 2 ;;
        -h | --help) usage; exit 0 ;;
        -*) die "unknown option $1 (see --help)" ;;
        *) plans+=("$1"); shift ;;
    esac
done
[ -n "$px4_dir" ] || [ -n "$build" ] || die "-p PX4_DIR (a PX4-Autopilot checkout) or --build BUILD_DIR is required"
build=${build:-$px4_dir/build/px4_sitl_default}
check_build "$build"
[[ $count =~ ^[0-9]+$ ]] && [ "$count" -ge 1 ] || die "-n: expected a positive number, got $count"
if [ -z "$home" ] && [ "${#plans[@]}" -eq 0 ]; then
    home=$world_origin
fi

mapfile -t lines < <(homes "$count" "$home" "${plans[@]}") || die "utm4d could not read the plans"
[ "${#lines[@]}" -gt 0 ] || die "no vehicles"
PYTHON=${PYTHON:-python3}

# ENU offset (east,north in m) of a home from the world origin, via pymap3d (a utm4d dependency)
pose_of() {
    "$PYTHON" - "$world_origin" "$1" "$2" "$3" <<'PY'
import sys
import pymap3d
lat0, lon0, alt0 = (float(v) for v in sys.argv[1].split(","))
e, n, _ = pymap3d.geodetic2enu(float(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4]), lat0, lon0, alt0)
if max(abs(e), abs(n)) > 10000:
    sys.exit(f"home {sys.argv[2]},{sys.argv[3]} is {max(abs(e), abs(n)) / 1000:.0f} km from the world origin "
             f"{sys.argv[1]}: pass --world-origin with the world's spherical coordinates")
print(f"{e:.2f},{n:.2f}")
PY
}

trap stop_all INT TERM EXIT
for line in "${lines[@]}"; do
    read -r i port sysid lat lon alt <<<"$line"
    pose=$(pose_of "$lat" "$lon" "$alt") || die "cannot place instance $i"
    dir="$WORK/$i"
    mkdir -p "$dir"
    echo "instance $i: sysid $sysid, MAVLink to udp $port, pose $pose (home $lat $lon)" >&2
    envs=(PX4_SYS_AUTOSTART=4001 "PX4_SIM_MODEL=$model" "PX4_GZ_WORLD=$world" "PX4_GZ_MODEL_POSE=$pose")
    if [ "$i" -gt 0 ]; then
        envs+=(PX4_GZ_STANDALONE=1)  # join the Gazebo server instance 0 started
    fi
    (
        cd "$dir"
        exec env "${envs[@]}" "$build/bin/px4" -i "$i" -d "$build/etc" >"$dir/px4.log" 2>&1
    ) &
    PIDS+=("$!")
    if [ "$i" -eq 0 ]; then
        sleep "${GZ_START_WAIT:-10}"  # the first instance brings up the Gazebo server
    fi
done
print_usage_hint "${#lines[@]}"
wait
