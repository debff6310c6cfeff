# 04-heartbeat-loss — a drive stops its heartbeat: the daemon detects it within the consumer
# time and stops safely.
#
# What it checks, with `cannula sim` and `cannula run` as separate processes on vcan0:
#   1. After enable and homing, during a slow `move-tip`, node 5 (tube 2 rotation) stops
#      producing its heartbeat (`cannula sim --fault-on-usr1 5:heartbeat-stop`, SIGUSR1) while
#      it goes on answering PDOs, as a drive whose heartbeat producer alone failed would.
#   2. The daemon declares the drive lost: mode fault, the status fault names node 5 and its
#      heartbeat, the move ends "faulted", no motion runs, and a new move is refused.
#   3. The fault does not clear while the heartbeat is still missing: `reset-fault` is refused
#      naming node 5, and after it and `enable` the daemon is still in fault and cannot be moved.
# The host check measures on candump's log that the quick stop was commanded after the
# consumer time (bus.heartbeat_timeout_ms: 2500 ms in the guest) since node 5's last heartbeat and within two
# SYNC periods past it, with every drive in quick stop within two periods of that command.
# Why: a drive that is silent for its heartbeat may be dead; the tubes must not go on moving on
# the word of the others, nor stop on a heartbeat that was only late.
#
# Runs in the guest, sourced by /init with /hil/lib.sh loaded; the bus logger is running.

LOST_NODE=5

hil_step "simulated drives (node $LOST_NODE's heartbeat stops on SIGUSR1) and daemon on $HIL_BUS"
hil_sim_start sim --fault-on-usr1 "$LOST_NODE:heartbeat-stop"
hil_daemon_start daemon
hil_enable_and_home
hil_tip_offset 0 4 0
target=$HIL_TARGET

hil_step "slow move-tip to $target, heartbeat of node $LOST_NODE stops mid-move"
# shellcheck disable=SC2086
out=$(hil_ctl move-tip $target --speed 0.2 2>&1) || hil_fail "cannula ctl move-tip: $out"
hil_wait_status 30 '.result.motion != null'
hil_sim_signal sim USR1
hil_wait_status 30 '.result.mode == "fault"'
fault=$(hil_jq .result.fault)
echo "fault: $fault"
case $fault in
*"node $LOST_NODE"*heartbeat*) ;;
*) hil_fail "the status fault is '$fault', expected node $LOST_NODE's heartbeat" ;;
esac
[ "$(hil_jq .result.last_motion.outcome)" = faulted ] ||
    hil_fail "the interrupted move ended '$(hil_jq .result.last_motion.outcome)', expected faulted"
[ "$(hil_jq .result.motion)" = null ] || hil_fail "a motion still runs after the heartbeat loss"
# shellcheck disable=SC2086
if out=$(hil_ctl move-tip $target --wait 2>&1); then
    hil_fail "move-tip was accepted after the heartbeat loss: $out"
fi
echo "refused: $out"

hil_step "reset_fault while the heartbeat is still missing"
if out=$(hil_ctl reset-fault 2>&1); then
    hil_fail "reset_fault succeeded although node $LOST_NODE's heartbeat is still missing: $out"
fi
echo "reset-fault refused: $out"
case $out in *"node $LOST_NODE"*) ;; *) hil_fail "reset_fault's refusal does not name node $LOST_NODE: $out" ;; esac
hil_ctl enable || true
sleep 1
hil_status
echo "after reset-fault and enable: mode $(hil_jq .result.mode), enabled $(hil_jq .result.enabled), fault $(hil_jq .result.fault)"
if [ "$(hil_jq .result.mode)" = hold ] || [ "$(hil_jq .result.enabled)" = true ]; then
    hil_fail "the daemon enabled again although node $LOST_NODE's heartbeat is still missing"
fi
# shellcheck disable=SC2086
if out=$(hil_ctl move-tip $target --wait 2>&1); then
    hil_fail "move-tip was accepted with node $LOST_NODE's heartbeat still missing: $out"
fi

hil_stop daemon
hil_stop sim
hil_bus_log_stop
hil_candump_check_format "$HIL_CANDUMP_LOG"
