//! The JSON form of every recorded topic, serialized on the writer thread.
//!
//! The loop's `Copy` records are turned into borrowed view structs here, so only the entries
//! that are present (`tube_count`, `drive_count`) reach the file. The foxglove messages follow
//! Foxglove's well-known schemas field for field (see [`super::schemas`]).

use serde::Serialize;

use super::types::{CanRecord, StateRecord, TipPose, TubeJoints};
use crate::control::vocabulary::Mode;

/// `{sec, nsec}` as Foxglove's `time` type.
#[derive(Debug, Clone, Copy, Serialize, PartialEq, Eq)]
pub struct Time {
    pub sec: u64,
    pub nsec: u32,
}

impl Time {
    pub fn from_ns(ns: u64) -> Time {
        Time {
            sec: ns / 1_000_000_000,
            nsec: (ns % 1_000_000_000) as u32,
        }
    }
}

/// `{sec, nsec}` as Foxglove's `duration` type.
#[derive(Debug, Clone, Copy, Serialize, PartialEq, Eq)]
pub struct Duration {
    pub sec: i64,
    pub nsec: u32,
}

#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Quaternion {
    fn from_xyzw(q: [f64; 4]) -> Quaternion {
        Quaternion {
            x: q[0],
            y: q[1],
            z: q[2],
            w: q[3],
        }
    }
}

#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Color {
    pub r: f64,
    pub g: f64,
    pub b: f64,
    pub a: f64,
}

// ---- /cannula/state ----

#[derive(Serialize)]
struct JointsView<'a> {
    translation_mm: &'a [f64],
    rotation_rad: &'a [f64],
}

impl<'a> JointsView<'a> {
    fn new(j: &'a TubeJoints, n: usize) -> Self {
        JointsView {
            translation_mm: &j.translation_mm[..n],
            rotation_rad: &j.rotation_rad[..n],
        }
    }
}

#[derive(Serialize)]
struct PoseView {
    position_mm: Vector3,
    orientation: Quaternion,
}

impl PoseView {
    fn new(p: &TipPose) -> Self {
        PoseView {
            position_mm: Vector3 {
                x: p.position_mm[0],
                y: p.position_mm[1],
                z: p.position_mm[2],
            },
            orientation: Quaternion::from_xyzw(p.orientation_xyzw),
        }
    }
}

#[derive(Serialize)]
struct DriveView {
    node: u8,
    statusword: u16,
    state: &'static str,
    position: i32,
}

#[derive(Serialize)]
struct IkView {
    iterations: u32,
    residual: f64,
}

#[derive(Serialize)]
struct StateView<'a> {
    cycle: u64,
    missed_cycles: u64,
    timestamp: Time,
    lateness_ns: i64,
    mode: Mode,
    measured: JointsView<'a>,
    commanded: JointsView<'a>,
    tip_measured: PoseView,
    tip_target: PoseView,
    ik: IkView,
    stability_margin: f64,
    max_strain: f64,
    drives: DrivesView<'a>,
}

/// Serializes the present drives as an array without collecting them into a `Vec`.
struct DrivesView<'a>(&'a [super::types::DriveSample]);

impl Serialize for DrivesView<'_> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(self.0.iter().map(|d| DriveView {
            node: d.node,
            statusword: d.statusword,
            state: d.state,
            position: d.position,
        }))
    }
}

/// Appends the JSON of a state record to `out`.
pub fn write_state(out: &mut Vec<u8>, s: &StateRecord) -> serde_json::Result<()> {
    let n = s.tubes();
    let view = StateView {
        cycle: s.cycle,
        missed_cycles: s.missed_cycles,
        timestamp: Time::from_ns(s.time_ns),
        lateness_ns: s.lateness_ns,
        mode: s.mode,
        measured: JointsView::new(&s.measured, n),
        commanded: JointsView::new(&s.commanded, n),
        tip_measured: PoseView::new(&s.tip_measured),
        tip_target: PoseView::new(&s.tip_target),
        ik: IkView {
            iterations: s.ik_iterations,
            residual: s.ik_residual,
        },
        stability_margin: s.stability_margin,
        max_strain: s.max_strain,
        drives: DrivesView(s.active_drives()),
    };
    serde_json::to_writer(out, &view)
}

// ---- /cannula/can ----

#[derive(Serialize)]
struct CanView<'a> {
    timestamp: Time,
    direction: &'static str,
    id: u16,
    len: u8,
    data: &'a [u8],
}

/// Appends the JSON of a CAN frame record to `out`.
pub fn write_can(out: &mut Vec<u8>, c: &CanRecord) -> serde_json::Result<()> {
    serde_json::to_writer(
        out,
        &CanView {
            timestamp: Time::from_ns(c.time_ns),
            direction: c.direction.as_str(),
            id: c.id,
            len: c.payload().len() as u8,
            data: c.payload(),
        },
    )
}

// ---- /cannula/command ----

