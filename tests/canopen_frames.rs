//! Byte-exact NMT, SYNC, heartbeat, EMCY and PDO frames against the tables in canopen.md, the
//! PDO configuration sequence, the heartbeat consumer, and the bus-load figures.

use std::time::{Duration, Instant};

use cannula::can::Frame;
use cannula::canopen::busload::{frame_bits_nominal, frame_bits_worst, BusConfig, BusLoadError};
use cannula::canopen::emcy::{error_code_name, Emcy};
use cannula::canopen::nmt::{
    bootup_frame, consumer_heartbeat_entry, decode_consumer_heartbeat_entry, decode_heartbeat,
    heartbeat_frame, HeartbeatConsumer, HeartbeatEvent, HeartbeatProducer, NmtCommand, NmtRequest,
    NmtState,
};
use cannula::canopen::pdo::{
    csp_rpdo1, csp_tpdo1, disable_write, sign_extend, CspCommand, CspFeedback, MappingEntry,
    PdoDirection, PdoError, PdoMapping,
};
use cannula::canopen::sdo::SdoWrite;
use cannula::canopen::sync::{decode_sync, SyncError, SyncProducer};
use cannula::canopen::{FrameError, NodeId};

fn node(id: u8) -> NodeId {
    NodeId::new(id).unwrap()
}

fn f(id: u16, data: &[u8]) -> Frame {
    Frame::new(id, data).unwrap()
}

#[test]
fn nmt_commands_are_byte_exact_and_round_trip() {
    let cases = [
        (NmtCommand::Start, 0x01),
        (NmtCommand::Stop, 0x02),
        (NmtCommand::EnterPreOperational, 0x80),
        (NmtCommand::ResetNode, 0x81),
        (NmtCommand::ResetCommunication, 0x82),
    ];
    for (command, code) in cases {
        let to_node = NmtRequest::to_node(command, node(5));
        assert_eq!(to_node.encode(), f(0x000, &[code, 5]));
        assert_eq!(NmtRequest::decode(&to_node.encode()), Ok(to_node));
        let to_all = NmtRequest::to_all(command);
        assert_eq!(to_all.encode(), f(0x000, &[code, 0]));
        assert_eq!(NmtRequest::decode(&to_all.encode()), Ok(to_all));
    }
    let to_3 = NmtRequest::to_node(NmtCommand::Start, node(3));
    assert!(to_3.applies_to(node(3)) && !to_3.applies_to(node(4)));
    assert!(NmtRequest::to_all(NmtCommand::Stop).applies_to(node(127)));
}

#[test]
fn malformed_nmt_frames_are_errors_not_panics() {
    assert_eq!(
        NmtRequest::decode(&f(0x000, &[0x03, 1])),
        Err(FrameError::UnknownNmtCommand { command: 0x03 })
    );
    assert_eq!(
        NmtRequest::decode(&f(0x000, &[0x01, 200])),
        Err(FrameError::InvalidNodeId { id: 200 })
    );
    assert!(matches!(
        NmtRequest::decode(&f(0x000, &[0x01])),
        Err(FrameError::WrongLength { actual: 1, .. })
    ));
    assert!(matches!(
        NmtRequest::decode(&f(0x001, &[0x01, 1])),
        Err(FrameError::WrongCobId { id: 0x001, .. })
    ));
    assert!(NodeId::new(0).is_err() && NodeId::new(128).is_err());
}

#[test]
fn nmt_state_transitions_of_a_slave() {
    use NmtCommand::*;
    let s = NmtState::PreOperational;
    assert_eq!(s.after(Start), NmtState::Operational);
    assert_eq!(NmtState::Operational.after(Stop), NmtState::Stopped);
    assert_eq!(
        NmtState::Stopped.after(EnterPreOperational),
        NmtState::PreOperational
    );
    assert_eq!(NmtState::Operational.after(ResetNode), NmtState::BootUp);
    assert_eq!(
        NmtState::Operational.after(ResetCommunication),
        NmtState::BootUp
    );
}

