//! Throughput of the MCAP recorder at the controller's load: 500 Hz `/cannula/state`, 13 CAN
//! frames per cycle, tf at 100 Hz and a 3-tube backbone at 30 Hz.
//!
//! `cargo run --release --example record_throughput -- [--seconds N] [--paced]
//! [--compression zstd|lz4|none] [--dir DIR]` (`--dir` keeps the recording, else a temp dir).
//!
//! Unpaced (default): pushes N simulated seconds as fast as the writer takes them (the producer
//! spins on a full ring, which the real loop never does) and prints how many times real time the
//! writer sustains. `--paced`: pushes at 500 Hz in real time like the loop, and prints the drops
//! (the goal is zero) and the process CPU time the recording cost.

use std::time::{Duration, Instant};

use cannula::record::{
    CanDirection, CanRecord, Compression, DriveSample, Recorder, RecorderConfig, StateRecord,
};

const RATE_HZ: u64 = 500;
const FRAMES: usize = 13;

fn state(cycle: u64, t0: u64) -> StateRecord {
    let mut s = StateRecord::EMPTY;
    s.cycle = cycle;
    s.time_ns = t0 + cycle * (1_000_000_000 / RATE_HZ);
    s.lateness_ns = (cycle % 97) as i64 * 311;
    s.mode = cannula::control::vocabulary::Mode::MoveTip;
    s.tube_count = 3;
    let x = cycle as f64 * 1e-3;
    for i in 0..3 {
        s.measured.translation_mm[i] = 20.0 * i as f64 + x.sin() * 5.0;
        s.measured.rotation_rad[i] = (x + i as f64).cos();
        s.commanded.translation_mm[i] = s.measured.translation_mm[i] + 1e-3;
        s.commanded.rotation_rad[i] = s.measured.rotation_rad[i] - 1e-4;
    }
    s.tip_measured.position_mm = [x.sin(), x.cos(), 120.0 + x];
    s.tip_target.position_mm = [1.0, 0.0, 121.0];
    s.ik_iterations = 3;
    s.ik_residual = 1.234e-7 * (1.0 + x.sin());
    s.stability_margin = 0.42 + 0.01 * x.cos();
    s.max_strain = 0.0312 + 1e-4 * x.sin();
    s.drive_count = 6;
    for d in 0..6 {
        s.drives[d] = DriveSample {
            node: d as u8 + 1,
            statusword: 0x1637,
            state: "operation_enabled",
            position: (s.measured.translation_mm[d % 3] * 1000.0) as i32,
        };
    }
    s
}

fn frame(s: &StateRecord, k: usize) -> CanRecord {
    let p = s.drives[k % 6].position.to_le_bytes();
    CanRecord {
        time_ns: s.time_ns + k as u64 * 5_000,
        direction: if k < 6 {
            CanDirection::Rx
        } else {
            CanDirection::Tx
        },
        id: if k == 12 {
            0x80
        } else if k < 6 {
            0x181 + k as u16
        } else {
            0x201 + k as u16 - 6
        },
        len: if k == 12 { 0 } else { 8 },
        data: [0x37, 0x16, p[0], p[1], p[2], p[3], 0, 0],
    }
}

fn cpu_seconds() -> f64 {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage fills the struct it is given; RUSAGE_SELF is always valid.
    let usage = unsafe {
        libc::getrusage(libc::RUSAGE_SELF, usage.as_mut_ptr());
        usage.assume_init()
    };
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(usage.ru_utime) + tv(usage.ru_stime)
}

