//! Typed views of the recorded JSON messages, parsed with serde straight from the message bytes.
//!
//! They mirror what `crate::record::messages` writes (see `crate::record::schemas`), but read
//! leniently: unknown fields are ignored, `null` numbers (NaN when written) come back as NaN, and
//! arrays land in fixed-size buffers so a state message parses without allocating.

use std::borrow::Cow;
use std::fmt;
use std::marker::PhantomData;

use serde::de::{Deserializer, SeqAccess, Visitor};
use serde::Deserialize;

use crate::record::{MAX_DRIVES, MAX_TUBES};

/// `{sec, nsec}`.
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
pub struct Time {
    #[serde(default)]
    pub sec: u64,
    #[serde(default)]
    pub nsec: u32,
}

impl Time {
    pub fn ns(&self) -> u64 {
        self.sec.saturating_mul(1_000_000_000) + u64::from(self.nsec)
    }
}

/// A number that may be `null` (NaN when it was written) or missing.
fn nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

fn nan() -> f64 {
    f64::NAN
}

/// A JSON array of at most `N` items kept in place; longer arrays keep their first `N`.
#[derive(Debug, Clone, Copy)]
pub struct Fixed<T: Copy + Default, const N: usize> {
    pub len: usize,
    pub items: [T; N],
}

impl<T: Copy + Default, const N: usize> Default for Fixed<T, N> {
    fn default() -> Self {
        Fixed {
            len: 0,
            items: [T::default(); N],
        }
    }
}

impl<T: Copy + Default, const N: usize> Fixed<T, N> {
    pub fn as_slice(&self) -> &[T] {
        &self.items[..self.len]
    }
}

/// A float slot of a [`Fixed`] array: `null` reads as NaN.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Num(pub f64);

impl Default for Num {
    fn default() -> Self {
        Num(f64::NAN)
    }
}

impl<'de> Deserialize<'de> for Num {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        nan_if_null(d).map(Num)
    }
}

impl<'de, T, const N: usize> Deserialize<'de> for Fixed<T, N>
where
    T: Copy + Default + Deserialize<'de>,
{
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V<T, const N: usize>(PhantomData<T>);
        impl<'de, T: Copy + Default + Deserialize<'de>, const N: usize> Visitor<'de> for V<T, N> {
            type Value = Fixed<T, N>;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                write!(f, "an array of at most {N} items")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
                let mut out = Fixed::<T, N>::default();
                while let Some(item) = seq.next_element::<T>()? {
                    if out.len < N {
                        out.items[out.len] = item;
                        out.len += 1;
                    }
                }
                Ok(out)
            }
        }
        d.deserialize_seq(V::<T, N>(PhantomData))
    }
}

#[derive(Debug, Clone, Copy, Default, Deserialize)]
pub struct Joints {
    #[serde(default)]
    pub translation_mm: Fixed<Num, MAX_TUBES>,
    #[serde(default)]
    pub rotation_rad: Fixed<Num, MAX_TUBES>,
}

#[derive(Debug, Clone, Copy, Deserialize)]
pub struct Vec3 {
    #[serde(deserialize_with = "nan_if_null", default = "nan")]
    pub x: f64,
    #[serde(deserialize_with = "nan_if_null", default = "nan")]
    pub y: f64,
    #[serde(deserialize_with = "nan_if_null", default = "nan")]
    pub z: f64,
}

impl Default for Vec3 {
    fn default() -> Self {
        Vec3 {
            x: f64::NAN,
            y: f64::NAN,
            z: f64::NAN,
        }
    }
}

impl Vec3 {
    pub fn array(&self) -> [f64; 3] {
        [self.x, self.y, self.z]
    }
}

#[derive(Debug, Clone, Copy, Deserialize)]
pub struct Quat {
    #[serde(deserialize_with = "nan_if_null", default = "nan")]
    pub x: f64,
    #[serde(deserialize_with = "nan_if_null", default = "nan")]
    pub y: f64,
    #[serde(deserialize_with = "nan_if_null", default = "nan")]
    pub z: f64,
    #[serde(deserialize_with = "nan_if_null", default = "nan")]
    pub w: f64,
}

impl Default for Quat {
    fn default() -> Self {
        Quat {
            x: f64::NAN,
            y: f64::NAN,
            z: f64::NAN,
            w: f64::NAN,
        }
    }
}

impl Quat {
    pub fn array(&self) -> [f64; 4] {
        [self.x, self.y, self.z, self.w]
    }
}

#[derive(Debug, Clone, Copy, Default, Deserialize)]
pub struct Pose {
    #[serde(default)]
    pub position_mm: Vec3,
    #[serde(default)]
    pub orientation: Quat,
}

#[derive(Debug, Clone, Copy, Deserialize)]
pub struct Ik {
    #[serde(default)]
    pub iterations: u32,
    #[serde(deserialize_with = "nan_if_null", default = "nan")]
    pub residual: f64,
}

