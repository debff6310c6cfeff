# 01-cannula-can-processes, host side — the bus log is valid CANopen, checked off the guest.
#
# What it checks: every frame the guest's candump logged is well-formed for its COB-ID (SDO
# request of 8 bytes, SYNC, heartbeat with a valid state, NMT start, PDOs), by the same checker
# the daemon scenarios use, and the log holds the 2 SYNCs sent. Why: it runs that checker on a
# log that really came out of the guest, so a format mismatch between candump and the checker
# shows up here first.
#
# Run by hil/run on the host: $1 is this scenario's artefact folder, $HIL_PYTHON and $HIL_CHECK
# are set.
set -euo pipefail
summary=$("$HIL_PYTHON" "$HIL_CHECK/candump.py" --json "$1/candump.log")
echo "$summary"
syncs=$("$HIL_PYTHON" -c 'import json, sys; print(json.load(sys.stdin)["syncs"])' <<<"$summary")
[[ $syncs -eq 2 ]] || { echo "the checker counted $syncs SYNCs in candump.log, 2 were sent"; exit 1; }
