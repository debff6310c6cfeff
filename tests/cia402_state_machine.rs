//! The master's state driver against the device state machine: from any state a drive can be
//! left in, the driver reaches operation enabled in a few steps; a stuck drive times out with an
//! error naming the node and the state.

use std::time::{Duration, Instant};

use cannula::cia402::master::{DriveStep, StateDriver};
use cannula::cia402::{Cia402Error, DeviceStateMachine, State};
use proptest::prelude::*;

/// What may happen to a drive before the master takes over.
#[derive(Debug, Clone, Copy)]
enum Event {
    Controlword(u16),
    Fault,
    FaultReactionDone,
    QuickStopDone,
}

fn event() -> impl Strategy<Value = Event> {
    prop_oneof![
        4 => prop::sample::select(vec![0x00u16, 0x02, 0x06, 0x07, 0x0F, 0x80, 0x8F, 0x1F])
            .prop_map(Event::Controlword),
        1 => Just(Event::Fault),
        1 => Just(Event::FaultReactionDone),
        1 => Just(Event::QuickStopDone),
    ]
}

/// A drive as the master sees it: the device machine plus the automatic transitions a real drive
/// makes by itself (fault reaction and quick stop end once the motor is at rest).
fn react(d: &mut DeviceStateMachine, cw: u16) -> u16 {
    d.on_controlword(cw);
    d.fault_reaction_done();
    d.quick_stop_done();
    d.state().statusword_bits() | 0x0200
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn reaches_operation_enabled_from_anywhere(events in prop::collection::vec(event(), 0..20)) {
        let mut d = DeviceStateMachine::new();
        d.self_test_done();
        for e in events {
            match e {
                Event::Controlword(cw) => { d.on_controlword(cw); }
                Event::Fault => { d.fault(); }
                Event::FaultReactionDone => d.fault_reaction_done(),
                Event::QuickStopDone => d.quick_stop_done(),
            }
        }
        let t = Instant::now();
        let mut m = StateDriver::new(7, State::OperationEnabled, Duration::from_millis(100));
        let mut sw = d.state().statusword_bits() | 0x0200;
        let mut reached = false;
        // Worst case: fault (0, 0x80), switch on disabled, ready, switched on, enabled.
        for _ in 0..8 {
            match m.step(sw, t).unwrap() {
                DriveStep::Reached(_) => { reached = true; break; }
                DriveStep::Send(cw) => sw = react(&mut d, cw.0),
            }
        }
        prop_assert!(reached, "stuck in {}", d.state());
        prop_assert_eq!(d.state(), State::OperationEnabled);
    }

    #[test]
    fn reaches_switch_on_disabled_from_anywhere(events in prop::collection::vec(event(), 0..20)) {
        let mut d = DeviceStateMachine::new();
        d.self_test_done();
        for e in events {
            match e {
                Event::Controlword(cw) => { d.on_controlword(cw); }
                Event::Fault => { d.fault(); }
                Event::FaultReactionDone => d.fault_reaction_done(),
                Event::QuickStopDone => d.quick_stop_done(),
            }
        }
        let t = Instant::now();
        let mut m = StateDriver::new(7, State::SwitchOnDisabled, Duration::from_millis(100));
        let mut sw = d.state().statusword_bits();
        for _ in 0..4 {
            match m.step(sw, t).unwrap() {
                DriveStep::Reached(_) => break,
                DriveStep::Send(cw) => sw = react(&mut d, cw.0),
            }
        }
        prop_assert_eq!(d.state(), State::SwitchOnDisabled);
    }
}

#[test]
fn a_drive_that_never_finishes_its_self_test_times_out_by_name() {
    let d = DeviceStateMachine::new();
    let t0 = Instant::now();
    let mut m = StateDriver::new(5, State::OperationEnabled, Duration::from_millis(500));
    let sw = d.state().statusword_bits();
    assert!(matches!(m.step(sw, t0), Ok(DriveStep::Send(_))));
    assert!(m.step(sw, t0 + Duration::from_millis(400)).is_ok());
    let err = m.step(sw, t0 + Duration::from_millis(600)).unwrap_err();
    assert!(matches!(
        err,
        Cia402Error::TransitionTimeout {
            node: 5,
            stuck_in: State::NotReadyToSwitchOn,
            target: State::OperationEnabled,
            ..
        }
    ));
    assert_eq!(
        err.to_string(),
        "node 5: transition toward operation enabled timed out after 600ms, drive is stuck in \
         not ready to switch on (statusword 0x0000)"
    );
}

#[test]
fn a_drive_that_ignores_enable_times_out_in_switched_on() {
    // The drive answers shutdown and switch on, but never enables (e.g. STO input open).
    let mut d = DeviceStateMachine::new();
    d.self_test_done();
    let t0 = Instant::now();
    let mut m = StateDriver::new(2, State::OperationEnabled, Duration::from_millis(100));
    let mut sw = d.state().statusword_bits();
    let mut t = t0;
    let err = loop {
        match m.step(sw, t) {
            Ok(DriveStep::Send(cw)) => {
                if cw.0 != 0x0F {
                    sw = react(&mut d, cw.0);
                }
            }
            Ok(DriveStep::Reached(_)) => panic!("cannot be reached"),
            Err(e) => break e,
        }
        t += Duration::from_millis(10);
    };
    assert!(matches!(
        err,
        Cia402Error::TransitionTimeout {
            node: 2,
            stuck_in: State::SwitchedOn,
            ..
        }
    ));
}
