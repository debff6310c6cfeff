#!/usr/bin/env bash
# The UDP multicast CAN bus against a real python-can, both directions, in a private network
# namespace (multicast must never leave by the default route, see shared/design/platform.md).
#
#   tests/netns/udp_python_can.sh        as root (CI), or as a user allowed user namespaces
#   CANNULA_PROFILE=debug tests/netns/...  use debug builds (default: release, as .ci/run builds)
#
# Checks: frames sent by `cannula can send` are received by python-can and are byte for byte what
# python-can's pack_message produces; frames sent by python-can are printed by `cannula can dump`
# (29-bit frames skipped); two Rust endpoints exchange 1000 frames without hearing their own
# echoes (tests/can_udp.rs). Exits non-zero with a message naming the failed check.
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
root=$(cd "$here/../.." && pwd)
peer="$root/tests/python/udp_peer.py"
bus="udp://239.74.163.2:43113"

fail() {
    echo "FAIL udp_python_can: $*" >&2
    exit 1
}

if [[ "${CANNULA_IN_NETNS:-}" != 1 ]]; then
    # Outside the namespace: everything that needs the package registries or the build.
    command -v unshare >/dev/null || fail "unshare (util-linux) is not installed"
    command -v ip >/dev/null || fail "ip (iproute2) is not installed"
    if ! python3 -c 'import can, msgpack' 2>/dev/null; then
        echo "installing python-can and msgpack" >&2
        python3 -m pip install --quiet python-can msgpack || fail "pip install python-can msgpack failed"
    fi
    cd "$root"
    profile=${CANNULA_PROFILE:-release}
    case "$profile" in
        release) cargo_profile=(--release) ;;
        debug) cargo_profile=() ;;
        *) fail "CANNULA_PROFILE must be release or debug, not '$profile'" ;;
    esac
    cargo build --quiet "${cargo_profile[@]}" --bin cannula || fail "cargo build failed"
    test_bin=$(cargo test --quiet "${cargo_profile[@]}" --test can_udp --no-run --message-format=json 2>/dev/null |
        python3 -c 'import json,sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["name"] == "can_udp":
        print(m["executable"])') || fail "building tests/can_udp.rs failed"
    [[ -x "$test_bin" ]] || fail "could not find the can_udp test binary"
    export CANNULA_BIN="${CANNULA_BIN:-$root/target/$profile/cannula}" CANNULA_UDP_TEST_BIN="$test_bin"
    if [[ $(id -u) == 0 ]]; then
        exec unshare --net env CANNULA_IN_NETNS=1 bash "$0" "$@"
    else
        exec unshare --map-root-user --net env CANNULA_IN_NETNS=1 bash "$0" "$@"
    fi
fi

# ---- inside the private namespace ----
ip link set lo up
ip link set lo multicast on
ip route add 224.0.0.0/4 dev lo
if ip -o link show | grep -qv ': lo:'; then
    fail "refusing to run: this network namespace has interfaces other than lo"
fi

work=$(mktemp -d)
pids=()
cleanup() {
    for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null || true; done
    rm -rf "$work"
}
trap cleanup EXIT

# wait_for FILE TEXT: until a background process has printed TEXT (it has joined the group).
wait_for() {
    for _ in $(seq 100); do
        grep -q "$2" "$1" 2>/dev/null && return 0
        sleep 0.05
    done
    fail "timed out waiting for '$2' in $1: $(cat "$1" 2>/dev/null)"
}

# 1. cannula -> python-can, and byte-exactness of our datagrams against python-can's packer.
sent=(601#4041600000000000 080# 701#R1 7FF#0102030405060708 000#8101)
python3 "$peer" recv "${#sent[@]}" 10 >"$work/py.out" 2>"$work/py.err" &
py_recv=$!; pids+=("$py_recv")
python3 "$peer" check-bytes "${#sent[@]}" 10 >"$work/bytes.out" 2>"$work/bytes.err" &
py_bytes=$!; pids+=("$py_bytes")
wait_for "$work/py.err" ready
wait_for "$work/bytes.err" ready
"$CANNULA_BIN" can send --bus "$bus" "${sent[@]}" || fail "cannula can send failed"
wait "$py_recv" || fail "python-can did not receive cannula's frames: $(cat "$work/py.err")"
wait "$py_bytes" || fail "cannula's datagrams differ from python-can's: $(cat "$work/bytes.err")"
printf '%s\n' "${sent[@]}" >"$work/expected"
diff -u "$work/expected" "$work/py.out" || fail "python-can received other frames than cannula sent"
echo "ok: python-can received ${#sent[@]} frames from cannula can send, byte-exact"

# 2. python-can -> cannula (the 29-bit frame must be skipped by cannula).
"$CANNULA_BIN" can dump --bus "$bus" --count 3 --timeout 10 >"$work/dump.out" 2>"$work/dump.err" &
dump=$!; pids+=("$dump")
wait_for "$work/dump.err" "listening on"
python3 "$peer" send 181#010203 18FF0001#09 182#04 701#R 2>"$work/pysend.err" ||
    fail "python-can could not send: $(cat "$work/pysend.err")"
wait "$dump" || fail "cannula can dump failed: $(cat "$work/dump.err")"
awk '{print $3}' "$work/dump.out" >"$work/dumped"
printf '%s\n' 181#010203 182#04 701#R >"$work/expected"
diff -u "$work/expected" "$work/dumped" || fail "cannula can dump printed other frames than python-can sent"
grep -Eq '^\([0-9]+\.[0-9]{6}\) udp://239\.74\.163\.2:43113 181#010203$' "$work/dump.out" ||
    fail "dump line format: $(head -1 "$work/dump.out")"
echo "ok: cannula can dump received python-can's frames (29-bit frame skipped)"

# 3. Rust endpoints: round trips, no own echoes.
CANNULA_NETNS=1 "$CANNULA_UDP_TEST_BIN" --ignored --test-threads=1 --nocapture >"$work/rust.out" 2>&1 ||
    fail "tests/can_udp.rs failed: $(cat "$work/rust.out")"
echo "ok: tests/can_udp.rs ($(grep -o '[0-9]* passed' "$work/rust.out"))"
grep -h "round trips" "$work/rust.out" || true
echo "PASS udp_python_can"
