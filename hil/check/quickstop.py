#!/usr/bin/env python3
"""Host-side check that the daemon quick-stopped every drive, and how fast, from the bus log.

The trigger is either the first EMCY with a non-zero error code from --node (``--emcy``) or the
last heartbeat of --node (``--heartbeat-lost``, a drive whose producer stopped). From there,
counting SYNC periods on the bus (a period starts at a SYNC):

* every drive's TPDO1 statusword must leave "operation enabled" for "quick stop active"
  (statusword & 0x6F == 0x07), or, for the drive that faulted, "fault reaction active" /
  "fault" (& 0x4F == 0x0F / 0x08), within --within periods of the trigger (EMCY);
* with --heartbeat-lost and --consumer-ms T, the daemon's first quick-stop command (an RPDO1
  controlword with quick stop, & 0x86 == 0x02, or disable voltage, & 0x82 == 0) must come no
  earlier than T - one period after the last heartbeat (a lost heartbeat is not declared while
  the producer still had time) and no later than T plus --within of the periods actually run
  on the bus (the largest SYNC period around it), and every drive must then be in quick stop
  within --within periods of that command.

With --emcy and --mcap FILE (the daemon's recording), the daemon's own reaction is measured on
its /cannula/can topic, which holds frames in the order its loop read and sent them: from the
EMCY it read, its first quick-stop command to every drive must go out within --within cycles
(SYNCs it sent). The drives' answers on the bus must then come within --report-within SYNC
periods (default: --within): inside the emulated guest the simulated drives answer several
SYNCs late, which is the emulation's lag, not the daemon's, so the guest scenario gives more.

Usage: quickstop.py LOG --node N (--emcy [--mcap FILE] | --heartbeat-lost --consumer-ms T
                    --period-ms P) [--nodes 1-6] [--within 2] [--report-within K]
Exit status 0 when it holds, 1 with the problem on the last line of stderr.
"""

from __future__ import annotations

import argparse
import re
import sys

LINE = re.compile(r"^\((\d+\.\d{6})\) \S+ ([0-9A-F]{3})#([0-9A-F]*)(?: [RT])?$")
SYNC = 0x080


def read(path: str) -> list[tuple[float, int, bytes]]:
    frames = []
    with open(path, encoding="ascii", errors="replace") as f:
        for line in f:
            m = LINE.match(line.rstrip("\n"))
            if m:
                frames.append((float(m[1]), int(m[2], 16), bytes.fromhex(m[3])))
    return frames


