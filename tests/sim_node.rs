//! The simulated drive, sans-IO, frame by frame: SDO, PDO mapping, CiA 402 states, CSP motion,
//! faults with EMCY, heartbeat.

use std::time::{Duration, Instant};

use cannula::can::Frame;
use cannula::canopen::nmt::NmtState;
use cannula::canopen::pdo::{MappingEntry, PdoMapping};
use cannula::cia402::{AxisConfig, State};
use cannula::sim::{NodeConfig, SimNode};

const ID: u8 = 1;

fn f(id: u16, data: &[u8]) -> Frame {
    Frame::new(id, data).unwrap()
}

/// A linear axis: 1000 counts/mm, travel -200..50 mm, 20 mm/s, 200 mm/s².
fn axis() -> AxisConfig {
    AxisConfig::linear(ID, "tube1_extension", 1000.0, -200.0, 50.0)
}

struct Bench {
    node: SimNode,
    t: Instant,
}

impl Bench {
    fn new() -> Bench {
        Bench::with(NodeConfig::new(axis()))
    }

    fn with(cfg: NodeConfig) -> Bench {
        let t = Instant::now();
        let mut node = SimNode::new(cfg, t).unwrap();
        let mut out = Vec::new();
        node.tick(t, &mut out);
        assert_eq!(out, [f(0x701, &[0x00])], "boot-up first");
        Bench { node, t }
    }

    fn send(&mut self, frame: Frame) -> Vec<Frame> {
        let mut out = Vec::new();
        self.node.handle(&frame, self.t, &mut out);
        out
    }

    fn advance(&mut self, d: Duration) -> Vec<Frame> {
        self.t += d;
        let mut out = Vec::new();
        self.node.tick(self.t, &mut out);
        out
    }

    /// One SDO request, its response bytes.
    fn sdo(&mut self, req: [u8; 8]) -> [u8; 8] {
        let out = self.send(f(0x600 + ID as u16, &req));
        let resp: Vec<_> = out.iter().filter(|f| f.id() == 0x580 + ID as u16).collect();
        assert_eq!(resp.len(), 1, "one SDO response to {req:02X?}: {out:?}");
        resp[0].data().try_into().unwrap()
    }

    fn write(&mut self, index: u16, sub: u8, value: u32, len: usize) -> [u8; 8] {
        let cmd = 0x23 | (((4 - len) as u8) << 2);
        let i = index.to_le_bytes();
        let v = value.to_le_bytes();
        self.sdo([cmd, i[0], i[1], sub, v[0], v[1], v[2], v[3]])
    }

    fn write_ok(&mut self, index: u16, sub: u8, value: u32, len: usize) {
        let i = index.to_le_bytes();
        assert_eq!(
            self.write(index, sub, value, len),
            [0x60, i[0], i[1], sub, 0, 0, 0, 0],
            "write 0x{index:04X}:{sub}"
        );
    }

    fn read_u32(&mut self, index: u16, sub: u8) -> u32 {
        let i = index.to_le_bytes();
        let r = self.sdo([0x40, i[0], i[1], sub, 0, 0, 0, 0]);
        assert_eq!(r[0] & 0xF3, 0x43, "expedited upload response {r:02X?}");
        u32::from_le_bytes([r[4], r[5], r[6], r[7]])
    }

    /// One CSP cycle: RPDO1 (controlword, target), SYNC, 2 ms; returns the TPDO1 (statusword,
    /// position) and every frame sent.
    fn cycle(&mut self, cw: u16, target: i32) -> (Option<(u16, i32)>, Vec<Frame>) {
        let mut data = [0u8; 6];
        data[..2].copy_from_slice(&cw.to_le_bytes());
        data[2..].copy_from_slice(&target.to_le_bytes());
        let mut out = self.send(f(0x201, &data));
        out.extend(self.send(f(0x080, &[])));
        let tpdo = out.iter().find(|f| f.id() == 0x181).map(|f| {
            let d = f.data();
            (
                u16::from_le_bytes([d[0], d[1]]),
                i32::from_le_bytes([d[2], d[3], d[4], d[5]]),
            )
        });
        out.extend(self.advance(Duration::from_millis(2)));
        (tpdo, out)
    }

    /// Pre-operational to operation enabled in CSP.
    fn enable_csp(&mut self) {
        self.write_ok(0x6060, 0, 8, 1);
        self.send(f(0x000, &[0x01, ID]));
        assert_eq!(self.node.nmt_state(), NmtState::Operational);
        for cw in [0x06, 0x07, 0x0F] {
            self.cycle(cw, 0);
        }
        assert_eq!(self.node.state(), State::OperationEnabled);
    }
}

