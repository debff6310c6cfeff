#!/usr/bin/env python3
"""Host-side check of a daemon recording with an independent MCAP reader (PyPI `mcap`).

Checks that the file reads (indexed, through its summary; or linearly with --partial for a
`.mcap.partial` left by a crash), that the state topic (default /cannula/state) holds one message
per control cycle: per-channel sequence numbers without gaps or repeats, log times never going
back, and, when messages are JSON objects with an integer `cycle` field, cycles that step by one.
With --cycles N the count must be N; with --syncs LOG it must equal the number of SYNC frames in
that candump log within --tolerance (the first and last cycles may fall outside the recording).

The daemon's loop skips the periods it missed rather than bursting (src/control/rt.rs), so under
load its `cycle` numbers jump; --skipped-cycles-ok accepts such jumps (counting them) while
still requiring every executed cycle's state, in order: each state says how many periods the
loop skipped before it (`missed_cycles`), and a jump that is not exactly that is a lost record.
Recordings without the field accept any forward jump. With --since-first-state, only SYNCs at
or after the first state message's log time count (the daemon's bring-up sends SYNCs before its
loop starts; the guest's candump and the daemon share one clock); with --until-last-state, only
SYNCs up to the last one's (its shutdown disables the drives over SYNC cycles of its own, more
of them when the drives answer late).

Usage: mcap_state.py FILE [--topic T] [--partial] [--skipped-cycles-ok]
                        [--cycles N | --syncs LOG [--since-first-state] [--until-last-state]
                         [--tolerance K]]
Exit status 0 when the file passes, 1 with the first problem on the last line of stderr.
"""

from __future__ import annotations

import argparse
import json
import re
import sys

try:
    from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
    from mcap.reader import NonSeekingReader, make_reader
except ImportError:  # pragma: no cover - reported to the caller
    print("mcap check: the PyPI package 'mcap' is not installed (hil/run installs it "
          "into hil/cache/venv)", file=sys.stderr)
    sys.exit(1)

SYNC_LINE = re.compile(r"^\((\d+)\.(\d{6})\) \S+ 080#(?:[0-9A-F]{2})?(?: [RT])?$")


def count_syncs(path: str, since_ns: int | None = None, until_ns: int | None = None) -> int:
    count = 0
    with open(path, encoding="ascii", errors="replace") as f:
        for line in f:
            m = SYNC_LINE.match(line.rstrip("\n"))
            if not m:
                continue
            t = int(m[1]) * 10**9 + int(m[2]) * 1000
            if (since_ns is None or t >= since_ns) and (until_ns is None or t <= until_ns):
                count += 1
    return count


