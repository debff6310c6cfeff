"""Self-tests of the host-side checks: each check must pass a good artefact and catch each kind
of bad one, or a green HIL run would mean nothing. Run by hil/run before it boots the guest:
    hil/cache/venv/bin/python -m unittest discover -s hil/check
(the MCAP tests are skipped where PyPI `mcap` is not installed)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import tempfile
import unittest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import candump  # noqa: E402

try:
    from mcap.writer import Writer

    import mcap_state
except (ImportError, SystemExit):
    Writer = None

NODES = range(1, 7)


def cycle_lines(t0: float, cycles: int, counter: bool = False) -> list[str]:
    """A clean CSP stretch: per cycle one RPDO1 per node, SYNC, one TPDO1 per node."""
    lines, t = [], t0
    for c in range(cycles):
        for n in NODES:
            lines.append(f"({t:.6f}) vcan0 {0x200 + n:03X}#0F0001000000")
            t += 0.0001
        sync = f"#{(c % 240) + 1:02X}" if counter else "#"
        lines.append(f"({t:.6f}) vcan0 080{sync}")
        t += 0.0001
        for n in NODES:
            lines.append(f"({t:.6f}) vcan0 {0x180 + n:03X}#370001000000")
            t += 0.0001
        t += 0.002 - 0.0013
    return lines


def bring_up_lines(t: float) -> list[str]:
    lines = [f"({t:.6f}) vcan0 000#8100"]
    for n in NODES:
        lines.append(f"({t:.6f}) vcan0 {0x700 + n:03X}#00")
        lines.append(f"({t:.6f}) vcan0 {0x600 + n:03X}#2B17100064000000")
        lines.append(f"({t:.6f}) vcan0 {0x580 + n:03X}#6017100000000000")
    lines.append(f"({t:.6f}) vcan0 000#0100")
    return lines


class CandumpCheck(unittest.TestCase):
    def run_check(self, lines: list[str], *args: str) -> tuple[int, str, str]:
        with tempfile.NamedTemporaryFile("w", suffix=".log", delete=False) as f:
            f.write("\n".join(lines) + "\n")
        self.addCleanup(os.unlink, f.name)
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            status = candump.main([f.name, "--json", *args])
        return status, out.getvalue(), err.getvalue()

    def test_clean_bus_passes_and_counts_periods(self):
        status, out, err = self.run_check(
            bring_up_lines(100.0) + cycle_lines(100.01, 50), "--nodes", "1-6"
        )
        self.assertEqual(status, 0, err)
        summary = json.loads(out)
        self.assertEqual(summary["syncs"], 50)
        self.assertEqual(summary["periods_checked"], 50)
        self.assertAlmostEqual(summary["period_ms"]["p50"], 2.0, places=2)

    def test_sync_counter_steps_and_wraps(self):
        status, _, err = self.run_check(cycle_lines(1.0, 250, counter=True), "--nodes", "1-6")
        self.assertEqual(status, 0, err)

    def test_sync_counter_skip_is_caught(self):
        lines = [l for l in cycle_lines(1.0, 10, counter=True) if not l.endswith("080#05")]
        status, _, err = self.run_check(lines)
        self.assertEqual(status, 1)
        self.assertIn("SYNC counter 6 after 4", err)

    def test_missing_rpdo_in_a_period_names_the_node(self):
        lines = cycle_lines(1.0, 10)
        lines.remove(next(l for l in lines[13 * 4:] if " 203#" in l))
        status, _, err = self.run_check(lines, "--nodes", "1-6")
        self.assertEqual(status, 1)
        self.assertIn("node 3: 0", err)

    def test_duplicate_rpdo_in_a_period_is_caught(self):
        lines = cycle_lines(1.0, 5)
        lines.insert(2, lines[1])
        status, _, err = self.run_check(lines, "--nodes", "1-6")
        self.assertEqual(status, 1)
        self.assertIn("node 2: 2", err)

    def test_malformed_frames_for_their_cob_id(self):
        cases = {
            "000#01": "NMT with 1 bytes",
            "000#0705": "NMT command 0x07",
            "080#0000": "SYNC with 2 bytes",
            "081#1000": "EMCY from node 1 with 2 bytes",
            "583#4341": "SDO response for node 3 with 2 bytes",
            "604#2B171000": "SDO request for node 4 with 4 bytes",
            "705#": "heartbeat of node 5 with 0 bytes",
            "706#06": "heartbeat of node 6 with state 0x06",
            "200#0F00": "names node 0",
            "7E5#00": "no CANopen service",
            "185#": "PDO 0x185 with no data",
        }
        for frame, expected in cases.items():
            with self.subTest(frame=frame):
                status, _, err = self.run_check(
                    ["(1.000000) vcan0 000#0100", f"(1.000100) vcan0 {frame}"]
                )
                self.assertEqual(status, 1)
                self.assertIn(expected, err)

    def test_garbage_extended_and_remote_lines_are_caught(self):
        for line, expected in [
            ("vcan0 181#00", "not a candump -l line"),
            ("(1.000000) vcan0 00000181#00", "extended identifier"),
            ("(1.000000) vcan0 181#R", "remote frame"),
            ("(1.000000) vcan0 181#0", "not a candump -l line"),
        ]:
            with self.subTest(line=line):
                status, _, err = self.run_check(["(0.500000) vcan0 000#0100", line])
                self.assertEqual(status, 1)
                self.assertIn(expected, err)

    def test_format_only_accepts_any_id_but_not_garbage(self):
        lines = ["(1.000000) vcan0 7E5#00", "(1.000100) vcan0 123#R", "(1.000200) vcan0 000#",
                 "(1.000250) vcan0 12345678#0102"]
        self.assertEqual(self.run_check(lines)[0], 1)
        status, out, err = self.run_check(lines, "--format-only")
        self.assertEqual(status, 0, err)
        self.assertEqual(json.loads(out)["frames"], 4)
        for bad in ["(1.0003) vcan0 123#00", "(1.000300) vcan0 123##0112233"]:
            with self.subTest(bad=bad):
                status, _, err = self.run_check(lines + [bad], "--format-only")
                self.assertEqual(status, 1)
                self.assertIn("line 5: not a candump -l line", err)

    def test_python_can_direction_suffix_is_accepted(self):
        lines = [l + " R" for l in cycle_lines(1.0, 3)]
        status, out, err = self.run_check(lines, "--nodes", "1-6")
        self.assertEqual(status, 0, err)
        self.assertEqual(json.loads(out)["periods_checked"], 3)
        status, _, err = self.run_check(["(1.000000) vcan0 000#0100 X"])
        self.assertEqual(status, 1)

    def test_ignored_marker_ids_are_left_out(self):
        lines = ["(1.000000) vcan0 7FF#48494C3E"] + cycle_lines(1.001, 3)
        self.assertEqual(self.run_check(lines)[0], 1)
        self.assertEqual(self.run_check(lines, "--ignore-id", "7FF")[0], 0)

    def test_long_period_fails_only_when_asked(self):
        lines = cycle_lines(1.0, 5) + cycle_lines(2.0, 5)
        self.assertEqual(self.run_check(lines)[0], 0)
        status, _, err = self.run_check(lines, "--max-period-ms", "10")
        self.assertEqual(status, 1)
        self.assertIn("longest SYNC period", err)

    def test_empty_log_fails(self):
        status, _, err = self.run_check([])
        self.assertEqual(status, 1)


@unittest.skipIf(Writer is None, "PyPI mcap is not installed")
class McapStateCheck(unittest.TestCase):
    def write(self, cycles, finish=True, topic="/cannula/state", sequence=None, time=None,
              missed=None):
        fd, path = tempfile.mkstemp(suffix=".mcap")
        self.addCleanup(os.unlink, path)
        with os.fdopen(fd, "wb") as f:
            w = Writer(f, chunk_size=256)
            w.start()
            schema = w.register_schema("cannula.State", "jsonschema", b'{"type":"object"}')
            channel = w.register_channel(topic, "json", schema)
            for i, c in enumerate(cycles):
                seq = sequence(i) if sequence else i
                t = time(i) if time else 1_000_000_000 + 2_000_000 * i
                body = {"cycle": c}
                if missed is not None:
                    body["missed_cycles"] = missed(i)
                w.add_message(channel, t, json.dumps(body).encode(), t, sequence=seq)
            if finish:
                w.finish()
        return path

    def check(self, *args):
        err = io.StringIO()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            return mcap_state.main(list(args)), err.getvalue()

    def bus_log(self, lines):
        """A candump-format log of `lines`, removed after the test."""
        with tempfile.NamedTemporaryFile("w", suffix=".log", delete=False) as f:
            f.write("\n".join(lines) + "\n")
        self.addCleanup(os.unlink, f.name)
        return f.name

    def test_one_message_per_cycle_passes(self):
        path = self.write(range(500))
        self.assertEqual(self.check(path, "--cycles", "500")[0], 0)

    def test_count_against_candump_syncs(self):
        path = self.write(range(50))
        log = self.bus_log(cycle_lines(1.0, 51))
        self.assertEqual(self.check(path, "--syncs", log)[0], 0)
        status, err = self.check(path, "--syncs", log, "--tolerance", "0")
        self.assertEqual(status, 1)
        self.assertIn("50 /cannula/state messages but 51 SYNCs", err)

    def test_wrong_count_gap_and_skipped_cycle_are_caught(self):
        self.assertIn("499 /cannula/state messages for 500 cycles",
                      self.check(self.write(range(499)), "--cycles", "500")[1])
        gap = self.write(range(10), sequence=lambda i: i + (i >= 5))
        self.assertIn("sequence 6 after 4 (gap)", self.check(gap)[1])
        skipped = self.write([0, 1, 2, 4, 5])
        self.assertIn("cycle 4 after 2", self.check(skipped)[1])

    def test_skipped_cycles_pass_only_when_allowed_and_never_backwards(self):
        skipped = self.write([0, 1, 2, 5, 6])
        self.assertEqual(self.check(skipped, "--skipped-cycles-ok")[0], 0)
        backwards = self.write([0, 1, 2, 1, 3])
        self.assertIn("cycle 1 after 2", self.check(backwards, "--skipped-cycles-ok")[1])

    def test_a_jump_must_be_the_periods_the_loop_says_it_skipped(self):
        cycles = [0, 1, 2, 5, 6]
        told = self.write(cycles, missed=lambda i: 2 if i == 3 else 0)
        self.assertEqual(self.check(told, "--skipped-cycles-ok")[0], 0)
        # One period skipped, one state lost: the jump of two is not all the loop's doing.
        lost = self.write(cycles, missed=lambda i: 1 if i == 3 else 0)
        self.assertIn("cycle 5 after 2 but the loop skipped 1: 1 states lost",
                      self.check(lost, "--skipped-cycles-ok")[1])

    def test_syncs_before_the_first_state_are_left_out_when_asked(self):
        # States from t = 1 s (write()'s first log time); 5 bring-up SYNCs before, 10 after.
        path = self.write(range(10))
        lines = [f"(0.{i:06d}) vcan0 080#" for i in range(5)]
        lines += [f"(1.{2000 * i:06d}) vcan0 080#" for i in range(10)]
        log = self.bus_log(lines)
        status, err = self.check(path, "--syncs", log)
        self.assertIn("10 /cannula/state messages but 15 SYNCs", err)
        self.assertEqual(self.check(path, "--syncs", log, "--since-first-state",
                                    "--tolerance", "0")[0], 0)

    def test_syncs_after_the_last_state_are_left_out_when_asked(self):
        # States at 1.000-1.018 s; 10 SYNCs among them, then 6 shutdown SYNCs after the last.
        path = self.write(range(10))
        lines = [f"(1.{1000 * i:06d}) vcan0 080#" for i in range(10)]
        lines += [f"(2.{i:06d}) vcan0 080#" for i in range(6)]
        log = self.bus_log(lines)
        self.assertIn("10 /cannula/state messages but 16 SYNCs",
                      self.check(path, "--syncs", log, "--since-first-state")[1])
        self.assertEqual(self.check(path, "--syncs", log, "--since-first-state",
                                    "--until-last-state", "--tolerance", "0")[0], 0)

    def test_log_time_going_back_is_caught(self):
        path = self.write(range(10), time=lambda i: 1_000_000 + 1000 * i - 5000 * (i == 7))
        self.assertIn("log_time 1002000 before 1006000", self.check(path)[1])

    def test_missing_topic_is_caught(self):
        status, err = self.check(self.write(range(3), topic="/cannula/other"))
        self.assertEqual(status, 1)
        self.assertIn("no channel /cannula/state", err)

    def test_partial_file_reads_linearly_but_not_indexed(self):
        path = self.write(range(200), finish=False)
        status, err = self.check(path)
        self.assertEqual(status, 1)
        self.assertIn(path, err)
        out = io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
            self.assertEqual(mcap_state.main([path, "--partial"]), 0)
        summary = dict(kv.split("=") for kv in out.getvalue().split())
        self.assertEqual(summary["truncated"], "True")
        # The last chunk never reached the file: some messages are lost, not all.
        self.assertTrue(0 < int(summary["messages"]) < 200, summary)

    def test_partial_file_ending_in_a_chunk_being_written_reads_linearly(self):
        # What the daemon's recorder leaves when killed mid-chunk: a chunk record whose length
        # is still the placeholder (all ones).
        path = self.write(range(200), finish=False)
        with open(path, "ab") as f:
            f.write(b"\x06" + b"\xff" * 8 + b"\x00" * 16)
        out = io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
            self.assertEqual(mcap_state.main([path, "--partial"]), 0)
        self.assertIn("truncated=True", out.getvalue())

    def test_corrupt_file_is_a_finding_not_a_crash(self):
        path = self.write(range(50))
        with open(path, "r+b") as f:
            f.seek(200)
            f.write(b"\xff" * 64)
        status, err = self.check(path)
        self.assertEqual(status, 1)
        self.assertIn("mcap check failed", err)


if __name__ == "__main__":
    unittest.main()
