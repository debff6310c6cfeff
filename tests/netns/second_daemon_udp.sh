#!/usr/bin/env bash
# A second daemon never touches the drives: real processes on one UDP multicast bus in a private
# network namespace, logged by python-can (an independent reader of the bus).
#
#   tests/netns/second_daemon_udp.sh     as root (CI), or as a user allowed user namespaces
#
# `cannula sim` (six drives) and daemon A (`cannula run`) on udp://239.74.163.2:43113; A enables,
# homes and starts a slow move. During that move three more `cannula run` try to start, each
# must exit non-zero with an error that names what is taken, and none may send a frame:
#   B  the same bus, another socket, the same run directory  -> the bus lock, naming A's pid;
#   C  another bus (239.74.163.3:43114, logged too), A's socket -> the socket lock, naming A's pid;
#   D  the same bus, another run directory (as another machine would be) -> A's frames heard.
# Then: python-can saw no NMT command and no SDO request while they ran and C's bus saw nothing,
# every drive's statusword stayed operation enabled, A's move completed without fault; after A's
# SIGTERM no drive sends an EMCY (A released their heartbeat consumers before it stopped); and
# after a SIGKILL the next daemon takes over the stale socket and the lock the kernel released.
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
root=$(cd "$here/../.." && pwd)
bus="udp://239.74.163.2:43113"
# Another port, not only another group: a receiver bound to a port hears every group on it.
other_bus="udp://239.74.163.3:43114"
fail() {
    echo "FAIL second_daemon_udp: $*" >&2
    exit 1
}

if [[ "${CANNULA_IN_NETNS:-}" != 1 ]]; then
    python3 -c 'import can, msgpack' 2>/dev/null ||
        python3 -m pip install --quiet python-can msgpack || fail "pip install python-can msgpack failed"
    command -v jq >/dev/null || fail "jq is needed"
    (cd "$root" && cargo build --quiet --release --bin cannula) || fail "cargo build failed"
    exec env CANNULA_IN_NETNS=1 "$root/hil/netns" bash "$0" "$@"
fi

# ---- inside the private namespace (hil/netns set up lo for multicast) ----
cannula="$root/target/release/cannula"
work=$(mktemp -d)
pids=()
cleanup() {
    for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
    wait 2>/dev/null || true
    rm -rf "$work"
}
trap cleanup EXIT
export RUST_BACKTRACE=0 NO_COLOR=1
wait_for() { # SECS WHAT CMD...
    local secs=$1 what=$2
    shift 2
    for _ in $(seq $((secs * 10))); do "$@" && return 0; sleep 0.1; done
    fail "timed out after $secs s waiting for $what"
}

sed -e 's|^interface = .*|interface = "'"$bus"'"|' "$root/config/default.toml" >"$work/a.toml"
sed -e 's|^interface = .*|interface = "'"$other_bus"'"|' "$root/config/default.toml" >"$work/c.toml"
grep -q "^interface = \"$bus\"" "$work/a.toml" || fail "could not set the bus in the config"

python3 "$root/hil/check/pycan_log.py" "$work/bus.log" >"$work/logger.out" 2>&1 &
pids+=($!)
# C's bus is logged by `cannula can dump` (python-can's logger has no port option).
"$cannula" can dump --bus "$other_bus" >"$work/other.log" 2>"$work/other.out" &
pids+=($!)
wait_for 10 "the python-can logger" grep -qs ready "$work/logger.out"

"$cannula" sim --bus "$bus" --config "$work/a.toml" >"$work/sim.out" 2>&1 &
pids+=($!)
wait_for 10 "cannula sim" grep -qs "simulated drives running" "$work/sim.out"

start_daemon() { # NAME CONFIG SOCKET RUN-DIR
    mkdir -p "$work/rec-$1"
    "$cannula" run --config "$2" --socket "$3" --record-dir "$work/rec-$1" --run-dir "$4" \
        --no-realtime >"$work/$1.out" 2>"$work/$1.err" &
}
start_daemon a "$work/a.toml" "$work/a.sock" "$work/run"
a=$!
pids+=("$a")
ctl() { "$cannula" ctl --socket "$work/a.sock" "$@"; }
status() { ctl --json status; }
wait_for 30 "daemon A to answer" sh -c "'$cannula' ctl --socket '$work/a.sock' status >/dev/null 2>&1"
ctl enable >/dev/null
wait_for 10 "daemon A to hold" sh -c "'$cannula' ctl --socket '$work/a.sock' --json status | jq -e '.result.mode == \"hold\"' >/dev/null"
ctl home --wait --wait-timeout 60 >/dev/null
read -r bx by bz < <(status | jq -r '.result.tip.position_mm | map(tostring) | join(" ")')
target=$(awk -v x="$bx" -v y="$by" -v z="$bz" 'BEGIN { printf "%.4f %.4f %.4f", x, y, z + 4 }')
# shellcheck disable=SC2086
reply=$(ctl --json move-tip $target --speed 0.8)
motion_id=$(jq -r '.result.motion_id' <<<"$reply")
[[ "$motion_id" =~ ^[0-9]+$ ]] || fail "daemon A started no motion: $reply"

refused() { # NAME EXPECTED-TEXT...: the attempt exits non-zero within 20 s naming what is taken
    local name=$1 pid=$2 rc=0
    shift 2
    for _ in $(seq 200); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    if kill -0 "$pid" 2>/dev/null; then
        kill -KILL "$pid"
        fail "daemon $name was still running after 20 s: $(tail -3 "$work/$name.err")"
    fi
    wait "$pid" || rc=$?
    ((rc != 0)) || fail "daemon $name exited 0"
    for text in "$@"; do
        grep -qF -- "$text" "$work/$name.err" ||
            fail "daemon $name's error does not say \"$text\": $(tail -3 "$work/$name.err")"
    done
    echo "daemon $name refused (exit $rc): $(grep -m1 -i error "$work/$name.err" | cut -c1-240)"
}