def read_state(
    path: str, topic: str, partial: bool, problems: list[str], skips_ok: bool = False
) -> dict:
    with open(path, "rb") as f:
        if partial:
            reader = NonSeekingReader(f, validate_crcs=True)
        else:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None:
                problems.append(f"{path} has no summary (unfinished? use --partial)")
                return {"messages": 0}
            topics = {c.topic for c in summary.channels.values()}
            if topic not in topics:
                problems.append(f"no channel {topic} in {path} (has: {sorted(topics)})")
                return {"messages": 0}

        count = 0
        last_seq: dict[int, int] = {}
        last_time = None
        last_cycle = None
        first_time = None
        skipped = 0
        truncated = False
        # File order, not the reader's log-time sort: the order written is what is checked.
        messages = reader.iter_messages(topics=[topic], log_time_order=False)
        while True:
            try:
                _schema, channel, message = next(messages)
            except StopIteration:
                break
            except (EndOfFile, RecordLengthLimitExceeded):
                if not partial:
                    raise
                # A crash leaves no footer: what the complete chunks hold is what survived. The
                # chunk being written when it came may still have its length placeholder
                # (all ones), which the reader sees as an oversized record.
                truncated = True
                break
            count += 1
            previous = last_seq.get(channel.id)
            if previous is not None and message.sequence != previous + 1:
                problems.append(
                    f"{topic}: sequence {message.sequence} after {previous} "
                    f"({'gap' if message.sequence > previous else 'repeat or reorder'})"
                )
            last_seq[channel.id] = message.sequence
            if last_time is not None and message.log_time < last_time:
                problems.append(f"{topic}: log_time {message.log_time} before {last_time}")
            last_time = message.log_time
            if first_time is None:
                first_time = message.log_time
            if channel.message_encoding == "json":
                try:
                    body = json.loads(message.data)
                except ValueError as e:
                    problems.append(f"{topic}: message {message.sequence} is not JSON: {e}")
                    continue
                cycle = body.get("cycle") if isinstance(body, dict) else None
                missed = body.get("missed_cycles") if isinstance(body, dict) else None
                if isinstance(cycle, int):
                    if last_cycle is not None and cycle != last_cycle + 1:
                        jump = cycle - last_cycle - 1
                        if skips_ok and jump > 0 and missed in (None, jump):
                            skipped += jump
                        elif skips_ok and jump > 0:
                            problems.append(
                                f"{topic}: cycle {cycle} after {last_cycle} but the loop "
                                f"skipped {missed}: {jump - missed} states lost"
                            )
                        else:
                            problems.append(f"{topic}: cycle {cycle} after {last_cycle}")
                    last_cycle = cycle
    result = {"messages": count, "first_log_time": first_time, "last_log_time": last_time}
    if skips_ok:
        result["skipped_cycles"] = skipped
    if partial:
        result["truncated"] = truncated
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file")
    parser.add_argument("--topic", default="/cannula/state")
    parser.add_argument("--partial", action="store_true", help="read linearly, no summary")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--cycles", type=int, help="exact number of cycles expected")
    group.add_argument("--syncs", metavar="LOG", help="candump log whose SYNCs count the cycles")
    parser.add_argument("--tolerance", type=int, default=2, help="allowed difference to --syncs")
    parser.add_argument("--since-first-state", action="store_true",
                        help="count only SYNCs from the first state message's log time on")
    parser.add_argument("--until-last-state", action="store_true",
                        help="count only SYNCs up to the last state message's log time")
    parser.add_argument("--skipped-cycles-ok", action="store_true",
                        help="accept cycle numbers that jump forward (missed periods)")
    args = parser.parse_args(argv)

    problems: list[str] = []
    try:
        summary = read_state(args.file, args.topic, args.partial, problems,
                             args.skipped_cycles_ok)
    except OSError as e:
        problems.append(f"cannot read {args.file}: {e.strerror}")
        summary = {"messages": 0}
    except Exception as e:  # the reader's own errors: a corrupt file is a finding, not a crash
        problems.append(f"{args.file} is not readable MCAP: {type(e).__name__}: {e}")
        summary = {"messages": 0}

    count = summary["messages"]
    if count == 0 and not problems:
        problems.append(f"no {args.topic} message in {args.file}")
    if args.cycles is not None and count != args.cycles:
        problems.append(f"{count} {args.topic} messages for {args.cycles} cycles")
    if args.syncs:
        since = summary.get("first_log_time") if args.since_first_state else None
        until = summary.get("last_log_time") if args.until_last_state else None
        try:
            syncs = count_syncs(args.syncs, since, until)
        except OSError as e:
            problems.append(f"cannot read {args.syncs}: {e.strerror}")
            syncs = count
        summary["syncs"] = syncs
        if abs(count - syncs) > args.tolerance:
            problems.append(
                f"{count} {args.topic} messages but {syncs} SYNCs on the bus "
                f"(tolerance {args.tolerance})"
            )
    summary.pop("first_log_time", None)
    summary.pop("last_log_time", None)
    summary["problems"] = len(problems)
    print(" ".join(f"{k}={v}" for k, v in summary.items()))
    for p in problems[:50]:
        print(f"mcap check: {p}", file=sys.stderr)
    if problems:
        print(f"mcap check failed: {problems[0]}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
