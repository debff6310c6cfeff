# 05-sigkill-restart — the daemon is killed with SIGKILL mid-move and started again.
#
# What it checks, with `cannula sim` running throughout and `cannula run` killed and restarted:
#   1. During a slow `move-tip` the daemon gets SIGKILL (no clean-up at all): it leaves its
#      recording as rec/NAME.mcap.partial, unfinished.
#   2. A new daemon on the same bus and drives brings them back cleanly: after the kill (marked
#      on the bus with 7FF#4B494C4C, "KILL") every one of the six drives is reset and boots up
#      again (NMT reset, boot-up 70N#00), the daemon comes up disabled with no fault, and
#      enable, `home --wait` and a `move-tip --wait` within tolerance all complete.
#   3. `cannula recover` rewrites the partial recording into an indexed MCAP and says what it
#      kept; the host check reads both with PyPI `mcap` (the partial one linearly).
# Why: a crashed or killed controller must never leave the robot needing a power cycle, and the
# recording of the run that crashed is the one most worth reading.
#
# Runs in the guest, sourced by /init with /hil/lib.sh loaded; the bus logger is running.

TOLERANCE_MM=0.05

hil_step "simulated drives and the first daemon"
hil_sim_start sim
hil_daemon_start daemon1
hil_enable_and_home
hil_tip_offset -3 0 2
target=$HIL_TARGET
# shellcheck disable=SC2086
out=$(hil_ctl move-tip $target --speed 0.2 2>&1) || hil_fail "cannula ctl move-tip: $out"
hil_wait_status 30 '.result.motion != null'
sleep 1

hil_step "SIGKILL mid-move"
hil_sim_signal daemon1 KILL
hil_wait_exit daemon1 30
[ "$HIL_STATUS" -eq 137 ] || hil_fail "the killed daemon exited with status $HIL_STATUS, expected 137 (SIGKILL)"
hil_send 7FF#4B494C4C
partial=$(ls "$HIL_OUT"/rec/*.mcap.partial 2>/dev/null | head -n 1)
[ -n "$partial" ] || hil_fail "the killed daemon left no rec/*.mcap.partial: $(ls "$HIL_OUT/rec")"
echo "left behind: $(basename "$partial"), $(wc -c <"$partial") bytes"
hil_running sim || hil_fail "cannula sim died with the daemon: $(tail -n 1 "$HIL_OUT/sim.log")"
# The drives notice the silent master (no SYNC, no RPDO): give them a moment, as a person would.
sleep 1

hil_step "restart"
mv "$HIL_OUT/rec" "$HIL_OUT/rec-killed"
partial=$HIL_OUT/rec-killed/$(basename "$partial")
hil_daemon_start daemon2
hil_status
[ "$(hil_jq .result.mode)" = disabled ] && [ "$(hil_jq .result.fault)" = null ] ||
    hil_fail "the restarted daemon is in mode $(hil_jq .result.mode) with fault $(hil_jq .result.fault)"
out=$(hil_ctl enable 2>&1) || hil_fail "cannula ctl enable after restart: $out"
hil_wait_status 30 '.result.mode == "hold"'
out=$(hil_ctl home --wait --wait-timeout 120 2>&1) || hil_fail "home after restart: $out"
# shellcheck disable=SC2086
out=$(hil_ctl move-tip $target --speed 5 --wait --wait-timeout 120 2>&1) || hil_fail "move-tip after restart: $out"
# shellcheck disable=SC2086
hil_tip_error $target
awk -v e="$HIL_TIP_ERROR" -v t="$TOLERANCE_MM" 'BEGIN { exit !(e <= t) }' ||
    hil_fail "after the restart the measured tip is $HIL_TIP_ERROR mm from $target"
echo "after restart: move-tip to $target completed, measured tip $HIL_TIP_ERROR mm from it"
hil_stop daemon2
[ "$HIL_STATUS" -eq 0 ] || hil_fail "the restarted daemon exited with status $HIL_STATUS on SIGTERM"
hil_stop sim

hil_step "cannula recover"
recovered=${partial%.partial}
cannula recover "$partial" >"$HIL_OUT/recover.log" 2>&1 ||
    hil_fail "cannula recover $(basename "$partial") failed: $(tail -n 1 "$HIL_OUT/recover.log")"
cat "$HIL_OUT/recover.log"
[ -s "$recovered" ] || hil_fail "cannula recover wrote no $(basename "$recovered")"

hil_bus_log_stop
hil_candump_check_format "$HIL_CANDUMP_LOG"
after_kill=$(sed -n '/ 7FF#4B494C4C$/,$p' "$HIL_CANDUMP_LOG")
[ -n "$after_kill" ] || hil_fail "the KILL marker is not in the bus log"
echo "$after_kill" | grep -qE ' 000#8[12][0-9A-F]{2}$' || hil_fail "no NMT reset on the bus after the kill"
for n in 1 2 3 4 5 6; do
    echo "$after_kill" | grep -q " 70$n#00\$" || hil_fail "node $n did not boot up again after the restart"
done
echo "restart: NMT reset and six boot-ups after the kill"
