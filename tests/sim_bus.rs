//! A small master (canopen SDO client, heartbeat consumer, cia402 state driver) against the
//! simulator thread over the in-process bus: bring-up of six drives to operation enabled in CSP,
//! a CSP move, a fault injected mid-move and reset, heartbeat loss, an SDO abort.
//!
//! Real time on a shared machine: waits are generous upper bounds, never timing assertions.

use std::time::{Duration, Instant};

use cannula::can::inproc::InprocBus;
use cannula::can::{Bus, Frame};
use cannula::canopen::nmt::{HeartbeatConsumer, HeartbeatEvent, NmtState};
use cannula::canopen::sdo::{AbortCode, SdoClient, SdoError, SdoOutcome};
use cannula::canopen::NodeId;
use cannula::cia402::master::{DriveStep, StateDriver};
use cannula::cia402::{Controlword, State};
use cannula::sim::config::default_axes;
use cannula::sim::runner::{Injection, NodeStatus};
use cannula::sim::{NodeConfig, SimHandle, SimRunner};

const PATIENCE: Duration = Duration::from_secs(10);

fn f(id: u16, data: &[u8]) -> Frame {
    Frame::new(id, data).unwrap()
}

struct Master {
    bus: InprocBus,
    sim: SimHandle,
}

impl Master {
    fn start(name: &str, configs: Vec<NodeConfig>) -> Master {
        let (bus, sim) = SimRunner::spawn_inproc(name, configs).unwrap();
        Master { bus, sim }
    }

    fn sim(&self) -> &SimHandle {
        &self.sim
    }

