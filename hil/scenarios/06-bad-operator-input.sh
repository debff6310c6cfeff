# 06-bad-operator-input — bad input on the operator socket during motion: every bad request
# gets an error reply naming what is wrong, and the motion goes on unaffected.
#
# What it checks, with `cannula sim` and `cannula run` as separate processes on vcan0:
#   1. During a slow `move-tip`, one connection (`cannula ctl raw`) sends, in order: text that
#      is not JSON, a request without id, one without cmd, an unknown command, move_tip with two
#      coordinates, with a misspelt field, with a string for a coordinate, a line over the
#      64 KiB limit, an unreachable move_tip target, then a valid status. Each gets one reply in
#      order with the expected error code (bad_json, missing_id, missing_cmd, unknown_command,
#      bad_field, unknown_field, bad_field, line_too_long, an error), the status succeeds: the
#      connection survived all of it.
#   2. Meanwhile a second client connects and hangs up mid-line.
#   3. The motion that was running is the same one afterwards, has progressed, and completes
#      with the measured tip within tolerance of its target; the daemon never faulted.
# Why: the operator socket is the daemon's one input from outside; a typo or a broken client
# must never move, stop or crash the robot.
#
# Runs in the guest, sourced by /init with /hil/lib.sh loaded; the bus logger is running.

TOLERANCE_MM=0.05

hil_step "simulated drives and daemon on $HIL_BUS"
hil_sim_start sim
hil_daemon_start daemon
hil_enable_and_home
hil_tip_offset 0 -2 2
target=$HIL_TARGET

hil_step "slow move-tip to $target"
# shellcheck disable=SC2086
out=$(hil_ctl move-tip $target --speed 0.2 2>&1) || hil_fail "cannula ctl move-tip: $out"
hil_wait_status 30 '.result.motion != null'
motion_id=$(hil_jq .result.motion.id)
progress_before=$(hil_jq .result.motion.progress)

hil_step "bad requests on the socket during motion $motion_id"
{
    echo 'this is not json'
    echo '{"cmd":"status"}'
    echo '{"id":1}'
    echo '{"id":2,"cmd":"fly"}'
    echo '{"id":3,"cmd":"move_tip","position_mm":[1,2]}'
    echo '{"id":4,"cmd":"move_tip","positon_mm":[1,2,3]}'
    echo '{"id":5,"cmd":"move_tip","position_mm":["x",0,0]}'
    awk 'BEGIN { s = "{\"id\":6,\"cmd\":\"mark\",\"text\":\""; while (length(s) < 70000) s = s "xxxxxxxxxxxxxxxx"; print s "\"}" }'
    echo '{"id":7,"cmd":"move_tip","position_mm":[500,500,500]}'
    echo '{"id":8,"cmd":"status"}'
} >"$HIL_OUT/bad-requests.jsonl"
# A second client that hangs up in the middle of a line.
printf '{"id":1,"cmd":"sta' | cannula ctl --socket "$HIL_SOCKET" raw >"$HIL_OUT/hangup.log" 2>&1 || true
# ctl raw exits non-zero when any reply is an error: here most are.
hil_ctl raw <"$HIL_OUT/bad-requests.jsonl" >"$HIL_OUT/bad-replies.jsonl" 2>"$HIL_OUT/bad-replies.err" || true
codes=$(jq -r 'if .ok then "ok" else .error.code end' "$HIL_OUT/bad-replies.jsonl" | tr '\n' ' ')
echo "replies: $codes"
expected="bad_json missing_id missing_cmd unknown_command bad_field unknown_field bad_field line_too_long"
case $codes in
"$expected "*" ok ") ;;
*) hil_fail "replies were '$codes', expected '$expected <an error> ok'" ;;
esac
unreachable=$(jq -r 'select(.id == 7) | .ok' "$HIL_OUT/bad-replies.jsonl")
[ "$unreachable" = false ] || hil_fail "the unreachable move_tip got '$unreachable', expected an error"
jq -r 'select(.ok == false) | "  \(.error.code): \(.error.message)"' "$HIL_OUT/bad-replies.jsonl" | cut -c1-200

hil_step "the motion is unaffected"
hil_status
[ "$(hil_jq .result.fault)" = null ] || hil_fail "the daemon faulted: $(hil_jq .result.fault)"
# At 0.2 mm/s the 2.8 mm move takes 14 s: it should still run; if the guest was slow enough
# for it to have ended, it must have ended completed (checked below), never stopped or faulted.
if [ "$(hil_jq '.result.motion.id')" = "$motion_id" ]; then
    progress_after=$(hil_jq .result.motion.progress)
    awk -v a="$progress_before" -v b="$progress_after" 'BEGIN { exit !(b > a) }' ||
        hil_fail "motion $motion_id did not progress ($progress_before -> $progress_after)"
    echo "motion $motion_id still running, progress $progress_before -> $progress_after"
else
    [ "$(hil_jq '.result.last_motion.id')" = "$motion_id" ] ||
        hil_fail "motion $motion_id is gone (now: $(hil_jq -c .result.motion), last: $(hil_jq -c .result.last_motion))"
    echo "motion $motion_id already ended: $(hil_jq -c .result.last_motion)"
fi
hil_wait_status 120 ".result.last_motion.id == $motion_id"
[ "$(hil_jq .result.last_motion.outcome)" = completed ] ||
    hil_fail "motion $motion_id ended $(hil_jq .result.last_motion.outcome): $(hil_jq .result.last_motion.message)"
# shellcheck disable=SC2086
hil_tip_error $target
awk -v e="$HIL_TIP_ERROR" -v t="$TOLERANCE_MM" 'BEGIN { exit !(e <= t) }' ||
    hil_fail "motion $motion_id completed with the measured tip $HIL_TIP_ERROR mm from $target"
echo "motion $motion_id completed, measured tip $HIL_TIP_ERROR mm from $target"

hil_stop daemon
[ "$HIL_STATUS" -eq 0 ] || hil_fail "cannula run exited with status $HIL_STATUS on SIGTERM"
hil_stop sim
hil_bus_log_stop
hil_candump_check_format "$HIL_CANDUMP_LOG"