#[test]
fn expedited_sdo_upload_and_download_are_byte_exact() {
    let mut b = Bench::new();
    // Device type: CiA 402 servo drive, 4 bytes.
    assert_eq!(
        b.sdo([0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0]),
        [0x43, 0x00, 0x10, 0x00, 0x92, 0x01, 0x02, 0x00]
    );
    // Heartbeat time, 2 bytes: 100 ms.
    assert_eq!(
        b.sdo([0x40, 0x17, 0x10, 0x00, 0, 0, 0, 0]),
        [0x4B, 0x17, 0x10, 0x00, 100, 0, 0, 0]
    );
    // Supported modes: PP, homing, CSP.
    assert_eq!(b.read_u32(0x6502, 0), 0xA1);
    // Modes of operation display follows the mode written.
    b.write_ok(0x6060, 0, 8, 1);
    assert_eq!(
        b.sdo([0x40, 0x61, 0x60, 0x00, 0, 0, 0, 0]),
        [0x4F, 0x61, 0x60, 0x00, 8, 0, 0, 0]
    );
    // Interpolation period 2 ms: value 2, power -3.
    b.write_ok(0x60C2, 1, 2, 1);
    assert_eq!(b.read_u32(0x60C2, 2) as u8 as i8, -3);
}

#[test]
fn sdo_refusals_are_decoded_aborts() {
    let mut b = Bench::new();
    // Missing object.
    assert_eq!(
        b.sdo([0x40, 0x34, 0x12, 0x00, 0, 0, 0, 0]),
        [0x80, 0x34, 0x12, 0x00, 0x00, 0x00, 0x02, 0x06]
    );
    // Missing sub-index of an existing object.
    assert_eq!(
        b.sdo([0x40, 0x7D, 0x60, 0x05, 0, 0, 0, 0]),
        [0x80, 0x7D, 0x60, 0x05, 0x11, 0x00, 0x09, 0x06]
    );
    // Read-only statusword.
    assert_eq!(
        b.write(0x6041, 0, 0, 2),
        [0x80, 0x41, 0x60, 0x00, 0x02, 0x00, 0x01, 0x06]
    );
    // Unsupported mode (profile velocity, 3): value out of range.
    assert_eq!(
        b.write(0x6060, 0, 3, 1),
        [0x80, 0x60, 0x60, 0x00, 0x30, 0x00, 0x09, 0x06]
    );
    // Wrong length for the controlword (4 bytes to a u16).
    assert_eq!(b.write(0x6040, 0, 6, 4)[0], 0x80);
}

