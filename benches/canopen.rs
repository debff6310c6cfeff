//! Per-cycle CANopen work of the master: CSP PDO encode/decode for six drives, the heartbeat
//! consumer's timeout scan, and an expedited SDO round trip (client + server).

use std::hint::black_box;
use std::time::{Duration, Instant};

use cannula::canopen::nmt::{heartbeat_frame, HeartbeatConsumer, NmtState};
use cannula::canopen::pdo::{CspCommand, CspFeedback};
use cannula::canopen::sdo::{AbortCode, ObjectDictionary, SdoClient, SdoServer};
use cannula::canopen::NodeId;
use criterion::{criterion_group, criterion_main, Criterion};

struct OneValue(u32);

impl ObjectDictionary for OneValue {
    fn read(&mut self, _: u16, _: u8, out: &mut [u8]) -> Result<usize, AbortCode> {
        out[..4].copy_from_slice(&self.0.to_le_bytes());
        Ok(4)
    }
    fn write(&mut self, _: u16, _: u8, data: &[u8]) -> Result<(), AbortCode> {
        let mut b = [0u8; 4];
        b[..data.len().min(4)].copy_from_slice(&data[..data.len().min(4)]);
        self.0 = u32::from_le_bytes(b);
        Ok(())
    }
}

fn benches(c: &mut Criterion) {
    let nodes: Vec<NodeId> = (1..=6).map(|i| NodeId::new(i).unwrap()).collect();

    c.bench_function("csp_pdos_6_drives_encode_decode", |b| {
        b.iter(|| {
            let mut sum = 0i64;
            for (i, &node) in nodes.iter().enumerate() {
                let cmd = CspCommand {
                    controlword: 0x0F,
                    target_position: black_box(i as i32 * 1000),
                };
                let rpdo = cmd.encode(node);
                let fb = CspFeedback {
                    statusword: 0x1237,
                    actual_position: cmd.target_position,
                };
                let tpdo = fb.encode(node);
                sum += CspFeedback::decode(black_box(&tpdo))
                    .unwrap()
                    .actual_position as i64;
                sum += rpdo.len() as i64;
            }
            sum
        })
    });

    let mut consumer = HeartbeatConsumer::new();
    let t0 = Instant::now();
    for &node in &nodes {
        consumer.watch(node, Duration::from_millis(300));
        consumer
            .handle(&heartbeat_frame(node, NmtState::Operational), t0)
            .unwrap();
    }
    c.bench_function("heartbeat_consumer_poll_127_slots", |b| {
        b.iter(|| consumer.poll(black_box(t0 + Duration::from_millis(1))))
    });

    let node = nodes[0];
    let mut client = SdoClient::new(node, Duration::from_millis(100));
    let mut server = SdoServer::new(node);
    let mut od = OneValue(0);
    c.bench_function("sdo_expedited_upload_round_trip", |b| {
        b.iter(|| {
            let now = t0;
            let req = client.upload(0x6064, 0, now).unwrap();
            let resp = server.handle(&req, &mut od).unwrap();
            client.handle(&resp, now)
        })
    });
}

/// The master's whole per-cycle work for six simulated drives on the in-process bus: drain the
/// TPDOs/heartbeats, check timers, send six RPDOs and SYNC. (The simulator runs on its own
/// thread; iterations come faster than a real 2 ms cycle, so this is the master's cost only.)
fn exchange(c: &mut Criterion) {
    use cannula::can::inproc::InprocBus;
    use cannula::drives::{DriveNetwork, NetworkConfig};
    use cannula::sim::{config::default_axes, NodeConfig, SimRunner};

    let bus = InprocBus::new("bench-exchange");
    let axes = default_axes();
    let sim = SimRunner::new(
        Box::new(bus.endpoint()),
        axes.iter().cloned().map(NodeConfig::new).collect(),
    )
    .unwrap()
    .spawn()
    .unwrap();
    let config = NetworkConfig::from_axes(&axes, Duration::from_millis(2)).unwrap();
    let mut net = DriveNetwork::new(Box::new(bus), config).unwrap();
    net.bring_up().unwrap();
    let mut targets = [0i32; 6];
    c.bench_function("drive_network_exchange_6_drives", |b| {
        b.iter(|| {
            targets[0] = targets[0].wrapping_add(1) % 1000;
            net.set_targets(&targets);
            net.exchange(Instant::now()).unwrap();
        })
    });
    drop(sim);
}

criterion_group!(canopen, benches, exchange);
criterion_main!(canopen);
