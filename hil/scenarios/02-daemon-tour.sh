# 02-daemon-tour — bring-up from power-on, homing and a tour of tip poses through `cannula ctl`.
#
# What it checks, with `cannula sim` (six simulated CiA 402 drives) and `cannula run` (the
# daemon) as separate processes over SocketCAN on vcan0, driven only through `cannula ctl`:
#   1. The daemon brings the six drives up from power-on (NMT reset, boot-up, SDO configuration,
#      operation enabled in CSP) and answers on its operator socket, disabled and not homed.
#   2. `enable` puts it in hold; `home --wait` completes and the status says homed.
#   3. Five `move-tip --wait` targets around home each complete, and the measured tip (from the
#      drives' own positions, through the model) is within the arrival tolerance of the target.
#   4. Home again, then SIGTERM: the daemon exits 0 and closes its recording (a .mcap).
# Why: this is the bench session every other scenario builds on, on the real kernel CAN path.
# Timing is emulated here: the host check measures the bus and the recording (SYNC periods, one
# RPDO1 per node per cycle, one /cannula/state per SYNC).
#
# Runs in the guest, sourced by /init with /hil/lib.sh loaded; the bus logger is running.

# The daemon's own arrival tolerance (control.arrival_tolerance_mm): a completed move has the
# measured tip this close, and holding keeps it there.
TOLERANCE_MM=0.05

hil_step "simulated drives and daemon on $HIL_BUS"
hil_sim_start sim
hil_daemon_start daemon
hil_status
[ "$(hil_jq .result.mode)" = disabled ] || hil_fail "after bring-up the mode is $(hil_jq .result.mode), expected disabled"
[ "$(hil_jq .result.homed)" = false ] || hil_fail "the daemon says homed before homing"

hil_step "enable and home"
hil_enable_and_home
[ "$(hil_jq .result.homed)" = true ] || hil_fail "home completed but the status is not homed"
base=$(hil_jq '.result.tip.position_mm | map(tostring) | join(" ")')
# shellcheck disable=SC2086 # three numbers
set -- $base
bx=$1 by=$2 bz=$3
echo "home tip: $bx $by $bz mm"

hil_step "tour of tip poses"
n=0
for offset in "0 0 4" "0 4 4" "-3 4 0" "-3 -4 0" "0 -4 -3"; do
    # shellcheck disable=SC2086
    set -- $offset
    target=$(awk -v x="$bx" -v y="$by" -v z="$bz" -v dx="$1" -v dy="$2" -v dz="$3" \
        'BEGIN { printf "%.4f %.4f %.4f", x + dx, y + dy, z + dz }')
    # shellcheck disable=SC2086
    out=$(hil_ctl move-tip $target --speed 5 --wait --wait-timeout 120 2>&1) ||
        hil_fail "move-tip to $target (home + $offset): $out"
    # shellcheck disable=SC2086
    hil_tip_error $target
    echo "move-tip to $target (home + $offset): completed, measured tip $HIL_TIP_ERROR mm from it"
    awk -v e="$HIL_TIP_ERROR" -v t="$TOLERANCE_MM" 'BEGIN { exit !(e <= t) }' ||
        hil_fail "move-tip to $target completed but the measured tip is $HIL_TIP_ERROR mm away (tolerance $TOLERANCE_MM)"
    n=$((n + 1))
done

hil_step "home again and shut down"
out=$(hil_ctl home --wait --wait-timeout 120 2>&1) || hil_fail "cannula ctl home --wait (back): $out"
hil_tip_error "$bx" "$by" "$bz"
awk -v e="$HIL_TIP_ERROR" -v t="$TOLERANCE_MM" 'BEGIN { exit !(e <= t) }' ||
    hil_fail "back home, the measured tip is $HIL_TIP_ERROR mm from the home tip"
hil_stop daemon
[ "$HIL_STATUS" -eq 0 ] || hil_fail "cannula run exited with status $HIL_STATUS on SIGTERM: $(tail -n 1 "$HIL_OUT/daemon.log")"
hil_stop sim
ls "$HIL_OUT"/rec/*.mcap >/dev/null 2>&1 || hil_fail "the daemon left no closed recording in rec/"
hil_bus_log_stop
hil_candump_check_format "$HIL_CANDUMP_LOG"
echo "bring-up, homing, $n tour targets within $TOLERANCE_MM mm and shutdown over $HIL_BUS"
