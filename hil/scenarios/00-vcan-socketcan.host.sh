# 00-vcan-socketcan, host side — the bus log came out of the guest whole.
#
# What it checks: the candump log copied out through the 9p share is well-formed line by line,
# and the host counts the same number of vcan-tests frames between the two marker frames as the
# guest did (its output.log says "candump saw N frames"). Why: every later scenario's bus and
# MCAP checks run on the host from these copies; a lost or cut file must fail here, not pass.
#
# Run by hil/run on the host: $1 is this scenario's artefact folder, $HIL_PYTHON and $HIL_CHECK
# are set.
set -euo pipefail
dir=$1
log="$dir/candump.log"
[[ -s $log ]] || { echo "no candump.log came out of the guest"; exit 1; }
"$HIL_PYTHON" "$HIL_CHECK/candump.py" --format-only "$log"

guest=$(sed -n 's/.*candump saw \([0-9][0-9]*\) frames.*/\1/p' "$dir/output.log")
[[ -n $guest ]] || { echo "output.log has no 'candump saw N frames' line"; exit 1; }
start=$(grep -n ' 7FF#48494C3E$' "$log" | head -n 1 | cut -d: -f1)
end=$(grep -n ' 7FF#3C48494C$' "$log" | tail -n 1 | cut -d: -f1)
[[ -n $start && -n $end ]] || { echo "the marker frames are missing from the copied log"; exit 1; }
host=$((end - start - 1))
[[ $host -eq $guest ]] || { echo "host counts $host frames between the markers, the guest $guest"; exit 1; }
echo "candump.log: $host frames between the markers, as in the guest"
