#!/usr/bin/env python3
"""Host-side check that the daemon quick-stopped every drive, and how fast, from the bus log.

The trigger is either the first EMCY with a non-zero error code from --node (``--emcy``) or the
last heartbeat of --node (``--heartbeat-lost``, a drive whose producer stopped).

* --heartbeat-lost with --consumer-ms T: the daemon's first quick-stop command (an RPDO1
  controlword with quick stop, & 0x86 == 0x02, or disable voltage, & 0x82 == 0) must come no
  earlier than T - one period after the last heartbeat (a lost heartbeat is not declared while
  the producer still had time) and no later than T plus --within of the periods actually run
  on the bus (the largest SYNC period around it).
* --emcy with --mcap FILE (the daemon's recording): the daemon's own reaction, on its
  /cannula/can topic, which holds frames in the order its loop read and sent them: from the
  EMCY it read, its quick-stop command to every drive must go out within --within cycles (SYNCs
  it sent). Without --mcap: the first quick-stop command within --within SYNCs of the EMCY on
  the bus.

Then, in both: the quick stop must reach every drive within --within SYNCs of the first such
command, and every drive's TPDO1 statusword must leave "operation enabled" for "quick stop
active" (& 0x6F == 0x07), or, for the drive that raised the EMCY, "fault reaction active" /
"fault" (& 0x4F == 0x0F / 0x08), by its answer to the --within-th SYNC after the command. That
is counted on the drive's own answers (each drive answers every SYNC with one TPDO1, in order),
not on bus periods: inside the emulated guest the simulated drives, starved, answer many SYNCs
late (27 seen), which is the emulation's lag, not the daemon's nor the drive's reaction; the
lag is printed.

Usage: quickstop.py LOG --node N (--emcy [--mcap FILE] | --heartbeat-lost --consumer-ms T
                    --period-ms P) [--nodes 1-6] [--within 2]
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


def answered_syncs(frames, node: int, since: int) -> list[tuple[int, int]]:
    """(bus index, number of the SYNC it answers) for each TPDO1 of `node` from frame `since`.

    A simulated drive (a real one too) answers every SYNC it reads with one TPDO1, in the
    order the SYNCs came, but a starved one answers late: on an emulated guest's bus its answer
    can follow several later SYNCs. Counting bus periods would charge that lag to the drive's
    reaction; counting the drive's own answers does not. The k-th TPDO1 answers SYNC a0 + k
    (SYNCs numbered from 0 in bus order). An answer cannot come before its SYNC, so a0 is at
    most min(SYNCs before the k-th answer - 1 - k); the largest such a0 is taken, which is the
    drive's least lagged moment in the window. A drive that never caught up there is judged
    on earlier answers than it really gave: stricter, never looser."""
    syncs_before, answers = 0, []
    for i, (_, cob, data) in enumerate(frames):
        if cob == SYNC:
            syncs_before += 1
        elif cob == 0x180 + node and i >= since and len(data) >= 2:
            answers.append((i, syncs_before))
    if not answers:
        return []
    a0 = min(before - 1 - k for k, (_, before) in enumerate(answers))
    return [(i, a0 + k) for k, (i, _) in enumerate(answers)]


def every_drive_commanded(frames, start: int, nodes, within: int,
                          problems: list[str]) -> int | None:
    """SYNCs on the bus between the first quick-stop command (frames[start]) and the one that
    reached the last of `nodes`; None, with a problem, beyond `within`."""
    syncs, commanded = 0, set()
    for _, cob, data in frames[start:]:
        if cob == SYNC:
            syncs += 1
            if syncs > within:
                break
        elif cob - 0x200 in nodes and len(data) >= 2 and quick_stop_command(
                int.from_bytes(data[:2], "little")):
            commanded.add(cob - 0x200)
            if len(commanded) == len(nodes):
                return syncs
    problems.append(f"quick stop not commanded to drive(s) {sorted(set(nodes) - commanded)} "
                    f"within {within} SYNCs of the first quick-stop command")
    return None


def every_drive_stopped(frames, start: int, nodes, faulted: int | None, within: int,
                        problems: list[str]) -> int | None:
    """The SYNC (1-based, counted from frames[start]) by whose answer every drive reported
    quick stop, counted on each drive's own answers from the trigger on (`answered_syncs`:
    earlier answers could hold a gap, a drive that was not operational, that would make the
    count looser); None, with a problem, when some drive had not by its answer to the
    `within`-th SYNC after the trigger. Prints how far each drive lagged behind the bus."""
    first_after = sum(1 for _, cob, _ in frames[:start + 1] if cob == SYNC)
    stopped: dict[int, int] = {}
    lags: dict[int, int] = {}
    for n in nodes:
        for i, answered in answered_syncs(frames, n, start + 1):
            lags.setdefault(n, max(first_after - 1 - answered, 0))
            period = answered - first_after + 1
            if period > within:
                break
            sw = int.from_bytes(frames[i][2][:2], "little")
            if quick_stopped(sw, n == faulted):
                stopped[n] = max(period, 0)
                break
    if lags:
        print("drives' answers behind the bus at the trigger, in SYNCs: "
              + ", ".join(f"node {n}: {lags[n]}" for n in sorted(lags)))
    missing = [n for n in nodes if n not in stopped]
    if missing:
        problems.append(f"drive(s) {missing} not in quick stop within {within} SYNC periods "
                        f"of the trigger (counted on their own answers to the SYNCs)")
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


def first_command(frames, after: int, nodes) -> int | None:
    """Bus index of the first quick-stop RPDO1 to one of `nodes` after frames[after]."""
    return next((i for i in range(after + 1, len(frames))
                 if frames[i][1] - 0x200 in nodes and len(frames[i][2]) >= 2
                 and quick_stop_command(int.from_bytes(frames[i][2][:2], "little"))), None)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log")
    p.add_argument("--node", type=int, required=True)
    p.add_argument("--nodes", type=nodes_arg, default=nodes_arg("1-6"))
    p.add_argument("--within", type=int, default=2)
    p.add_argument("--mcap")
    kind = p.add_mutually_exclusive_group(required=True)
    kind.add_argument("--emcy", action="store_true")
    kind.add_argument("--heartbeat-lost", action="store_true")
    p.add_argument("--consumer-ms", type=float)
    p.add_argument("--period-ms", type=float)
    a = p.parse_args(argv)
    frames = read(a.log)
    problems: list[str] = []
    command = None

    if a.emcy:
        trigger = next((i for i, (_, cob, d) in enumerate(frames)
                        if cob == 0x80 + a.node and len(d) == 8 and d[:2] != b"\0\0"), None)
        if trigger is None:
            problems.append(f"no EMCY with an error code from node {a.node} in {a.log}")
        else:
            code = int.from_bytes(frames[trigger][2][:2], "little")
            command = first_command(frames, trigger, a.nodes)
            if command is None:
                problems.append(f"no quick-stop command after node {a.node}'s EMCY")
            elif a.mcap:
                reaction = daemon_reaction(a.mcap, a.node, a.nodes, problems)
                if reaction is not None:
                    print(f"the daemon commanded quick stop to every drive {reaction} cycle(s) "
                          f"after it read the EMCY 0x{code:04X}")
                    if reaction > a.within:
                        problems.append(f"the daemon commanded quick stop {reaction} cycles "
                                        f"after reading the EMCY, more than {a.within}")
            else:
                syncs = sum(1 for _, cob, _ in frames[trigger:command] if cob == SYNC)
                print(f"the first quick-stop command came {syncs} SYNC(s) after the EMCY "
                      f"0x{code:04X} on the bus")
                if syncs > a.within:
                    problems.append(f"the first quick-stop command came {syncs} SYNCs after "
                                    f"the EMCY, more than {a.within}")
    else:
        if a.consumer_ms is None or a.period_ms is None:
            p.error("--heartbeat-lost needs --consumer-ms and --period-ms")
        beats = [i for i, (_, cob, _) in enumerate(frames) if cob == 0x700 + a.node]
        if beats:
            command = first_command(frames, beats[-1], a.nodes)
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

    if command is not None:
        commanded = every_drive_commanded(frames, command, a.nodes, a.within, problems)
        if commanded is not None:
            print(f"quick stop commanded to every drive {commanded} SYNC(s) after the first "
                  f"such command")
        took = every_drive_stopped(frames, command, a.nodes, a.node if a.emcy else None,
                                   a.within, problems)
        if took is not None:
            print(f"every drive in quick stop by its answer to SYNC {took} after the command")

    for problem in problems:
        print(f"quickstop check failed: {problem}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