def nodes_arg(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def quick_stopped(sw: int, faulted: bool) -> bool:
    if faulted:
        return sw & 0x4F in (0x0F, 0x08)
    return sw & 0x6F == 0x07


def quick_stop_command(cw: int) -> bool:
    return cw & 0x86 == 0x02 or cw & 0x82 == 0


def every_drive_stopped(frames, start: int, nodes, faulted: int | None, within: int,
                        problems: list[str]) -> int | None:
    """Index of the SYNC period (1-based, after frames[start]) by which every drive reported
    quick stop; None (with a problem) when some did not within `within` periods."""
    periods = 0
    stopped: dict[int, int] = {}
    for _, cob, data in frames[start + 1:]:
        if cob == SYNC:
            periods += 1
            if periods > within:
                break
            continue
        n = cob - 0x180
        if n in nodes and n not in stopped and len(data) >= 2:
            sw = int.from_bytes(data[:2], "little")
            if quick_stopped(sw, n == faulted):
                stopped[n] = periods
    missing = [n for n in nodes if n not in stopped]
    if missing:
        problems.append(f"drive(s) {missing} not in quick stop within {within} SYNC periods "
                        f"of the trigger")
        return None
    return max(stopped.values())


def daemon_reaction(path: str, node: int, nodes, problems: list[str]) -> int | None:
    """SYNCs the daemon sent between reading node's EMCY and commanding quick stop to every
    drive (the faulted one: disable voltage or quick stop), from its /cannula/can topic."""
    import json

    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        rows = [json.loads(m.data) for _s, _c, m in
                reader.iter_messages(topics=["/cannula/can"], log_time_order=False)]
    start = next((i for i, r in enumerate(rows) if r["direction"] == "rx"
                  and r["id"] == 0x80 + node and len(r["data"]) == 8 and r["data"][:2] != [0, 0]),
                 None)
    if start is None:
        problems.append(f"no EMCY from node {node} in {path}'s /cannula/can")
        return None
    syncs, commanded = 0, set()
    for r in rows[start + 1:]:
        if r["direction"] != "tx":
            continue
        if r["id"] == SYNC:
            syncs += 1
        n = r["id"] - 0x200
        if n in nodes and len(r["data"]) >= 2:
            cw = r["data"][0] | r["data"][1] << 8
            if quick_stop_command(cw):
                commanded.add(n)
            if len(commanded) == len(nodes):
                return syncs
    problems.append(f"the daemon never commanded quick stop to drive(s) "
                    f"{sorted(set(nodes) - commanded)} after the EMCY")
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log")
    p.add_argument("--node", type=int, required=True)
    p.add_argument("--nodes", type=nodes_arg, default=nodes_arg("1-6"))
    p.add_argument("--within", type=int, default=2)
    p.add_argument("--report-within", type=int)
    p.add_argument("--mcap")
    kind = p.add_mutually_exclusive_group(required=True)
    kind.add_argument("--emcy", action="store_true")
    kind.add_argument("--heartbeat-lost", action="store_true")
    p.add_argument("--consumer-ms", type=float)
    p.add_argument("--period-ms", type=float)
    a = p.parse_args(argv)
    frames = read(a.log)
    problems: list[str] = []

    if a.emcy:
        trigger = next((i for i, (_, cob, d) in enumerate(frames)
                        if cob == 0x80 + a.node and len(d) == 8 and d[:2] != b"\0\0"), None)
        if trigger is None:
            problems.append(f"no EMCY with an error code from node {a.node} in {a.log}")
        else:
            code = int.from_bytes(frames[trigger][2][:2], "little")
            if a.mcap:
                reaction = daemon_reaction(a.mcap, a.node, a.nodes, problems)
                if reaction is not None:
                    print(f"the daemon commanded quick stop to every drive {reaction} cycle(s) "
                          f"after it read the EMCY")
                    if reaction > a.within:
                        problems.append(f"the daemon commanded quick stop {reaction} cycles "
                                        f"after reading the EMCY, more than {a.within}")
            took = every_drive_stopped(frames, trigger, a.nodes, a.node,
                                       a.report_within or a.within, problems)
            if took is not None:
                print(f"EMCY 0x{code:04X} from node {a.node}: every drive in quick stop "
                      f"(node {a.node} in fault) {took} SYNC period(s) after it")
    else:
        if a.consumer_ms is None or a.period_ms is None:
            p.error("--heartbeat-lost needs --consumer-ms and --period-ms")
        beats = [i for i, (_, cob, _) in enumerate(frames) if cob == 0x700 + a.node]
        command = None
        if beats:
            command = next((i for i in range(beats[-1] + 1, len(frames))
                            if frames[i][1] - 0x200 in a.nodes and len(frames[i][2]) >= 2
                            and quick_stop_command(int.from_bytes(frames[i][2][:2], "little"))),
                           None)
        if not beats:
            problems.append(f"no heartbeat from node {a.node} in {a.log}")
        elif command is None:
            problems.append(f"no quick-stop command after node {a.node}'s last heartbeat")
        else:
            last = frames[beats[-1]][0]
            delay_ms = (frames[command][0] - last) * 1000
            syncs = [t for t, cob, _ in frames if cob == SYNC]
            near = [b - s for s, b in zip(syncs, syncs[1:]) if last - 1 <= s <= frames[command][0] + 1]
            slowest_ms = max(near, default=a.period_ms / 1000) * 1000
            earliest = a.consumer_ms - a.period_ms
            latest = a.consumer_ms + a.within * max(a.period_ms, slowest_ms)
            print(f"node {a.node}: last heartbeat at {last:.6f}, quick-stop command "
                  f"{delay_ms:.1f} ms later (consumer time {a.consumer_ms:g} ms, accepted "
                  f"{earliest:g}..{latest:.1f} ms; slowest SYNC period around it "
                  f"{slowest_ms:.1f} ms)")
            if delay_ms < earliest:
                problems.append(f"heartbeat loss declared {delay_ms:.1f} ms after the last "
                                f"heartbeat, before the consumer time {a.consumer_ms:g} ms")
            elif delay_ms > latest:
                problems.append(f"heartbeat loss detected {delay_ms:.1f} ms after the last "
                                f"heartbeat, later than {latest:.1f} ms")
            took = every_drive_stopped(frames, command, a.nodes, None, a.within, problems)
            if took is not None:
                print(f"every drive in quick stop {took} SYNC period(s) after the command")

    for problem in problems:
        print(f"quickstop check failed: {problem}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
