//! The master's cycle against the simulated drives in lockstep (see `lockstep/mod.rs`): what it
//! puts on the bus, cycle by cycle, while chosen TPDOs come late or not at all.
//!
//! The four late-TPDO fixes in the history are two pairs, each pair made on its own branch for
//! one bug: 895bca5 and 57967ad (the quick stop waited for a TPDO), df5f62e and 66c92ce
//! (re-arming a late drive sent it 0x00). One fix of each pair is kept, the same mechanism for
//! both: a new intent (`quick_stop_all`, `reset_fault`) marks the drive fresh, so its state
//! driver is stepped on the latest statusword at the next transmit (895bca5, 66c92ce). Without
//! the mark in `quick_stop_all` the two quick-stop tests fail; without it in `reset_fault` the
//! two re-enable tests fail (checked by hand).

mod lockstep;

use cannula::can::Frame;
use cannula::canopen::emcy::code;
use cannula::canopen::pdo::CspCommand;
use cannula::canopen::{cob, NodeId};
use cannula::cia402::State;
use cannula::drives::{CyclicMaster, DriveEvent, Phase};

use lockstep::{controlwords, Fate, Lockstep, Sent};

const NODES: [u8; 6] = [1, 2, 3, 4, 5, 6];
/// Controlwords (CiA 402).
const ENABLE_OPERATION: u16 = 0x0F;
const QUICK_STOP: u16 = 0x02;
const DISABLE_VOLTAGE: u16 = 0x00;
const FAULT_RESET: u16 = 0x80;

/// When the master last heard drive `node`'s TPDO1.
fn fed_at(ls: &Lockstep, node: u8) -> Option<std::time::Instant> {
    ls.master.status(node as usize - 1).unwrap().last_feedback
}

/// The daemon's enable (and fault recovery): every drive's state driver re-armed.
fn re_enable_every_drive(net: &mut CyclicMaster) {
    for node in NODES {
        net.reset_fault(node).unwrap();
    }
}

/// No drive failed a transition or faulted in `cycles`.
fn assert_no_drive_dropped(cycles: &[Sent]) {
    for s in cycles {
        for e in &s.events {
            assert!(
                !matches!(
                    e,
                    DriveEvent::TransitionFailed { .. } | DriveEvent::Fault { .. }
                ),
                "cycle {}: {e:?}",
                s.cycle
            );
        }
    }
}

/// After a quick stop the master sends quick stop until the drive, braked, is in switch on
/// disabled, then disable voltage: never enable operation again.
fn assert_quick_stop_runs_its_course(ls: &mut Lockstep, node: u8, after: &[u16]) {
    let stops = after.iter().take_while(|&&cw| cw == QUICK_STOP).count();
    assert!(
        after[stops..].iter().all(|&cw| cw == DISABLE_VOLTAGE),
        "node {node}: {after:02X?}"
    );
    assert_eq!(ls.node(node, |n| n.state()), State::SwitchOnDisabled);
}

