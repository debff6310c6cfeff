//! Realistic recordings for the review tests and the review benchmark, made with the recorder's
//! own API, and the ground truth of what went into them.
//!
//! A run goes through the modes a bench session does (disabled, homing, hold, move_tip, a
//! fault with its EMCY, reset, move_joints, hold), with a lagging drive response (tracking
//! error), jittery wake-ups with a heavy tail, one overrun that skips cycles, a few IK failures
//! before the fault, operator commands (one refused) and marks, and a writer stall that makes
//! the recorder drop a known number of state records.
#![allow(dead_code, clippy::needless_range_loop)]

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use cannula::control::vocabulary::Mode;
use cannula::record::{
    CanDirection, CanRecord, DriveSample, LogLevel, LoopEvent, Recorder, RecorderConfig,
    StateRecord, TipPose,
};

pub const PERIOD_NS: u64 = 2_000_000;
pub const FRAMES_PER_CYCLE: usize = 13;
pub const TUBES: usize = 3;

/// The robot description stored in the recording (names and strain limits are read back).
pub const CONFIG_TOML: &str = r#"
[[tubes]]
name = "inner"
outer_diameter_mm = 0.8
strain_limit = 0.08
[[tubes]]
name = "middle"
outer_diameter_mm = 1.27
strain_limit = 0.08
[[tubes]]
name = "outer"
outer_diameter_mm = 2.39
strain_limit = 0.07
"#;

/// Mode schedule: (first cycle, mode).
pub const SCHEDULE: [(u64, &str); 8] = [
    (0, "disabled"),
    (150, "homing"),
    (400, "hold"),
    (600, "move_tip"),
    (1300, "fault"),
    (1500, "hold"),
    (1700, "move_joints"),
    (2000, "hold"),
];
/// Cycles of the paced run (4.8 s at 500 Hz).
pub const CYCLES: u64 = 2400;
/// The loop skips these cycle numbers (an overrun of three periods).
pub const OVERRUN_SKIP: std::ops::Range<u64> = 1000..1003;
/// Cycles whose IK ends far from the target (failures), just before the fault.
pub const IK_FAIL: std::ops::Range<u64> = 1290..1295;
pub const FAULT_CYCLE: u64 = 1300;
/// The writer stalls at the first backbone at or after this cycle; the loop then pushes until
/// `DROPPED` records have been refused.
pub const STALL_AT: u64 = 2050;
pub const DROPPED: u64 = 40;
pub const STATE_RING: usize = 256;
/// How far an unpaced run may run ahead of the writer, in cycles (well inside both rings).
const UNPACED_LEAD: u64 = 2000;
pub const MARK_START: (u64, &str) = (600, "start of sweep");
pub const MARK_END: (u64, &str) = (1900, "end of sweep");
pub const STABILITY_MIN: (u64, f64) = (1111, 0.21);
pub const STRAIN_PEAK: (u64, f64) = (1234, 0.052);

pub fn mode_at(cycle: u64) -> &'static str {
    SCHEDULE
        .iter()
        .rev()
        .find(|(c, _)| cycle >= *c)
        .map_or("disabled", |s| s.1)
}

/// A small deterministic generator (the same run every time).
pub struct Lcg(u64);

