//! Master-side homing and profile-position procedures against a simulated drive (sans-IO):
//! the controlword handshakes of modes 6 and 1, and their failures by name.

use std::time::{Duration, Instant};

use cannula::can::Frame;
use cannula::cia402::master::{HomingProcedure, MoveStep, ProfileMove};
use cannula::cia402::{AxisConfig, Cia402Error, State};
use cannula::sim::{NodeConfig, SimNode};

struct Drive {
    node: SimNode,
    t: Instant,
}

impl Drive {
    fn new() -> Drive {
        let t = Instant::now();
        let axis = AxisConfig::linear(2, "tube2_extension", 1000.0, -200.0, 50.0);
        let mut node = SimNode::new(NodeConfig::new(axis), t).unwrap();
        node.tick(t, &mut Vec::new());
        Drive { node, t }
    }

    /// Expedited SDO download; panics on an abort.
    fn write(&mut self, index: u16, sub: u8, value: i32, len: usize) {
        let i = index.to_le_bytes();
        let v = value.to_le_bytes();
        let cmd = 0x23 | (((4 - len) as u8) << 2);
        let req = [cmd, i[0], i[1], sub, v[0], v[1], v[2], v[3]];
        let mut out = Vec::new();
        self.node
            .handle(&Frame::new(0x602, &req).unwrap(), self.t, &mut out);
        assert_eq!(out[0].data()[0], 0x60, "write 0x{index:04X}:{sub}: {out:?}");
    }

    fn enable(&mut self, mode: i32) {
        self.write(0x6060, 0, mode, 1);
        for cw in [0x06, 0x07, 0x0F] {
            self.write(0x6040, 0, cw, 2);
        }
        assert_eq!(self.node.state(), State::OperationEnabled);
    }

    /// Run a procedure: each step's controlword goes out, then 2 ms pass.
    fn run(
        &mut self,
        mut step: impl FnMut(u16, Instant) -> Result<MoveStep, Cia402Error>,
    ) -> Result<Vec<u16>, Cia402Error> {
        let mut sent = Vec::new();
        for _ in 0..5000 {
            match step(self.node.statusword(), self.t)? {
                MoveStep::Done(_) => return Ok(sent),
                MoveStep::Send(cw) => {
                    if sent.last() != Some(&cw.0) {
                        sent.push(cw.0);
                    }
                    self.write(0x6040, 0, i32::from(cw.0), 2);
                }
            }
            self.t += Duration::from_millis(2);
            self.node.tick(self.t, &mut Vec::new());
        }
        panic!("procedure never ended");
    }
}

#[test]
fn homing_on_a_switch_completes_and_zeroes_the_position() {
    let mut d = Drive::new();
    d.write(0x6098, 0, 17, 1);
    d.enable(6);
    let mut homing = HomingProcedure::new(2, d.t, Duration::from_secs(5));
    let sent = d.run(|sw, now| homing.step(sw, now)).unwrap();
    assert_eq!(sent, [0x0F, 0x1F]);
    assert_eq!(d.node.position(), 0);
}

#[test]
fn homing_error_and_timeout_are_named() {
    let mut d = Drive::new();
    d.write(0x6098, 0, 99, 1);
    d.enable(6);
    let mut homing = HomingProcedure::new(2, d.t, Duration::from_secs(5));
    let err = d.run(|sw, now| homing.step(sw, now)).unwrap_err();
    assert!(
        matches!(err, Cia402Error::HomingError { node: 2, .. }),
        "{err}"
    );

    // A switch search that cannot finish in 100 ms.
    let mut d = Drive::new();
    d.write(0x6098, 0, 17, 1);
    d.enable(6);
    let mut homing = HomingProcedure::new(2, d.t, Duration::from_millis(100));
    let err = d.run(|sw, now| homing.step(sw, now)).unwrap_err();
    assert!(
        matches!(
            err,
            Cia402Error::MoveTimeout {
                node: 2,
                operation: "homing",
                ..
            }
        ),
        "{err}"
    );
    assert!(
        err.to_string().starts_with("node 2: homing did not finish"),
        "{err}"
    );
}

#[test]
fn profile_moves_absolute_then_relative() {
    let mut d = Drive::new();
    d.enable(1);
    d.write(0x607A, 0, 3_000, 4);
    let mut mv = ProfileMove::new(2, false, d.t, Duration::from_secs(5));
    let sent = d.run(|sw, now| mv.step(sw, now)).unwrap();
    assert_eq!(sent, [0x0F, 0x1F, 0x0F]);
    assert_eq!(d.node.position(), 3_000);

    d.write(0x607A, 0, -1_000, 4);
    let mut mv = ProfileMove::new(2, true, d.t, Duration::from_secs(5));
    let sent = d.run(|sw, now| mv.step(sw, now)).unwrap();
    assert_eq!(sent, [0x0F, 0x5F, 0x0F]);
    assert_eq!(d.node.position(), 2_000);
}

#[test]
fn a_fault_during_a_profile_move_interrupts_it() {
    let mut d = Drive::new();
    d.enable(1);
    d.write(0x607A, 0, 20_000, 4);
    let mut mv = ProfileMove::new(2, false, d.t, Duration::from_secs(5));
    // Part of the way (0.1 s of a 2 s move).
    for _ in 0..50 {
        match mv.step(d.node.statusword(), d.t).unwrap() {
            MoveStep::Send(cw) => d.write(0x6040, 0, i32::from(cw.0), 2),
            MoveStep::Done(_) => panic!("a 20 mm move cannot be done in 0.1 s"),
        }
        d.t += Duration::from_millis(2);
        d.node.tick(d.t, &mut Vec::new());
    }
    assert!(d.node.position() > 0);
    // Over-temperature: the simulated drive faults.
    d.node.inject_drive_fault(0x4310);
    d.node.tick(d.t, &mut Vec::new());
    let err = mv.step(d.node.statusword(), d.t).unwrap_err();
    assert!(
        matches!(err, Cia402Error::MoveInterrupted { node: 2, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("fault"), "{err}");
}
