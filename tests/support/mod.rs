//! A deliberately minimal scripted CiA 402 slave for master tests (not the simulator): NMT,
//! boot-up, heartbeat, an SDO server over a map, the device state machine, TPDO1 on SYNC, and
//! targets followed instantly.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use cannula::can::inproc::InprocBus;
use cannula::can::Bus;
use cannula::canopen::emcy::Emcy;
use cannula::canopen::nmt::{bootup_frame, heartbeat_frame, NmtRequest, NmtState};
use cannula::canopen::objects;
use cannula::canopen::pdo::{CspCommand, CspFeedback};
use cannula::canopen::sdo::{AbortCode, ObjectDictionary, SdoServer};
use cannula::canopen::NodeId;
use cannula::cia402::{DeviceStateMachine, State};

struct Od(BTreeMap<(u16, u8), Vec<u8>>);

impl ObjectDictionary for Od {
    fn read(&mut self, index: u16, sub: u8, out: &mut [u8]) -> Result<usize, AbortCode> {
        let v = self
            .0
            .get(&(index, sub))
            .ok_or(AbortCode::OBJECT_DOES_NOT_EXIST)?;
        out[..v.len()].copy_from_slice(v);
        Ok(v.len())
    }
    fn write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), AbortCode> {
        if index == objects::MODES_OF_OPERATION {
            self.0
                .insert((objects::MODES_OF_OPERATION_DISPLAY, 0), data.to_vec());
        }
        self.0.insert((index, sub), data.to_vec());
        Ok(())
    }
}

/// Shared controls of the scripted slaves.
#[derive(Default)]
pub struct Script {
    pub stop: AtomicBool,
    /// Node that faults at its next SYNC (0 = none).
    pub fault_node: Mutex<u8>,
    /// Node whose heartbeat stops.
    pub silent_node: Mutex<u8>,
}

/// One thread playing `nodes` as trivial CiA 402 slaves that follow targets instantly.
pub fn spawn_slaves(mut bus: InprocBus, nodes: Vec<u8>, script: Arc<Script>) -> JoinHandle<()> {
    std::thread::spawn(move || {
        struct Slave {
            node: NodeId,
            nmt: NmtState,
            sm: DeviceStateMachine,
            sdo: SdoServer,
            od: Od,
            position: i32,
            target: i32,
            next_heartbeat: Instant,
        }
        let mut slaves: Vec<Slave> = nodes
            .iter()
            .map(|&id| {
                let node = NodeId::new(id).unwrap();
                let mut od = BTreeMap::new();
                od.insert((objects::MODES_OF_OPERATION_DISPLAY, 0), vec![0]);
                Slave {
                    node,
                    nmt: NmtState::PreOperational,
                    sm: DeviceStateMachine::new(),
                    sdo: SdoServer::new(node),
                    od: Od(od),
                    position: 1000 * id as i32,
                    target: 0,
                    next_heartbeat: Instant::now(),
                }
            })
            .collect();
        let statusword = |s: &Slave| s.sm.state().statusword_bits() | 0x0200;
        while !script.stop.load(Ordering::Relaxed) {
            let now = Instant::now();
            let silent = *script.silent_node.lock().unwrap();
            for s in &mut slaves {
                if now >= s.next_heartbeat && s.node.get() != silent {
                    bus.send(&heartbeat_frame(s.node, s.nmt)).unwrap();
                    s.next_heartbeat = now + Duration::from_millis(20);
                }
            }
            let Ok(Some(rx)) = bus.recv_timeout(Duration::from_millis(1)) else {
                continue;
            };
            let f = rx.frame;
            for s in &mut slaves {
                let id = s.node.get() as u16;
                if f.id() == 0 {
                    let req = NmtRequest::decode(&f).unwrap();
                    if req.applies_to(s.node) {
                        s.nmt = s.nmt.after(req.command);
                        if s.nmt == NmtState::BootUp {
                            s.sm = DeviceStateMachine::new();
                            s.sm.self_test_done();
                            bus.send(&bootup_frame(s.node)).unwrap();
                            s.nmt = NmtState::PreOperational;
                        }
                    }
                } else if f.id() == 0x600 + id {
                    if let Some(resp) = s.sdo.handle(&f, &mut s.od) {
                        s.od.0.insert(
                            (objects::STATUSWORD, 0),
                            statusword(s).to_le_bytes().to_vec(),
                        );
                        s.od.0.insert(
                            (objects::POSITION_ACTUAL, 0),
                            s.position.to_le_bytes().to_vec(),
                        );
                        bus.send(&resp).unwrap();
                    }
                } else if f.id() == 0x200 + id && s.nmt == NmtState::Operational {
                    let cmd = CspCommand::decode(&f).unwrap();
                    s.sm.on_controlword(cmd.controlword);
                    s.target = cmd.target_position;
                } else if f.id() == 0x080 && s.nmt == NmtState::Operational {
                    let mut fault = script.fault_node.lock().unwrap();
                    if *fault == s.node.get() {
                        *fault = 0;
                        s.sm.fault();
                        s.sm.fault_reaction_done();
                        bus.send(&Emcy::new(0x8611, 0x21).encode(s.node)).unwrap();
                    }
                    if s.sm.state() == State::OperationEnabled {
                        s.position = s.target;
                    }
                    let fb = CspFeedback {
                        statusword: statusword(s),
                        actual_position: s.position,
                    };
                    bus.send(&fb.encode(s.node)).unwrap();
                }
            }
        }
    })
}
