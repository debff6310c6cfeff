#!/usr/bin/env python3
"""Host-side check of a `candump -l` log of the CANopen bus (CiA 301 / CiA 402).

Checks, frame by frame, that each frame is well-formed for its COB-ID (the table in
shared/design/canopen.md), and, SYNC period by SYNC period, that the master sent what a cyclic
synchronous cycle needs: with --nodes, exactly one RPDO1 (0x200 + id) per node in every period
between two SYNCs once the cyclic phase has begun. With a SYNC counter, its steps. Timing is
reported (period percentiles) but asserted only with --max-period-ms, since inside the emulated
guest timing means nothing.

With --format-only, only the candump line format is checked (for logs of tests that put
arbitrary frames on the bus).

Usage: candump.py LOG [--nodes 1-6] [--ignore-id 7FF]... [--max-period-ms N] [--format-only]
                      [--json]
Exit status 0 when the log passes, 1 with the first problem on the last line of stderr.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from dataclasses import dataclass

LINE = re.compile(
    r"^\((?P<ts>\d+\.\d{6})\) (?P<iface>\S+) (?P<id>[0-9A-F]{3}|[0-9A-F]{8})#"
    r"(?P<data>(?:[0-9A-F]{2}){0,8}|R[0-8]?)(?: [RT])?$"
)
# The optional " R" / " T" (received / transmitted) is how python-can's logger writes this format.

NMT_COMMANDS = {0x01, 0x02, 0x80, 0x81, 0x82}
HEARTBEAT_STATES = {0x00, 0x04, 0x05, 0x7F}
SYNC_ID = 0x080


@dataclass(frozen=True)
class Frame:
    line: int
    ts: float
    cob_id: int
    data: bytes


def parse_nodes(text: str) -> list[int]:
    """'1-6' or '1,3,5' or '2' -> node ids, each 1..127."""
    nodes: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        first, last = int(lo), int(hi or lo)
        nodes.extend(range(first, last + 1))
    for n in nodes:
        if not 1 <= n <= 127:
            raise argparse.ArgumentTypeError(f"node id {n} is outside 1..127")
    return nodes


def frame_problem(cob_id: int, data: bytes) -> str | None:
    """Why this frame is not a well-formed CANopen frame for its COB-ID, or None."""
    n = len(data)
    function, node = cob_id & 0x780, cob_id & 0x7F
    if cob_id == 0x000:
        if n != 2:
            return f"NMT with {n} bytes (needs 2: command, node)"
        if data[0] not in NMT_COMMANDS:
            return f"NMT command 0x{data[0]:02X} is not start/stop/pre-op/reset"
        if data[1] > 127:
            return f"NMT for node {data[1]} (0 = all, 1..127)"
        return None
    if cob_id == SYNC_ID:
        if n > 1:
            return f"SYNC with {n} bytes (0, or 1 for the counter)"
        if n == 1 and not 1 <= data[0] <= 240:
            return f"SYNC counter {data[0]} outside 1..240"
        return None
    if node == 0:
        return f"COB-ID 0x{cob_id:03X} names node 0"
    if function == 0x080:  # EMCY
        return None if n == 8 else f"EMCY from node {node} with {n} bytes (needs 8)"
    if 0x180 <= function <= 0x500:  # TPDO1-4 and RPDO1-4
        return None if n >= 1 else f"PDO 0x{cob_id:03X} with no data"
    if function in (0x580, 0x600):  # SDO response / request
        kind = "response" if function == 0x580 else "request"
        return None if n == 8 else f"SDO {kind} for node {node} with {n} bytes (needs 8)"
    if function == 0x700:
        if n != 1:
            return f"heartbeat of node {node} with {n} bytes (needs 1)"
        if data[0] not in HEARTBEAT_STATES:
            return f"heartbeat of node {node} with state 0x{data[0]:02X}"
        return None
    return f"COB-ID 0x{cob_id:03X} is no CANopen service this project uses"


def read_log(
    path: str, ignore: set[int], problems: list[str], canopen: bool = True
) -> list[Frame]:
    frames: list[Frame] = []
    with open(path, encoding="ascii", errors="replace") as f:
        for number, raw in enumerate(f, 1):
            text = raw.rstrip("\n")
            m = LINE.match(text)
            if not m:
                problems.append(f"line {number}: not a candump -l line: {text!r}")
                continue
            if len(m["id"]) == 8 and canopen:
                problems.append(f"line {number}: extended identifier {m['id']} on a CANopen bus")
                continue
            if m["data"].startswith("R") and canopen:
                problems.append(f"line {number}: remote frame {m['id']}#{m['data']}")
                continue
            cob_id = int(m["id"], 16)
            if cob_id in ignore:
                continue
            data = b"" if m["data"].startswith("R") else bytes.fromhex(m["data"])
            why = frame_problem(cob_id, data) if canopen else None
            if why:
                problems.append(f"line {number}: {text.split(' ')[2]}: {why}")
            frames.append(Frame(number, float(m["ts"]), cob_id, data))
    return frames


def check_sync_periods(frames: list[Frame], nodes: list[int], problems: list[str]) -> dict:
    syncs = [f for f in frames if f.cob_id == SYNC_ID]
    periods_ms = [(b.ts - a.ts) * 1e3 for a, b in zip(syncs, syncs[1:])]

    counters = [f for f in syncs if f.data]
    for a, b in zip(counters, counters[1:]):
        if b.data[0] != a.data[0] + 1 and b.data[0] != 1:
            problems.append(
                f"line {b.line}: SYNC counter {b.data[0]} after {a.data[0]} (line {a.line})"
            )

    checked = 0
    if nodes:
        # The cyclic phase begins with the first RPDO1; from there every period between two
        # SYNCs holds exactly one RPDO1 per node (sent before the SYNC that latches it).
        rpdo_ids = {0x200 + n: n for n in nodes}
        first_rpdo = next((f.line for f in frames if f.cob_id in rpdo_ids), None)
        if first_rpdo is None:
            problems.append(f"no RPDO1 for nodes {nodes} in the log")
        else:
            counts: dict[int, int] = {}
            previous_sync: Frame | None = None
            for f in frames:
                if f.line < first_rpdo:
                    continue
                if f.cob_id in rpdo_ids:
                    counts[rpdo_ids[f.cob_id]] = counts.get(rpdo_ids[f.cob_id], 0) + 1
                elif f.cob_id == SYNC_ID:
                    wrong = {n: counts.get(n, 0) for n in nodes if counts.get(n, 0) != 1}
                    if wrong:
                        since = f"line {previous_sync.line}" if previous_sync else "the start"
                        problems.append(
                            f"line {f.line}: SYNC period since {since} has RPDO1 counts "
                            + ", ".join(f"node {n}: {c}" for n, c in wrong.items())
                            + " (needs exactly 1 each)"
                        )
                    checked += 1
                    counts = {}
                    previous_sync = f

    summary = {"syncs": len(syncs), "periods_checked": checked}
    if periods_ms:
        ordered = sorted(periods_ms)
        summary["period_ms"] = {
            "min": round(ordered[0], 3),
            "p50": round(statistics.median(ordered), 3),
            "p99": round(ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))], 3),
            "max": round(ordered[-1], 3),
        }
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log")
    parser.add_argument("--nodes", type=parse_nodes, default=[], help="e.g. 1-6")
    parser.add_argument(
        "--ignore-id", action="append", default=[], type=lambda s: int(s, 16),
        help="hex COB-ID to leave out (a scenario's marker frames)",
    )
    parser.add_argument("--max-period-ms", type=float, help="fail on a longer SYNC period")
    parser.add_argument("--format-only", action="store_true", help="no CANopen rules")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = parser.parse_args(argv)

    problems: list[str] = []
    try:
        frames = read_log(args.log, set(args.ignore_id), problems, not args.format_only)
    except OSError as e:
        print(f"candump check: cannot read {args.log}: {e.strerror}", file=sys.stderr)
        return 1
    if not frames:
        problems.append(f"{args.log} holds no frame")
    summary = {"frames": len(frames)}
    if not args.format_only:
        summary.update(check_sync_periods(frames, args.nodes, problems))
    longest = summary.get("period_ms", {}).get("max")
    if args.max_period_ms is not None and longest is not None and longest > args.max_period_ms:
        problems.append(f"longest SYNC period {longest} ms exceeds {args.max_period_ms} ms")
    summary["problems"] = len(problems)

    print(json.dumps(summary) if args.json else
          " ".join(f"{k}={v}" for k, v in summary.items()))
    for p in problems[:50]:
        print(f"candump check: {p}", file=sys.stderr)
    if len(problems) > 50:
        print(f"candump check: ... {len(problems) - 50} more", file=sys.stderr)
    if problems:
        print(f"candump check failed: {problems[0]}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