#[test]
fn sync_frames_with_and_without_counter() {
    let mut plain = SyncProducer::new(Duration::from_millis(2)).unwrap();
    assert_eq!(plain.next_frame(), f(0x080, &[]));
    assert_eq!(decode_sync(&plain.next_frame()), Ok(None));

    let mut counted = SyncProducer::with_counter(Duration::from_millis(2), 3).unwrap();
    let counters: Vec<u8> = (0..7).map(|_| counted.next_frame().data()[0]).collect();
    assert_eq!(counters, [1, 2, 3, 1, 2, 3, 1]);
    assert_eq!(decode_sync(&f(0x080, &[7])), Ok(Some(7)));
    assert!(decode_sync(&f(0x080, &[1, 2])).is_err());

    assert_eq!(
        SyncProducer::with_counter(Duration::from_millis(2), 1).unwrap_err(),
        SyncError::InvalidOverflow { overflow: 1 }
    );
    assert_eq!(
        SyncProducer::new(Duration::ZERO).unwrap_err(),
        SyncError::ZeroPeriod
    );
}

#[test]
fn sync_schedule_fires_once_per_period() {
    let t0 = Instant::now();
    let period = Duration::from_millis(2);
    let mut sync = SyncProducer::new(period).unwrap();
    assert!(sync.poll(t0).is_some());
    assert!(sync.poll(t0 + Duration::from_millis(1)).is_none());
    assert!(sync.poll(t0 + period).is_some());
    assert!(sync.poll(t0 + period).is_none());
}

#[test]
fn heartbeat_and_bootup_are_byte_exact() {
    assert_eq!(bootup_frame(node(1)), f(0x701, &[0x00]));
    assert_eq!(
        heartbeat_frame(node(6), NmtState::Stopped),
        f(0x706, &[0x04])
    );
    assert_eq!(
        heartbeat_frame(node(6), NmtState::Operational),
        f(0x706, &[0x05])
    );
    assert_eq!(
        heartbeat_frame(node(127), NmtState::PreOperational),
        f(0x77F, &[0x7F])
    );
    assert_eq!(
        decode_heartbeat(&f(0x705, &[0x05])),
        Ok((node(5), NmtState::Operational))
    );
    assert_eq!(
        decode_heartbeat(&f(0x705, &[0x06])),
        Err(FrameError::UnknownNmtState { node: 5, state: 6 })
    );
    // 0x1016 entry: node in bits 16-23, ms in 0-15.
    assert_eq!(consumer_heartbeat_entry(node(5), 150), 0x0005_0096);
    assert_eq!(decode_consumer_heartbeat_entry(0x0005_0096), (5, 150));
}

#[test]
fn heartbeat_producer_follows_its_period() {
    let t0 = Instant::now();
    let ms = Duration::from_millis;
    let mut p = HeartbeatProducer::new(node(2), ms(100));
    p.restart(t0);
    assert_eq!(p.poll(t0 + ms(99), NmtState::PreOperational), None);
    assert_eq!(
        p.poll(t0 + ms(100), NmtState::PreOperational),
        Some(f(0x702, &[0x7F]))
    );
    assert_eq!(p.poll(t0 + ms(150), NmtState::Operational), None);
    assert_eq!(
        p.poll(t0 + ms(200), NmtState::Operational),
        Some(f(0x702, &[0x05]))
    );
    p.set_period(Duration::ZERO, t0 + ms(200));
    assert_eq!(p.poll(t0 + ms(10_000), NmtState::Operational), None);
}

#[test]
fn heartbeat_consumer_tracks_states_and_detects_loss_per_node() {
    let t0 = Instant::now();
    let ms = Duration::from_millis;
    let mut c = HeartbeatConsumer::new();
    c.watch(node(1), ms(50));
    c.watch(node(2), ms(200));

    assert_eq!(
        c.handle(&bootup_frame(node(1)), t0),
        Ok(Some(HeartbeatEvent::BootUp { node: node(1) }))
    );
    assert_eq!(c.state(node(1)), Some(NmtState::PreOperational));
    assert_eq!(
        c.handle(&heartbeat_frame(node(2), NmtState::Operational), t0),
        Ok(Some(HeartbeatEvent::StateChanged {
            node: node(2),
            from: None,
            to: NmtState::Operational
        }))
    );
    assert_eq!(
        c.handle(&heartbeat_frame(node(2), NmtState::Operational), t0),
        Ok(None)
    );
    // Non-heartbeat frames are not the consumer's business.
    assert_eq!(c.handle(&f(0x181, &[0; 6]), t0), Ok(None));

    assert_eq!(c.poll(t0 + ms(49)), None);
    let Some(HeartbeatEvent::Lost {
        node: lost,
        silent_for,
        timeout,
        ..
    }) = c.poll(t0 + ms(50))
    else {
        panic!("node 1 should be lost");
    };
    assert_eq!((lost, timeout), (node(1), ms(50)));
    assert!(silent_for >= ms(50));
    assert!(c.is_lost(node(1)));
    // Reported once; node 2 still within its 200 ms.
    assert_eq!(c.poll(t0 + ms(100)), None);
    assert!(matches!(
        c.poll(t0 + ms(200)),
        Some(HeartbeatEvent::Lost { node: n, .. }) if n == node(2)
    ));
    assert_eq!(
        c.handle(
            &heartbeat_frame(node(1), NmtState::PreOperational),
            t0 + ms(300)
        ),
        Ok(Some(HeartbeatEvent::Resumed {
            node: node(1),
            state: NmtState::PreOperational
        }))
    );
    assert!(!c.is_lost(node(1)));
}

