//! The master's cycle against the simulated drives in lockstep (see `lockstep/mod.rs`): what it
//! puts on the bus, cycle by cycle, while chosen TPDOs come late or not at all.

mod lockstep;

use cannula::can::Frame;
use cannula::canopen::pdo::CspCommand;
use cannula::canopen::{cob, NodeId};
use cannula::cia402::State;
use cannula::drives::Phase;

use lockstep::{Fate, Lockstep};

const NODES: [u8; 6] = [1, 2, 3, 4, 5, 6];
/// Controlword "enable operation".
const ENABLE_OPERATION: u16 = 0x0F;

/// The harness itself: each cycle is one RPDO1 per drive in node order then SYNC, byte for
/// byte, and a scripted late TPDO reaches the master exactly as many cycles late as scripted.
#[test]
fn each_cycle_is_one_rpdo_per_drive_then_sync_and_a_late_tpdo_arrives_when_scripted() {
    let mut ls = Lockstep::new();
    assert_eq!(ls.net.phase(), Phase::Running);
    for node in NODES {
        assert_eq!(ls.node(node, |n| n.state()), State::OperationEnabled);
    }
    for sent in ls.idle(3) {
        let mut expected: Vec<Frame> = NODES
            .iter()
            .map(|&node| {
                let command = CspCommand {
                    controlword: ENABLE_OPERATION,
                    target_position: ls.net.status(node as usize - 1).unwrap().target_position,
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
    let fed_at = |ls: &Lockstep| ls.net.status(1).unwrap().last_feedback;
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
    assert_eq!(ls.net.status(0).unwrap().last_feedback, Some(ls.time_of(9)));
}