/// One operator request and the daemon's reply.
#[derive(Serialize)]
pub struct CommandMessage<'a> {
    pub timestamp: Time,
    pub request: &'a serde_json::Value,
    pub reply: &'a serde_json::Value,
}

// ---- /cannula/recorder ----

/// The recorder's own counters, written about once a second and at the end.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq, Eq)]
pub struct RecorderStats {
    /// State records the loop could not push because the ring was full.
    pub state_dropped: u64,
    /// CAN records the loop could not push because the ring was full.
    pub can_dropped: u64,
    /// Loop events the loop could not push because the ring was full.
    pub event_dropped: u64,
    /// Operator-side messages (commands, events, marks) refused because the queue was full.
    pub async_dropped: u64,
    /// State records written to the file so far.
    pub state_written: u64,
    /// CAN records written to the file so far.
    pub can_written: u64,
    /// Messages written on every topic so far, this one excluded.
    pub messages_written: u64,
}

#[derive(Serialize)]
pub(crate) struct StatsMessage {
    pub timestamp: Time,
    #[serde(flatten)]
    pub stats: RecorderStats,
}

// ---- /cannula/events: foxglove.Log ----

/// Foxglove log levels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum LogLevel {
    Debug = 1,
    Info = 2,
    Warning = 3,
    Error = 4,
    Fatal = 5,
}

#[derive(Serialize)]
pub(crate) struct LogMessage<'a> {
    pub timestamp: Time,
    pub level: u8,
    pub message: &'a str,
    pub name: &'a str,
    pub file: &'a str,
    pub line: u32,
}

// ---- /cannula/tf: foxglove.FrameTransforms ----

#[derive(Serialize)]
pub(crate) struct FrameTransform<'a> {
    pub timestamp: Time,
    pub parent_frame_id: &'a str,
    pub child_frame_id: &'a str,
    pub translation: Vector3,
    pub rotation: Quaternion,
}

#[derive(Serialize)]
pub(crate) struct FrameTransforms<'a> {
    pub transforms: [FrameTransform<'a>; 1],
}

/// The base -> tip transform of a state's measured tip, in metres.
pub(crate) fn tip_transform(s: &StateRecord) -> FrameTransforms<'static> {
    let p = s.tip_measured.position_mm;
    FrameTransforms {
        transforms: [FrameTransform {
            timestamp: Time::from_ns(s.time_ns),
            parent_frame_id: super::BASE_FRAME,
            child_frame_id: super::TIP_FRAME,
            translation: Vector3 {
                x: p[0] * 1e-3,
                y: p[1] * 1e-3,
                z: p[2] * 1e-3,
            },
            rotation: Quaternion::from_xyzw(s.tip_measured.orientation_xyzw),
        }],
    }
}

// ---- /cannula/backbone: foxglove.SceneUpdate ----

#[derive(Serialize)]
pub(crate) struct Pose {
    pub position: Vector3,
    pub orientation: Quaternion,
}

#[derive(Serialize)]
pub(crate) struct LinePrimitive {
    #[serde(rename = "type")]
    pub kind: u8,
    pub pose: Pose,
    pub thickness: f64,
    pub scale_invariant: bool,
    pub points: Vec<Vector3>,
    pub color: Color,
    pub colors: [Color; 0],
    pub indices: [u32; 0],
}

#[derive(Serialize)]
pub(crate) struct KeyValuePair {
    pub key: &'static str,
    pub value: String,
}

/// An empty primitive array (the backbone only uses lines).
type None0 = [u8; 0];

#[derive(Serialize)]
pub(crate) struct SceneEntity {
    pub timestamp: Time,
    pub frame_id: &'static str,
    pub id: &'static str,
    pub lifetime: Duration,
    pub frame_locked: bool,
    pub metadata: Vec<KeyValuePair>,
    pub arrows: None0,
    pub cubes: None0,
    pub spheres: None0,
    pub cylinders: None0,
    pub lines: Vec<LinePrimitive>,
    pub triangles: None0,
    pub texts: None0,
    pub models: None0,
}

#[derive(Serialize)]
pub(crate) struct SceneUpdate {
    pub deletions: None0,
    pub entities: [SceneEntity; 1],
}

/// Tube colours, innermost first (inner tubes lighter so they read apart from the outer ones).
const TUBE_COLORS: [Color; 3] = [
    Color {
        r: 0.95,
        g: 0.75,
        b: 0.2,
        a: 1.0,
    },
    Color {
        r: 0.3,
        g: 0.7,
        b: 0.95,
        a: 1.0,
    },
    Color {
        r: 0.6,
        g: 0.6,
        b: 0.65,
        a: 1.0,
    },
];