t0=$(date +%s.%N)
start_daemon b "$work/a.toml" "$work/b.sock" "$work/run"
refused b $! "the CAN bus $bus" "is taken" "pid $a"
start_daemon c "$work/c.toml" "$work/a.sock" "$work/run"
refused c $! "the operator socket $work/a.sock" "is taken" "pid $a"
start_daemon d "$work/a.toml" "$work/d.sock" "$work/run-elsewhere"
refused d $! "another master is active on this bus" "the drives were not touched"
t1=$(date +%s.%N)
[[ $(status | jq -r '.result.motion.id') == "$motion_id" ]] ||
    fail "A's move ended before the attempts did (make it slower): $(status | jq -c .result.last_motion)"

wait_for 60 "A's move to end" sh -c "'$cannula' ctl --socket '$work/a.sock' --json status | jq -e '.result.last_motion.id == $motion_id' >/dev/null"
[[ $(status | jq -r .result.last_motion.outcome) == completed ]] ||
    fail "A's move ended $(status | jq -c .result.last_motion)"
[[ $(status | jq -r .result.fault) == null ]] || fail "A faulted: $(status | jq -c .result.fault)"
echo "daemon A's move $motion_id completed without fault"

kill -TERM "$a"
rc=0
wait "$a" || rc=$?
((rc == 0)) || fail "daemon A exited $rc on SIGTERM: $(tail -3 "$work/a.err")"
t_stop=$(date +%s.%N)
# Longer than the drives' master-heartbeat timeout (500 ms): a consumer left armed would fire.
sleep 1.5

python3 - "$work/bus.log" "$work/other.log" "$t0" "$t1" "$t_stop" <<'PY' || fail "the bus logs"
import re, sys
log, other, t0, t1, t_stop = sys.argv[1], sys.argv[2], *map(float, sys.argv[3:])
frames = []
for line in open(log):
    m = re.match(r"^\((\d+\.\d+)\) \S+ ([0-9A-F]{3})#([0-9A-F]*)", line)
    if m:
        frames.append((float(m.group(1)), int(m.group(2), 16), bytes.fromhex(m.group(3))))
assert frames, "python-can logged nothing"
during = [f for f in frames if t0 <= f[0] <= t1]
syncs = sum(1 for f in during if f[1] == 0x080)
assert syncs > 100, f"A's loop ran while the others were refused: only {syncs} SYNCs"
nmt = [f for f in during if f[1] == 0x000]
assert not nmt, f"NMT commands while the others tried to start: {nmt[:5]}"
sdo = [f for f in during if 0x601 <= f[1] <= 0x67F]
assert not sdo, f"SDO requests while the others tried to start: {sdo[:5]}"
tpdo = [f for f in during if 0x181 <= f[1] <= 0x1FF and len(f[2]) >= 2]
off = [f for f in tpdo if (int.from_bytes(f[2][:2], "little") & 0x6F) != 0x27]
assert tpdo and not off, f"{len(off)} of {len(tpdo)} TPDOs not operation enabled: {off[:3]}"
emcy = [f for f in frames if 0x081 <= f[1] <= 0x0FF]
assert not emcy, f"EMCY on the bus: {emcy[:5]}"
after = [f for f in frames if f[0] > t_stop + 0.1 and f[1] != 0x000 and (f[1] & ~0x7F) != 0x700]
assert not after, f"frames other than heartbeats after A stopped: {after[:5]}"
others = [l for l in open(other) if l.startswith("(")]
assert not others, f"the refused daemon C sent {len(others)} frames on its bus: {others[:3]}"
print(f"bus: {syncs} SYNCs and {len(tpdo)} operation-enabled TPDOs while B, C and D were refused; "
      f"no NMT, no SDO, no EMCY, nothing on C's bus")
PY
# Well-formed frames only: the one-RPDO1-per-SYNC-period check is not for this test (a python
# logger on a loaded 2-core machine misses or reorders the odd frame of a 500 Hz burst).
python3 "$root/hil/check/candump.py" "$work/bus.log" --format-only >/dev/null ||
    fail "the python-can log has a malformed CANopen frame"

# A crash leaves a stale socket; the kernel drops the lock: the next daemon takes both over.
start_daemon e "$work/a.toml" "$work/a.sock" "$work/run"
e=$!
pids+=("$e")
wait_for 30 "daemon E to answer" sh -c "'$cannula' ctl --socket '$work/a.sock' status >/dev/null 2>&1"
kill -KILL "$e"
wait "$e" 2>/dev/null || true
[[ -S "$work/a.sock" ]] || fail "the killed daemon left no socket file (the test needs a stale one)"
start_daemon f "$work/a.toml" "$work/a.sock" "$work/run"
f=$!
pids+=("$f")
wait_for 30 "daemon F to take over the stale socket and the lock" sh -c "'$cannula' ctl --socket '$work/a.sock' status >/dev/null 2>&1"
kill -TERM "$f"
rc=0
wait "$f" || rc=$?
((rc == 0)) || fail "daemon F exited $rc: $(tail -3 "$work/f.err")"
echo "PASS second_daemon_udp: B, C and D refused without a frame; A's move completed; a killed daemon's socket and lock taken over"
