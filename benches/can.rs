//! Cost of the frame-level bus on the control loop's path: one CSP cycle for six drives over the
//! in-process bus (6 RPDOs + SYNC out, 6 TPDOs back), and python-can's wire codec per frame.
//!
//!     cargo bench --bench can

use std::hint::black_box;
use std::time::Duration;

use cannula::can::inproc::InprocBus;
use cannula::can::msgpack::{decode, encode, MAX_ENCODED_LEN};
use cannula::can::{Bus, Frame};
use criterion::{criterion_group, criterion_main, Criterion};

fn inproc_cycle(c: &mut Criterion) {
    let mut master = InprocBus::new("bench");
    let mut drives: Vec<InprocBus> = (0..6).map(|_| master.endpoint()).collect();
    let sync = Frame::new(0x080, &[]).unwrap();
    c.bench_function(
        "inproc: one CSP cycle, 6 drives (13 frames sent, 78 deliveries)",
        |b| {
            b.iter(|| {
                for k in 0..6u16 {
                    let rpdo =
                        Frame::new(0x201 + k, &[0x0F, 0x00, 0x10, 0x27, 0x00, 0x00]).unwrap();
                    master.send(&rpdo).unwrap();
                }
                master.send(&sync).unwrap();
                for (k, d) in drives.iter_mut().enumerate() {
                    while let Some(r) = d.try_recv().unwrap() {
                        black_box(r);
                    }
                    let tpdo =
                        Frame::new(0x181 + k as u16, &[0x37, 0x06, 0x10, 0x27, 0, 0]).unwrap();
                    d.send(&tpdo).unwrap();
                }
                while let Some(r) = master.recv_timeout(Duration::ZERO).unwrap() {
                    black_box(r);
                }
            })
        },
    );
}

fn codec(c: &mut Criterion) {
    let frame = Frame::new(0x601, &[0x40, 0x41, 0x60, 0, 0, 0, 0, 0]).unwrap();
    let mut buf = [0u8; MAX_ENCODED_LEN];
    let n = encode(&frame, 1.0e9, &mut buf);
    c.bench_function("msgpack: encode one 8-byte frame", |b| {
        b.iter(|| encode(black_box(&frame), black_box(1.0e9), &mut buf))
    });
    let datagram = buf[..n].to_vec();
    c.bench_function("msgpack: decode one 8-byte frame", |b| {
        b.iter(|| decode(black_box(&datagram)).unwrap())
    });
}

criterion_group!(benches, inproc_cycle, codec);
criterion_main!(benches);
