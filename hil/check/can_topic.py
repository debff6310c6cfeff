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
* merged, both sequences interleave the same way (same order of all frames) except where a
  drive's frame and a master's frame crossed in flight: each such crossing swaps two adjacent
  frames from different senders, counted and reported, and at most --max-crossings allowed.

Usage: can_topic.py LOG FILE [--max-crossings N]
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


def fmt(frame: tuple[int, bytes]) -> str:
    return f"{frame[0]:03X}#{frame[1].hex().upper()}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log")
    p.add_argument("file")
    p.add_argument("--max-crossings", type=int, default=50)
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
    window = []
    for name, mine, theirs in (("master (tx)", tx, log_master), ("drives (rx)", rx, log_drives)):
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
        window.append((theirs[at][0], theirs[at + len(mine) - 1][0]))
        print(f"{name}: {len(mine)} frames, the same and in the same order as the log's "
              f"{at + 1}..{at + len(mine)} of {len(theirs)}")
    if not problems:
        # Merged order over the overlap: the log's frames in the window vs the topic's order.
        lo, hi = max(w[0] for w in window), min(w[1] for w in window)
        in_log = log[lo:hi + 1]
        topic_frames = [(i, d) for _, i, d in topic]
        at = find_run(topic_frames, in_log[:1]) if in_log else None
        crossings = 0
        if in_log and at is not None:
            mine = topic_frames[at:at + len(in_log) + 8]
            # Count adjacent swaps (bubble distance) between the two orders on the overlap.
            ours = list(mine[:len(in_log)])
            for k, f in enumerate(in_log):
                if k < len(ours) and ours[k] == f:
                    continue
                # Find f a little later in ours and bubble it here: one swap per frame passed.
                try:
                    m = ours.index(f, k)
                except ValueError:
                    problems.append(f"frame {fmt(f)} of the log's overlap is not in the topic there")
                    break
                if sender_is_master(f[0]) == all(sender_is_master(g[0]) for g in ours[k:m]):
                    problems.append(f"frames from one sender reordered at {fmt(f)}")
                    break
                crossings += m - k
                ours.insert(k, ours.pop(m))
            print(f"overlap: {len(in_log)} frames of both senders; {crossings} crossing(s) in "
                  f"flight between master and drive frames")
            if crossings > a.max_crossings:
                problems.append(f"{crossings} crossings in the merged order, more than "
                                f"--max-crossings {a.max_crossings}")
    for problem in problems:
        print(f"can topic check failed: {problem}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
