//! The review's summary of a recorded run matches what went into the recording: timing,
//! tracking error, IK, margins, modes, events, commands and the recording's health; windows by
//! seconds and by marks; a file cut short by a crash reviews up to its last complete chunk.

mod review_support;

use std::sync::OnceLock;

use cannula::review::{review, Bound, ReviewError, ReviewOptions};
use review_support::*;

struct Run {
    _dir: tempfile::TempDir,
    truth: Truth,
}

fn run() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let truth = record_run(dir.path(), &Spec::TEST);
        Run { _dir: dir, truth }
    })
}

fn t_s(truth: &Truth, cycle: u64) -> f64 {
    let _ = truth;
    (cycle * PERIOD_NS) as f64 * 1e-9
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * b.abs().max(1e-12)
}

#[test]
fn summary_timing_matches_the_cycles_recorded() {
    let truth = &run().truth;
    let r = review(&truth.path, &ReviewOptions::default()).unwrap();
    let s = &r.summary;
    assert!(s.file.finished && s.file.complete);
    assert_eq!(s.window.origin_ns, truth.t0_ns);
    let t = &s.timing;
    assert_eq!(t.cycles, truth.states.len() as u64);
    assert_eq!(t.first_cycle, Some(0));
    assert_eq!(t.last_cycle, Some(CYCLES - 1));
    assert!(close(t.nominal_rate_hz.unwrap(), 500.0, 1e-9));
    assert!(
        close(t.duration_s, CYCLES as f64 * 0.002, 1e-9),
        "{}",
        t.duration_s
    );
    let achieved = truth.states.len() as f64 / (CYCLES as f64 * 0.002);
    assert!(close(t.achieved_rate_hz.unwrap(), achieved, 1e-9));
    // One overrun (3 cycles) and the recorder's drop (DROPPED cycles in one run).
    assert_eq!(t.cycle_jumps, 2);
    assert_eq!(
        t.missing_cycles,
        (OVERRUN_SKIP.end - OVERRUN_SKIP.start) + DROPPED
    );
    // Told apart: the loop's skip from its missed_cycles, the lost records from the rest, and
    // the latter agree with the recorder's own count of the states it dropped.
    assert_eq!(t.stalls, 1);
    assert_eq!(t.skipped_cycles, OVERRUN_SKIP.end - OVERRUN_SKIP.start);
    assert_eq!((t.lost_records, t.recording_gaps), (DROPPED, 1));
    assert_eq!(s.health.recorder.unwrap().state_dropped, t.lost_records);
    assert_eq!(t.unattributed, 0);

    let lateness: Vec<f64> = truth
        .states
        .iter()
        .map(|s| s.lateness_ns as f64 * 1e-3)
        .collect();
    assert_eq!(t.lateness_us.p50, percentile(&lateness, 0.5));
    assert_eq!(t.lateness_us.p99, percentile(&lateness, 0.99));
    assert_eq!(t.lateness_us.p99_9, percentile(&lateness, 0.999));
    assert_eq!(
        t.lateness_us.max,
        lateness.iter().cloned().fold(f64::MIN, f64::max)
    );
    assert!(t.lateness_us.p99_9 > 500.0, "the heavy tail is seen");
    assert_eq!(
        t.late_by_more_than_a_period,
        lateness.iter().filter(|&&l| l > 2000.0).count() as u64
    );
}

