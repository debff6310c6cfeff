#!/usr/bin/env bash
# Two processes over the UDP multicast bus, and python-can listening: the simulated drives
# (`cannula sim`) and the CANopen master (`cannula drives run`: bring-up of six drives into CSP,
# a move out and back) as separate processes on udp://239.74.163.2:43113 in a private network
# namespace (multicast must never leave by the default route: shared/design/platform.md), with a
# python-can process logging every frame through python-can's own logger.
#
#   tests/netns/sim_master_udp.sh     as root (CI), or as a user allowed user namespaces
#
# Checks: the master reports every drive brought up and moved back to where it started; the
# python-can log is well-formed CANopen, frame by frame (hil/check/candump.py), and shows what
# the two processes said to each other: NMT reset, the six boot-ups, SDO configuration requests
# and answers, NMT start, SYNCs with one RPDO1 per drive per period, and each drive's TPDO1.
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
root=$(cd "$here/../.." && pwd)
bus="udp://239.74.163.2:43113"
fail() {
    echo "FAIL sim_master_udp: $*" >&2
    exit 1
}

if [[ "${CANNULA_IN_NETNS:-}" != 1 ]]; then
    python3 -c 'import can, msgpack' 2>/dev/null ||
        python3 -m pip install --quiet python-can msgpack || fail "pip install python-can msgpack failed"
    (cd "$root" && cargo build --quiet --release --bin cannula) || fail "cargo build failed"
    exec env CANNULA_IN_NETNS=1 "$root/hil/netns" bash "$0" "$@"
fi

# ---- inside the private namespace (hil/netns set up lo for multicast) ----
cannula="$root/target/release/cannula"
work=$(mktemp -d)
pids=()
cleanup() {
    for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null || true; done
    wait 2>/dev/null || true
    rm -rf "$work"
}
trap cleanup EXIT

python3 "$root/hil/check/pycan_log.py" "$work/bus.log" > "$work/logger.out" 2>&1 &
pids+=($!)
for _ in $(seq 200); do grep -q ready "$work/logger.out" 2>/dev/null && break; sleep 0.05; done
grep -q ready "$work/logger.out" || fail "python-can logger did not start: $(cat "$work/logger.out")"

"$cannula" sim --bus "$bus" --config "$root/config/default.toml" > "$work/sim.out" 2>&1 &
sim=$!
pids+=("$sim")
sleep 0.5
kill -0 "$sim" 2>/dev/null || fail "cannula sim exited: $(cat "$work/sim.out")"

"$cannula" drives run --bus "$bus" --seconds 0.5 --move-counts 2000 > "$work/master.out" 2> "$work/master.err" ||
    fail "cannula drives run failed: $(tail -5 "$work/master.err")"
kill -TERM "$sim"
wait "$sim" || fail "cannula sim did not exit cleanly on SIGTERM: $(tail -3 "$work/sim.out")"
kill -TERM "${pids[0]}"
wait "${pids[0]}" || true
pids=()

python3 - "$work/master.out" <<'PY' || fail "the master's report: $(cat "$work/master.out")"
import json, sys
lines = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
nodes = sorted(l["node"] for l in lines)
assert nodes == [1, 2, 3, 4, 5, 6], f"drives reported: {nodes}"
print(f"master: {len(lines)} drives brought up and moved")
PY

python3 "$root/hil/check/candump.py" "$work/bus.log" --nodes 1-6 ||
    fail "the python-can log is not a well-formed CSP bus log"

python3 - "$work/bus.log" <<'PY' || fail "the python-can log misses part of the conversation"
import re, sys
ids = []
for line in open(sys.argv[1]):
    m = re.match(r"^\(\d+\.\d+\) \S+ ([0-9A-F]{3})#([0-9A-F]*)", line)
    if m:
        ids.append((int(m.group(1), 16), m.group(2)))
def count(pred):
    return sum(1 for i, d in ids if pred(i, d))
checks = {
    "NMT reset (000#81..)": count(lambda i, d: i == 0 and d.startswith("81")),
    "NMT start (000#01..)": count(lambda i, d: i == 0 and d.startswith("01")),
    "SYNC (080)": count(lambda i, d: i == 0x080),
}
for node in range(1, 7):
    checks[f"boot-up of node {node} (70{node}#00)"] = count(lambda i, d, n=node: i == 0x700 + n and d == "00")
    checks[f"SDO requests to node {node} (60{node})"] = count(lambda i, d, n=node: i == 0x600 + n)
    checks[f"SDO answers of node {node} (58{node})"] = count(lambda i, d, n=node: i == 0x580 + n)
    checks[f"TPDO1 of node {node} (18{node})"] = count(lambda i, d, n=node: i == 0x180 + n)
missing = [k for k, v in checks.items() if v == 0]
assert not missing, "never seen: " + ", ".join(missing)
print(f"python-can saw {len(ids)} frames: " + ", ".join(f"{k.split(' (')[0]} x{v}" for k, v in list(checks.items())[:3]))
PY
echo "PASS sim_master_udp"