#[test]
fn a_node_that_never_speaks_is_lost_when_watched_from_now() {
    let t0 = Instant::now();
    let mut c = HeartbeatConsumer::new();
    c.watch(node(9), Duration::from_millis(10));
    assert_eq!(
        c.poll(t0 + Duration::from_secs(1)),
        None,
        "not monitored until heard"
    );
    c.watch_from(node(9), Duration::from_millis(10), t0);
    assert!(c.poll(t0 + Duration::from_millis(10)).is_some());
}

#[test]
fn emcy_is_byte_exact_and_named() {
    let following = Emcy {
        code: 0x8611,
        register: 0x21,
        vendor: [1, 2, 3, 4, 5],
    };
    let frame = following.encode(node(3));
    assert_eq!(frame, f(0x083, &[0x11, 0x86, 0x21, 1, 2, 3, 4, 5]));
    assert_eq!(Emcy::decode(&frame), Ok((node(3), following)));
    assert_eq!(following.name(), "following error");
    assert_eq!(
        following.to_string(),
        "EMCY 0x8611 (following error), error register 0x21"
    );
    assert_eq!(
        Emcy::reset().encode(node(3)),
        f(0x083, &[0, 0, 0, 0, 0, 0, 0, 0])
    );
    assert!(Emcy::decode(&f(0x083, &[0; 8])).unwrap().1.is_reset());

    for (code, name) in [
        (0x0000, "no error / error reset"),
        (0x1000, "generic error"),
        (0x2310, "continuous over-current"),
        (0x3210, "DC link over-voltage"),
        (0x4210, "excess ambient / device temperature"),
        (
            0x5441,
            "power stage interlock (enable input / safe torque off)",
        ),
        (0x8110, "CAN overrun (objects lost)"),
        (0x8130, "life guard or heartbeat error"),
        (0x8611, "following error"),
        (0xFF00, "device specific error"),
        (0x2399, "current error"),
        (0xFF42, "device specific error"),
    ] {
        assert_eq!(error_code_name(code), name, "code 0x{code:04X}");
    }
    assert!(Emcy::decode(&f(0x083, &[0x11, 0x86])).is_err());
    assert!(
        Emcy::decode(&f(0x080, &[0; 8])).is_err(),
        "0x080 is SYNC, not EMCY"
    );
}

#[test]
fn csp_pdo_configuration_sequence_is_exact() {
    let rpdo = csp_rpdo1(node(2));
    assert_eq!(rpdo.cob_id, 0x202);
    assert_eq!(rpdo.mapping.byte_len(), 6);
    let writes = rpdo.configuration_writes().unwrap();
    assert_eq!(
        writes,
        vec![
            SdoWrite::u32(0x1400, 1, 0x8000_0202),
            SdoWrite::u8(0x1600, 0, 0),
            SdoWrite::u32(0x1600, 1, 0x6040_0010),
            SdoWrite::u32(0x1600, 2, 0x607A_0020),
            SdoWrite::u8(0x1600, 0, 2),
            SdoWrite::u8(0x1400, 2, 1),
            SdoWrite::u32(0x1400, 1, 0x0000_0202),
        ]
    );
    // And the frames those writes become (expedited download, 0x23 for u32, 0x2F for u8).
    assert_eq!(writes[0].data(), &[0x02, 0x02, 0x00, 0x80]);
    assert_eq!(writes[2].data(), &[0x10, 0x00, 0x40, 0x60]);

    let tpdo = csp_tpdo1(node(2));
    assert_eq!(tpdo.cob_id, 0x182);
    let writes = tpdo.configuration_writes().unwrap();
    assert_eq!(writes[0], SdoWrite::u32(0x1800, 1, 0x8000_0182));
    assert_eq!(writes[2], SdoWrite::u32(0x1A00, 1, 0x6041_0010));
    assert_eq!(writes[3], SdoWrite::u32(0x1A00, 2, 0x6064_0020));
    assert_eq!(writes[6], SdoWrite::u32(0x1800, 1, 0x0000_0182));

    assert_eq!(
        disable_write(PdoDirection::Tpdo, 2, node(2)).unwrap(),
        SdoWrite::u32(0x1801, 1, 0x8000_0282)
    );
}

