# 00-vcan-socketcan — the project's SocketCAN backend on real kernel CAN.
#
# What it checks:
#   1. The `vcan-tests` binary (tests/vcan.rs, built with --features vcan-tests) passes on vcan0
#      and really ran tests (a harness that ran none is a failure, not a pass).
#   2. The frames it put on the bus reached the kernel's CAN layer, seen by an independent
#      reader: candump, logging the whole bus, saw frames between two marker frames sent with
#      cansend just before and just after the tests, and every line of its log is a well-formed
#      classic frame.
# Why: these machines have no kernel CAN, so this is the only place where the socketcan code
# path (open, send, receive, filters, errors on a real interface) runs for real before the bench.
#
# Runs in the guest, sourced by /init with /hil/lib.sh loaded; the bus logger is running.

MARKER_ID=7FF
hil_send "$MARKER_ID#48494C3E" # "HIL>"

hil_step "vcan-tests on $HIL_BUS"
# One test at a time: the tests share one bus, and one's frames must not reach another's reader.
vcan-tests --test-threads=1 >"$HIL_OUT/vcan-tests.log" 2>&1
status=$?
cat "$HIL_OUT/vcan-tests.log"
result=$(grep -E '^test result:' "$HIL_OUT/vcan-tests.log" | tail -n 1)
if [ "$status" -ne 0 ]; then
    failing=$(sed -n 's/^test \(.*\) \.\.\. FAILED$/\1/p' "$HIL_OUT/vcan-tests.log" | tr '\n' ' ')
    hil_fail "vcan-tests exited with status $status; failing: ${failing:-none named} (${result:-no result line})"
fi
ran=$(echo "$result" | sed -n 's/^test result: ok\. \([0-9][0-9]*\) passed.*/\1/p')
[ -n "$ran" ] || hil_fail "vcan-tests printed no 'test result: ok' line"
[ "$ran" -gt 0 ] || hil_fail "vcan-tests ran no test ($result)"

hil_send "$MARKER_ID#3C48494C" # "<HIL"
hil_bus_log_stop

hil_step "checking $HIL_CANDUMP_LOG"
hil_candump_check_format "$HIL_CANDUMP_LOG"
start=$(grep -nE " $HIL_BUS $MARKER_ID#48494C3E$" "$HIL_CANDUMP_LOG" | head -n 1 | cut -d: -f1)
end=$(grep -nE " $HIL_BUS $MARKER_ID#3C48494C$" "$HIL_CANDUMP_LOG" | tail -n 1 | cut -d: -f1)
[ -n "$start" ] || hil_fail "candump did not log the start marker $MARKER_ID#48494C3E"
[ -n "$end" ] || hil_fail "candump did not log the end marker $MARKER_ID#3C48494C"
between=$((end - start - 1))
[ "$between" -gt 0 ] || hil_fail "candump saw no frame from vcan-tests between the markers"
echo "vcan-tests: $ran tests passed; candump saw $between frames from them on $HIL_BUS"
