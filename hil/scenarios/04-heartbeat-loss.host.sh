# 04-heartbeat-loss, host side — detection time and quick stop, measured on the bus log.
#
# What it checks: candump's log is well-formed; the daemon's first quick-stop command came at
# least the consumer time (bus.heartbeat_timeout_ms of hil/cannula-vcan.toml, less one period) after node 5's last heartbeat and at most
# two SYNC periods past it (periods as run on the bus), and every drive then reported quick stop
# within two SYNC periods; the recording reads and its /cannula/events name the lost heartbeat.
# Why: "detected within its consumer time" is timing, measured here, not in the guest.
#
# Run by hil/run on the host: $1 is this scenario's artefact folder; HIL_PYTHON, HIL_CHECK set.
set -euo pipefail
dir=$1
"$HIL_PYTHON" "$HIL_CHECK/candump.py" --format-only "$dir/candump.log"
# The consumer time (bus.heartbeat_timeout_ms) and the period (1000 / control.rate_hz) the
# guest ran with.
read -r consumer period < <("$HIL_PYTHON" -c 'import sys, tomllib
c = tomllib.load(open(sys.argv[1], "rb"))
print(c["bus"].get("heartbeat_timeout_ms", 300), 1000 / c["control"]["rate_hz"])' "$HIL_CHECK/../cannula-vcan.toml")
"$HIL_PYTHON" "$HIL_CHECK/quickstop.py" "$dir/candump.log" --node 5 --heartbeat-lost \
    --consumer-ms "$consumer" --period-ms "$period" --within 2
recordings=("$dir"/rec/*.mcap)
[[ -e ${recordings[0]} ]] || { echo "no closed recording in rec/"; exit 1; }
"$HIL_PYTHON" "$HIL_CHECK/mcap_state.py" "${recordings[0]}" --skipped-cycles-ok
"$HIL_PYTHON" "$HIL_CHECK/mcap_events.py" "${recordings[0]}" "node 5.*heartbeat"
