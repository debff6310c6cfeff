#!/usr/bin/env python3
"""Independent check of a cannula MCAP recording with PyPI `mcap` and `jsonschema`.

Usage: check_mcap.py FILE.mcap [--expect-states N] [--partial]

Checks that the file is indexed (or, with --partial, readable linearly), that every channel
carries JSON with a JSON Schema, that Foxglove topics use Foxglove's schema names, that every
message validates against the schema embedded in the file, that per-channel sequence numbers
run 1, 2, 3, ... and that state cycles increase, each jump at least the `missed_cycles` the loop
recorded (periods it skipped), and exactly that when the recorder reports no drops, and that the metadata hold the program version and the configuration text.
Exits 1 with the list of problems, 0 with a per-topic summary.
"""

import argparse
import json
import sys
from collections import defaultdict

import jsonschema
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader

WELL_KNOWN = {
    "/cannula/state": "cannula.State",
    "/cannula/can": "cannula.CanFrame",
    "/cannula/command": "cannula.Command",
    "/cannula/events": "foxglove.Log",
    "/cannula/tf": "foxglove.FrameTransforms",
    "/cannula/backbone": "foxglove.SceneUpdate",
    "/cannula/recorder": "cannula.RecorderStats",
}


def read_messages(reader, args, problems, validators, counts, last_seq, cycles, stats):
    """Validates every message in file order (sequence numbers follow the writer's order,
    while log times on different topics may interleave)."""
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        topic = channel.topic
        counts[topic] += 1
        if channel.message_encoding != "json":
            problems.append(f"{topic}: message encoding {channel.message_encoding!r}")
        if schema is None or schema.encoding != "jsonschema":
            problems.append(f"{topic}: schema missing or not jsonschema")
            continue
        want = WELL_KNOWN.get(topic)
        if want is None:
            problems.append(f"unexpected topic {topic}")
        elif schema.name != want:
            problems.append(f"{topic}: schema {schema.name!r}, expected {want!r}")
        if schema.id not in validators:
            doc = json.loads(schema.data)
            cls = jsonschema.validators.validator_for(doc)
            cls.check_schema(doc)
            validators[schema.id] = cls(doc)
        try:
            value = json.loads(message.data)
        except ValueError as e:
            problems.append(f"{topic} seq {message.sequence}: not JSON: {e}")
            continue
        errors = list(validators[schema.id].iter_errors(value))
        for e in errors[:3]:
            path = "/".join(str(p) for p in e.absolute_path)
            problems.append(f"{topic} seq {message.sequence}: {path}: {e.message}")
        prev = last_seq.get(channel.id, 0)
        if message.sequence != prev + 1:
            problems.append(f"{topic}: sequence {message.sequence} after {prev}")
        last_seq[channel.id] = message.sequence
        if topic == "/cannula/state":
            cycles.append((value.get("cycle"), value.get("missed_cycles")))
        if topic == "/cannula/recorder":
            stats.append(value)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("file")
    ap.add_argument("--expect-states", type=int)
    ap.add_argument("--partial", action="store_true", help="no summary expected")
    args = ap.parse_args()

    problems = []
    validators = {}
    counts = defaultdict(int)
    last_seq = {}
    cycles = []
    stats = []

    with open(args.file, "rb") as f:
        reader = NonSeekingReader(f) if args.partial else make_reader(f)
        if not args.partial:
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                problems.append("no summary or statistics")
        try:
            read_messages(reader, args, problems, validators, counts, last_seq, cycles, stats)
        except EndOfFile:
            if not args.partial:
                raise
            print(f"(partial file: it ends mid-record after {sum(counts.values())} messages)")
        last_stats = stats[-1] if stats else None
        metadata = {}
        if not args.partial:
            for item in reader.iter_metadata():
                metadata[item.name] = item.metadata
            if "version" not in metadata.get("cannula", {}):
                problems.append("metadata 'cannula' lacks the program version")
            if "text" not in metadata.get("cannula.config", {}):
                problems.append("metadata 'cannula.config' lacks the configuration text")

    if any(b <= a for (a, _), (b, _) in zip(cycles, cycles[1:])):
        problems.append("state cycles do not increase")
    no_drops = last_stats is not None and last_stats.get("state_dropped") == 0
    for (a, _), (b, missed) in zip(cycles, cycles[1:]):
        if not isinstance(missed, int):
            problems.append(f"state cycle {b} has no missed_cycles")
            break
        jump = b - a - 1
        if jump < missed:
            problems.append(f"state cycle {b} after {a}: {missed} missed cycles recorded")
            break
        if no_drops and jump != missed:
            problems.append(
                f"no drops reported but state cycle {b} follows {a} with {missed} missed cycles"
            )
            break
    if args.expect_states is not None and counts["/cannula/state"] != args.expect_states:
        problems.append(f"{counts['/cannula/state']} states, expected {args.expect_states}")

    for p in problems[:50]:
        print("PROBLEM:", p)
    if problems:
        print(f"{len(problems)} problems in {args.file}")
        return 1
    for topic in sorted(counts):
        print(f"{topic:<22} {counts[topic]:>8} messages valid")
    print(f"OK {args.file}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