#[test]
fn csp_pdos_are_byte_exact() {
    let cmd = CspCommand {
        controlword: 0x000F,
        target_position: -2,
    };
    let frame = cmd.encode(node(4));
    assert_eq!(frame, f(0x204, &[0x0F, 0x00, 0xFE, 0xFF, 0xFF, 0xFF]));
    assert_eq!(CspCommand::decode(&frame), Ok(cmd));

    let fb = CspFeedback {
        statusword: 0x1237,
        actual_position: 100_000,
    };
    let frame = fb.encode(node(4));
    assert_eq!(frame, f(0x184, &[0x37, 0x12, 0xA0, 0x86, 0x01, 0x00]));
    assert_eq!(CspFeedback::decode(&frame), Ok(fb));
    assert!(CspFeedback::decode(&f(0x184, &[0x37, 0x12])).is_err());
}

#[test]
fn generic_mapping_encodes_like_the_typed_csp_pdo() {
    let mapping = csp_tpdo1(node(4)).mapping;
    let frame = mapping
        .encode(0x184, &[0x1237, (-7i32) as u32 as u64])
        .unwrap();
    assert_eq!(
        frame,
        CspFeedback {
            statusword: 0x1237,
            actual_position: -7
        }
        .encode(node(4))
    );
    let mut out = [0u64; 8];
    assert_eq!(mapping.decode(&frame, &mut out), Ok(2));
    assert_eq!(out[0], 0x1237);
    assert_eq!(sign_extend(out[1], 32), -7);
    assert!(matches!(
        mapping.encode(0x184, &[1]),
        Err(PdoError::WrongValueCount {
            expected: 2,
            actual: 1,
            ..
        })
    ));
}

#[test]
fn invalid_mappings_are_refused_with_the_entry() {
    assert_eq!(MappingEntry(0x6041_0010).index(), 0x6041);
    assert_eq!(MappingEntry::new(0x6041, 0, 16), MappingEntry(0x6041_0010));
    assert!(matches!(
        PdoMapping::new(&[MappingEntry::new(0x6041, 0, 12)]),
        Err(PdoError::NotByteAligned {
            index: 0x6041,
            bits: 12,
            ..
        })
    ));
    let big = MappingEntry::new(0x607A, 0, 32);
    assert_eq!(
        PdoMapping::new(&[big, big, big]),
        Err(PdoError::TooLong { bits: 96 })
    );
}

#[test]
fn frame_bit_counts_follow_the_formula() {
    // SYNC: 47 bits, up to 8 stuff bits.
    assert_eq!(frame_bits_nominal(0), 47);
    assert_eq!(frame_bits_worst(0), 55);
    // 6-byte PDO: 95 bits + 20 stuff bits; 8-byte: 111 + 24.
    assert_eq!(frame_bits_nominal(6), 95);
    assert_eq!(frame_bits_worst(6), 115);
    assert_eq!(frame_bits_worst(8), 135);
}

#[test]
fn canopen_md_bus_budget_figures_hold() {
    // Six drives, 6-byte PDOs, 1 Mbit/s: one cycle is 1 SYNC + 6 + 6 frames.
    let at_500 = BusConfig::csp(1_000_000, 6, 500.0).load().unwrap();
    assert_eq!(at_500.bits_per_cycle_nominal, 47 + 12 * 95);
    assert_eq!(at_500.bits_per_cycle_worst, 55 + 12 * 115);
    // "about 1.3 kbit": between 1187 (no stuffing) and 1435 (all stuff bits).
    assert!(at_500.bits_per_cycle_nominal < 1300 && 1300 < at_500.bits_per_cycle_worst);
    // "500 Hz is ~65 % load": 59.4 % without stuffing, 71.8 % worst case; 65 % lies between.
    assert!((at_500.load_nominal - 0.5935).abs() < 1e-9);
    assert!((at_500.load_worst - 0.7175).abs() < 1e-9);
    let midpoint = (at_500.load_nominal + at_500.load_worst) / 2.0;
    assert!((midpoint - 0.65).abs() < 0.01, "midpoint {midpoint}");
    // "cannot run at 1 kHz": over 100 % even without stuff bits.
    let at_1k = BusConfig::csp(1_000_000, 6, 1000.0).load().unwrap();
    assert!(at_1k.load_nominal > 1.0 && at_1k.load_worst > 1.0);
    assert!(at_500.cycle_wire_time_worst_s(1_000_000) > 1.3e-3);
}

