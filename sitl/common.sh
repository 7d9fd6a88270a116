# shellcheck shell=bash
# Shared by px4_sih_multi.sh and px4_gz_multi.sh (sourced, not run).
#
# Homes: one line per vehicle "instance port sysid lat lon alt", made by utm4d itself
# (`utm4d sim --print-homes`): vehicle i stands on the ground under the first waypoint of the
# i-th plan (through the plan's origin), sends MAVLink to UDP 14540+i with sysid i+1 -- exactly
# what the mocked PX4 of `utm4d sim` does, so `utm4d fly` cannot tell them apart.

UTM4D=${UTM4D:-utm4d}  # the utm4d command (e.g. UTM4D="python -m utm4d.cli")
WORK=${WORK:-/tmp/utm4d-sitl}  # one working folder per instance below this
PIDS=()

die() {
    echo "$(basename "$0"): error: $*" >&2
    exit 2
}

# homes COUNT HOME PLANS... -> prints the home lines (PLANS may be empty: COUNT vehicles at HOME)
homes() {
    local count=$1 home=$2
    shift 2
    local args=(sim --print-homes)
    if [ "$#" -gt 0 ]; then
        args+=("$@")
    else
        args+=(--count "$count")
    fi
    if [ -n "$home" ]; then
        args+=(--home "$home")
    fi
    # shellcheck disable=SC2086  # UTM4D may be a command with arguments
    $UTM4D "${args[@]}"
}

check_build() {
    local build=$1
    [ -x "$build/bin/px4" ] || die "no PX4 SITL binary at $build/bin/px4 (build it: make px4_sitl)"
    [ -d "$build/etc" ] || die "no $build/etc (a PX4 SITL build folder has bin/ and etc/)"
}

# usable_build BUILD -> prints a folder PX4 can run from: BUILD itself, or, when its bin/px4-*
# commands are not executable (a copy that lost PX4's symlinks: rcS then fails with
# "px4-param: Permission denied"), $WORK/build with links to the real binary and etc/.
usable_build() {
    local build=$1 f name
    build=$(cd "$build" && pwd)
    if [ -x "$build/bin/px4-param" ] || [ ! -e "$build/bin/px4-param" ]; then
        echo "$build"
        return
    fi
    local shadow="$WORK/build"
    rm -rf "$shadow"
    mkdir -p "$shadow/bin"
    ln -s "$build/bin/px4" "$shadow/bin/px4"
    ln -s "$build/etc" "$shadow/etc"
    for f in "$build"/bin/px4-*; do
        name=$(basename "$f")
        if [ "$name" = px4-alias.sh ]; then ln -s "$f" "$shadow/bin/$name"; else ln -s px4 "$shadow/bin/$name"; fi
    done
    echo "$shadow"
}

stop_all() {
    trap - INT TERM EXIT
    if [ "${#PIDS[@]}" -gt 0 ]; then
        echo "stopping ${#PIDS[@]} PX4 instance(s)" >&2
        kill "${PIDS[@]}" 2>/dev/null || true
        wait "${PIDS[@]}" 2>/dev/null || true
    fi
}

print_usage_hint() {  # print_usage_hint N [FIRST]
    local n=$1 first=${2:-0}
    echo
    echo "PX4 instances are starting (armable about 5 s after launch). Logs: $WORK/<instance>/px4.log"
    local i
    for ((i = first; i < first + n; i++)); do
        echo "  instance $i: sysid $((i + 1)), utm4d fly PLAN --connect udpin://0.0.0.0:$((14540 + i))"
    done
    echo "Ctrl-C stops them all."
}