/// The harness itself: each cycle is one RPDO1 per drive in node order then SYNC, byte for
/// byte, and a scripted late TPDO reaches the master exactly as many cycles late as scripted.
#[test]
fn each_cycle_is_one_rpdo_per_drive_then_sync_and_a_late_tpdo_arrives_when_scripted() {
    let mut ls = Lockstep::new();
    assert_eq!(ls.master.phase(), Phase::Running);
    for node in NODES {
        assert_eq!(ls.node(node, |n| n.state()), State::OperationEnabled);
    }
    for sent in ls.idle(3) {
        let mut expected: Vec<Frame> = NODES
            .iter()
            .map(|&node| {
                let command = CspCommand {
                    controlword: ENABLE_OPERATION,
                    target_position: ls.master.status(node as usize - 1).unwrap().target_position,
                };
                command.encode(NodeId::new(node).unwrap())
            })
            .collect();
        expected.push(Frame::new(cob::SYNC, &[]).unwrap());
        // A master heartbeat may precede them; nothing else is sent.
        let cyclic: Vec<Frame> = sent
            .frames
            .iter()
            .copied()
            .filter(|f| f.id() != cob::HEARTBEAT + 127)
            .collect();
        assert_eq!(cyclic, expected, "cycle {}", sent.cycle);
    }

    // Node 2's answer to the SYNC of cycle 3 is two cycles late: the master's receive of cycles
    // 4 and 5 sees nothing from it, that of cycle 6 sees the three answers held behind it.
    // (Cycle k's receive sees the answer to cycle k-1's SYNC.)
    ls.script(2, 3, Fate::Late(2));
    let fed_at = |ls: &Lockstep| fed_at(ls, 2);
    ls.idle(1);
    assert_eq!(fed_at(&ls), Some(ls.time_of(3)));
    ls.idle(2);
    assert_eq!(fed_at(&ls), Some(ls.time_of(3)));
    assert_eq!(ls.in_flight(2).len(), 3);
    ls.idle(1);
    assert_eq!(fed_at(&ls), Some(ls.time_of(6)));
    assert_eq!(ls.in_flight(2).len(), 1);
    // Lost: the answer to cycle 7's SYNC never arrives.
    ls.script(2, 7, Fate::Lost);
    ls.idle(1);
    assert_eq!(fed_at(&ls), Some(ls.time_of(7)));
    ls.idle(1);
    assert_eq!(fed_at(&ls), Some(ls.time_of(7)));
    ls.idle(1);
    assert_eq!(fed_at(&ls), Some(ls.time_of(9)));
    // The other drives were never affected.
    assert_eq!(
        ls.master.status(0).unwrap().last_feedback,
        Some(ls.time_of(9))
    );
}

/// 895bca5: `quick_stop_all` repeated enable operation to a drive until its next TPDO, so with
/// TPDOs running late a fault's quick stop went out cycles after it was decided.
#[test]
fn a_quick_stop_goes_out_in_the_cycle_it_is_decided_while_a_drives_tpdos_run_three_cycles_late() {
    let mut ls = Lockstep::new();
    ls.idle(3);
    // Node 3's answers from the SYNC of cycle 3 on reach the master three cycles late: the
    // receives of cycles 4, 5 and 6 hear nothing from it.
    ls.script(3, 3, Fate::Late(3));
    ls.idle(3);
    let stop = ls.cycle(|net| net.quick_stop_all());
    assert_eq!(stop.cycle, 6);
    assert_eq!(fed_at(&ls, 3), Some(ls.time_of(3)), "node 3 is late");
    for node in NODES {
        assert_eq!(stop.rpdo(node).controlword, QUICK_STOP, "node {node}");
    }
    // The drive itself took it at this cycle's SYNC.
    assert_eq!(ls.node(3, |n| n.state()), State::QuickStopActive);
    let after = ls.idle(40);
    for node in NODES {
        assert_quick_stop_runs_its_course(&mut ls, node, &controlwords(&after, node));
    }
}

/// 57967ad: a drive's EMCY arrived in a cycle without another drive's TPDO, and the quick stop
/// the loop decided on it reached that drive two cycles later, the drive following its
/// targets meanwhile.
#[test]
fn an_emcys_quick_stop_reaches_a_drive_whose_tpdo_is_late_in_the_cycle_of_the_emcy() {
    let mut ls = Lockstep::new();
    ls.idle(3);
    // Node 2's answer to the SYNC of cycle 3 is one cycle late; node 5 faults after cycle 3,
    // so its EMCY and no TPDO of node 2 reach the receive of cycle 4.
    ls.script(2, 3, Fate::Late(1));
    ls.idle(1);
    ls.node(5, |n| n.inject_drive_fault(code::DC_LINK_OVER_VOLTAGE));
    // The control loop's part: an EMCY is a fault, and a fault quick-stops every drive.
    let fault = ls.cycle(|net| {
        let emcy = net
            .events()
            .iter()
            .any(|e| matches!(e, DriveEvent::Emcy { node: 5, .. }));
        if emcy {
            net.quick_stop_all();
        }
    });
    assert!(
        fault
            .events
            .iter()
            .any(|e| matches!(e, DriveEvent::Emcy { node: 5, .. })),
        "{:?}",
        fault.events
    );
    assert_eq!(fed_at(&ls, 2), Some(ls.time_of(3)), "node 2 is late");
    assert_eq!(fault.rpdo(2).controlword, QUICK_STOP);
    // It no longer follows its target from this SYNC on: it brakes.
    assert_eq!(ls.node(2, |n| n.state()), State::QuickStopActive);
    let after = ls.idle(40);
    assert_quick_stop_runs_its_course(&mut ls, 2, &controlwords(&after, 2));
}

