#!/usr/bin/env bash
# Start N PX4 SITL instances of the SIH quadrotor (no Gazebo needed) from your own PX4-Autopilot
# build, each at the home utm4d expects, then wait; Ctrl-C stops them all.
#
#   sitl/px4_sih_multi.sh -p ~/PX4-Autopilot flightplans/uav0.yaml flightplans/uav1.yaml flightplans/uav2.yaml
#   sitl/px4_sih_multi.sh -p ~/PX4-Autopilot -n 2 --home 47.397742,8.545594,488
#
# Instance i runs from its own working folder $WORK/i as
#   PX4_SYS_AUTOSTART=10040 PX4_SIM_MODEL=sihsim_quadx PX4_HOME_LAT=.. PX4_HOME_LON=.. PX4_HOME_ALT=.. \
#       <build>/bin/px4 -i i -d <build>/etc
# and streams its offboard-API MAVLink link to UDP 14540+i with sysid i+1 (PX4's rcS does that
# from the instance number), so `utm4d fly PLAN --connect udpin://0.0.0.0:$((14540+i))` flies it.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
# shellcheck source=sitl/common.sh
. "$here/common.sh"

usage() {
    sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'
    echo "options: -p PX4_DIR (required)  -b BUILD_DIR (default PX4_DIR/build/px4_sitl_default)"
    echo "         -n N (vehicles without plans, default 1)  --home LAT,LON,ALT  PLANS..."
}

px4_dir="" build="" count=1 home=""
plans=()
while [ "$#" -gt 0 ]; do
    case $1 in
        -p) px4_dir=${2:?-p needs a folder}; shift 2 ;;
        -b) build=${2:?-b needs a folder}; shift 2 ;;
        -n) count=${2:?-n needs a number}; shift 2 ;;
        --home) home=${2:?--home needs LAT,LON,ALT}; shift 2 ;;
        -h | --help) usage; exit 0 ;;
        -*) die "unknown option $1 (see --help)" ;;
        *) plans+=("$1"); shift ;;
    esac
done
[ -n "$px4_dir" ] || die "-p PX4_DIR is required (your PX4-Autopilot checkout)"
build=${build:-$px4_dir/build/px4_sitl_default}
check_build "$build"
[[ $count =~ ^[0-9]+$ ]] && [ "$count" -ge 1 ] || die "-n: expected a positive number, got $count"

mapfile -t lines < <(homes "$count" "$home" "${plans[@]}") || die "utm4d could not read the plans"
[ "${#lines[@]}" -gt 0 ] || die "no vehicles"

trap stop_all INT TERM EXIT
for line in "${lines[@]}"; do
    read -r i port sysid lat lon alt <<<"$line"
    dir="$WORK/$i"
    mkdir -p "$dir"
    echo "instance $i: sysid $sysid, MAVLink to udp $port, home $lat $lon $alt" >&2
    (
        cd "$dir"
        PX4_SYS_AUTOSTART=10040 PX4_SIM_MODEL=sihsim_quadx \
            PX4_HOME_LAT=$lat PX4_HOME_LON=$lon PX4_HOME_ALT=$alt \
            exec "$build/bin/px4" -i "$i" -d "$build/etc" >"$dir/px4.log" 2>&1
    ) &
    PIDS+=("$!")
done
print_usage_hint "${#lines[@]}"
wait
