# 05-sigkill-restart, host side — both recordings, read by an independent MCAP reader.
#
# What it checks:
#   1. The partial recording the SIGKILL left reads linearly with PyPI `mcap` (no footer), one
#      /cannula/state per executed cycle up to where it stops.
#   2. The file `cannula recover` made from it reads indexed, holds at least the state messages
#      the independent reader found in the partial one, with the same per-cycle checks.
#   3. The restarted daemon's recording (closed on SIGTERM) reads indexed with one state per
#      executed cycle; the bus log is well-formed.
# Why: a crash must not cost the recording of the run that crashed.
#
# Run by hil/run on the host: $1 is this scenario's artefact folder; HIL_PYTHON, HIL_CHECK set.
set -euo pipefail
dir=$1
"$HIL_PYTHON" "$HIL_CHECK/candump.py" --format-only "$dir/candump.log"
partials=("$dir"/rec-killed/*.mcap.partial)
[[ -e ${partials[0]} ]] || { echo "no .mcap.partial in rec-killed/"; exit 1; }
partial=${partials[0]}
in_partial=$("$HIL_PYTHON" "$HIL_CHECK/mcap_state.py" "$partial" --partial --skipped-cycles-ok)
echo "partial: $in_partial"
in_recovered=$("$HIL_PYTHON" "$HIL_CHECK/mcap_state.py" "${partial%.partial}" --skipped-cycles-ok)
echo "recovered: $in_recovered"
count() { sed -n 's/.*messages=\([0-9]*\).*/\1/p' <<<"$1"; }
(($(count "$in_recovered") >= $(count "$in_partial"))) ||
    { echo "the recovered file holds $(count "$in_recovered") states, the partial one $(count "$in_partial")"; exit 1; }
restarted=("$dir"/rec/*.mcap)
[[ -e ${restarted[0]} ]] || { echo "the restarted daemon left no closed recording in rec/"; exit 1; }
"$HIL_PYTHON" "$HIL_CHECK/mcap_state.py" "${restarted[0]}" --skipped-cycles-ok
