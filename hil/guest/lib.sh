# shellcheck shell=sh
# /hil/lib.sh — helpers for HIL scenarios (busybox sh), loaded by /init's runner before a
# scenario is sourced. In a scenario:
#   $HIL_SCENARIO   its name;  $HIL_OUT   its artefact folder (the host sees hil/out/artefacts/NAME)
#   $HIL_CONFIG     the project's config/ folder (example TOML files), when it has one
#   hil_fail REASON             fail the scenario with a one-line reason (and exit)
#   hil_step TEXT               note progress in output.log
#   hil_bus_log_stop            stop the bus logger; sets HIL_CANDUMP_LOG to the complete log
#   hil_candump_check_format F  fail unless every line of F is a well-formed classic frame
#   hil_candump_count F ID      number of frames with 11-bit identifier ID (3 hex digits) in F
#   hil_send ID#DATA            cansend on vcan0, failing the scenario if it fails
# Separate processes (NAME: letters, digits, _):
#   hil_spawn NAME CMD...       start CMD in the background, output in $HIL_OUT/NAME.log
#   hil_running NAME            true while it runs
#   hil_wait_exit NAME SECS     wait for it to end (fail after SECS); its status in HIL_STATUS
#   hil_stop NAME               SIGTERM (SIGKILL after 5 s), then as hil_wait_exit
#   hil_wait_until SECS WHAT CMD...   poll CMD every 0.1 s; fail "timed out ... waiting for WHAT"
# The daemon (cannula run) and the simulated drives (cannula sim) as separate processes on vcan0:
#   hil_sim_start NAME [ARG]...     cannula sim on vcan0 with the HIL config (extra args: faults)
#   hil_daemon_start NAME [ARG]...  cannula run, recording into $HIL_OUT/rec; waits until it answers
#   hil_ctl ARG...                  cannula ctl on the daemon's socket (output on stdout)
#   hil_status                      the daemon's status as one JSON line, in HIL_STATUS_JSON
#   hil_jq [-c] FILTER              jq -r (or -c, one line) FILTER on HIL_STATUS_JSON
#   hil_tip_error X Y Z             distance (mm) of the measured tip from X Y Z, in HIL_TIP_ERROR
#   hil_sim_signal NAME SIGNAL      send SIGNAL to the simulator NAME (its --fault-on-usr1 faults)

export HIL_BUS=vcan0
export HIL_CONFIG=/hil/config

hil_fail() {
    echo "$*" | head -n 1 >"$HIL_OUT/reason"
    echo "HIL scenario $HIL_SCENARIO failed: $*"
    exit 1
}

hil_step() {
    echo "--- $(cut -d' ' -f1 /proc/uptime)s $*"
}

# `candump -l` writes candump-<date>.log into the current folder (the scenario's $HIL_OUT).
hil_bus_log_start() {
    candump -l "$HIL_BUS" &
    HIL_CANDUMP_PID=$!
    # Let it open its socket before the scenario sends anything.
    i=0
    while [ $i -lt 50 ] && ! ls "$HIL_OUT"/candump-*.log >/dev/null 2>&1; do
        sleep 0.1
        i=$((i + 1))
    done
    ls "$HIL_OUT"/candump-*.log >/dev/null 2>&1 || hil_fail "candump -l $HIL_BUS did not start"
}

# candump buffers its file; SIGTERM makes it flush and close it.
hil_bus_log_stop() {
    [ -n "${HIL_CANDUMP_PID:-}" ] || hil_fail "hil_bus_log_stop: the bus logger is not running"
    kill -TERM "$HIL_CANDUMP_PID" 2>/dev/null
    wait "$HIL_CANDUMP_PID"
    HIL_CANDUMP_PID=
    for f in "$HIL_OUT"/candump-*.log; do
        [ -e "$f" ] && mv "$f" "$HIL_OUT/candump.log"
    done
    HIL_CANDUMP_LOG=$HIL_OUT/candump.log
    [ -e "$HIL_CANDUMP_LOG" ] || hil_fail "candump left no log in $HIL_OUT"
}

