# 10-udp-cannula-python-can — the release binary on the UDP multicast bus, logged by python-can.
#
# What it checks, between separate host processes on the UDP multicast bus (no kernel CAN):
#   1. python-can's own logger (can.Logger, hil/check/pycan_log.py), joined to the bus as an
#      independent reader, logs exactly the frames `cannula can send` puts on it: same order,
#      same ids and bytes (a CANopen bring-up and two cycles).
#   2. That log, in candump's format, passes the CANopen bus checker: every frame well-formed
#      for its COB-ID and both SYNC periods holding one RPDO1 per node (nodes 1 and 2).
# Why: the daemon scenario between host processes (issue 5) is judged by this same logger and
# checker against the daemon's /cannula/can topic; here both are proven on a known sequence.
#
# Run by hil/run inside a private network namespace (hil/netns): $1 is the artefact folder;
# HIL_PYTHON (python with python-can), HIL_CHECK (hil/check/) and CANNULA_BIN are set.
set -euo pipefail
dir=$1
bus=udp://239.74.163.2:43113
log="$dir/python-can.log"

"$HIL_PYTHON" "$HIL_CHECK/pycan_log.py" "$log" >"$dir/pycan_log.out" 2>&1 &
logger=$!
trap 'kill "$logger" 2>/dev/null || true' EXIT
for _ in $(seq 100); do
    grep -qs '^ready' "$dir/pycan_log.out" && break
    kill -0 "$logger" 2>/dev/null || { echo "python-can logger died: $(tail -n 1 "$dir/pycan_log.out")"; exit 1; }
    sleep 0.1
done
grep -qs '^ready' "$dir/pycan_log.out" || { echo "python-can logger did not join the bus in 10 s"; exit 1; }

sent=(000#0100 701#05 702#05
    201#0F00A0860100 202#0F0040420F00 080# 181#3700A0860100 182#370040420F00
    201#0F00A1860100 202#0F0041420F00 080# 181#3700A1860100 182#370041420F00
    081#1000010000000000)
"$CANNULA_BIN" can send --bus "$bus" --gap-ms 1 "${sent[@]}" ||
    { echo "cannula can send --bus $bus failed"; exit 1; }
sleep 0.5 # the logger's notifier polls every 50 ms
kill -TERM "$logger"
wait "$logger" || { echo "python-can logger exited with status $?"; exit 1; }
trap - EXIT

logged=$(sed -E 's/^\([0-9.]+\) [^ ]+ ([^ ]+).*/\1/' "$log" | tr '\n' ' ')
[[ $logged == "${sent[*]} " ]] ||
    { echo "python-can logged '$logged', cannula sent '${sent[*]}'"; exit 1; }
"$HIL_PYTHON" "$HIL_CHECK/candump.py" --nodes 1-2 "$log"
echo "python-can logged all ${#sent[@]} frames cannula sent on $bus, in order"
