#!/usr/bin/env python3
"""Checks that the HIL daemon configuration still describes the bench robot.

hil/cannula-vcan.toml is config/default.toml with the bus, the loop rate and the guest paths
changed. A copy drifts: this compares the robot itself (tubes, model, axes, and every [control]
key but rate_hz, max_stall_ms, max_consecutive_overruns and settle_timeout_ms) with the project's configuration and names the first key that differs.

Usage: hil_config.py HIL_TOML PROJECT_TOML   (exit 0 when they agree, 1 naming the difference)
"""

from __future__ import annotations

import sys
import tomllib

# [control] keys the guest may set on its own (the emulated guest cannot keep the bench rate,
# its scheduler stalls the loop for hundreds of ms now and then, under a loaded host it misses
# deadlines in longer runs than the bench allows, and its starved simulator arrives later).
CONTROL_OWN = {"rate_hz", "max_stall_ms", "max_consecutive_overruns", "settle_timeout_ms"}


def main() -> int:
    if len(sys.argv) != 3:
        print(__doc__.strip().splitlines()[-1], file=sys.stderr)
        return 2
    with open(sys.argv[1], "rb") as f:
        hil = tomllib.load(f)
    with open(sys.argv[2], "rb") as f:
        project = tomllib.load(f)
    for key in ("tubes", "model", "axes"):
        if hil.get(key) != project.get(key):
            print(f"{sys.argv[1]}: [{key}] differs from {sys.argv[2]}", file=sys.stderr)
            return 1
    hc, pc = hil.get("control", {}), project.get("control", {})
    for key in sorted((set(hc) | set(pc)) - CONTROL_OWN):
        if hc.get(key) != pc.get(key):
            print(f"{sys.argv[1]}: control.{key} = {hc.get(key)!r}, "
                  f"{sys.argv[2]} has {pc.get(key)!r}", file=sys.stderr)
            return 1
    if hil.get("bus", {}).get("interface") != "vcan0":
        print(f"{sys.argv[1]}: bus.interface must be \"vcan0\"", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