/// df5f62e: the daemon's enable re-arms every drive (`reset_fault`), and a drive whose TPDO
/// was one cycle late was sent the new state driver's nothing, 0x00 (disable voltage): the
/// master dropped an enabled drive.
#[test]
fn re_enabling_keeps_an_enabled_drive_enabled_while_its_tpdo_is_one_cycle_late() {
    let mut ls = Lockstep::new();
    ls.idle(3);
    ls.script(4, 3, Fate::Late(1));
    ls.idle(1);
    let enable = ls.cycle(re_enable_every_drive);
    assert_eq!(fed_at(&ls, 4), Some(ls.time_of(3)), "node 4 is late");
    let mut cycles = vec![enable];
    cycles.extend(ls.idle(20));
    for node in NODES {
        assert!(
            controlwords(&cycles, node)
                .iter()
                .all(|&cw| cw == ENABLE_OPERATION),
            "node {node}: {:02X?}",
            controlwords(&cycles, node)
        );
        assert_eq!(ls.node(node, |n| n.state()), State::OperationEnabled);
        assert!(
            ls.master
                .status(node as usize - 1)
                .unwrap()
                .enable_requested
        );
    }
    assert_no_drive_dropped(&cycles);
}

/// 66c92ce: `reset_fault` left the new state driver unstepped until the drive's next TPDO, so
/// fault recovery (every drive re-armed) sent 0x00 to a drive whose TPDO was missing that cycle
/// and dropped it to switch on disabled, and the loop faulted. Here the TPDO is lost outright
/// while the faulted drive is being recovered.
#[test]
fn fault_recovery_keeps_an_enabled_drive_enabled_when_its_tpdo_is_lost_and_resets_the_faulted_one()
{
    let mut ls = Lockstep::new();
    ls.idle(3);
    ls.node(5, |n| n.inject_drive_fault(code::DC_LINK_OVER_VOLTAGE));
    // The master holds the faulted drive disabled; the others stay enabled.
    let faulted = ls.idle(10);
    assert!(controlwords(&faulted, 5).ends_with(&[DISABLE_VOLTAGE; 5]));
    assert_eq!(ls.node(5, |n| n.state()), State::Fault);
    let k = ls.next_cycle();
    ls.script(1, k, Fate::Lost);
    ls.idle(1);
    let recovery = ls.cycle(re_enable_every_drive);
    assert_eq!(
        fed_at(&ls, 1),
        Some(ls.time_of(k)),
        "node 1's TPDO was lost"
    );
    let mut cycles = vec![recovery];
    cycles.extend(ls.idle(30));
    for node in [1, 2, 3, 4, 6] {
        assert!(
            controlwords(&cycles, node)
                .iter()
                .all(|&cw| cw == ENABLE_OPERATION),
            "node {node}: {:02X?}",
            controlwords(&cycles, node)
        );
        assert_eq!(ls.node(node, |n| n.state()), State::OperationEnabled);
    }
    // The faulted drive: a rising edge of bit 7, then back to operation enabled.
    let node5 = controlwords(&cycles, 5);
    assert!(node5.contains(&FAULT_RESET), "{node5:02X?}");
    assert_eq!(node5.last(), Some(&ENABLE_OPERATION), "{node5:02X?}");
    assert_eq!(ls.node(5, |n| n.state()), State::OperationEnabled);
}
