#!/usr/bin/env python3
"""Host-side check that a bus log and the daemon's /cannula/can topic hold the same frames.

LOG is a candump-format log of the whole bus by an independent reader (python-can's logger on
the UDP bus, or candump); FILE is the daemon's MCAP, read with PyPI `mcap`. The daemon records
the frames it sends ("tx") and receives ("rx") on /cannula/can. Over the time both cover:

* the frames the master sends (NMT, SYNC, RPDOs, SDO requests, its heartbeat: ids 000, 080,
  200-57F, 600-67F, 77F) are, in order and byte for byte, one unbroken run of the log's frames
  of those kinds, and the daemon's recorded tx frames are exactly that run;
* the same for the frames the drives send (EMCY 081-0FF, TPDOs 180-4FF, SDO responses
  580-5FF, heartbeats 700-77E) against the daemon's rx frames;
* merged, both sequences interleave the same way except where a drive's frame and the master's
  crossed in flight (the daemon reads what arrived during its own transmit burst at its next
  read): the crossed pairs are counted, and no frame may cross more than --max-crossed frames
  of the other sender (default 12, about one cycle's: six RPDO1s, SYNC and a heartbeat from
  the master; six TPDO1s and six heartbeats from the drives).

Usage: can_topic.py LOG FILE [--max-crossed N]
Exit status 0 when they agree, 1 naming the first difference.
"""

from __future__ import annotations

import argparse
import json
import re
import sys

from mcap.reader import make_reader

LINE = re.compile(r"^\((\d+\.\d{6})\) \S+ ([0-9A-F]{3})#([0-9A-F]*)(?: [RT])?$")


def is_tpdo(cob_id: int) -> bool:
    # TPDO1-4 of nodes 1-127: 0x181-0x1FF, 0x281-0x2FF, 0x381-0x3FF, 0x481-0x4FF.
    return (cob_id & 0x7F) != 0 and (cob_id & 0x780) in (0x180, 0x280, 0x380, 0x480)


def is_rpdo(cob_id: int) -> bool:
    # RPDO1-4: 0x201-0x27F, 0x301-0x37F, 0x401-0x47F, 0x501-0x57F.
    return (cob_id & 0x7F) != 0 and (cob_id & 0x780) in (0x200, 0x300, 0x400, 0x500)


def sender_is_master(cob_id: int) -> bool:
    return cob_id in (0x000, 0x080, 0x77F) or is_rpdo(cob_id) or 0x601 <= cob_id <= 0x67F


def read_log(path: str) -> list[tuple[int, bytes]]:
    out = []
    with open(path, encoding="ascii", errors="replace") as f:
        for line in f:
            m = LINE.match(line.rstrip("\n"))
            if m:
                out.append((int(m[2], 16), bytes.fromhex(m[3])))
    return out


def read_topic(path: str) -> list[tuple[str, int, bytes]]:
    rows = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _s, _c, m in reader.iter_messages(topics=["/cannula/can"], log_time_order=False):
            d = json.loads(m.data)
            rows.append((d["direction"], int(d["id"]), bytes(d["data"])))
    return rows


def find_run(haystack: list, needle: list) -> int | None:
    """Index where `needle` occurs as an unbroken run in `haystack`, else None."""
    if not needle:
        return None
    first = needle[0]
    for i in range(len(haystack) - len(needle) + 1):
        if haystack[i] == first and haystack[i:i + len(needle)] == needle:
            return i
    return None


def inversions(seq: list[int]) -> int:
    """Pairs out of order (merge sort count)."""
    if len(seq) < 2:
        return 0
    mid = len(seq) // 2
    left, right = seq[:mid], seq[mid:]
    count = inversions(left) + inversions(right)
    left.sort()
    right.sort()
    j = 0
    for x in left:
        while j < len(right) and right[j] < x:
            j += 1
        count += j
    return count


def fmt(frame: tuple[int, bytes]) -> str:
    return f"{frame[0]:03X}#{frame[1].hex().upper()}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log")
    p.add_argument("file")
    p.add_argument("--max-crossed", type=int, default=12,
                   help="frames of the other sender one frame may cross (about one cycle's)")
    a = p.parse_args(argv)
    log = read_log(a.log)
    topic = read_topic(a.file)
    problems = []

    # The same frame can only be told apart by position; compare sequences, not sets.
    tx = [(i, d) for direction, i, d in topic if direction == "tx"]
    rx = [(i, d) for direction, i, d in topic if direction == "rx"]
    wrong_dir = [fmt(f) for f in tx if not sender_is_master(f[0])][:3] + \
        [fmt(f) for f in rx if sender_is_master(f[0])][:3]
    if wrong_dir:
        problems.append(f"/cannula/can frames recorded in the wrong direction: {wrong_dir}")
    log_master = [(k, f) for k, f in enumerate(log) if sender_is_master(f[0])]
    log_drives = [(k, f) for k, f in enumerate(log) if not sender_is_master(f[0])]
    # Where each of the daemon's frames is in the log: per sender, an unbroken run.
    position: dict[str, list[int]] = {}
    for name, direction, mine, theirs in (("master (tx)", "tx", tx, log_master),
                                          ("drives (rx)", "rx", rx, log_drives)):
        at = find_run([f for _, f in theirs], mine)
        if at is None:
            # Name the first frame where they part, from the best alignment at the start.
            seq = [f for _, f in theirs]
            start = seq.index(mine[0]) if mine and mine[0] in seq else 0
            k = next((j for j, f in enumerate(mine) if start + j >= len(seq) or seq[start + j] != f),
                     len(mine))
            problems.append(
                f"the daemon's {name} frames are not an unbroken run of the log's: frame {k} of "
                f"{len(mine)} is {fmt(mine[k]) if k < len(mine) else 'missing'}, the log has "
                f"{fmt(seq[start + k]) if start + k < len(seq) else 'nothing'} there")
            continue
        position[direction] = [theirs[at + k][0] for k in range(len(mine))]
        print(f"{name}: {len(mine)} frames, the same and in the same order as the log's "
              f"{at + 1}..{at + len(mine)} of {len(theirs)}")
    if not problems:
        # Merged order: the log positions of the topic's frames, in the topic's order. Equal
        # orders give an increasing sequence; each crossing in flight is one inversion.
        cursor = {"tx": iter(position["tx"]), "rx": iter(position["rx"])}
        merged = [next(cursor[direction]) for direction, _, _ in topic]
        crossings = inversions(merged)
        # The most frames of the other sender that one frame was crossed by: for a frame at
        # log position p, the other sender's frames before it in the topic but after it in the
        # log (per-sender order holds, so that is a count of positions).
        import bisect
        others = {"tx": position["rx"], "rx": position["tx"]}
        seen = {"tx": 0, "rx": 0}
        worst = {"tx": 0, "rx": 0}
        for (direction, _, _), log_at in zip(topic, merged):
            other = "rx" if direction == "tx" else "tx"
            crossed = seen[other] - bisect.bisect_left(others[direction], log_at, 0, seen[other])
            worst[direction] = max(worst[direction], crossed)
            seen[direction] += 1
        print(f"merged: {len(merged)} frames of both senders; {crossings} pair(s) crossed in "
              f"flight; at most {worst['rx']} master frame(s) crossed by one drive frame, "
              f"{worst['tx']} drive frame(s) by one master frame")
        farthest = max(worst.values())
        if farthest > a.max_crossed:
            problems.append(f"one frame crossed {farthest} frames of the other sender in the "
                            f"merged order, more than --max-crossed {a.max_crossed} (a cycle's)")
    for problem in problems:
        print(f"can topic check failed: {problem}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