#[test]
fn tracking_error_per_axis_and_at_the_tip() {
    let truth = &run().truth;
    let s = review(&truth.path, &ReviewOptions::default())
        .unwrap()
        .summary;
    let names = ["inner", "middle", "outer"];
    assert_eq!(s.tracking.len(), 2 * TUBES);
    for (i, name) in names.iter().enumerate() {
        let tr = &s.tracking[2 * i];
        let rot = &s.tracking[2 * i + 1];
        assert_eq!(tr.axis, format!("{name} translation"));
        assert_eq!((tr.unit, rot.unit), ("mm", "deg"));
        let (rms, max) = rms_max(
            truth
                .states
                .iter()
                .map(|s| s.commanded.translation_mm[i] - s.measured.translation_mm[i]),
        );
        assert!(close(tr.rms, rms, 1e-9), "{} {rms}", tr.rms);
        assert!(close(tr.max, max, 1e-12));
        let (rms, max) = rms_max(
            truth
                .states
                .iter()
                .map(|s| (s.commanded.rotation_rad[i] - s.measured.rotation_rad[i]).to_degrees()),
        );
        assert!(close(rot.rms, rms, 1e-9));
        assert!(close(rot.max, max, 1e-9));
        assert!(rot.max > 1.0, "rotation errors are in degrees");
        assert_eq!(tr.samples, truth.states.len() as u64);
    }
    let (rms, max) = rms_max(truth.states.iter().map(|s| {
        let (a, b) = (s.tip_target.position_mm, s.tip_measured.position_mm);
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    }));
    assert!(close(s.tip.position_rms_mm, rms, 1e-9));
    assert!(close(s.tip.position_max_mm, max, 1e-12));
    // The measured tip is turned 0.002 rad about z from the target throughout.
    assert!(close(
        s.tip.orientation_max_deg,
        0.002f64.to_degrees(),
        1e-3
    ));
    assert!(close(
        s.tip.orientation_rms_deg,
        0.002f64.to_degrees(),
        1e-3
    ));
}

#[test]
fn tracking_per_mode() {
    let truth = &run().truth;
    let s = review(&truth.path, &ReviewOptions::default())
        .unwrap()
        .summary;
    let names: Vec<&str> = s.by_mode.iter().map(|m| m.mode.as_str()).collect();
    assert_eq!(
        names,
        [
            "disabled",
            "homing",
            "hold",
            "move_tip",
            "fault",
            "move_joints"
        ]
    );
    for m in &s.by_mode {
        let in_mode: Vec<_> = truth
            .states
            .iter()
            .filter(|st| st.mode.as_str() == m.mode)
            .collect();
        assert_eq!(m.cycles, in_mode.len() as u64, "{}", m.mode);
        assert!(close(m.seconds, in_mode.len() as f64 * 0.002, 1e-9));
        let (rms, max) = rms_max(in_mode.iter().map(|st| {
            let (a, b) = (st.tip_target.position_mm, st.tip_measured.position_mm);
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
        }));
        assert!(close(m.tip_position_rms_mm, rms, 1e-9), "{}", m.mode);
        assert!(close(m.tip_position_max_mm, max, 1e-12), "{}", m.mode);
        let (rms, _) = rms_max(in_mode.iter().flat_map(|st| {
            (0..TUBES).map(|i| st.commanded.translation_mm[i] - st.measured.translation_mm[i])
        }));
        assert!(close(m.translation_rms_mm, rms, 1e-9), "{}", m.mode);
    }
}

#[test]
fn ik_and_margins() {
    let truth = &run().truth;
    let s = review(&truth.path, &ReviewOptions::default())
        .unwrap()
        .summary;
    let ran: Vec<&cannula::record::StateRecord> = truth
        .states
        .iter()
        .filter(|s| s.ik_iterations > 0)
        .collect();
    assert_eq!(s.ik.cycles_run, ran.len() as u64);
    assert_eq!(s.ik.failures, IK_FAIL.end - IK_FAIL.start);
    assert_eq!(s.ik.iterations_max, 60);
    assert_eq!(s.ik.residual_max, Some(0.5));
    let first = s.ik.first_failure_s.unwrap();
    assert!(close(first, t_s(truth, IK_FAIL.start), 1e-9));
    // A stricter threshold counts more.
    let strict = ReviewOptions {
        ik_failure_residual: 1e-7,
        ..ReviewOptions::default()
    };
    let s2 = review(&truth.path, &strict).unwrap().summary;
    assert_eq!(s2.ik.failures, ran.len() as u64);

    let m = &s.margins;
    assert_eq!(m.stability_margin_min, Some(STABILITY_MIN.1));
    assert!(close(
        m.stability_margin_min_at_s.unwrap(),
        t_s(truth, STABILITY_MIN.0),
        1e-9
    ));
    assert_eq!(m.max_strain_peak, Some(STRAIN_PEAK.1));
    assert_eq!(
        m.strain_limit,
        Some(0.07),
        "the smallest limit of the recorded config"
    );
    assert!(close(
        m.strain_margin_min.unwrap(),
        0.07 - STRAIN_PEAK.1,
        1e-12
    ));
}