impl Default for Ik {
    fn default() -> Self {
        Ik {
            iterations: 0,
            residual: f64::NAN,
        }
    }
}

/// One drive's feedback. The state name is kept only as a short fixed string (CSV needs it).
#[derive(Debug, Clone, Copy, Default, Deserialize)]
pub struct Drive {
    #[serde(default)]
    pub node: u8,
    #[serde(default)]
    pub statusword: u16,
    #[serde(default)]
    pub state: ShortStr,
    #[serde(default)]
    pub position: i64,
}

/// A string of at most 31 bytes held inline (longer ones are cut at a character boundary).
#[derive(Clone, Copy, Default, PartialEq, Eq)]
pub struct ShortStr {
    len: u8,
    bytes: [u8; 31],
}

impl ShortStr {
    pub fn new(s: &str) -> ShortStr {
        let mut end = s.len().min(31);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        let mut bytes = [0u8; 31];
        bytes[..end].copy_from_slice(&s.as_bytes()[..end]);
        ShortStr {
            len: end as u8,
            bytes,
        }
    }

    pub fn as_str(&self) -> &str {
        // Built from a &str cut at a boundary: always UTF-8.
        std::str::from_utf8(&self.bytes[..self.len as usize]).unwrap_or("")
    }
}

impl fmt::Debug for ShortStr {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self.as_str(), f)
    }
}

impl<'de> Deserialize<'de> for ShortStr {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = Cow::<'de, str>::deserialize(d)?;
        Ok(ShortStr::new(&s))
    }
}

/// `/cannula/state`: one control cycle. `D` is how the drives are read: in full (the default,
/// for CSV) or skipped ([`StateCore`], for the summary: it parses faster).
#[derive(Debug, Clone, Deserialize)]
#[serde(bound(deserialize = "D: Deserialize<'de> + Default"))]
pub struct State<'a, D = Fixed<Drive, MAX_DRIVES>> {
    pub cycle: u64,
    /// Periods the loop skipped before this cycle; `None` in recordings made before the
    /// field existed (a jump there cannot be told from lost records).
    #[serde(default)]
    pub missed_cycles: Option<u64>,
    #[serde(default)]
    pub timestamp: Time,
    #[serde(default)]
    pub lateness_ns: i64,
    #[serde(borrow, default = "unknown_mode")]
    pub mode: Cow<'a, str>,
    #[serde(default)]
    pub measured: Joints,
    #[serde(default)]
    pub commanded: Joints,
    #[serde(default)]
    pub tip_measured: Pose,
    #[serde(default)]
    pub tip_target: Pose,
    #[serde(default)]
    pub ik: Ik,
    #[serde(deserialize_with = "nan_if_null", default = "nan")]
    pub stability_margin: f64,
    #[serde(deserialize_with = "nan_if_null", default = "nan")]
    pub max_strain: f64,
    #[serde(default)]
    pub drives: D,
}

/// A state without its drives.
pub type StateCore<'a> = State<'a, serde::de::IgnoredAny>;

fn unknown_mode() -> Cow<'static, str> {
    Cow::Borrowed("unknown")
}

impl<D> State<'_, D> {
    pub fn tubes(&self) -> usize {
        self.measured
            .translation_mm
            .len
            .max(self.commanded.translation_mm.len)
    }
}

/// Parses a state (the mode name is borrowed from `data` unless it holds JSON escapes).
pub fn parse_state(data: &[u8]) -> Result<State<'_>, serde_json::Error> {
    serde_json::from_slice(data)
}

/// Parses a state without its drives.
pub fn parse_state_core(data: &[u8]) -> Result<StateCore<'_>, serde_json::Error> {
    serde_json::from_slice(data)
}

/// `/cannula/events` (`foxglove.Log`).
#[derive(Debug, Clone, Deserialize)]
pub struct Log<'a> {
    #[serde(default)]
    pub timestamp: Time,
    #[serde(default)]
    pub level: u8,
    #[serde(borrow, default)]
    pub message: Cow<'a, str>,
    #[serde(borrow, default)]
    pub name: Cow<'a, str>,
    #[serde(borrow, default)]
    pub file: Cow<'a, str>,
    #[serde(default)]
    pub line: u32,
}

/// `/cannula/command`: an operator request and the reply.
#[derive(Debug, Clone, Deserialize)]
pub struct Command {
    #[serde(default)]
    pub timestamp: Time,
    #[serde(default)]
    pub request: serde_json::Value,
    #[serde(default)]
    pub reply: serde_json::Value,
}

/// `/cannula/recorder`: the recorder's counters.
#[derive(Debug, Clone, Copy, Default, Deserialize, serde::Serialize, PartialEq, Eq)]
pub struct RecorderStats {
    #[serde(default)]
    pub state_dropped: u64,
    #[serde(default)]
    pub can_dropped: u64,
    #[serde(default)]
    pub event_dropped: u64,
    #[serde(default)]
    pub async_dropped: u64,
    #[serde(default)]
    pub state_written: u64,
    #[serde(default)]
    pub can_written: u64,
    #[serde(default)]
    pub messages_written: u64,
}

