"""Self-tests of the daemon scenarios' host checks (quickstop.py, mcap_events.py,
can_topic.py): each must pass a good artefact and catch each kind of bad one. Run by hil/run
with the other self-tests: hil/cache/venv/bin/python -m unittest discover -s hil/check"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import tempfile
import unittest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import quickstop  # noqa: E402

try:
    from mcap.writer import Writer

    import can_topic
    import mcap_events
except (ImportError, SystemExit):
    Writer = None

NODES = range(1, 7)
OE, QSA, FAULT_REACTION = "3712", "1702", "1F02"  # statuswords, little-endian hex


def run(main, *args):
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        return main(list(args)), err.getvalue()


class Bus:
    """A candump-format log built cycle by cycle, 10 ms apart."""

    def __init__(self):
        self.lines, self.t = [], 1.0

    def frame(self, text, dt=0.0001):
        self.lines.append(f"({self.t:.6f}) vcan0 {text}")
        self.t += dt

    def cycle(self, cw="0F00", status=None, faulted=None, extra=()):
        for n in NODES:
            self.frame(f"{0x200 + n:03X}#{cw}00000000")
        self.frame("080#")
        for n in NODES:
            sw = (status or {}).get(n, OE)
            self.frame(f"{0x180 + n:03X}#{sw}00000000")
        for text in extra:
            self.frame(text)
        self.t += 0.01

    def write(self, case):
        f = tempfile.NamedTemporaryFile("w", suffix=".log", delete=False)
        f.write("\n".join(self.lines) + "\n")
        f.close()
        case.addCleanup(os.unlink, f.name)
        return f.name


class QuickStopCheck(unittest.TestCase):
    def emcy_bus(self, late_node=None):
        bus = Bus()
        for _ in range(5):
            bus.cycle()
        bus.cycle(extra=["083#1023030000000000"])  # EMCY 0x2310 from node 3 after a SYNC
        stopped = {n: QSA for n in NODES} | {3: FAULT_REACTION}
        for k in range(4):
            status = dict(stopped)
            if late_node and k < 3:
                status[late_node] = OE
            bus.cycle(cw="0200", status=status)
        return bus.write(self)

    def test_quick_stop_within_two_periods_passes(self):
        self.assertEqual(run(quickstop.main, self.emcy_bus(), "--node", "3", "--emcy")[0], 0)

    def test_a_drive_still_enabled_after_two_periods_is_named(self):
        status, err = run(quickstop.main, self.emcy_bus(late_node=5), "--node", "3", "--emcy")
        self.assertEqual(status, 1)
        self.assertIn("drive(s) [5] not in quick stop within 2", err)

    def lagging_heartbeat_bus(self, lag, reacts_on_answer=1, skip_node=None):
        """Node 5's heartbeat stops; the daemon commands quick stop at the consumer time (to
        every node but `skip_node`); the drives answer each SYNC `lag` SYNCs late, reporting
        quick stop from their answer to the `reacts_on_answer`-th SYNC after the command."""
        bus = Bus()
        answers = []  # statusword of each SYNC's answer, in SYNC order
        command_sync, last_beat = None, None
        for c in range(150):
            extra = ["705#05"] if c % 10 == 0 and c <= 50 else []
            stopping = last_beat is not None and c > 50 and bus.t - last_beat >= 0.305
            if stopping and command_sync is None:
                command_sync = c
            for n in NODES:
                cw = "0200" if stopping and n != skip_node else "0F00"
                bus.frame(f"{0x200 + n:03X}#{cw}00000000")
            bus.frame("080#")
            stopped = command_sync is not None and c - command_sync + 1 >= reacts_on_answer
            answers.append(QSA if stopped else OE)
            if c >= lag:
                for n in NODES:
                    bus.frame(f"{0x180 + n:03X}#{answers[c - lag]}00000000")
            for text in extra:
                bus.frame(text)
                last_beat = bus.t
            bus.t += 0.01
        for sw in answers[len(answers) - lag:]:  # the drives catch up once the bus is quiet
            for n in NODES:
                bus.frame(f"{0x180 + n:03X}#{sw}00000000")
        return bus.write(self)

    def test_drives_answering_late_are_judged_on_their_own_answers(self):
        for lag in (0, 1, 5, 27):
            path = self.lagging_heartbeat_bus(lag)
            status, err = run(quickstop.main, *self.heartbeat_args(path))
            self.assertEqual(status, 0, f"lag {lag}: {err}")

    def test_a_late_reaction_is_caught_whatever_the_lag(self):
        for lag in (0, 5, 27):
            path = self.lagging_heartbeat_bus(lag, reacts_on_answer=3)
            status, err = run(quickstop.main, *self.heartbeat_args(path))
            self.assertEqual(status, 1, f"lag {lag}")
            self.assertIn("not in quick stop within 2 SYNC periods", err)

    def test_a_drive_never_commanded_is_named(self):
        path = self.lagging_heartbeat_bus(3, skip_node=4)
        status, err = run(quickstop.main, *self.heartbeat_args(path))
        self.assertEqual(status, 1)
        self.assertIn("quick stop not commanded to drive(s) [4]", err)

    def test_no_emcy_is_caught(self):
        bus = Bus()
        for _ in range(5):
            bus.cycle()
        status, err = run(quickstop.main, bus.write(self), "--node", "3", "--emcy")
        self.assertIn("no EMCY with an error code from node 3", err)

    def heartbeat_bus(self, detect_after_s):
        bus = Bus()
        last_beat = None
        # 10 ms cycles; node 5 beats every 100 ms until 0.5 s in, then stops.
        for c in range(150):
            extra = []
            if c % 10 == 0 and c <= 50:
                extra.append("705#05")
                last_beat = bus.t
            stopping = last_beat is not None and c > 50 and bus.t - last_beat >= detect_after_s
            bus.cycle(cw="0200" if stopping else "0F00",
                      status={n: QSA for n in NODES} if stopping else None, extra=extra)
        return bus.write(self)

    def heartbeat_args(self, path):
        return (path, "--node", "5", "--heartbeat-lost", "--consumer-ms", "300",
                "--period-ms", "10")

    def test_heartbeat_loss_detected_at_the_consumer_time_passes(self):
        self.assertEqual(run(quickstop.main, *self.heartbeat_args(self.heartbeat_bus(0.305)))[0], 0)

    def test_heartbeat_loss_declared_early_or_late_is_caught(self):
        early = run(quickstop.main, *self.heartbeat_args(self.heartbeat_bus(0.15)))
        self.assertIn("before the consumer time", early[1])
        late = run(quickstop.main, *self.heartbeat_args(self.heartbeat_bus(0.6)))
        self.assertIn("later than", late[1])


@unittest.skipIf(Writer is None, "PyPI mcap is not installed")
class McapChecks(unittest.TestCase):
    def write(self, events=(), frames=()):
        fd, path = tempfile.mkstemp(suffix=".mcap")
        self.addCleanup(os.unlink, path)
        with os.fdopen(fd, "wb") as f:
            w = Writer(f, chunk_size=512)
            w.start()
            schema = w.register_schema("x", "jsonschema", b'{"type":"object"}')
            ev = w.register_channel("/cannula/events", "json", schema)
            can = w.register_channel("/cannula/can", "json", schema)
            for i, (t, message) in enumerate(events):
                w.add_message(ev, t, json.dumps({"level": 4, "name": "control",
                                                 "message": message}).encode(), t, sequence=i)
            for i, (direction, cob, data) in enumerate(frames):
                t = 1000 + i
                w.add_message(can, t, json.dumps({"direction": direction, "id": cob,
                                                  "len": len(data), "data": list(data)}).encode(),
                              t, sequence=i)
            w.finish()
        return path

    def test_events_in_log_time_order_pass_and_wrong_order_or_missing_fail(self):
        # Written out of log-time order, as two threads would.
        path = self.write(events=[(20, "fault: quick stop"), (10, "EMCY (node 3, code 0x2310)"),
                                  (30, "drive fault cleared (node 3)")])
        self.assertEqual(run(mcap_events.main, path, r"EMCY \(node 3", "quick stop",
                             "cleared")[0], 0)
        self.assertIn("no event matching 'EMCY'",
                      run(mcap_events.main, path, "quick stop", "EMCY")[1])
        self.assertIn("no event matching 'heartbeat'", run(mcap_events.main, path, "heartbeat")[1])

    def bus_and_topic(self):
        bus = Bus()
        bus.frame("705#05")  # before the daemon: not in its recording
        frames = []
        for c in range(20):
            for n in (1, 2):
                bus.frame(f"{0x200 + n:03X}#0F00{c:02X}000000")
                frames.append(("tx", 0x200 + n, bytes([0x0F, 0, c, 0, 0, 0])))
            bus.frame("080#")
            frames.append(("tx", 0x80, b""))
            for n in (1, 2):
                bus.frame(f"{0x180 + n:03X}#3712{c:02X}000000")
                frames.append(("rx", 0x180 + n, bytes([0x37, 0x12, c, 0, 0, 0])))
        bus.frame("701#05")  # after the daemon
        return bus, frames

    def test_same_frames_pass(self):
        bus, frames = self.bus_and_topic()
        self.assertEqual(run(can_topic.main, bus.write(self), self.write(frames=frames))[0], 0)

    def test_missing_changed_or_misdirected_frames_are_caught(self):
        bus, frames = self.bus_and_topic()
        log = bus.write(self)
        missing = frames[:30] + frames[31:]
        self.assertIn("not an unbroken run", run(can_topic.main, log, self.write(frames=missing))[1])
        changed = list(frames)
        changed[12] = ("tx", changed[12][1], b"\x0F\x00\x09\x09\x00\x00")
        self.assertIn("not an unbroken run", run(can_topic.main, log, self.write(frames=changed))[1])
        misdirected = list(frames)
        misdirected[3] = ("tx",) + misdirected[3][1:]
        self.assertIn("wrong direction", run(can_topic.main, log, self.write(frames=misdirected))[1])

    def test_crossings_in_flight_are_counted_and_bounded(self):
        bus, frames = self.bus_and_topic()
        # The daemon saw a TPDO before its own next RPDO: one crossing.
        # Per cycle: tx 201, tx 202, tx 080, rx 181, rx 182; cycle 1's RPDO before cycle 0's 182.
        crossed = frames[:4] + [frames[5], frames[4]] + frames[6:]
        log = bus.write(self)
        self.assertEqual(run(can_topic.main, log, self.write(frames=crossed))[0], 0)
        status, err = run(can_topic.main, log, self.write(frames=crossed), "--max-crossed", "0")
        self.assertIn("one frame crossed 1 frames of the other sender", err)
        # Cycle 0's TPDO read after all of cycle 1's master frames: it crossed 3.
        far = frames[:4] + frames[5:8] + [frames[4]] + frames[8:]
        self.assertEqual(run(can_topic.main, log, self.write(frames=far))[0], 0)
        self.assertIn("one frame crossed 3 frames",
                      run(can_topic.main, log, self.write(frames=far), "--max-crossed", "2")[1])


if __name__ == "__main__":
    unittest.main()