#[test]
fn mode_timeline_events_and_commands() {
    let truth = &run().truth;
    let s = review(&truth.path, &ReviewOptions::default())
        .unwrap()
        .summary;
    let modes: Vec<(&str, u64)> = s
        .modes
        .iter()
        .map(|m| (m.mode.as_str(), m.first_cycle))
        .collect();
    let expect: Vec<(&str, u64)> = SCHEDULE.iter().map(|(c, m)| (*m, *c)).collect();
    assert_eq!(modes, expect);
    let fault = &s.modes[4];
    assert!(close(fault.from_s, t_s(truth, FAULT_CYCLE), 1e-9));
    assert_eq!(fault.cycles, 200);

    // The EMCY from the loop, at the fault cycle's time, and the recorder's mode-change events.
    let emcy: Vec<_> = s
        .faults()
        .filter(|e| e.message.starts_with("EMCY"))
        .collect();
    assert_eq!(emcy.len(), 1);
    assert_eq!(emcy[0].message, "EMCY (node 4, code 0x8611)");
    assert!(close(emcy[0].t_s, t_s(truth, FAULT_CYCLE), 1e-9));
    assert!(s
        .faults()
        .any(|e| e.message == format!("mode move_tip -> fault at cycle {FAULT_CYCLE}")));
    // Events are in time order.
    assert!(s.events.windows(2).all(|w| w[0].t_s <= w[1].t_s));

    // Marks and commands carry the wall clock: within a few tens of ms of their cycle.
    let marks: Vec<_> = s.marks().collect();
    assert_eq!(marks.len(), 2);
    assert_eq!(marks[0].message, MARK_START.1);
    assert!(
        (marks[0].t_s - t_s(truth, MARK_START.0)).abs() < 0.1,
        "{}",
        marks[0].t_s
    );
    let cmds: Vec<(&str, Option<bool>)> =
        s.commands.iter().map(|c| (c.cmd.as_str(), c.ok)).collect();
    let expect: Vec<(&str, Option<bool>)> =
        truth.commands.iter().map(|c| (c.1, Some(c.2))).collect();
    assert_eq!(cmds, expect);
    let refused = s.commands.iter().find(|c| c.ok == Some(false)).unwrap();
    assert_eq!(
        refused.error.as_deref(),
        Some("in fault: reset_fault first")
    );
    assert_eq!(
        refused.request["position_mm"],
        serde_json::json!([0, 5, 120])
    );
}

#[test]
fn recording_health_reports_drops_and_no_sequence_gaps() {
    let truth = &run().truth;
    let s = review(&truth.path, &ReviewOptions::default())
        .unwrap()
        .summary;
    let h = &s.health;
    assert_eq!(h.sequence_gaps(), 0);
    assert_eq!(h.recorder.unwrap().state_dropped, DROPPED);
    assert_eq!(h.dropped(), DROPPED);
    assert!(h.drop_warnings >= 1);
    assert!(s.events.iter().any(|e| e.level == 3
        && e.message.contains("dropped")
        && e.message.contains("state records")));
    let state = h
        .topics
        .iter()
        .find(|t| t.topic == "/cannula/state")
        .unwrap();
    assert_eq!(state.messages, truth.states.len() as u64);
    assert_eq!(h.can_rx + h.can_tx, truth.frames);
    assert_eq!(h.can_tx * 6, h.can_rx * 7, "6 rx and 7 tx frames a cycle");
    assert_eq!(h.unreadable_messages, 0);
}

