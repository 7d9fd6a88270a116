#!/usr/bin/env bash
# Start N PX4 SITL instances of the SIH quadrotor (no Gazebo needed), each at the home utm4d
# expects, then wait; Ctrl-C stops them all. From a PX4-Autopilot checkout or a prebuilt build folder:
#
#   sitl/px4_sih_multi.sh -p ~/PX4-Autopilot flightplans/uav0.yaml flightplans/uav1.yaml flightplans/uav2.yaml
#   sitl/px4_sih_multi.sh --build ../shared/px4-sitl flightplans/uav0.yaml flightplans/uav1.yaml
#   sitl/px4_sih_multi.sh -p ~/PX4-Autopilot -n 2 --home 47.397742,8.545594,488
#
# Instance i runs from its own working folder $WORK/i as
#   PX4_SYS_AUTOSTART=10040 PX4_SIM_MODEL=sihsim_quadx PX4_HOME_LAT=.. PX4_HOME_LON=.. PX4_HOME_ALT=.. \
#       <build>/bin/px4 -i i -d <build>/etc
# and streams its offboard-API MAVLink link to UDP 14540+i with sysid i+1 (PX4's rcS does that
# from the instance number), so `utm4d fly PLAN --connect udpin://0.0.0.0:$((14540+i))` flies it.
# --first-instance K numbers them K, K+1, ... (PX4 instance N is machine-wide: /tmp/px4_lock-N).
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
# shellcheck source=sitl/common.sh
. "$here/common.sh"

usage() {
    sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'
    echo "options: -p PX4_DIR  or  --build BUILD_DIR (bin/px4 + etc/; default PX4_DIR/build/px4_sitl_default)"
    echo "         -n N (vehicles without plans, default 1)  --home LAT,LON,ALT  --first-instance K  PLANS..."
}

px4_dir="" build="" count=1 home="" first=0
plans=()
while [ "$#" -gt 0 ]; do
    case $1 in
        -p) px4_dir=${2:?-p needs a folder}; shift 2 ;;
        -b | --build) build=${2:?--build needs a folder}; shift 2 ;;
        -i | --first-instance) first=${2:?--first-instance needs a number}; shift 2 ;;
        -n) count=${2:?-n needs a number}; shift 2 ;;
        --home) home=${2:?--home needs LAT,LON,ALT}; shift 2 ;;
        -h | --help) usage; exit 0 ;;
        -*) die "unknown option $1 (see --help)" ;;
        *) plans+=("$1"); shift ;;
    esac
done
[ -n "$px4_dir" ] || [ -n "$build" ] || die "-p PX4_DIR (a PX4-Autopilot checkout) or --build BUILD_DIR is required"
build=${build:-$px4_dir/build/px4_sitl_default}
check_build "$build"
[[ $count =~ ^[0-9]+$ ]] && [ "$count" -ge 1 ] || die "-n: expected a positive number, got $count"
[[ $first =~ ^[0-9]$ ]] || die "--first-instance: expected 0-9, got $first"
mkdir -p "$WORK"
build=$(usable_build "$build")

mapfile -t lines < <(homes "$count" "$home" "${plans[@]}") || die "utm4d could not read the plans"
[ "${#lines[@]}" -gt 0 ] || die "no vehicles"

trap stop_all INT TERM EXIT
[ $((first + ${#lines[@]})) -le 10 ] || die "PX4 SITL has instances 0-9: $first + ${#lines[@]} vehicles do not fit"
for line in "${lines[@]}"; do
    read -r i port sysid lat lon alt <<<"$line"
    i=$((i + first)) port=$((port + first)) sysid=$((sysid + first))
    dir="$WORK/$i"
    mkdir -p "$dir"
    if [ "${KEEP_STATE:-0}" != 1 ]; then  # each start from PX4's defaults, as a fresh SITL
        rm -rf "$dir"/parameters*.bson "$dir/eeprom" "$dir/dataman"
    fi
    echo "instance $i: sysid $sysid, MAVLink to udp $port, home $lat $lon $alt" >&2
    (
        cd "$dir"
        PX4_SYS_AUTOSTART=10040 PX4_SIM_MODEL=sihsim_quadx \
            PX4_HOME_LAT=$lat PX4_HOME_LON=$lon PX4_HOME_ALT=$alt \
            exec "$build/bin/px4" -i "$i" -d "$build/etc" >"$dir/px4.log" 2>&1
    ) &
    PIDS+=("$!")
done
print_usage_hint "${#lines[@]}" "$first"
wait
