#!/usr/bin/env python3
"""Log every frame of a python-can bus with python-can's own logger, until SIGTERM or SIGINT.

An independent reader of the project's UDP multicast bus (python-can's `udp_multicast`
interface): `can.Logger` picks the format from the file name (`.log` is candump -l's format, which
hil/check/candump.py checks; `.asc`, `.blf`, `.csv` work too). Prints `ready` once it has joined
the bus, so a caller knows when to start sending; on SIGTERM it stops, flushes and closes the log.
Run it only inside hil/netns: outside a private namespace multicast leaves by the default route.

Usage: pycan_log.py OUTPUT [--interface udp_multicast] [--channel 239.74.163.2]
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

import can


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("output")
    parser.add_argument("--interface", default="udp_multicast")
    parser.add_argument("--channel", default="239.74.163.2")
    args = parser.parse_args(argv)

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    with can.Bus(interface=args.interface, channel=args.channel) as bus:
        logger = can.Logger(args.output)
        notifier = can.Notifier(bus, [logger], timeout=0.05)
        print("ready", flush=True)
        stop.wait()
        notifier.stop()
        logger.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