#[test]
fn text_summary_names_what_matters() {
    let truth = &run().truth;
    let s = review(&truth.path, &ReviewOptions::default())
        .unwrap()
        .summary;
    let text = s.to_string();
    for needle in [
        "TIMING",
        "p99.9",
        "inner translation",
        "outer rotation",
        "tip position",
        "IK ",
        "5 failures",
        "stability margin min 0.2100",
        "move_tip",
        "EMCY (node 4, code 0x8611)",
        "start of sweep",
        "reset_fault",
        "refused: in fault: reset_fault first",
        &format!("{DROPPED} records dropped"),
        "finished cleanly",
    ] {
        assert!(text.contains(needle), "summary lacks {needle:?}:\n{text}");
    }
}

#[test]
fn a_window_in_seconds_reviews_only_those_cycles() {
    let truth = &run().truth;
    let opts = ReviewOptions {
        from: Some(Bound::Seconds(1.0)),
        to: Some(Bound::Seconds(2.0)),
        ..ReviewOptions::default()
    };
    let s = review(&truth.path, &opts).unwrap().summary;
    let inside: Vec<_> = truth
        .states
        .iter()
        .filter(|s| (500..=1000).contains(&s.cycle))
        .collect();
    assert_eq!(s.timing.cycles, inside.len() as u64);
    assert_eq!(s.timing.first_cycle, Some(500));
    assert_eq!(
        s.timing.last_cycle,
        Some(999),
        "1000..1002 were skipped by the overrun"
    );
    assert_eq!(s.timing.missing_cycles, 0, "the jump ends after the window");
    assert_eq!(s.window.from_s, Some(1.0));
    assert_eq!(s.window.to_s, Some(2.0));
    assert!(s
        .modes
        .iter()
        .all(|m| m.mode == "hold" || m.mode == "move_tip"));
    // Events outside the window are left out; the whole file's health is still reported.
    assert!(s.faults().all(|e| e.t_s >= 1.0 && e.t_s <= 2.0));
    assert_eq!(s.health.recorder.unwrap().state_dropped, DROPPED);
}

#[test]
fn a_window_between_marks() {
    let truth = &run().truth;
    let opts = ReviewOptions {
        from: Some(Bound::parse("start of sweep")),
        to: Some(Bound::parse("end of")), // a unique part of a mark's text
        ..ReviewOptions::default()
    };
    let s = review(&truth.path, &opts).unwrap().summary;
    let first = s.timing.first_cycle.unwrap();
    let last = s.timing.last_cycle.unwrap();
    assert!(first.abs_diff(MARK_START.0) <= 50, "{first}");
    assert!(last.abs_diff(MARK_END.0) <= 50, "{last}");
    assert!(s.modes.iter().any(|m| m.mode == "fault"));
    assert!(s.window.from.as_deref().unwrap().contains("start of sweep"));

    let bad = ReviewOptions {
        from: Some(Bound::parse("no such mark")),
        ..ReviewOptions::default()
    };
    let e = review(&truth.path, &bad).unwrap_err();
    assert!(matches!(e, ReviewError::UnknownMark { .. }));
    let text = e.to_string();
    assert!(
        text.contains("--from") && text.contains("\"start of sweep\""),
        "{text}"
    );

    let reversed = ReviewOptions {
        from: Some(Bound::Seconds(3.0)),
        to: Some(Bound::Seconds(1.0)),
        ..ReviewOptions::default()
    };
    assert!(matches!(
        review(&truth.path, &reversed).unwrap_err(),
        ReviewError::EmptyWindow { .. }
    ));
}