/// `/cannula/can`.
#[derive(Debug, Clone, Deserialize)]
pub struct CanFrame<'a> {
    #[serde(default)]
    pub timestamp: Time,
    #[serde(borrow, default)]
    pub direction: Cow<'a, str>,
    #[serde(default)]
    pub id: u16,
    #[serde(default)]
    pub len: u8,
    #[serde(default)]
    pub data: Fixed<u8, 8>,
}

/// `/cannula/tf` (`foxglove.FrameTransforms`), the first transform only.
#[derive(Debug, Clone, Deserialize)]
pub struct FrameTransforms<'a> {
    #[serde(borrow, default)]
    pub transforms: Vec<FrameTransform<'a>>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct FrameTransform<'a> {
    #[serde(default)]
    pub timestamp: Time,
    #[serde(borrow, default)]
    pub parent_frame_id: Cow<'a, str>,
    #[serde(borrow, default)]
    pub child_frame_id: Cow<'a, str>,
    #[serde(default)]
    pub translation: Vec3,
    #[serde(default)]
    pub rotation: Quat,
}

/// `/cannula/backbone` (`foxglove.SceneUpdate`): only the line strips matter here.
#[derive(Debug, Clone, Deserialize)]
pub struct SceneUpdate {
    #[serde(default)]
    pub entities: Vec<SceneEntity>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct SceneEntity {
    #[serde(default)]
    pub timestamp: Time,
    #[serde(default)]
    pub id: String,
    #[serde(default)]
    pub lines: Vec<Line>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Line {
    #[serde(default)]
    pub thickness: f64,
    #[serde(default)]
    pub points: Vec<Vec3>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::messages::write_state;
    use crate::record::StateRecord;

    #[test]
    fn a_recorded_state_parses_back_with_nan_for_null() {
        let mut s = StateRecord::EMPTY;
        s.cycle = 42;
        s.time_ns = 1_797_238_800_123_456_789;
        s.lateness_ns = -1500;
        s.mode = crate::control::vocabulary::Mode::MoveTip;
        s.tube_count = 3;
        s.measured.translation_mm[..3].copy_from_slice(&[-10.0, -20.0, -30.5]);
        s.commanded.rotation_rad[..3].copy_from_slice(&[0.1, 0.2, 0.3]);
        s.ik_iterations = 4;
        s.drive_count = 2;
        s.drives[1].node = 7;
        s.drives[1].state = "operation_enabled";
        s.drives[1].position = -123_456;
        let mut out = Vec::new();
        write_state(&mut out, &s).unwrap();
        let p = parse_state(&out).unwrap();
        assert_eq!(p.cycle, 42);
        assert_eq!(p.timestamp.ns(), s.time_ns);
        assert_eq!(p.lateness_ns, -1500);
        assert_eq!(p.mode, "move_tip");
        assert_eq!(p.tubes(), 3);
        assert_eq!(p.measured.translation_mm.as_slice()[2].0, -30.5);
        assert_eq!(p.commanded.rotation_rad.as_slice()[1].0, 0.2);
        assert_eq!(p.ik.iterations, 4);
        assert!(p.ik.residual.is_nan(), "NaN was written as null");
        assert!(p.stability_margin.is_nan());
        assert_eq!(p.drives.len, 2);
        assert_eq!(p.drives.items[1].node, 7);
        assert_eq!(p.drives.items[1].state.as_str(), "operation_enabled");
        assert_eq!(p.drives.items[1].position, -123_456);
    }

    #[test]
    fn states_with_unknown_or_missing_fields_still_parse() {
        // A newer daemon may add fields; an older one may lack some.
        let json = br#"{"cycle":9,"mode":"jog","extra":{"a":[1,2]},"measured":{"translation_mm":[1.5,null]},"lateness_ns":-3}"#;
        let p = parse_state(json).unwrap();
        assert_eq!((p.cycle, p.lateness_ns, &*p.mode), (9, -3, "jog"));
        assert_eq!(p.measured.translation_mm.len, 2);
        assert!(p.measured.translation_mm.items[1].0.is_nan());
        assert_eq!(p.commanded.translation_mm.len, 0);
        assert!(p.stability_margin.is_nan());
        assert_eq!(p.drives.len, 0);
        // More entries than the fixed arrays hold are cut, not an error.
        let long =
            br#"{"cycle":1,"measured":{"translation_mm":[1,2,3,4,5,6,7,8],"rotation_rad":[]}}"#;
        assert_eq!(
            parse_state(long).unwrap().measured.translation_mm.len,
            MAX_TUBES
        );
        assert!(
            parse_state(br#"{"mode":"hold"}"#).is_err(),
            "a state needs its cycle"
        );
    }

    #[test]
    fn short_strings_cut_at_a_character_boundary() {
        let s = ShortStr::new(&"é".repeat(20));
        assert_eq!(s.as_str().chars().count(), 15);
    }
}