# A candump -l line of a classic frame: "(seconds.micros) vcan0 ID#DATA" with a 3-digit standard
# or 8-digit extended id and 0-8 data bytes, or "ID#R" / "ID#Rn" for a remote frame. CAN FD
# ("ID##...") is not well-formed here: the project's buses are classic.
HIL_CANDUMP_LINE='^\([0-9]+\.[0-9]{6}\) vcan0 ([0-7][0-9A-F]{2}|[01][0-9A-F]{7})#(([0-9A-F]{2}){0,8}|R[0-8]?)$'

hil_candump_check_format() {
    bad=$(grep -vcE "$HIL_CANDUMP_LINE" "$1")
    if [ "$bad" -ne 0 ]; then
        first=$(grep -vnE "$HIL_CANDUMP_LINE" "$1" | head -n 1)
        hil_fail "$bad malformed line(s) in $(basename "$1"), first: $first"
    fi
}

hil_candump_count() {
    grep -cE "^\([0-9.]+\) $HIL_BUS $2#" "$1"
}

hil_send() {
    cansend "$HIL_BUS" "$1" || hil_fail "cansend $HIL_BUS $1 failed"
}

hil_spawn() {
    case $1 in *[!A-Za-z0-9_]* | "") hil_fail "hil_spawn: bad process name '$1'" ;; esac
    hil_name=$1
    shift
    "$@" >"$HIL_OUT/$hil_name.log" 2>&1 &
    eval "HIL_PID_$hil_name=$!"
}

# Sets hil_p to the pid of the process spawned as NAME (no subshell, so hil_fail ends the scenario).
hil_pid() {
    eval "hil_p=\${HIL_PID_$1:-}"
    [ -n "$hil_p" ] || hil_fail "no process '$1' was spawned"
}

# A child that has ended stays a zombie until waited for: 'kill -0' would still succeed.
hil_running() {
    hil_pid "$1"
    [ -e "/proc/$hil_p/stat" ] && [ "$(sed 's/.*) //' "/proc/$hil_p/stat" | cut -c1)" != Z ]
}

hil_wait_exit() {
    hil_pid "$1"
    hil_ticks=$(($2 * 10))
    while hil_running "$1"; do
        [ "$hil_ticks" -gt 0 ] || hil_fail "$1 (pid $hil_p) still running after $2 s"
        sleep 0.1
        hil_ticks=$((hil_ticks - 1))
    done
    wait "$hil_p"
    # shellcheck disable=SC2034 # read by the scenarios
    HIL_STATUS=$?
}

hil_stop() {
    hil_pid "$1"
    kill -TERM "$hil_p" 2>/dev/null
    hil_ticks=50
    while hil_running "$1" && [ "$hil_ticks" -gt 0 ]; do
        sleep 0.1
        hil_ticks=$((hil_ticks - 1))
    done
    hil_running "$1" && kill -KILL "$hil_p" 2>/dev/null
    hil_wait_exit "$1" 5
}

hil_wait_until() {
    hil_secs=$1 hil_what=$2
    shift 2
    hil_ticks=$((hil_secs * 10))
    until "$@"; do
        [ "$hil_ticks" -gt 0 ] || hil_fail "timed out after $hil_secs s waiting for $hil_what"
        sleep 0.1
        hil_ticks=$((hil_ticks - 1))
    done
}

# ----- the daemon and the simulated drives ------------------------------------------------------

export HIL_DAEMON_CONFIG=/hil/cannula-vcan.toml
export HIL_SOCKET=/tmp/cannula.sock

# True once the simulator hil_sim_start spawned runs its drives; fails the scenario if it died.
hil_sim_up() {
    hil_running "$hil_sim_name" ||
        hil_fail "cannula sim ($hil_sim_name) exited: $(tail -n 1 "$HIL_OUT/$hil_sim_name.log")"
    grep -qs "simulated drives running" "$HIL_OUT/$hil_sim_name.log"
}

hil_sim_start() {
    hil_sim_name=$1
    shift
    hil_spawn "$hil_sim_name" cannula sim --bus "$HIL_BUS" --config "$HIL_DAEMON_CONFIG" "$@"
    hil_wait_until 30 "cannula sim ($hil_sim_name) to start" hil_sim_up
}

