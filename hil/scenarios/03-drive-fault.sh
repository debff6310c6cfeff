# 03-drive-fault — a drive faults mid-move: every drive quick-stops, the fault is reported and
# recorded, and after reset_fault the robot recovers.
#
# What it checks, with `cannula sim` and `cannula run` as separate processes on vcan0:
#   1. After enable and homing, a slow `move-tip` is under way (status: motion running) when
#      the simulator's node 3 (tube 3 extension) faults: `cannula sim --fault-on-usr1 3:drive`
#      and SIGUSR1, so the fault lands mid-move however slow the emulated guest is. The drive
#      sends EMCY 0x2310 (continuous over-current) and enters fault.
#   2. The daemon goes to mode fault; its status names node 3 and the code; the move ends
#      "faulted"; a new motion command is refused while the fault stands.
#   3. `reset-fault` clears it (the drive's fault reset), `enable` and `home --wait` complete,
#      and a `move-tip --wait` reaches its target within tolerance: the robot recovered.
# The host check measures that the daemon commanded quick stop to every drive within two cycles
# of reading the EMCY (on its own /cannula/can record), that every drive then reported quick stop
# (node 3: fault) on candump's log, and finds the EMCY and the fault in /cannula/events.
# Why: one drive's fault must stop every tube at once (the tubes are nested: one stopping alone
# would strain the others), and the operator must be able to recover without a restart.
#
# Runs in the guest, sourced by /init with /hil/lib.sh loaded; the bus logger is running.

FAULT_NODE=3
TOLERANCE_MM=0.05

hil_step "simulated drives (node $FAULT_NODE faults on SIGUSR1) and daemon on $HIL_BUS"
hil_sim_start sim --fault-on-usr1 "$FAULT_NODE:drive"
hil_daemon_start daemon
hil_enable_and_home
hil_tip_offset 0 0 4
target=$HIL_TARGET

hil_step "slow move-tip to $target, drive fault mid-move"
# shellcheck disable=SC2086
out=$(hil_ctl move-tip $target --speed 0.2 2>&1) || hil_fail "cannula ctl move-tip: $out"
hil_wait_status 30 '.result.motion != null and (.result.joints.beta_mm[2] != -125)'
motion=$(hil_jq .result.motion)
echo "moving: $motion"
hil_sim_signal sim USR1
hil_wait_status 30 '.result.mode == "fault"'
fault=$(hil_jq .result.fault)
echo "fault: $fault"
case $fault in
*"node $FAULT_NODE"*0x2310*) ;;
*) hil_fail "the status fault is '$fault', expected node $FAULT_NODE with EMCY 0x2310" ;;
esac
[ "$(hil_jq .result.last_motion.outcome)" = faulted ] ||
    hil_fail "the interrupted move ended '$(hil_jq .result.last_motion.outcome)', expected faulted"
[ "$(hil_jq .result.motion)" = null ] || hil_fail "a motion is still running in fault: $(hil_jq .result.motion)"
# shellcheck disable=SC2086
if out=$(hil_ctl move-tip $target --wait 2>&1); then
    hil_fail "move-tip was accepted while the fault stands: $out"
fi
echo "refused in fault: $out"

hil_step "reset_fault, enable, home, move"
out=$(hil_ctl reset-fault 2>&1) || hil_fail "cannula ctl reset-fault: $out"
hil_wait_status 30 '.result.mode != "fault" and .result.fault == null'
out=$(hil_ctl enable 2>&1) || hil_fail "cannula ctl enable after reset_fault: $out"
hil_wait_status 30 '.result.mode == "hold"'
out=$(hil_ctl home --wait --wait-timeout 120 2>&1) || hil_fail "home after reset_fault: $out"
# shellcheck disable=SC2086
out=$(hil_ctl move-tip $target --speed 5 --wait --wait-timeout 120 2>&1) || hil_fail "move-tip after recovery: $out"
# shellcheck disable=SC2086
hil_tip_error $target
awk -v e="$HIL_TIP_ERROR" -v t="$TOLERANCE_MM" 'BEGIN { exit !(e <= t) }' ||
    hil_fail "after recovery the measured tip is $HIL_TIP_ERROR mm from $target"
echo "recovered: move-tip to $target completed, measured tip $HIL_TIP_ERROR mm from it"

hil_stop daemon
[ "$HIL_STATUS" -eq 0 ] || hil_fail "cannula run exited with status $HIL_STATUS on SIGTERM"
hil_stop sim
hil_bus_log_stop
hil_candump_check_format "$HIL_CANDUMP_LOG"