#[test]
fn a_recording_cut_mid_chunk_reviews_up_to_the_cut() {
    let truth = &run().truth;
    let (partial, kept) = cut_mid_chunk(&truth.path, 0.6);
    assert!(partial.to_string_lossy().ends_with(".mcap.partial"));
    let s = review(&partial, &ReviewOptions::default()).unwrap().summary;
    assert!(!s.file.complete && !s.file.finished);
    assert!(s.file.stopped_by.is_some());
    // Every state of the complete chunks, and those of the cut chunk the streaming
    // decompressor could still deliver: a prefix of the run, nothing invented.
    let last = s.timing.last_cycle.unwrap();
    assert!(s.timing.cycles >= kept.len() as u64);
    assert!(last >= *kept.last().unwrap());
    assert!(s.timing.cycles < truth.states.len() as u64);
    let prefix = truth
        .states
        .iter()
        .take_while(|st| st.cycle <= last)
        .count();
    assert_eq!(s.timing.cycles, prefix as u64);
    assert_eq!(s.health.sequence_gaps(), 0);
    assert!(s.to_string().contains("CUT SHORT"));
    // The same cycles as the finished file up to the cut.
    let whole = review(
        &truth.path,
        &ReviewOptions {
            to: Some(Bound::Seconds(t_s(truth, last) + 1e-4)),
            ..ReviewOptions::default()
        },
    )
    .unwrap()
    .summary;
    assert_eq!(whole.timing.cycles, s.timing.cycles);
    assert_eq!(whole.tracking[0].rms, s.tracking[0].rms);
    std::fs::remove_file(partial).unwrap();
}

#[test]
fn not_a_recording_is_a_named_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.mcap");
    std::fs::write(&p, b"not an mcap file at all").unwrap();
    let e = review(&p, &ReviewOptions::default()).unwrap_err();
    assert!(matches!(e, ReviewError::NotMcap { .. }), "{e}");
    assert!(e.to_string().contains("x.mcap"));
    let missing = review(&dir.path().join("none.mcap"), &ReviewOptions::default()).unwrap_err();
    assert!(matches!(missing, ReviewError::Read { .. }));
}

#[test]
fn a_file_with_no_control_cycles_reviews_without_failing() {
    // Another program's MCAP: an unknown topic and one log message, no /cannula/state.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("other.mcap");
    {
        let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
        let mut w = mcap::WriteOptions::new().create(file).unwrap();
        let other = w
            .add_channel(0, "/other/thing", "json", &Default::default())
            .unwrap();
        let log = w
            .add_channel(0, "/cannula/events", "json", &Default::default())
            .unwrap();
        for (seq, t) in [(1u32, 5_000_000_000u64), (2, 6_000_000_000)] {
            let header = mcap::records::MessageHeader {
                channel_id: other,
                sequence: seq,
                log_time: t,
                publish_time: t,
            };
            w.write_to_known_channel(&header, br#"{"v":1}"#).unwrap();
        }
        let header = mcap::records::MessageHeader {
            channel_id: log,
            sequence: 1,
            log_time: 5_500_000_000,
            publish_time: 5_500_000_000,
        };
        let msg = br#"{"timestamp":{"sec":5,"nsec":500000000},"level":3,"message":"hello","name":"x","file":"","line":0}"#;
        w.write_to_known_channel(&header, msg).unwrap();
        w.finish().unwrap();
    }
    let r = review(&path, &ReviewOptions::default()).unwrap();
    // The report still renders, its plots saying there is nothing to draw.
    let page = cannula::review::html::report(&r).unwrap();
    assert_eq!(page.matches("no data in this window").count(), 4);
    let s = r.summary;
    assert_eq!(s.timing.cycles, 0);
    assert!(s.tracking.is_empty());
    assert_eq!(
        s.window.origin_ns, 5_000_000_000,
        "time 0 is the first message"
    );
    assert_eq!(s.events.len(), 1);
    assert!(close(s.events[0].t_s, 0.5, 1e-12));
    let other = s
        .health
        .topics
        .iter()
        .find(|t| t.topic == "/other/thing")
        .unwrap();
    assert_eq!(other.messages, 2);
    assert!(s.to_string().contains("0 cycles"));
}