    /// Wait until the simulator's status snapshot satisfies `pred`.
    fn wait_status(&self, what: &str, pred: impl Fn(&[NodeStatus]) -> bool) {
        let start = Instant::now();
        while start.elapsed() < PATIENCE {
            if pred(&self.sim().status()) {
                return;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        panic!("timed out waiting for {what}: {:?}", self.sim().status());
    }

    fn send(&mut self, frame: Frame) {
        self.bus.send(&frame).unwrap();
    }

    /// Receive until `pred` returns `Some`, or fail after PATIENCE.
    fn until<T>(&mut self, what: &str, mut pred: impl FnMut(&Frame, Instant) -> Option<T>) -> T {
        let start = Instant::now();
        while start.elapsed() < PATIENCE {
            if let Some(rx) = self.bus.recv_timeout(Duration::from_millis(10)).unwrap() {
                if let Some(v) = pred(&rx.frame, Instant::now()) {
                    return v;
                }
            }
        }
        panic!("timed out waiting for {what}");
    }

    fn sdo(
        &mut self,
        node: u8,
        write: Option<&[u8]>,
        index: u16,
        sub: u8,
    ) -> Result<Vec<u8>, SdoError> {
        let mut client = SdoClient::new(NodeId::new(node).unwrap(), Duration::from_secs(2));
        let now = Instant::now();
        let first = match write {
            Some(data) => client.download(index, sub, data, now)?,
            None => client.upload(index, sub, now)?,
        };
        self.send(first);
        let start = Instant::now();
        while start.elapsed() < PATIENCE {
            let now = Instant::now();
            if let Some(SdoOutcome::Failed { error, .. }) = client.poll(now) {
                return Err(error);
            }
            let Some(rx) = self.bus.recv_timeout(Duration::from_millis(10)).unwrap() else {
                continue;
            };
            match client.handle(&rx.frame, Instant::now()) {
                Some(SdoOutcome::Send(fr)) => self.send(fr),
                Some(SdoOutcome::Uploaded { len, .. }) => return Ok(client.data()[..len].to_vec()),
                Some(SdoOutcome::Downloaded { .. }) => return Ok(vec![]),
                Some(SdoOutcome::Failed { error, .. }) => return Err(error),
                None => {}
            }
        }
        panic!("SDO to node {node} never finished");
    }

    fn write(&mut self, node: u8, index: u16, sub: u8, data: &[u8]) {
        self.sdo(node, Some(data), index, sub)
            .unwrap_or_else(|e| panic!("{e}"));
    }

    /// One CSP cycle for `nodes`: RPDO1 (controlword, target) to each, SYNC, then collect TPDO1s
    /// (statusword, position) and any EMCY until every node answered.
    fn cycle(&mut self, cmds: &[(u8, u16, i32)]) -> (Vec<(u8, u16, i32)>, Vec<Frame>) {
        for &(node, cw, target) in cmds {
            let mut d = [0u8; 6];
            d[..2].copy_from_slice(&cw.to_le_bytes());
            d[2..].copy_from_slice(&target.to_le_bytes());
            self.send(f(0x200 + u16::from(node), &d));
        }
        self.send(f(0x080, &[]));
        let mut tpdos = Vec::new();
        let mut others = Vec::new();
        let want = cmds.len();
        self.until("TPDOs of a cycle", |fr, _| {
            let id = fr.id();
            if (0x181..=0x1FF).contains(&id) {
                let d = fr.data();
                tpdos.push((
                    (id - 0x180) as u8,
                    u16::from_le_bytes([d[0], d[1]]),
                    i32::from_le_bytes([d[2], d[3], d[4], d[5]]),
                ));
            } else {
                others.push(*fr);
            }
            (tpdos.len() == want).then_some(())
        });
        std::thread::sleep(Duration::from_millis(2));
        tpdos.sort_by_key(|t| t.0);
        (tpdos, others)
    }
}

/// NMT reset, boot-ups, SDO configuration, NMT start, state machine to operation enabled.
fn bring_up(m: &mut Master, ids: &[u8]) -> Vec<i32> {
    m.send(f(0x000, &[0x81, 0x00]));
    let mut booted = Vec::new();
    m.until("boot-up of every node", |fr, _| {
        if (0x701..=0x77F).contains(&fr.id()) && fr.data() == [0x00] {
            booted.push((fr.id() - 0x700) as u8);
            booted.sort();
            booted.dedup();
        }
        (booted == ids).then_some(())
    });
    for &n in ids {
        let name = m.sdo(n, None, 0x1008, 0).unwrap();
        assert!(name.len() > 4, "segmented device name");
        m.write(n, 0x1017, 0, &50u16.to_le_bytes());
        m.write(n, 0x6060, 0, &[8]);
        m.write(n, 0x60C2, 1, &[2]);
        m.write(n, 0x60C2, 2, &[(-3i8) as u8]);
        assert_eq!(m.sdo(n, None, 0x6061, 0).unwrap(), [8], "node {n} in CSP");
    }
    m.send(f(0x000, &[0x01, 0x00]));
    let mut drivers: Vec<StateDriver> = ids
        .iter()
        .map(|&n| StateDriver::new(n, State::OperationEnabled, Duration::from_secs(2)))
        .collect();
    let mut cws: Vec<u16> = vec![0; ids.len()];
    let mut positions = vec![0; ids.len()];
    for _ in 0..200 {
        let cmds: Vec<_> = ids
            .iter()
            .zip(&cws)
            .zip(&positions)
            .map(|((&n, &cw), &p)| (n, cw, p))
            .collect();
        let (tpdos, _) = m.cycle(&cmds);
        let mut all = true;
        for (i, (_, sw, pos)) in tpdos.iter().enumerate() {
            positions[i] = *pos;
            match drivers[i]
                .step(*sw, Instant::now())
                .unwrap_or_else(|e| panic!("{e}"))
            {
                DriveStep::Reached(cw) => cws[i] = cw.0,
                DriveStep::Send(cw) => {
                    cws[i] = cw.0;
                    all = false;
                }
            }
        }
        if all {
            return positions;
        }
    }
    panic!("drives did not reach operation enabled");
}

#[test]
fn six_drives_come_up_move_fault_and_recover() {
    let mut m = Master::start(
        "sim_bus_six",
        default_axes().into_iter().map(NodeConfig::new).collect(),
    );
    let ids = [1, 2, 3, 4, 5, 6];
    let start = bring_up(&mut m, &ids);
    m.wait_status("every node operational", |s| {
        s.len() == 6 && s.iter().all(|st| st.nmt == NmtState::Operational)
    });

    // CSP move: every drive ramps 20 counts per cycle; measured positions follow.
    let mut targets = start.clone();
    let mut fault_seen = None;
    for k in 0..150 {
        for t in targets.iter_mut() {
            *t += 20;
        }
        if k == 75 {
            m.sim().inject(Injection::DriveFault {
                node: 3,
                code: 0x2310,
            });
        }
        let cmds: Vec<_> = ids
            .iter()
            .zip(&targets)
            .map(|(&n, &t)| (n, 0x0F, t))
            .collect();
        let (tpdos, others) = m.cycle(&cmds);
        if let Some(e) = others.iter().find(|fr| fr.id() == 0x083) {
            fault_seen.get_or_insert(*e);
        }
        for &(n, sw, pos) in &tpdos {
            if n != 3 || fault_seen.is_none() {
                // This master's cycle is not a fixed-rate loop (sleeps on a shared machine), so
                // the reference may pause between SYNCs and the stage overshoot a little; the
                // exact lag is checked sans-IO in sim_node.rs.
                let lag = targets[(n - 1) as usize] - pos;
                assert!((-300..=400).contains(&lag), "node {n}: lag {lag}");
                if fault_seen.is_none() {
                    assert_eq!(State::from_statusword(sw), Some(State::OperationEnabled));
                }
            }
        }
        if fault_seen.is_some() && k > 80 {
            let sw3 = tpdos[2].1;
            if State::from_statusword(sw3) == Some(State::Fault) {
                break;
            }
        }
    }
    let emcy = fault_seen.expect("EMCY from node 3");
    assert_eq!(emcy.data(), &[0x10, 0x23, 0x03, 0, 0, 0, 0, 0]);
    assert_eq!(m.sdo(3, None, 0x603F, 0).unwrap(), 0x2310u16.to_le_bytes());

    // Reset the fault with the state driver: 0 then 0x80, then back up to operation enabled.
    let mut driver = StateDriver::new(3, State::OperationEnabled, Duration::from_secs(2));
    let mut cw = Controlword(0x0F);
    let mut sent = vec![];
    let mut reset_emcy = false;
    let mut reached = false;
    for _ in 0..100 {
        let cmds: Vec<_> = ids
            .iter()
            .zip(&targets)
            .map(|(&n, &t)| if n == 3 { (n, cw.0, 0) } else { (n, 0x0F, t) })
            .collect();
        let (tpdos, others) = m.cycle(&cmds);
        reset_emcy |= others.contains(&f(0x083, &[0; 8]));
        match driver
            .step(tpdos[2].1, Instant::now())
            .unwrap_or_else(|e| panic!("{e}"))
        {
            DriveStep::Reached(_) => {
                reached = true;
                break;
            }
            DriveStep::Send(next) => {
                if sent.last() != Some(&next.0) {
                    sent.push(next.0);
                }
                cw = next;
            }
        }
    }
    assert_eq!(sent, [0x00, 0x80, 0x06, 0x07, 0x0F], "{sent:02X?}");
    assert!(reset_emcy, "EMCY error reset after fault reset");
    assert!(reached, "node 3 enabled again");
    m.wait_status("node 3 enabled in the simulator", |s| {
        s.get(2)
            .is_some_and(|st| st.state == State::OperationEnabled)
    });
}

#[test]
fn heartbeat_loss_is_detected_and_missing_object_aborts() {
    let axes = default_axes();
    let mut m = Master::start(
        "sim_bus_hb",
        axes.into_iter().take(2).map(NodeConfig::new).collect(),
    );
    m.send(f(0x000, &[0x81, 0x00]));
    for n in [1u8, 2] {
        m.write(n, 0x1017, 0, &20u16.to_le_bytes());
    }
    let err = m.sdo(1, None, 0x2345, 0).unwrap_err();
    match &err {
        SdoError::Aborted { code, index, .. } => {
            assert_eq!(*code, AbortCode::OBJECT_DOES_NOT_EXIST);
            assert_eq!(*index, 0x2345);
        }
        e => panic!("wrong error {e}"),
    }
    assert!(err.to_string().contains("does not exist"), "{err}");

    let mut hb = HeartbeatConsumer::new();
    for n in [1u8, 2] {
        hb.watch(NodeId::new(n).unwrap(), Duration::from_millis(200));
    }
    // Both heard, then node 2 stops.
    let mut heard = [false; 2];
    m.until("heartbeats of both nodes", |fr, now| {
        let _ = hb.handle(fr, now);
        if fr.id() == 0x701 || fr.id() == 0x702 {
            heard[(fr.id() - 0x701) as usize] = true;
        }
        (heard == [true, true]).then_some(())
    });
    m.sim().inject(Injection::StopHeartbeat { node: 2 });
    // Wait for node 2's loss (a node 1 event could only come from a stalled machine: ignore it).
    m.until("loss of node 2", |fr, now| {
        let _ = hb.handle(fr, now);
        while let Some(e) = hb.poll(now) {
            if let HeartbeatEvent::Lost { node, .. } = e {
                if node.get() == 2 {
                    return Some(());
                }
            }
        }
        None
    });
    // Node 1 keeps beating, node 2 stays silent.
    let mut beats_1 = 0;
    m.until("five heartbeats of node 1", |fr, _| {
        assert_ne!(fr.id(), 0x702, "node 2 heartbeat after it stopped");
        if fr.id() == 0x701 {
            beats_1 += 1;
        }
        (beats_1 == 5).then_some(())
    });
}
