#!/usr/bin/env python3
"""Host-side check that a recording's /cannula/events hold given messages in a given order.

Each PATTERN is a regular expression searched in the events' `message` fields (JSON, read with
PyPI `mcap`); they must match distinct events in the order given, by log time (others may come
between).
Prints every event of level 4 (error) and above, for the log.

Usage: mcap_events.py FILE [--partial] PATTERN...
Exit status 0 when every pattern matched in order, 1 naming the first that did not.
"""

from __future__ import annotations

import argparse
import json
import re
import sys

from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader


def events(path: str, partial: bool) -> list[dict]:
    out = []
    with open(path, "rb") as f:
        reader = NonSeekingReader(f) if partial else make_reader(f)
        try:
            for _s, _c, m in reader.iter_messages(topics=["/cannula/events"],
                                                  log_time_order=False):
                out.append((m.log_time, json.loads(m.data)))
        except EndOfFile:
            if not partial:
                raise
    # Log-time order (stable): events from different threads reach the file out of order.
    out.sort(key=lambda e: e[0])
    return [e for _, e in out]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("file")
    p.add_argument("--partial", action="store_true")
    p.add_argument("patterns", nargs="+")
    a = p.parse_args(argv)
    try:
        found = events(a.file, a.partial)
    except Exception as e:  # a corrupt file is a finding
        print(f"events check failed: {a.file} is not readable MCAP: {e}", file=sys.stderr)
        return 1
    for e in found:
        if e.get("level", 0) >= 4:
            print(f"event: {e.get('name')}: {e.get('message')}")
    i = 0
    for pattern in a.patterns:
        rx = re.compile(pattern)
        while i < len(found) and not rx.search(str(found[i].get("message", ""))):
            i += 1
        if i == len(found):
            print(f"events check failed: no event matching {pattern!r} (in order) among the "
                  f"{len(found)} /cannula/events", file=sys.stderr)
            return 1
        i += 1
    print(f"{len(a.patterns)} expected events found in order among {len(found)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