/// One line strip per tube from polylines in mm, converted to metres.
///
/// Non-finite points are skipped (Foxglove cannot draw them) and a tube with fewer than two
/// points is left out.
pub(crate) fn backbone_scene(
    time_ns: u64,
    tubes_mm: &[Vec<[f64; 3]>],
    outer_diameters_mm: &[f64],
) -> SceneUpdate {
    let mut lines = Vec::with_capacity(tubes_mm.len());
    for (i, tube) in tubes_mm.iter().enumerate() {
        let points: Vec<Vector3> = tube
            .iter()
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .map(|p| Vector3 {
                x: p[0] * 1e-3,
                y: p[1] * 1e-3,
                z: p[2] * 1e-3,
            })
            .collect();
        if points.len() < 2 {
            continue;
        }
        // A missing diameter draws a thin line rather than failing the whole scene.
        let od_mm = outer_diameters_mm.get(i).copied().unwrap_or(0.5);
        lines.push(LinePrimitive {
            kind: 0,
            pose: Pose {
                position: Vector3 {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                },
                orientation: Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                },
            },
            thickness: od_mm * 1e-3,
            scale_invariant: false,
            points,
            color: TUBE_COLORS[i % TUBE_COLORS.len()],
            colors: [],
            indices: [],
        });
    }
    SceneUpdate {
        deletions: [],
        entities: [SceneEntity {
            timestamp: Time::from_ns(time_ns),
            frame_id: super::BASE_FRAME,
            id: "cannula",
            lifetime: Duration { sec: 0, nsec: 0 },
            frame_locked: false,
            metadata: vec![KeyValuePair {
                key: "tubes",
                value: tubes_mm.len().to_string(),
            }],
            arrows: [],
            cubes: [],
            spheres: [],
            cylinders: [],
            lines,
            triangles: [],
            texts: [],
            models: [],
        }],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::types::{DriveSample, StateRecord};

    #[test]
    fn state_json_has_only_present_entries_and_nan_as_null() {
        let mut s = StateRecord::EMPTY;
        s.cycle = 7;
        s.missed_cycles = 4;
        s.time_ns = 1_700_000_000_123_456_789;
        s.tube_count = 3;
        s.measured.translation_mm = [1.0, 2.0, 3.0, 99.0, 99.0, 99.0];
        s.drive_count = 2;
        s.drives[0] = DriveSample {
            node: 1,
            statusword: 0x0237,
            state: "operation_enabled",
            position: -42,
        };
        s.drives[1] = DriveSample {
            node: 2,
            ..s.drives[0]
        };
        let mut out = Vec::new();
        write_state(&mut out, &s).unwrap();
        let v: serde_json::Value = serde_json::from_slice(&out).unwrap();
        assert_eq!(v["cycle"], 7);
        assert_eq!(v["missed_cycles"], 4);
        assert_eq!(v["timestamp"]["sec"], 1_700_000_000u64);
        assert_eq!(v["timestamp"]["nsec"], 123_456_789);
        assert_eq!(
            v["measured"]["translation_mm"],
            serde_json::json!([1.0, 2.0, 3.0])
        );
        assert_eq!(v["drives"].as_array().unwrap().len(), 2);
        assert_eq!(v["drives"][1]["node"], 2);
        assert_eq!(v["drives"][0]["statusword"], 0x0237);
        assert!(v["ik"]["residual"].is_null());
    }

    /// The typed mode is recorded as the same strings `cannula review` and the schema's readers
    /// have always read (and that the review's mode colours key on).
    #[test]
    fn state_json_records_each_mode_by_its_old_name() {
        let expected = [
            (Mode::Disabled, "disabled"),
            (Mode::Hold, "hold"),
            (Mode::Homing, "homing"),
            (Mode::MoveTip, "move_tip"),
            (Mode::MoveJoints, "move_joints"),
            (Mode::Jog, "jog"),
            (Mode::Fault, "fault"),
        ];
        assert_eq!(expected.len(), Mode::ALL.len());
        for (mode, name) in expected {
            let mut s = StateRecord::EMPTY;
            s.mode = mode;
            let mut out = Vec::new();
            write_state(&mut out, &s).unwrap();
            let text = std::str::from_utf8(&out).unwrap();
            assert!(text.contains(&format!(r#""mode":"{name}""#)), "{text}");
        }
    }

    #[test]
    fn backbone_is_metres_and_skips_degenerate_tubes() {
        let tubes = vec![
            vec![[0.0, 0.0, 0.0], [0.0, 0.0, 100.0]],
            vec![[0.0, 0.0, 0.0]],
            vec![[0.0, 0.0, 0.0], [f64::NAN, 0.0, 1.0], [1.0, 0.0, 50.0]],
        ];
        let scene = backbone_scene(5, &tubes, &[1.0, 2.0, 3.0]);
        let v = serde_json::to_value(&scene).unwrap();
        let lines = v["entities"][0]["lines"].as_array().unwrap();
        assert_eq!(lines.len(), 2);
        assert_eq!(lines[0]["points"][1]["z"], 0.1);
        assert_eq!(lines[0]["thickness"], 0.001);
        assert_eq!(lines[1]["points"].as_array().unwrap().len(), 2);
        assert_eq!(lines[1]["thickness"], 0.003);
        assert_eq!(lines[0]["type"], 0);
    }
}