#[test]
fn device_name_is_a_segmented_upload() {
    let mut b = Bench::new();
    let r = b.sdo([0x40, 0x08, 0x10, 0x00, 0, 0, 0, 0]);
    assert_eq!(&r[..4], &[0x41, 0x08, 0x10, 0x00]);
    let len = u32::from_le_bytes([r[4], r[5], r[6], r[7]]) as usize;
    assert!(len > 4);
    let mut name = Vec::new();
    let mut toggle = 0u8;
    loop {
        let r = b.sdo([0x60 | (toggle << 4), 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(r[0] & 0xE0, 0x00, "upload segment response");
        assert_eq!((r[0] >> 4) & 1, toggle, "toggle echoed");
        let n = 7 - ((r[0] >> 1) & 7) as usize;
        name.extend_from_slice(&r[1..1 + n]);
        toggle ^= 1;
        if r[0] & 1 == 1 {
            break;
        }
    }
    assert_eq!(name.len(), len);
    assert_eq!(
        String::from_utf8(name).unwrap(),
        "cannula-sim CiA 402 stage drive"
    );
}

#[test]
fn tpdo_remapping_is_honoured() {
    let mut b = Bench::new();
    // Remapping a valid PDO is refused: disable it first.
    assert_eq!(
        b.write(0x1A00, 0, 0, 1),
        [0x80, 0x00, 0x1A, 0x00, 0x22, 0x00, 0x00, 0x08]
    );
    b.write_ok(0x1800, 1, 0x8000_0181, 4);
    b.write_ok(0x1A00, 0, 0, 1);
    // Not mappable into a TPDO: the following error window, and the controlword (RPDO only).
    assert_eq!(
        b.write(0x1A00, 1, 0x6065_0020, 4),
        [0x80, 0x00, 0x1A, 0x01, 0x41, 0x00, 0x04, 0x06]
    );
    assert_eq!(b.write(0x1A00, 1, 0x6040_0010, 4)[0], 0x80);
    // Statusword, mode display, actual velocity (7 bytes).
    b.write_ok(0x1A00, 1, 0x6041_0010, 4);
    b.write_ok(0x1A00, 2, 0x6061_0008, 4);
    b.write_ok(0x1A00, 3, 0x606C_0020, 4);
    b.write_ok(0x1A00, 0, 3, 1);
    // Every second SYNC.
    b.write_ok(0x1800, 2, 2, 1);
    b.write_ok(0x1800, 1, 0x0000_0181, 4);
    b.write_ok(0x6060, 0, 8, 1);
    b.send(f(0x000, &[0x01, 0x00]));

    let first = b.send(f(0x080, &[]));
    assert!(first.iter().all(|f| f.id() != 0x181), "{first:?}");
    let second = b.send(f(0x080, &[]));
    let tpdo: Vec<_> = second.iter().filter(|f| f.id() == 0x181).collect();
    assert_eq!(tpdo.len(), 1);
    // Switch on disabled (0x40 | remote 0x200), mode 8, velocity 0.
    assert_eq!(tpdo[0].data(), &[0x40, 0x02, 0x08, 0, 0, 0, 0]);
    // The master's decoder reads it with the same mapping.
    let mapping = PdoMapping::new(&[
        MappingEntry(0x6041_0010),
        MappingEntry(0x6061_0008),
        MappingEntry(0x606C_0020),
    ])
    .unwrap();
    let mut values = [0u64; 8];
    assert_eq!(mapping.decode(tpdo[0], &mut values), Ok(3));
    assert_eq!(values[..3], [0x0240, 8, 0]);

    // A mapping longer than 64 bits is refused when it is activated.
    b.write_ok(0x1801, 1, 0x8000_0281, 4);
    for sub in 1..=3 {
        b.write_ok(0x1A01, sub, 0x6064_0020, 4);
    }
    assert_eq!(
        b.write(0x1A01, 0, 3, 1),
        [0x80, 0x01, 0x1A, 0x00, 0x42, 0x00, 0x04, 0x06]
    );
}

#[test]
fn rpdo_remapping_is_honoured() {
    let mut b = Bench::new();
    // RPDO2 on 0x301: controlword and mode of operation, applied at once (type 255).
    b.write_ok(0x1601, 1, 0x6040_0010, 4);
    b.write_ok(0x1601, 2, 0x6060_0008, 4);
    b.write_ok(0x1601, 0, 2, 1);
    b.write_ok(0x1401, 2, 255, 1);
    b.write_ok(0x1401, 1, 0x0000_0301, 4);
    b.send(f(0x000, &[0x01, ID]));
    b.send(f(0x301, &[0x06, 0x00, 0x08]));
    assert_eq!(b.node.state(), State::ReadyToSwitchOn);
    assert_eq!(b.node.object(0x6061, 0).unwrap(), 8);
    // A short RPDO is not processed: EMCY 0x8210.
    let out = b.send(f(0x301, &[0x07]));
    assert_eq!(b.node.state(), State::ReadyToSwitchOn);
    assert!(
        out.contains(&f(0x081, &[0x10, 0x82, 0x11, 0, 0, 0, 0, 0])),
        "{out:?}"
    );
    // A longer one is applied from its mapped bytes; the rest are ignored.
    b.send(f(0x301, &[0x07, 0x00, 0x08, 0xFF, 0xFF]));
    assert_eq!(b.node.state(), State::SwitchedOn);
}

#[test]
fn steps_through_the_cia402_states_on_controlwords() {
    let mut b = Bench::new();
    let sw = |b: &mut Bench| b.read_u32(0x6041, 0) as u16;
    assert_eq!(sw(&mut b), 0x0240);
    b.write_ok(0x6040, 0, 0x0F, 2);
    assert_eq!(
        b.node.state(),
        State::SwitchOnDisabled,
        "enable needs shutdown first"
    );
    b.write_ok(0x6040, 0, 0x06, 2);
    assert_eq!(sw(&mut b), 0x0231);
    b.write_ok(0x6040, 0, 0x07, 2);
    assert_eq!(sw(&mut b), 0x0233);
    b.write_ok(0x6040, 0, 0x0F, 2);
    assert_eq!(sw(&mut b) & 0x6F, 0x27);
    assert_eq!(b.node.state(), State::OperationEnabled);
    // Quick stop: at rest already, so it ends in switch on disabled at the next step.
    b.write_ok(0x6040, 0, 0x02, 2);
    assert_eq!(b.node.state(), State::QuickStopActive);
    assert_eq!(sw(&mut b) & 0x6F, 0x07);
    b.advance(Duration::from_millis(1));
    assert_eq!(b.node.state(), State::SwitchOnDisabled);
}

#[test]
fn csp_follows_with_lag_and_within_limits() {
    let mut b = Bench::new();
    b.enable_csp();
    // A ramp at 10 mm/s (10 000 counts/s, 20 counts per 2 ms cycle) for 0.4 s.
    let mut last = None;
    for k in 1..=200 {
        let target = 20 * k;
        let (tpdo, _) = b.cycle(0x0F, target);
        let (sw, pos) = tpdo.unwrap();
        assert_eq!(sw & 0x6F, 0x27, "operation enabled");
        assert_eq!(sw & 0x1000, 0x1000, "drive follows the target");
        last = Some((target, pos));
    }
    let (target, pos) = last.unwrap();
    let lag = target - pos;
    // Measured trails the target: a few cycles of lag, but not far.
    assert!(lag > 20 && lag < 200, "lag {lag} counts");
    assert_eq!(b.node.state(), State::OperationEnabled);

    // Asked for 30 mm/s, beyond the 20 mm/s limit: the demand moves at most 40 counts a cycle.
    let mut target = 4000;
    let mut prev = b.node.demand_position();
    let mut max_step: f64 = 0.0;
    for _ in 0..50 {
        target += 60;
        b.cycle(0x0F, target);
        let d = b.node.demand_position();
        max_step = max_step.max(d - prev);
        prev = d;
    }
    assert!(max_step <= 40.0 + 1e-6, "{max_step}");
    assert!(max_step > 39.0, "{max_step}");
}

#[test]
fn following_error_faults_with_emcy_and_is_reset() {
    let mut b = Bench::new();
    b.enable_csp();
    // A 10 mm step: the window is 5000 counts for 10 ms.
    let mut emcy = vec![];
    let mut tpdos = vec![];
    for _ in 0..20 {
        let (tpdo, out) = b.cycle(0x0F, 10_000);
        emcy.extend(out.into_iter().filter(|f| f.id() == 0x081));
        tpdos.extend(tpdo);
    }
    assert_eq!(emcy, [f(0x081, &[0x11, 0x86, 0x21, 0, 0, 0, 0, 0])]);
    assert_eq!(b.node.state(), State::Fault);
    assert!(
        tpdos.iter().any(|(sw, _)| sw & 0x2000 != 0),
        "following error bit seen"
    );
    assert_eq!(
        tpdos.last().unwrap().0 & 0x4F,
        0x08,
        "fault in the statusword"
    );
    assert_eq!(b.read_u32(0x603F, 0) as u16, 0x8611);

    // Fault reset: bit 7 set on the first cycle does nothing without an edge? It is an edge
    // (0x0F -> 0x80); the master sends 0 first anyway, as the profile requires.
    b.cycle(0x00, 0);
    assert_eq!(b.node.state(), State::Fault);
    let (_, out) = b.cycle(0x80, 0);
    assert!(
        out.contains(&f(0x081, &[0, 0, 0, 0, 0, 0, 0, 0])),
        "{out:?}"
    );
    assert_eq!(b.node.state(), State::SwitchOnDisabled);
    assert_eq!(b.read_u32(0x603F, 0), 0);
}

#[test]
fn software_limit_faults_with_emcy() {
    let mut b = Bench::new();
    b.enable_csp();
    // 60 mm is beyond the 50 mm travel.
    let (_, out) = b.cycle(0x0F, 60_000);
    assert!(
        out.contains(&f(0x081, &[0x01, 0xFF, 0x21, 0, 0, 0, 0, 0])),
        "{out:?}"
    );
    assert!(b.node.state().is_fault());
    assert_eq!(
        b.node.statusword() & 0x0800,
        0x0800,
        "internal limit active"
    );
}

#[test]
fn heartbeat_is_produced_at_the_configured_period() {
    let mut b = Bench::new();
    assert!(b.advance(Duration::from_millis(99)).is_empty());
    assert_eq!(b.advance(Duration::from_millis(1)), [f(0x701, &[0x7F])]);
    b.write_ok(0x1017, 0, 20, 2);
    b.send(f(0x000, &[0x01, 0x00]));
    let mut beats = vec![];
    for _ in 0..100 {
        beats.extend(b.advance(Duration::from_millis(1)));
    }
    assert_eq!(beats, vec![f(0x701, &[0x05]); 5]);
    // Stopped nodes still beat, and say so; SDO is not answered.
    b.send(f(0x000, &[0x02, ID]));
    assert_eq!(b.advance(Duration::from_millis(20)), [f(0x701, &[0x04])]);
    assert!(b.send(f(0x601, &[0x40, 0, 0x10, 0, 0, 0, 0, 0])).is_empty());
    // Reset node: boot-up again, defaults back (100 ms).
    assert_eq!(b.send(f(0x000, &[0x81, ID])), [f(0x701, &[0x00])]);
    assert_eq!(b.read_u32(0x1017, 0) as u16, 100);
}

#[test]
fn injected_faults() {
    let mut cfg = NodeConfig::new(axis());
    cfg.faults.drive_fault_at = Some((Duration::from_millis(50), 0x2310));
    cfg.faults.heartbeat_stop_at = Some(Duration::from_millis(250));
    cfg.faults.mute_at = Some(Duration::from_millis(400));
    let mut b = Bench::with(cfg);
    let out = b.advance(Duration::from_millis(60));
    assert_eq!(out, [f(0x081, &[0x10, 0x23, 0x03, 0, 0, 0, 0, 0])]);
    assert_eq!(b.node.state(), State::Fault);
    let mut beats = vec![];
    for _ in 0..33 {
        beats.extend(b.advance(Duration::from_millis(10)));
    }
    // Heartbeats at 100 and 200 ms only.
    assert_eq!(beats.len(), 2, "{beats:?}");
    assert!(!b.send(f(0x601, &[0x40, 0, 0x10, 0, 0, 0, 0, 0])).is_empty());
    b.advance(Duration::from_millis(100));
    assert!(b.node.is_muted());
    assert!(b.send(f(0x601, &[0x40, 0, 0x10, 0, 0, 0, 0, 0])).is_empty());
}

#[test]
fn response_delay_and_seeded_frame_loss() {
    let mut cfg = NodeConfig::new(axis());
    cfg.faults.response_delay = Duration::from_millis(5);
    let mut b = Bench::with(cfg);
    assert!(b.send(f(0x601, &[0x40, 0, 0x10, 0, 0, 0, 0, 0])).is_empty());
    assert!(b.advance(Duration::from_millis(4)).is_empty());
    let late = b.advance(Duration::from_millis(1));
    assert_eq!(late.len(), 1);
    assert_eq!(late[0].id(), 0x581);

    // Frame loss is deterministic for a seed: two identical nodes lose the same frames.
    let answered = |seed: u64| {
        let mut cfg = NodeConfig::new(axis());
        cfg.faults.drop_rate = 0.3;
        cfg.faults.seed = seed;
        let t = Instant::now();
        let mut n = SimNode::new(cfg, t).unwrap();
        let mut pattern = vec![];
        for _ in 0..200 {
            let mut out = vec![];
            n.handle(&f(0x601, &[0x40, 0, 0x10, 0, 0, 0, 0, 0]), t, &mut out);
            pattern.push(out.iter().any(|f| f.id() == 0x581));
        }
        pattern
    };
    let a = answered(7);
    assert_eq!(a, answered(7));
    assert_ne!(a, answered(8));
    let lost = a.iter().filter(|x| !**x).count();
    // Each request and each response is lost with p = 0.3: about half go unanswered.
    assert!((70..=130).contains(&lost), "{lost} of 200 unanswered");
}

/// The statusword after `d` of simulated time.
fn settle(b: &mut Bench, d: Duration) -> u16 {
    for _ in 0..d.as_millis() {
        b.advance(Duration::from_millis(1));
    }
    b.node.statusword()
}

fn enable_in_mode(b: &mut Bench, mode: u8) {
    b.write_ok(0x6060, 0, u32::from(mode), 1);
    for cw in [0x06, 0x07, 0x0F] {
        b.write_ok(0x6040, 0, cw, 2);
    }
    assert_eq!(b.node.state(), State::OperationEnabled);
}

#[test]
fn homing_on_current_position_sets_the_home_offset() {
    let mut b = Bench::new();
    b.write_ok(0x6098, 0, 37, 1);
    b.write_ok(0x607C, 0, 1234, 4);
    enable_in_mode(&mut b, 6);
    b.write_ok(0x6040, 0, 0x1F, 2);
    let sw = settle(&mut b, Duration::from_millis(2));
    assert_eq!(sw & 0x3400, 0x1400, "homing attained and target reached");
    assert_eq!(b.node.position(), 1234);
    assert_eq!(b.read_u32(0x6064, 0) as i32, 1234);
}

#[test]
fn homing_on_a_switch_moves_there_and_zeroes() {
    let mut b = Bench::new();
    b.write_ok(0x6098, 0, 17, 1);
    enable_in_mode(&mut b, 6);
    b.write_ok(0x6040, 0, 0x1F, 2);
    let sw = settle(&mut b, Duration::from_millis(100));
    assert_eq!(sw & 0x3400, 0, "homing in progress");
    assert!(
        b.node.position() < 0,
        "moving toward the switch at -2000 counts"
    );
    let sw = settle(&mut b, Duration::from_millis(1000));
    assert_eq!(sw & 0x3400, 0x1400, "homing attained");
    assert_eq!(b.node.position(), 0);
}

#[test]
fn unsupported_homing_method_reports_homing_error() {
    let mut b = Bench::new();
    b.write_ok(0x6098, 0, 99, 1);
    enable_in_mode(&mut b, 6);
    b.write_ok(0x6040, 0, 0x1F, 2);
    let sw = settle(&mut b, Duration::from_millis(2));
    assert_eq!(sw & 0x3000, 0x2000, "homing error");
}

#[test]
fn profile_position_moves_at_the_profile_velocity() {
    let mut b = Bench::new();
    b.write_ok(0x6081, 0, 4_000, 4);
    b.write_ok(0x6083, 0, 40_000, 4);
    enable_in_mode(&mut b, 1);
    b.write_ok(0x607A, 0, 2_000, 4);
    b.write_ok(0x6040, 0, 0x1F, 2);
    assert_eq!(
        b.node.statusword() & 0x1000,
        0x1000,
        "set-point acknowledged"
    );
    b.write_ok(0x6040, 0, 0x0F, 2);
    assert_eq!(b.node.statusword() & 0x1000, 0);
    // 2000 counts at 4000 counts/s with 0.1 s ramps: about 0.6 s.
    let sw = settle(&mut b, Duration::from_millis(250));
    assert_eq!(sw & 0x0400, 0, "not there yet");
    let v = b.read_u32(0x606C, 0) as i32;
    assert!(v > 3_000 && v <= 4_000, "velocity {v}");
    let sw = settle(&mut b, Duration::from_millis(600));
    assert_eq!(sw & 0x0400, 0x0400, "target reached");
    assert_eq!(b.node.position(), 2_000);

    // A relative move (bit 6) of -500, then halt (bit 8) part-way.
    b.write_ok(0x607A, 0, (-500i32) as u32, 4);
    b.write_ok(0x6040, 0, 0x5F, 2);
    settle(&mut b, Duration::from_millis(100));
    b.write_ok(0x6040, 0, 0x014F, 2);
    let sw = settle(&mut b, Duration::from_millis(300));
    let p = b.node.position();
    assert!(p > 1_500 && p < 2_000, "halted at {p}");
    assert_eq!(sw & 0x0400, 0x0400, "halted counts as target reached");
}

#[test]
fn lost_master_heartbeat_faults_an_enabled_drive() {
    let mut b = Bench::new();
    // Consume node 127's heartbeat with a 100 ms timeout.
    b.write_ok(0x1016, 1, (127 << 16) | 100, 4);
    enable_in_mode(&mut b, 8);
    b.send(f(0x000, &[0x01, ID]));
    let mut emcy = vec![];
    for _ in 0..5 {
        b.send(f(0x77F, &[0x05]));
        emcy.extend(b.advance(Duration::from_millis(50)));
    }
    assert!(emcy.iter().all(|f| f.id() != 0x081), "{emcy:?}");
    assert_eq!(b.node.state(), State::OperationEnabled);
    let mut out = vec![];
    for _ in 0..15 {
        out.extend(b.advance(Duration::from_millis(10)));
    }
    assert!(
        out.contains(&f(0x081, &[0x30, 0x81, 0x11, 0, 0, 0, 0, 0])),
        "{out:?}"
    );
    assert!(b.node.state().is_fault());
}