hil_ctl() {
    cannula ctl --socket "$HIL_SOCKET" "$@"
}

# True once the daemon hil_daemon_start spawned answers; fails the scenario if it died.
hil_daemon_up() {
    hil_running "$hil_daemon_name" ||
        hil_fail "cannula run ($hil_daemon_name) exited: $(grep -v '^ *$' "$HIL_OUT/$hil_daemon_name.log" | tail -n 1)"
    [ -S "$HIL_SOCKET" ] && hil_ctl status >/dev/null 2>&1
}

hil_daemon_start() {
    hil_daemon_name=$1
    shift
    rm -f "$HIL_SOCKET"
    mkdir -p "$HIL_OUT/rec"
    hil_spawn "$hil_daemon_name" cannula run --config "$HIL_DAEMON_CONFIG" --socket "$HIL_SOCKET" \
        --record-dir "$HIL_OUT/rec" --no-realtime "$@"
    hil_wait_until 60 "cannula run ($hil_daemon_name) to bring up the drives and answer" hil_daemon_up
}

hil_status() {
    HIL_STATUS_JSON=$(hil_ctl --json status) || hil_fail "cannula ctl status failed: $HIL_STATUS_JSON"
}

hil_jq() {
    if [ "$1" = -c ]; then
        printf '%s\n' "$HIL_STATUS_JSON" | jq -c "$2"
    else
        printf '%s\n' "$HIL_STATUS_JSON" | jq -r "$1"
    fi
}

hil_tip_error() {
    hil_status
    # shellcheck disable=SC2034 # read by the scenarios
    HIL_TIP_ERROR=$(printf '%s\n' "$HIL_STATUS_JSON" | jq -r --argjson x "$1" --argjson y "$2" --argjson z "$3" \
        '.result.tip.position_mm | [.[0] - $x, .[1] - $y, .[2] - $z] | map(. * .) | add | sqrt')
}

# Enable the drives (wait for hold) and home (wait for it to finish); the status after it is in
# HIL_STATUS_JSON. Every daemon scenario starts this way.
hil_enable_and_home() {
    hil_reply=$(hil_ctl enable 2>&1) || hil_fail "cannula ctl enable: $hil_reply"
    hil_wait_status 30 '.result.mode == "hold" and .result.enabled'
    hil_reply=$(hil_ctl home --wait --wait-timeout 120 2>&1) || hil_fail "cannula ctl home --wait: $hil_reply"
    hil_status
}

# HIL_TARGET="x y z": the measured tip now plus the offset DX DY DZ (mm), to 0.1 um.
hil_tip_offset() {
    hil_status
    hil_here=$(hil_jq '.result.tip.position_mm | map(tostring) | join(" ")')
    # shellcheck disable=SC2086 # three numbers
    set -- "$1" "$2" "$3" $hil_here
    # shellcheck disable=SC2034 # read by the scenarios
    HIL_TARGET=$(awk -v dx="$1" -v dy="$2" -v dz="$3" -v x="$4" -v y="$5" -v z="$6" \
        'BEGIN { printf "%.4f %.4f %.4f", x + dx, y + dy, z + dz }')
}

hil_sim_signal() {
    hil_pid "$1"
    kill -"$2" "$hil_p" || hil_fail "kill -$2 $1 (pid $hil_p) failed"
}

# Seconds since boot (whole), for deadlines that hold however slow each poll is.
hil_now() {
    cut -d. -f1 /proc/uptime
}

# Waits up to SECS until the daemon's status satisfies the jq condition COND (e.g.
# '.result.mode == "hold"'); the failure names the last mode and fault seen. The deadline is by
# the clock: under emulation one `cannula ctl` call can take longer than the poll interval.
hil_wait_status() {
    hil_ws_deadline=$(($(hil_now) + $1))
    while :; do
        hil_status
        [ "$(hil_jq "$2")" = true ] && return 0
        [ "$(hil_now)" -lt "$hil_ws_deadline" ] ||
            hil_fail "timed out after $1 s waiting for $2 (last: $(hil_jq '.result | "mode \(.mode), motion \(.motion), fault \(.fault)"'))"
        sleep 0.1
    done
}