fn main() {
    let mut seconds = 10u64;
    let mut paced = false;
    let mut compression = Compression::Zstd;
    let mut keep: Option<std::path::PathBuf> = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--seconds" => {
                seconds = args
                    .next()
                    .and_then(|v| v.parse().ok())
                    .expect("--seconds N")
            }
            "--paced" => paced = true,
            "--dir" => keep = Some(args.next().expect("--dir DIR").into()),
            "--compression" => {
                compression = match args.next().as_deref() {
                    Some("zstd") => Compression::Zstd,
                    Some("lz4") => Compression::Lz4,
                    Some("none") => Compression::None,
                    other => panic!("--compression zstd|lz4|none, got {other:?}"),
                }
            }
            other => panic!("unknown argument {other}"),
        }
    }
    let tmp = tempfile::tempdir().expect("temp dir");
    let mut cfg = RecorderConfig::new(keep.as_deref().unwrap_or(tmp.path()));
    cfg.compression = compression;
    cfg.tube_outer_diameters_mm = vec![0.9, 1.5, 2.2];
    let backbone: cannula::record::BackboneFn = Box::new(|s: &StateRecord| {
        (0..s.tubes())
            .map(|i| {
                let len = 60.0 + s.measured.translation_mm[i];
                (0..=50)
                    .map(|k| {
                        let u = len * k as f64 / 50.0;
                        [0.002 * u * u, 0.0, u]
                    })
                    .collect()
            })
            .collect()
    });
    let (recorder, mut rings) = Recorder::start(cfg, Some(backbone)).expect("start recorder");
    let t0 = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    let cycles = seconds * RATE_HZ;
    let period = Duration::from_nanos(1_000_000_000 / RATE_HZ);
    let cpu0 = cpu_seconds();
    let start = Instant::now();
    let mut spins = 0u64;
    // Loop-side cost of one cycle's pushes (1 state + 13 frames), ns, preallocated.
    let mut push_ns: Vec<u32> = Vec::with_capacity(cycles as usize);
    for c in 0..cycles {
        let s = state(c, t0);
        if paced {
            let deadline = start + period * c as u32;
            if let Some(d) = deadline.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
            let frames: [CanRecord; FRAMES] = std::array::from_fn(|k| frame(&s, k));
            let t = Instant::now();
            rings.push_state(&s);
            for f in &frames {
                rings.push_can(f);
            }
            push_ns.push(t.elapsed().as_nanos() as u32);
        } else {
            while !rings.push_state(&s) {
                spins += 1;
                std::thread::yield_now();
            }
            for k in 0..FRAMES {
                while !rings.push_can(&frame(&s, k)) {
                    spins += 1;
                    std::thread::yield_now();
                }
            }
        }
    }
    let pushed = start.elapsed();
    let summary = recorder.finish().expect("finish");
    let wall = start.elapsed();
    let cpu = cpu_seconds() - cpu0;
    let size = std::fs::metadata(&summary.path)
        .map(|m| m.len())
        .unwrap_or(0);
    let total: u64 = summary.messages.values().sum();
    println!(
        "{} s of 500 Hz state + {FRAMES} CAN frames/cycle, {:?}, {}",
        seconds,
        compression,
        if paced {
            "paced in real time"
        } else {
            "unpaced"
        }
    );
    println!("recording: {}", summary.path.display());
    println!(
        "messages: {total} ({} state, {} can, {} tf, {} backbone)",
        summary.messages["/cannula/state"],
        summary.messages["/cannula/can"],
        summary.messages["/cannula/tf"],
        summary.messages["/cannula/backbone"]
    );
    println!(
        "wall {:.3} s (pushing {:.3} s), {:.0} messages/s, {:.1}x real time",
        wall.as_secs_f64(),
        pushed.as_secs_f64(),
        total as f64 / wall.as_secs_f64(),
        seconds as f64 / wall.as_secs_f64()
    );
    println!(
        "file {:.2} MB = {:.1} kB per recorded second; process CPU {:.3} s = {:.1}% of one core per recorded second",
        size as f64 / 1e6,
        size as f64 / 1e3 / seconds as f64,
        cpu,
        100.0 * cpu / seconds as f64
    );
    if paced {
        println!(
            "drops: state {}, can {}",
            summary.stats.state_dropped, summary.stats.can_dropped
        );
        push_ns.sort_unstable();
        let q = |p: f64| push_ns[((push_ns.len() - 1) as f64 * p) as usize];
        println!(
            "loop-side push per cycle (1 state + {FRAMES} frames): p50 {} ns, p99 {} ns, p99.9 {} ns, max {} ns",
            q(0.5),
            q(0.99),
            q(0.999),
            push_ns.last().copied().unwrap_or(0)
        );
    } else {
        // Unpaced, every refused push is retried (and counted by the recorder as a drop).
        println!("producer retries on a full ring: {spins}");
    }
}
