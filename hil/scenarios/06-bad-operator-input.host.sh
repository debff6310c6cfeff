# 06-bad-operator-input, host side — the recording holds the bad requests and stayed whole.
#
# What it checks: the bus log is well-formed and every SYNC period held one RPDO1 per drive
# (the bad input did not disturb the cycle); the recording reads indexed with one state per
# executed cycle; its /cannula/events show the motion completed and no fault.
# Why: the recorder sees every operator request; bad ones must not break it.
#
# Run by hil/run on the host: $1 is this scenario's artefact folder; HIL_PYTHON, HIL_CHECK set.
set -euo pipefail
dir=$1
"$HIL_PYTHON" "$HIL_CHECK/candump.py" --nodes 1-6 "$dir/candump.log"
recordings=("$dir"/rec/*.mcap)
[[ -e ${recordings[0]} ]] || { echo "no closed recording in rec/"; exit 1; }
"$HIL_PYTHON" "$HIL_CHECK/mcap_state.py" "${recordings[0]}" --skipped-cycles-ok \
    --syncs "$dir/candump.log" --since-first-state --until-last-state
"$HIL_PYTHON" "$HIL_CHECK/mcap_events.py" "${recordings[0]}" "motion 2 \(move_tip\) ended: Completed"
if "$HIL_PYTHON" "$HIL_CHECK/mcap_events.py" "${recordings[0]}" "fault" >/dev/null 2>&1; then
    echo "the recording has a fault event"; exit 1
fi
