# 02-daemon-tour, host side — the bus and the recording of a bench session, off the guest.
#
# What it checks:
#   1. candump's log of the whole bus: every frame well-formed for its COB-ID, and every SYNC
#      period from the first RPDO1 on holds exactly one RPDO1 for each of the six drives.
#   2. The daemon's MCAP reads through PyPI `mcap` (indexed: it was closed on SIGTERM) and holds
#      one /cannula/state per executed cycle (no sequence gaps, cycle numbers increasing; the
#      loop skips periods it missed under emulation, and says so), as many as the SYNCs on the
#      bus from the loop's first cycle to its last (bring-up sends a few before it, the
#      shutdown a few after it, more when the simulated drives answer late).
# Why: inside the guest only function is checked; this is where the cycle-by-cycle behaviour of
# the real SocketCAN path is measured, by tools independent of the daemon.
#
# Run by hil/run on the host: $1 is this scenario's artefact folder; HIL_PYTHON, HIL_CHECK set.
set -euo pipefail
dir=$1
"$HIL_PYTHON" "$HIL_CHECK/candump.py" --nodes 1-6 "$dir/candump.log"
recordings=("$dir"/rec/*.mcap)
[[ -e ${recordings[0]} && ${#recordings[@]} -eq 1 ]] ||
    { echo "expected one closed recording in rec/, found: ${recordings[*]}"; exit 1; }
"$HIL_PYTHON" "$HIL_CHECK/mcap_state.py" "${recordings[0]}" --skipped-cycles-ok \
    --syncs "$dir/candump.log" --since-first-state --until-last-state
