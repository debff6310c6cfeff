//! Shared helpers of the `record_*` integration tests: realistic records and file readers.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::Path;

use cannula::control::vocabulary::Mode;
use cannula::record::{
    CanDirection, CanRecord, DriveSample, RecorderConfig, StateRecord, TipPose, MAX_DRIVES,
};

/// 2026-12-14T09:00:00Z, ns: recordings in tests use a fixed start so they are reproducible.
pub const T0_NS: u64 = 1_797_238_800_000_000_000;
/// 500 Hz.
pub const PERIOD_NS: u64 = 2_000_000;
/// CAN frames per cycle in a 3-tube robot: 6 TPDOs in, 6 RPDOs out, 1 SYNC.
pub const FRAMES_PER_CYCLE: usize = 13;

pub const CONFIG_TOML: &str = "[robot]\nname = \"bench\"\n[[tube]]\nouter_diameter_mm = 1.2\n";

const STATES: [&str; 3] = ["operation_enabled", "switched_on", "fault"];

pub fn state(cycle: u64) -> StateRecord {
    let mut s = StateRecord::EMPTY;
    s.cycle = cycle;
    s.time_ns = T0_NS + cycle * PERIOD_NS;
    s.lateness_ns = (cycle % 17) as i64 * 1000 - 3000;
    s.mode = if cycle < 100 {
        Mode::Hold
    } else {
        Mode::MoveTip
    };
    s.tube_count = 3;
    for i in 0..3 {
        s.measured.translation_mm[i] = 10.0 * i as f64 + cycle as f64 * 1e-3;
        s.measured.rotation_rad[i] = 0.1 * i as f64 - cycle as f64 * 1e-4;
        s.commanded.translation_mm[i] = s.measured.translation_mm[i] + 0.01;
        s.commanded.rotation_rad[i] = s.measured.rotation_rad[i] - 0.001;
    }
    s.tip_measured = TipPose {
        position_mm: [1.0, -2.0, 120.0 + cycle as f64 * 1e-3],
        orientation_xyzw: [0.0, 0.0, 0.0, 1.0],
    };
    s.tip_target = TipPose {
        position_mm: [5.0, 0.0, 120.0],
        orientation_xyzw: [0.0, 0.0, (0.1f64).sin(), (0.1f64).cos()],
    };
    s.ik_iterations = (cycle % 5) as u32;
    s.ik_residual = if cycle.is_multiple_of(5) {
        f64::NAN
    } else {
        1e-7
    };
    s.stability_margin = 0.4;
    s.max_strain = 0.031;
    s.drive_count = 6;
    for d in 0..MAX_DRIVES.min(6) {
        s.drives[d] = DriveSample {
            node: d as u8 + 1,
            statusword: 0x0637,
            state: STATES[(cycle as usize + d) % 2],
            position: (cycle as i32) * 10 - d as i32 * 1000,
        };
    }
    s
}

pub fn frame(cycle: u64, k: usize) -> CanRecord {
    let tx = k >= 6;
    CanRecord {
        time_ns: T0_NS + cycle * PERIOD_NS + k as u64 * 1000,
        direction: if tx {
            CanDirection::Tx
        } else {
            CanDirection::Rx
        },
        id: if k == 12 {
            0x080
        } else if tx {
            0x200 + k as u16 - 5
        } else {
            0x180 + k as u16 + 1
        },
        len: if k == 12 { 0 } else { 8 },
        data: [k as u8, (cycle & 0xff) as u8, 2, 3, 4, 5, 6, 7],
    }
}

pub fn config(dir: &Path) -> RecorderConfig {
    let mut c = RecorderConfig::new(dir);
    c.file_stem = Some("test-run".into());
    c.config_toml = CONFIG_TOML.into();
    c.tube_outer_diameters_mm = vec![0.8, 1.4, 2.0];
    // Tests do not need the durability of fsync; it only slows the shared machine.
    c.sync_on_flush = false;
    c
}

/// A backbone callback: three straight tubes along z, lengths from the measured translations.
pub fn backbone() -> cannula::record::BackboneFn {
    Box::new(|s: &StateRecord| {
        (0..s.tubes())
            .map(|i| {
                let len = 50.0 + s.measured.translation_mm[i];
                (0..=10)
                    .map(|k| [0.0, 0.0, len * k as f64 / 10.0])
                    .collect()
            })
            .collect()
    })
}

/// Every message of a (complete) file, in file order.
pub fn messages(buf: &[u8]) -> Vec<mcap::Message<'static>> {
    mcap::MessageStream::new(buf)
        .expect("stream")
        .collect::<Result<Vec<_>, _>>()
        .expect("every message readable")
}

pub fn by_topic<'a>(
    msgs: &'a [mcap::Message<'static>],
) -> BTreeMap<String, Vec<&'a mcap::Message<'static>>> {
    let mut map: BTreeMap<String, Vec<_>> = BTreeMap::new();
    for m in msgs {
        map.entry(m.channel.topic.clone()).or_default().push(m);
    }
    map
}

pub fn json(m: &mcap::Message<'_>) -> serde_json::Value {
    serde_json::from_slice(&m.data).expect("message is JSON")
}

/// Asserts that each channel's sequence numbers run 1, 2, 3, ... without a gap.
pub fn assert_sequences_contiguous(msgs: &[mcap::Message<'static>]) {
    for (topic, list) in by_topic(msgs) {
        for (i, m) in list.iter().enumerate() {
            assert_eq!(
                m.sequence,
                i as u32 + 1,
                "{topic}: sequence gap at message {i}"
            );
        }
    }
}
