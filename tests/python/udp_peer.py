#!/usr/bin/env python3
"""A python-can peer on the udp_multicast bus, for tests/netns/udp_python_can.sh.

Modes (all print one line per frame in cannula's `ID#DATA` notation and exit non-zero on failure):
  recv COUNT TIMEOUT        receive COUNT frames through python-can and print them
  send FRAME...             send frames (ID#DATA, IDs over 3 hex digits are sent as 29-bit)
  check-bytes COUNT TIMEOUT receive COUNT raw datagrams and check each is byte for byte what
                            python-can's pack_message produces for the message it decodes to
It prints "ready" on stderr once it has joined the group.
"""

import socket
import struct
import sys
import time

import can
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

GROUP = "239.74.163.2"
PORT = 43113


def notation(msg: can.Message) -> str:
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    if msg.is_remote_frame:
        return f"{ident}#R" + (str(msg.dlc) if msg.dlc else "")
    return f"{ident}#{msg.data.hex().upper()}"


def parse(text: str) -> can.Message:
    ident, data = text.split("#", 1)
    extended = len(ident) > 3
    if data.upper().startswith("R"):
        dlc = int(data[1:] or "0")
        return can.Message(arbitration_id=int(ident, 16), is_extended_id=extended,
                           is_remote_frame=True, dlc=dlc)
    return can.Message(arbitration_id=int(ident, 16), is_extended_id=extended,
                       data=bytes.fromhex(data.replace(".", "")))


def ready() -> None:
    print("ready", file=sys.stderr, flush=True)


def recv(count: int, timeout: float) -> int:
    bus = can.Bus(interface="udp_multicast", channel=GROUP, port=PORT)
    ready()
    deadline = time.monotonic() + timeout
    got = 0
    try:
        while got < count:
            left = deadline - time.monotonic()
            if left <= 0:
                print(f"python-can peer: timed out after {got} of {count} frames", file=sys.stderr)
                return 1
            msg = bus.recv(timeout=left)
            if msg is None:
                continue
            print(notation(msg), flush=True)
            got += 1
    finally:
        bus.shutdown()
    return 0


def send(frames: list) -> int:
    bus = can.Bus(interface="udp_multicast", channel=GROUP, port=PORT)
    ready()
    try:
        for text in frames:
            bus.send(parse(text))
    finally:
        bus.shutdown()
    return 0


def check_bytes(count: int, timeout: float) -> int:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    sock.bind(("", PORT))
    mreq = socket.inet_aton(GROUP) + struct.pack("@I", socket.INADDR_ANY)
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
    sock.settimeout(timeout)
    ready()
    for _ in range(count):
        try:
            datagram, sender = sock.recvfrom(4096)
        except socket.timeout:
            print("python check-bytes: timed out waiting for a datagram", file=sys.stderr)
            return 1
        msg = unpack_message(datagram, check=True)
        expected = pack_message(msg)
        if datagram != expected:
            print(f"MISMATCH {notation(msg)} from {sender}\n  got      {datagram.hex()}\n"
                  f"  python   {expected.hex()}", file=sys.stderr)
            return 1
        print(f"{notation(msg)} byte-exact", flush=True)
    return 0


def main(argv: list) -> int:
    if len(argv) >= 2 and argv[1] == "recv" and len(argv) == 4:
        return recv(int(argv[2]), float(argv[3]))
    if len(argv) >= 3 and argv[1] == "send":
        return send(argv[2:])
    if len(argv) == 4 and argv[1] == "check-bytes":
        return check_bytes(int(argv[2]), float(argv[3]))
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv))
