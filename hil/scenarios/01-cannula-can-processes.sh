# 01-cannula-can-processes — the release binary talks over kernel CAN to separate processes.
#
# What it checks, with `cannula can dump` / `cannula can send` (the product binary, not a test
# build) and can-utils as independent peers on vcan0:
#   1. `cannula can dump --bus vcan0` in its own process receives, in order and byte for byte,
#      three frames sent by `cansend` from other processes (an SDO request, an empty SYNC, a
#      heartbeat), prints them in candump notation, and ends by itself after --count 3.
#   2. `cannula can send --bus vcan0` in its own process puts a sequence on the bus (NMT start,
#      RPDO1, SYNC, TPDO1) that candump, recording the whole bus, logs in the same order and
#      bytes; every candump line is well-formed.
# Why: every daemon scenario runs `cannula sim` and `cannula run` as separate processes over
# SocketCAN; this is that path with nothing else in the way, so a failure here points at the
# binary's bus code or at the guest, not at the daemon.
#
# Runs in the guest, sourced by /init with /hil/lib.sh loaded; the bus logger is running.

hil_step "cannula can dump receives cansend frames"
hil_spawn dump cannula can dump --bus "$HIL_BUS" --count 3 --timeout 60
dump_listening() { grep -qs "listening on" "$HIL_OUT/dump.log"; }
hil_wait_until 30 "cannula can dump to open $HIL_BUS" dump_listening
hil_send 601#2B17100064000000
hil_send 080#
hil_send 705#05
hil_wait_exit dump 30
[ "$HIL_STATUS" -eq 0 ] || hil_fail "cannula can dump exited with status $HIL_STATUS: $(tail -n 1 "$HIL_OUT/dump.log")"
received=$(grep -E '^\(' "$HIL_OUT/dump.log" | sed 's/^([0-9.]*) [^ ]* //' | tr '\n' ' ')
[ "$received" = "601#2B17100064000000 080# 705#05 " ] ||
    hil_fail "cannula can dump printed '$received', sent '601#2B17100064000000 080# 705#05'"

hil_step "candump receives cannula can send frames"
sent="000#0100 205#0F00A0860100 080# 185#3700A0860100"
# shellcheck disable=SC2086 # one argument per frame
hil_spawn send cannula can send --bus "$HIL_BUS" --gap-ms 1 $sent
hil_wait_exit send 30
[ "$HIL_STATUS" -eq 0 ] || hil_fail "cannula can send exited with status $HIL_STATUS: $(tail -n 1 "$HIL_OUT/send.log")"
hil_bus_log_stop
hil_candump_check_format "$HIL_CANDUMP_LOG"
# The bus log holds both parts; the last four frames are what cannula sent.
logged=$(sed 's/^([0-9.]*) [^ ]* //' "$HIL_CANDUMP_LOG" | tail -n 4 | tr '\n' ' ')
[ "$logged" = "$sent " ] || hil_fail "candump logged '$logged' after cannula can send '$sent'"
total=$(grep -c . "$HIL_CANDUMP_LOG")
[ "$total" -eq 7 ] || hil_fail "candump logged $total frames, 3 + 4 were sent"
echo "cannula can dump and cannula can send exchanged 7 frames with can-utils on $HIL_BUS"
