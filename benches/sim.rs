//! Cost of the simulator per control cycle: six simulated drives handling one CSP cycle (six
//! RPDOs and a SYNC, then 2 ms of motion), as the in-process simulator does 500 times a second.

use std::hint::black_box;
use std::time::{Duration, Instant};

use cannula::can::Frame;
use cannula::cia402::State;
use cannula::sim::config::default_axes;
use cannula::sim::{NodeConfig, SimNode};
use criterion::{criterion_group, criterion_main, Criterion};

fn rpdo(node: u8, cw: u16, target: i32) -> Frame {
    let mut d = [0u8; 6];
    d[..2].copy_from_slice(&cw.to_le_bytes());
    d[2..].copy_from_slice(&target.to_le_bytes());
    Frame::new(0x200 + u16::from(node), &d).unwrap()
}

fn benches(c: &mut Criterion) {
    let mut t = Instant::now();
    let mut nodes: Vec<SimNode> = default_axes()
        .into_iter()
        .map(|a| SimNode::new(NodeConfig::new(a), t).unwrap())
        .collect();
    let mut out = Vec::with_capacity(256);
    let sync = Frame::new(0x080, &[]).unwrap();
    let start = Frame::new(0x000, &[0x01, 0x00]).unwrap();
    let csp = [0x2F, 0x60, 0x60, 0x00, 0x08, 0, 0, 0];
    for n in nodes.iter_mut() {
        let id = n.node_id();
        n.handle(
            &Frame::new(0x600 + u16::from(id), &csp).unwrap(),
            t,
            &mut out,
        );
        n.handle(&start, t, &mut out);
    }
    // Enable every drive.
    for cw in [0x06u16, 0x07, 0x0F] {
        for n in nodes.iter_mut() {
            let f = rpdo(n.node_id(), cw, 0);
            n.handle(&f, t, &mut out);
            n.handle(&sync, t, &mut out);
        }
    }
    out.clear();
    assert!(
        nodes.iter().all(|n| n.state() == State::OperationEnabled),
        "every drive enabled in CSP before measuring"
    );
    let mut k = 0i32;
    c.bench_function("sim_6_drives_one_csp_cycle", |b| {
        b.iter(|| {
            k += 1;
            // A triangle wave, 10 counts per cycle (5000 counts/s): inside every limit.
            let phase = k % 4000;
            let target = black_box(10 * if phase < 2000 { phase } else { 4000 - phase });
            for i in 0..nodes.len() {
                let f = rpdo(nodes[i].node_id(), 0x0F, target);
                for n in nodes.iter_mut() {
                    n.handle(&f, t, &mut out);
                }
            }
            for n in nodes.iter_mut() {
                n.handle(&sync, t, &mut out);
            }
            t += Duration::from_millis(2);
            for n in nodes.iter_mut() {
                n.tick(t, &mut out);
            }
            black_box(out.len());
            out.clear();
        })
    });
    assert!(
        nodes.iter().all(|n| n.state() == State::OperationEnabled),
        "the measured cycles were normal CSP cycles, not faults"
    );
}

criterion_group!(sim, benches);
criterion_main!(sim);