#[test]
fn configuration_over_the_ceiling_is_refused_with_the_load() {
    let ok = BusConfig::csp(1_000_000, 6, 500.0).check(0.8).unwrap();
    assert!(ok.load_worst < 0.8);
    let err = BusConfig::csp(1_000_000, 6, 1000.0).check(0.8).unwrap_err();
    let BusLoadError::OverCeiling {
        load_percent,
        ceiling_percent,
        bits_per_cycle,
        ..
    } = err
    else {
        panic!("expected OverCeiling, got {err:?}");
    };
    assert!((load_percent - 143.5).abs() < 1e-6);
    assert_eq!((ceiling_percent, bits_per_cycle), (80.0, 1435));
    assert!(err.to_string().contains("bus load 143.5 %"), "{err}");
    assert!(err.to_string().contains("ceiling of 80.0 %"), "{err}");
    // A 70 % ceiling refuses 500 Hz in the worst case.
    assert!(BusConfig::csp(1_000_000, 6, 500.0).check(0.7).is_err());
    // Heartbeats add load; nonsense inputs name the field.
    let mut with_hb = BusConfig::csp(1_000_000, 6, 500.0);
    with_hb.heartbeat_period_s = 0.1;
    assert!(with_hb.load().unwrap().load_worst > ok.load_worst);
    let mut bad = BusConfig::csp(1_000_000, 6, 0.0);
    assert!(matches!(
        bad.load(),
        Err(BusLoadError::Invalid {
            field: "cycle_hz",
            ..
        })
    ));
    bad.cycle_hz = 500.0;
    bad.rpdo_bytes = 9;
    assert!(matches!(
        bad.load(),
        Err(BusLoadError::Invalid {
            field: "rpdo_bytes",
            ..
        })
    ));
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(256))]

    /// Any byte-aligned mapping that fits packs and unpacks every value unchanged (truncated to
    /// its width), and the frame is exactly as long as the mapping says.
    #[test]
    fn pdo_mapping_round_trips(
        widths in proptest::collection::vec(proptest::sample::select(vec![8u8, 16, 24, 32]), 1..=4),
        values in proptest::collection::vec(proptest::prelude::any::<u64>(), 4),
    ) {
        proptest::prop_assume!(widths.iter().map(|&b| b as u32).sum::<u32>() <= 64);
        let entries: Vec<MappingEntry> = widths
            .iter()
            .enumerate()
            .map(|(i, &bits)| MappingEntry::new(0x6000 + i as u16, 0, bits))
            .collect();
        let mapping = PdoMapping::new(&entries).unwrap();
        let values = &values[..entries.len()];
        let frame = mapping.encode(0x281, values).unwrap();
        proptest::prop_assert_eq!(frame.len(), widths.iter().map(|&b| b as usize / 8).sum::<usize>());
        let mut out = [0u64; 8];
        proptest::prop_assert_eq!(mapping.decode(&frame, &mut out).unwrap(), entries.len());
        for ((v, o), &bits) in values.iter().zip(&out).zip(&widths) {
            let mask = if bits == 64 { u64::MAX } else { (1u64 << bits) - 1 };
            proptest::prop_assert_eq!(*o, v & mask);
        }
    }

    /// Heartbeat, EMCY and NMT decoders return errors, never panic, on arbitrary frames.
    #[test]
    fn decoders_never_panic(id in 0u16..0x800, data in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..=8)) {
        let frame = Frame::new(id, &data).unwrap();
        let _ = NmtRequest::decode(&frame);
        let _ = decode_heartbeat(&frame);
        let _ = Emcy::decode(&frame);
        let _ = decode_sync(&frame);
        let _ = CspFeedback::decode(&frame);
        let mut c = HeartbeatConsumer::new();
        let _ = c.handle(&frame, Instant::now());
    }
}
