# 11-udp-daemon-tour-python-can — scenario 1 between host processes on the UDP multicast bus,
# logged by python-can.
#
# What it checks, inside a private network namespace (hil/netns), with three separate
# processes on python-can's udp_multicast bus: `cannula sim` (six drives), `cannula run` (the
# daemon, at the bench rate of config/default.toml) and python-can's own logger:
#   1. Bring-up, enable, homing and a tour of tip poses via `cannula ctl`: every target
#      completes with the measured tip within the arrival tolerance; SIGTERM ends the daemon
#      with status 0 and a closed recording.
#   2. python-can's log passes the CANopen checker (well-formed frames, one RPDO1 per drive in
#      every SYNC period).
#   3. The log agrees with the daemon's /cannula/can topic over the time both cover: the same
#      frames, byte for byte, in the same order per sender, and merged in the same order except
#      where a master and a drive frame crossed in flight (hil/check/can_topic.py).
#   4. The recording holds one /cannula/state per executed cycle.
# Why: the recording is what a person will trust after a run; an independent bus reader is how
# to know it is the bus.
#
# Run by hil/run inside a private network namespace (hil/netns): $1 is the artefact folder;
# HIL_PYTHON (python with python-can), HIL_CHECK (hil/check/) and CANNULA_BIN are set.
set -euo pipefail
dir=$1
hil=$(dirname "$HIL_CHECK")
bus=udp://239.74.163.2:43113
config="$dir/cannula-udp.toml"
socket="$dir/cannula.sock"
TOLERANCE_MM=0.05
export RUST_BACKTRACE=0 NO_COLOR=1

# The HIL configuration on the UDP bus at the bench rate (500 Hz: this is the host, not the
# emulated guest) and the bench's heartbeat and stall limits (the guest's are relaxed for
# emulation; the guest's 400 ms stall limit is above the bench's 300 ms heartbeat timeout, which
# the loader refuses).
sed -e 's|^interface = "vcan0"|interface = "'"$bus"'"|' \
    -e '/^drive_heartbeat_ms = /d' -e '/^heartbeat_timeout_ms = /d' -e '/^max_stall_ms = /d' \
    -e "s|^rate_hz = .*|rate_hz = $(sed -n 's/^rate_hz = //p' "$hil/../config/default.toml")|" \
    "$hil/cannula-vcan.toml" >"$config"
grep -q "^interface = \"$bus\"" "$config" || { echo "could not set the UDP bus in $config"; exit 1; }

pids=()
cleanup() { for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT
wait_for() { # SECS WHAT CMD...
    local secs=$1 what=$2
    shift 2
    for _ in $(seq $((secs * 10))); do "$@" && return 0; sleep 0.1; done
    echo "timed out after $secs s waiting for $what"
    exit 1
}

"$HIL_PYTHON" "$HIL_CHECK/pycan_log.py" "$dir/python-can.log" >"$dir/pycan_log.out" 2>&1 &
logger=$!
pids+=("$logger")
wait_for 10 "the python-can logger to join the bus" grep -qs '^ready' "$dir/pycan_log.out"
"$CANNULA_BIN" sim --bus "$bus" --config "$config" >"$dir/sim.log" 2>&1 &
pids+=($!)
wait_for 10 "cannula sim" grep -qs "simulated drives running" "$dir/sim.log"
mkdir -p "$dir/rec"
"$CANNULA_BIN" run --config "$config" --socket "$socket" --record-dir "$dir/rec" --no-realtime \
    >"$dir/daemon.log" 2>&1 &
daemon=$!
pids+=("$daemon")
ctl() { "$CANNULA_BIN" ctl --socket "$socket" "$@"; }
wait_for 30 "the daemon to answer" ctl status >/dev/null 2>&1

status() { ctl --json status; }
holding() { status | jq -e '.result.mode == "hold"' >/dev/null; }
ctl enable
wait_for 10 "the daemon to hold after enable" holding
ctl home --wait --wait-timeout 60
read -r bx by bz < <(status | jq -r '.result.tip.position_mm | map(tostring) | join(" ")')
n=0
for offset in "0 0 4" "0 4 4" "-3 4 0" "-3 -4 0" "0 -4 -3"; do
    read -r dx dy dz <<<"$offset"
    target=$(awk -v x="$bx" -v y="$by" -v z="$bz" -v dx="$dx" -v dy="$dy" -v dz="$dz" \
        'BEGIN { printf "%.4f %.4f %.4f", x + dx, y + dy, z + dz }')
    # shellcheck disable=SC2086
    ctl move-tip $target --speed 5 --wait --wait-timeout 60 >/dev/null ||
        { echo "move-tip to $target (home + $offset) did not complete"; exit 1; }
    # shellcheck disable=SC2086
    error=$(status | jq -r --argjson t "[${target// /,}]" \
        '.result.tip.position_mm | [.[0] - $t[0], .[1] - $t[1], .[2] - $t[2]] | map(. * .) | add | sqrt')
    echo "move-tip to $target (home + $offset): completed, measured tip $error mm from it"
    awk -v e="$error" -v t="$TOLERANCE_MM" 'BEGIN { exit !(e <= t) }' ||
        { echo "move-tip to $target: the measured tip is $error mm away (tolerance $TOLERANCE_MM)"; exit 1; }
    n=$((n + 1))
done
ctl home --wait --wait-timeout 60 >/dev/null
kill -TERM "$daemon"
status=0
wait "$daemon" || status=$?
((status == 0)) || { echo "cannula run exited with status $status on SIGTERM: $(tail -n 1 "$dir/daemon.log")"; exit 1; }
sleep 0.3 # the logger's notifier polls every 50 ms
cleanup
trap - EXIT

"$HIL_PYTHON" "$HIL_CHECK/candump.py" --nodes 1-6 "$dir/python-can.log"
recordings=("$dir"/rec/*.mcap)
[[ -e ${recordings[0]} ]] || { echo "the daemon left no closed recording in rec/"; exit 1; }
"$HIL_PYTHON" "$HIL_CHECK/can_topic.py" "$dir/python-can.log" "${recordings[0]}"
"$HIL_PYTHON" "$HIL_CHECK/mcap_state.py" "${recordings[0]}" --skipped-cycles-ok
echo "bring-up, homing and $n tour targets between host processes; python-can's log agrees with /cannula/can"