impl Lcg {
    pub fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// What went into a recording.
pub struct Truth {
    pub path: PathBuf,
    /// Every state the recorder accepted, in order.
    pub states: Vec<StateRecord>,
    /// Wall-clock ns of the first cycle (time 0 of the review).
    pub t0_ns: u64,
    pub dropped: u64,
    pub commands: Vec<(u64, &'static str, bool)>,
    pub frames: u64,
}

pub struct Spec {
    pub cycles: u64,
    /// Sleep so cycle times follow the wall clock (commands and marks, stamped by the recorder
    /// with the wall clock, then line up with the cycles).
    pub paced: bool,
    /// Stall the writer to force drops.
    pub stall: bool,
    pub can: bool,
}

impl Spec {
    pub const TEST: Spec = Spec {
        cycles: CYCLES,
        paced: true,
        stall: true,
        can: true,
    };
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

/// Commanded joints of a cycle: each mode moves the stages differently.
fn commanded(cycle: u64, t: f64) -> ([f64; TUBES], [f64; TUBES]) {
    let mut tr = [-100.0, -60.0, -30.0];
    let mut rot = [0.0; TUBES];
    match mode_at(cycle) {
        "homing" => {
            let f = (cycle - 150) as f64 / 250.0;
            for (i, v) in tr.iter_mut().enumerate() {
                *v = -120.0 + 20.0 * f + 10.0 * i as f64 * f;
            }
        }
        "move_tip" => {
            let s = t - 1.2;
            for i in 0..TUBES {
                tr[i] += 8.0 * (s * (1.0 + i as f64 * 0.3)).sin();
                rot[i] = 0.6 * (s * 2.0 + i as f64).sin();
            }
        }
        "move_joints" => {
            let s = t - 3.4;
            for i in 0..TUBES {
                tr[i] += 15.0 * s;
                rot[i] = -0.8 * s * (i as f64 + 1.0);
            }
        }
        _ => {}
    }
    (tr, rot)
}

/// Makes a recording in `dir`; returns what went in.
pub fn record_run(dir: &Path, spec: &Spec) -> Truth {
    let mut cfg = RecorderConfig::new(dir);
    cfg.file_stem = Some("bench-run".into());
    cfg.config_toml = CONFIG_TOML.into();
    cfg.tube_outer_diameters_mm = vec![0.8, 1.27, 2.39];
    cfg.sync_on_flush = false;
    cfg.state_ring_capacity = if spec.stall { STATE_RING } else { 4096 };
    cfg.can_ring_capacity = 64 * 1024;
    cfg.metadata.insert("mode".into(), "sim".into());

    // The backbone callback draws three arcs; at the stall cycle it blocks until released.
    let stalled = Arc::new(AtomicBool::new(!spec.stall));
    let (entered_tx, entered_rx) = mpsc::channel::<()>();
    let (release_tx, release_rx) = mpsc::channel::<()>();
    let entered_tx = Mutex::new(entered_tx);
    let release_rx = Mutex::new(release_rx);
    let flag = stalled.clone();
    // The last cycle the writer has reached (the callback runs on the writer thread): unpaced
    // runs wait on it so the rings never overflow.
    let progress = Arc::new(AtomicU64::new(0));
    let writer_at = progress.clone();
    let backbone: cannula::record::BackboneFn = Box::new(move |s: &StateRecord| {
        writer_at.store(s.cycle, Ordering::Relaxed);
        if s.cycle >= STALL_AT && !flag.swap(true, Ordering::SeqCst) {
            let _ = entered_tx.lock().unwrap().send(());
            let _ = release_rx.lock().unwrap().recv();
        }
        (0..s.tubes())
            .map(|i| {
                let len = 60.0 + 40.0 * i as f64 + s.measured.translation_mm[i] * 0.2;
                let kappa = 0.01 + 0.004 * i as f64;
                let phi = s.measured.rotation_rad[i];
                (0..=20)
                    .map(|k| {
                        let sarc = len * k as f64 / 20.0;
                        let r = (1.0 - (kappa * sarc).cos()) / kappa;
                        [r * phi.cos(), r * phi.sin(), (kappa * sarc).sin() / kappa]
                    })
                    .collect()
            })
            .collect()
    });
    let (recorder, mut rings) = Recorder::start(cfg, Some(backbone)).unwrap();
    let handle = recorder.handle();

    let t0 = now_ns() + 20_000_000;
    let mut rng = Lcg(7);
    let mut truth = Truth {
        path: PathBuf::new(),
        states: Vec::with_capacity(spec.cycles as usize),
        t0_ns: t0,
        dropped: 0,
        commands: Vec::new(),
        frames: 0,
    };
    let mut measured_tr = [-120.0, -60.0, -30.0];
    let mut measured_rot = [0.0; TUBES];
    let mut waiting_for_stall = false;
    let mut refused_since_stall = 0u64;
    let mut stall_done = false;
    let mut cycle = 0u64;
    while cycle < spec.cycles {
        if OVERRUN_SKIP.contains(&cycle) {
            cycle += 1;
            continue;
        }
        let time_ns = t0 + cycle * PERIOD_NS;
        if !spec.paced {
            while cycle > progress.load(Ordering::Relaxed) + UNPACED_LEAD {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        if spec.paced && !waiting_for_stall && cycle.is_multiple_of(10) {
            let now = now_ns();
            if time_ns > now {
                std::thread::sleep(Duration::from_nanos(time_ns - now));
            }
        }
        // Operator side, at the times the operator acted.
        let cmd = |c: u64| -> Option<(&'static str, serde_json::Value, serde_json::Value)> {
            use serde_json::json;
            Some(match c {
                140 => (
                    "enable",
                    json!({"id": 1, "cmd": "enable"}),
                    json!({"id": 1, "ok": true}),
                ),
                150 => (
                    "home",
                    json!({"id": 2, "cmd": "home"}),
                    json!({"id": 2, "ok": true}),
                ),
                600 => (
                    "move_tip",
                    json!({"id": 3, "cmd": "move_tip", "position_mm": [5, 0, 120], "speed_mm_s": 10}),
                    json!({"id": 3, "ok": true}),
                ),
                1400 => (
                    "move_tip",
                    json!({"id": 4, "cmd": "move_tip", "position_mm": [0, 5, 120]}),
                    json!({"id": 4, "ok": false, "error": "in fault: reset_fault first"}),
                ),
                1500 => (
                    "reset_fault",
                    json!({"id": 5, "cmd": "reset_fault"}),
                    json!({"id": 5, "ok": true}),
                ),
                1700 => (
                    "move_joints",
                    json!({"id": 6, "cmd": "move_joints", "beta_mm": [-85, -45, -15]}),
                    json!({"id": 6, "ok": true}),
                ),
                _ => return None,
            })
        };
        if spec.paced {
            if let Some((name, req, rep)) = cmd(cycle) {
                let ok = rep["ok"].as_bool().unwrap();
                handle.command(req, rep).unwrap();
                truth.commands.push((cycle, name, ok));
            }
            if cycle == MARK_START.0 {
                handle.mark(MARK_START.1).unwrap();
            }
            if cycle == MARK_END.0 {
                handle.mark(MARK_END.1).unwrap();
            }
        }

        let t = (cycle * PERIOD_NS) as f64 * 1e-9;
        let mode = mode_at(cycle);
        let (ctr, crot) = commanded(cycle, t);
        if mode != "fault" {
            for i in 0..TUBES {
                measured_tr[i] += 0.15 * (ctr[i] - measured_tr[i]) + (rng.next() - 0.5) * 0.002;
                measured_rot[i] += 0.15 * (crot[i] - measured_rot[i]);
            }
        }
        let mut s = StateRecord::EMPTY;
        s.cycle = cycle;
        s.time_ns = time_ns;
        let u = rng.next();
        s.lateness_ns = if u < 0.002 {
            500_000 + (rng.next() * 2_000_000.0) as i64
        } else if u < 0.01 {
            -5_000
        } else {
            40_000 + (rng.next() * 80_000.0) as i64
        };
        if cycle == OVERRUN_SKIP.end {
            // The loop's own account of the overrun: the periods it skipped, and the lateness
            // from the deadline it missed (three periods and a bit).
            s.missed_cycles = OVERRUN_SKIP.end - OVERRUN_SKIP.start;
            s.lateness_ns = (s.missed_cycles * PERIOD_NS) as i64 + 300_000;
        }
        s.mode = Mode::from_name(mode).expect("a mode of the schedule");
        s.tube_count = TUBES as u8;
        s.measured.translation_mm[..TUBES].copy_from_slice(&measured_tr);
        s.measured.rotation_rad[..TUBES].copy_from_slice(&measured_rot);
        s.commanded.translation_mm[..TUBES].copy_from_slice(&ctr);
        s.commanded.rotation_rad[..TUBES].copy_from_slice(&crot);
        let a = 0.3 * t;
        s.tip_target = TipPose {
            position_mm: [5.0 * a.cos(), 5.0 * a.sin(), 120.0 + t],
            orientation_xyzw: [0.0, 0.0, (a / 2.0).sin(), (a / 2.0).cos()],
        };
        let lag = (measured_tr[0] - ctr[0]) * 0.1;
        let b = a + 0.002;
        s.tip_measured = TipPose {
            position_mm: [5.0 * a.cos() + lag, 5.0 * a.sin(), 120.0 + t - lag * 0.5],
            orientation_xyzw: [0.0, 0.0, (b / 2.0).sin(), (b / 2.0).cos()],
        };
        if mode == "move_tip" {
            s.ik_iterations = 2 + (cycle % 5) as u32;
            s.ik_residual = 1e-6 * (1.0 + rng.next());
            if IK_FAIL.contains(&cycle) {
                s.ik_iterations = 60;
                s.ik_residual = if cycle == IK_FAIL.start {
                    f64::NAN
                } else {
                    0.5
                };
            }
        }
        s.stability_margin = 0.6 - 0.1 * (t * 0.5).sin().abs();
        s.max_strain = 0.03 + 0.01 * (t * 0.7).sin().abs();
        if cycle == STABILITY_MIN.0 {
            s.stability_margin = STABILITY_MIN.1;
        }
        if cycle == STRAIN_PEAK.0 {
            s.max_strain = STRAIN_PEAK.1;
        }
        s.drive_count = 6;
        for d in 0..6 {
            let faulted = mode == "fault" && d == 3;
            s.drives[d] = DriveSample {
                node: d as u8 + 1,
                statusword: if faulted { 0x0608 } else { 0x0637 },
                state: if faulted {
                    "fault"
                } else {
                    "operation_enabled"
                },
                position: ((if d % 2 == 0 {
                    measured_tr[d / 2]
                } else {
                    measured_rot[d / 2]
                }) * 1000.0) as i32,
            };
        }
        if cycle == FAULT_CYCLE {
            let e = LoopEvent::new(time_ns, LogLevel::Error, "EMCY")
                .node(4)
                .code(0x8611);
            assert!(rings.push_event(&e));
        }
        if rings.push_state(&s) {
            truth.states.push(s);
        } else if waiting_for_stall {
            refused_since_stall += 1;
            truth.dropped += 1;
        } else {
            panic!("state ring full at cycle {cycle} outside the planned stall");
        }
        if spec.can {
            for k in 0..FRAMES_PER_CYCLE {
                let tx = k >= 6;
                let f = CanRecord {
                    time_ns: time_ns + k as u64 * 1000,
                    direction: if tx {
                        CanDirection::Tx
                    } else {
                        CanDirection::Rx
                    },
                    id: if k == 12 {
                        0x080
                    } else if tx {
                        0x201 + (k as u16 - 6)
                    } else {
                        0x181 + k as u16
                    },
                    len: if k == 12 { 0 } else { 8 },
                    data: [k as u8, (cycle & 0xff) as u8, 0x37, 0x06, 0, 0, 0, 0],
                };
                assert!(rings.push_can(&f), "CAN ring full at cycle {cycle}");
                truth.frames += 1;
            }
        }
        // The writer is stuck once it reaches the stall cycle: from then on the ring fills and
        // the loop's pushes are refused (counted), until DROPPED of them have been.
        if spec.stall
            && cycle >= STALL_AT
            && !waiting_for_stall
            && !stall_done
            && stalled.load(Ordering::SeqCst)
        {
            entered_rx.recv().unwrap();
            waiting_for_stall = true;
        }
        if waiting_for_stall && refused_since_stall == DROPPED {
            release_tx.send(()).unwrap();
            waiting_for_stall = false;
            stall_done = true;
            // Let the writer drain the full ring before the loop goes on (no further drops).
            std::thread::sleep(Duration::from_millis(50));
        }
        cycle += 1;
    }
    let summary = recorder.finish().unwrap();
    assert_eq!(summary.stats.state_dropped, truth.dropped);
    truth.path = summary.path;
    truth
}

/// Cuts `finished` in the middle of one of its chunks (the one holding the state at about
/// `fraction` of the file) and writes it as `NAME.mcap.partial`, as a crash leaves it. Returns
/// the partial path and the state cycles in the complete chunks before the cut.
pub fn cut_mid_chunk(finished: &Path, fraction: f64) -> (PathBuf, Vec<u64>) {
    let bytes = std::fs::read(finished).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("indexed file");
    let chunks = &summary.chunk_indexes;
    let k = ((chunks.len() as f64 * fraction) as usize).clamp(1, chunks.len() - 1);
    let cut = &chunks[k];
    let at = (cut.chunk_start_offset + cut.chunk_length / 2) as usize;
    let mut kept = Vec::new();
    for ci in &chunks[..k] {
        for m in summary.stream_chunk(&bytes, ci).unwrap() {
            let m = m.unwrap();
            if m.channel.topic == "/cannula/state" {
                let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
                kept.push(v["cycle"].as_u64().unwrap());
            }
        }
    }
    let partial = PathBuf::from(format!("{}.partial", finished.display()));
    std::fs::write(&partial, &bytes[..at]).unwrap();
    (partial, kept)
}

/// RMS and max of |errors|.
pub fn rms_max(errors: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut n, mut sq, mut max) = (0.0, 0.0, 0.0f64);
    for e in errors.filter(|e| e.is_finite()) {
        n += 1.0;
        sq += e * e;
        max = max.max(e.abs());
    }
    ((sq / n).sqrt(), max)
}

/// Nearest-rank percentile.
pub fn percentile(values: &[f64], q: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1]
}
