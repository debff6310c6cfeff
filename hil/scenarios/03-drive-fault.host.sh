# 03-drive-fault, host side — the quick stop on the bus and the fault in the recording.
#
# What it checks:
#   1. The daemon commanded quick stop to every drive within two cycles of reading node 3's
#      EMCY (on its /cannula/can record, which has the order its loop read and sent frames);
#      on candump's log every frame is well-formed, the quick stop reached every drive within
#      two SYNCs, and every drive's TPDO1 statusword shows quick stop active (node 3: fault)
#      by its answer to the second SYNC after the command (counted on the drive's own
#      answers: the simulated drives, emulated too, answer late in the guest).
#   2. The daemon's MCAP (closed on SIGTERM) reads through PyPI `mcap`, one /cannula/state per
#      executed cycle, and its /cannula/events hold the EMCY of node 3 with code 0x2310, the
#      quick stop, the fault, and its clearing after reset_fault, in that order.
# Why: "within two cycles" is a timing claim, measured here in bus cycles, not in the guest.
#
# Run by hil/run on the host: $1 is this scenario's artefact folder; HIL_PYTHON, HIL_CHECK set.
set -euo pipefail
dir=$1
"$HIL_PYTHON" "$HIL_CHECK/candump.py" --format-only "$dir/candump.log"
recordings=("$dir"/rec/*.mcap)
[[ -e ${recordings[0]} && ${#recordings[@]} -eq 1 ]] ||
    { echo "expected one closed recording in rec/, found: ${recordings[*]}"; exit 1; }
# The daemon's reaction, on its own record of the bus: quick stop to every drive within two
# cycles of reading the EMCY; the drives' reaction on their own answers on the bus.
"$HIL_PYTHON" "$HIL_CHECK/quickstop.py" "$dir/candump.log" --node 3 --emcy --within 2 \
    --mcap "${recordings[0]}"
"$HIL_PYTHON" "$HIL_CHECK/mcap_state.py" "${recordings[0]}" --skipped-cycles-ok
"$HIL_PYTHON" "$HIL_CHECK/mcap_events.py" "${recordings[0]}" \
    "EMCY \(node 3, code 0x2310\)" "fault: quick stop" "drive fault cleared \(node 3\)"
# The fault's own event: logged by another thread, on either side of the EMCY.
"$HIL_PYTHON" "$HIL_CHECK/mcap_events.py" "${recordings[0]}" "node 3: emergency 0x2310"
