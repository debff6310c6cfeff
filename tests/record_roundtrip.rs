//! A recording reads back whole: every cycle, every frame, contiguous sequence numbers, the
//! metadata, the schemas, and the derived tf/backbone/events topics.

mod record_support;

use cannula::record::{topics, LogLevel, LoopEvent, Recorder};
use record_support::*;

const CYCLES: u64 = 1500; // 3 s at 500 Hz

#[test]
fn recording_reads_back_with_every_cycle_and_contiguous_sequences() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    // Room for the whole run: this test is about what reaches the file, not about drops.
    cfg.state_ring_capacity = CYCLES as usize;
    cfg.can_ring_capacity = CYCLES as usize * FRAMES_PER_CYCLE;
    cfg.flush_interval = std::time::Duration::from_millis(20);
    cfg.metadata.insert("mode".into(), "sim".into());
    cfg.config_json = Some(r#"{"robot":{"name":"bench"},"rate_hz":500}"#.into());
    let (recorder, mut rings) = Recorder::start(cfg, Some(backbone())).unwrap();
    let partial = recorder.partial_path().to_path_buf();
    assert!(partial.to_string_lossy().ends_with("test-run.mcap.partial"));
    assert!(partial.exists());

    let handle = recorder.handle();
    let from_task = handle.clone();
    std::thread::spawn(move || {
        from_task
            .command(
                serde_json::json!({"id": 1, "cmd": "move_tip", "target": [5, 0, 120]}),
                serde_json::json!({"id": 1, "ok": true}),
            )
            .unwrap();
    })
    .join()
    .unwrap();
    for c in 0..CYCLES {
        assert!(rings.push_state(&state(c)));
        for k in 0..FRAMES_PER_CYCLE {
            assert!(rings.push_can(&frame(c, k)));
        }
        if c == 900 {
            let fault = LoopEvent::new(state(c).time_ns, LogLevel::Error, "EMCY")
                .node(4)
                .code(0x8611);
            assert!(rings.push_event(&fault));
        }
        if c == 700 {
            handle.mark("operator note: tip at first target").unwrap();
            handle
                .event(LogLevel::Warning, "safety", "strain at 90% of limit")
                .unwrap();
        }
    }
    let summary = recorder.finish().unwrap();
    assert_eq!(summary.path, dir.path().join("test-run.mcap"));
    assert!(!partial.exists(), "the .partial file is renamed on finish");
    assert_eq!(summary.stats.state_dropped, 0);
    assert_eq!(summary.stats.can_dropped, 0);
    assert_eq!(summary.messages[topics::STATE], CYCLES);

    let buf = std::fs::read(&summary.path).unwrap();
    // Indexed readers accept it: summary with statistics and chunk indexes.
    let index = mcap::Summary::read(&buf).unwrap().expect("summary present");
    let stats = index.stats.as_ref().expect("statistics");
    assert!(
        index.chunk_indexes.len() > 1,
        "flushes closed several chunks"
    );

    let msgs = messages(&buf);
    assert_eq!(stats.message_count, msgs.len() as u64);
    assert_sequences_contiguous(&msgs);
    let topics_map = by_topic(&msgs);

    // Every cycle, in order, with the values pushed.
    let states = &topics_map[topics::STATE];
    assert_eq!(states.len() as u64, CYCLES);
    for (i, m) in states.iter().enumerate() {
        let v = json(m);
        assert_eq!(v["cycle"], i as u64);
        assert_eq!(m.log_time, T0_NS + i as u64 * PERIOD_NS);
    }
    let s700 = json(states[700]);
    let expect = state(700);
    assert_eq!(s700["mode"], "move_tip");
    assert_eq!(
        s700["measured"]["translation_mm"][2].as_f64().unwrap(),
        expect.measured.translation_mm[2]
    );
    assert_eq!(s700["drives"].as_array().unwrap().len(), 6);
    assert_eq!(s700["drives"][5]["position"], expect.drives[5].position);
    assert_eq!(s700["tip_target"]["orientation"]["w"], (0.1f64).cos());
    assert_eq!(s700["lateness_ns"], expect.lateness_ns);
    assert!(
        s700["ik"]["residual"].is_null(),
        "cycle 700 has no IK: NaN -> null"
    );

    // Every CAN frame, with its direction and bytes.
    let can = &topics_map[topics::CAN];
    assert_eq!(can.len(), CYCLES as usize * FRAMES_PER_CYCLE);
    let f = json(can[13 * 3 + 7]);
    assert_eq!(f["direction"], "tx");
    assert_eq!(f["id"], 0x202);
    assert_eq!(f["data"], serde_json::json!([7, 3, 2, 3, 4, 5, 6, 7]));
    let sync = json(can[12]);
    assert_eq!(sync["id"], 0x80);
    assert_eq!(sync["data"], serde_json::json!([]));

    // tf at 100 Hz and backbone at 30 Hz of state time, in metres.
    let tf = &topics_map[topics::TF];
    assert_eq!(tf.len() as u64, CYCLES / 5);
    let t = json(tf[0]);
    assert_eq!(t["transforms"][0]["parent_frame_id"], "base");
    assert_eq!(t["transforms"][0]["child_frame_id"], "tip");
    assert!((t["transforms"][0]["translation"]["z"].as_f64().unwrap() - 0.120).abs() < 1e-9);
    let scenes = &topics_map[topics::BACKBONE];
    let expected_scenes = (CYCLES * PERIOD_NS).div_ceil(1_000_000_000 / 30);
    assert!(
        (scenes.len() as u64).abs_diff(expected_scenes) <= 1,
        "{} scenes",
        scenes.len()
    );
    let scene = json(scenes[0]);
    let lines = scene["entities"][0]["lines"].as_array().unwrap();
    assert_eq!(lines.len(), 3);
    assert_eq!(lines[2]["thickness"].as_f64().unwrap(), 0.002);
    assert_eq!(lines[1]["points"].as_array().unwrap().len(), 11);

    // Command, mark, warning, and the derived mode changes on the events topic.
    let cmd = json(topics_map[topics::COMMAND][0]);
    assert_eq!(cmd["request"]["cmd"], "move_tip");
    assert_eq!(cmd["reply"]["ok"], true);
    let events: Vec<_> = topics_map[topics::EVENTS].iter().map(|m| json(m)).collect();
    let find = |name: &str| {
        events
            .iter()
            .filter(|e| e["name"] == name)
            .collect::<Vec<_>>()
    };
    let mark = find("mark");
    assert_eq!(mark.len(), 1);
    assert_eq!(mark[0]["message"], "operator note: tip at first target");
    assert_eq!(mark[0]["level"], 2);
    assert!(mark[0]["file"]
        .as_str()
        .unwrap()
        .ends_with("record_roundtrip.rs"));
    assert!(mark[0]["line"].as_u64().unwrap() > 0);
    assert_eq!(find("safety")[0]["level"], 3);
    let modes: Vec<_> = find("control")
        .iter()
        .filter(|e| e["message"].as_str().unwrap().starts_with("mode"))
        .map(|e| e["message"].clone())
        .collect();
    assert_eq!(
        modes,
        vec![
            serde_json::json!("mode hold at cycle 0"),
            serde_json::json!("mode hold -> move_tip at cycle 100")
        ]
    );
    assert!(find("recorder").is_empty(), "no drops, no drop warnings");
    let emcy: Vec<_> = events
        .iter()
        .filter(|e| e["message"] == "EMCY (node 4, code 0x8611)")
        .collect();
    assert_eq!(emcy.len(), 1, "{events:?}");
    assert_eq!(emcy[0]["level"], 4);
    assert_eq!(emcy[0]["name"], "control");
    assert!(emcy[0]["file"]
        .as_str()
        .unwrap()
        .ends_with("record_roundtrip.rs"));
    let t = T0_NS + 900 * PERIOD_NS;
    assert_eq!(emcy[0]["timestamp"]["sec"], t / 1_000_000_000);

    // Final recorder stats.
    let last = json(topics_map[topics::RECORDER].last().unwrap());
    assert_eq!(last["state_written"], CYCLES);
    assert_eq!(last["state_dropped"], 0);
    assert_eq!(last["can_written"], CYCLES * FRAMES_PER_CYCLE as u64);

    // Schemas: foxglove names exactly, JSON Schema encoding, JSON messages.
    for m in &msgs {
        let schema = m
            .channel
            .schema
            .as_ref()
            .expect("every channel has a schema");
        assert_eq!(schema.encoding, "jsonschema");
        assert_eq!(m.channel.message_encoding, "json");
        let expected = match m.channel.topic.as_str() {
            topics::EVENTS => "foxglove.Log",
            topics::TF => "foxglove.FrameTransforms",
            topics::BACKBONE => "foxglove.SceneUpdate",
            topics::STATE => "cannula.State",
            topics::CAN => "cannula.CanFrame",
            topics::COMMAND => "cannula.Command",
            topics::RECORDER => "cannula.RecorderStats",
            other => panic!("unexpected topic {other}"),
        };
        assert_eq!(schema.name, expected);
    }

    // Metadata: program version and the configuration text.
    let meta: std::collections::BTreeMap<_, _> = index
        .metadata_indexes
        .iter()
        .map(|i| {
            let m = mcap::read::metadata(&buf, i).unwrap();
            (m.name.clone(), m.metadata)
        })
        .collect();
    assert_eq!(meta["cannula"]["version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(meta["cannula"]["mode"], "sim");
    assert_eq!(meta["cannula.config"]["text"], CONFIG_TOML);
    assert_eq!(meta["cannula.config"]["format"], "toml");
    let resolved: serde_json::Value =
        serde_json::from_str(&meta["cannula.config"]["json"]).unwrap();
    assert_eq!(resolved["rate_hz"], 500);
}

#[test]
fn default_name_is_the_utc_start_time_and_never_reused() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.file_stem = None;
    let (a, _ra) = Recorder::start(cfg.clone(), None).unwrap();
    let (b, _rb) = Recorder::start(cfg, None).unwrap();
    let name_a = a
        .partial_path()
        .file_name()
        .unwrap()
        .to_string_lossy()
        .to_string();
    let name_b = b
        .partial_path()
        .file_name()
        .unwrap()
        .to_string_lossy()
        .to_string();
    assert_ne!(name_a, name_b);
    // e.g. 2026-12-14T09-52-09Z.mcap.partial
    let stem = name_a.strip_suffix(".mcap.partial").unwrap();
    assert_eq!(stem.len(), 20, "{stem}");
    assert!(stem.ends_with('Z') && stem.as_bytes()[10] == b'T', "{stem}");
    let sa = a.finish().unwrap();
    let sb = b.finish().unwrap();
    assert!(sa.path.exists() && sb.path.exists());
    assert_ne!(sa.path, sb.path);
}

#[test]
fn dropping_the_recorder_still_finishes_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let (recorder, mut rings) = Recorder::start(config(dir.path()), None).unwrap();
    for c in 0..10 {
        rings.push_state(&state(c));
    }
    drop(recorder);
    let buf = std::fs::read(dir.path().join("test-run.mcap")).unwrap();
    assert!(mcap::Summary::read(&buf).unwrap().is_some());
    let msgs = messages(&buf);
    assert_eq!(by_topic(&msgs)[topics::STATE].len(), 10);
}

#[test]
fn start_errors_name_the_path_or_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let e = Recorder::start(config(&file.join("runs")), None)
        .err()
        .expect("a directory under a file cannot be created")
        .to_string();
    assert!(e.contains("a-file/runs"), "{e}");
    let mut cfg = config(dir.path());
    cfg.tf_rate_hz = f64::NAN;
    let e = Recorder::start(cfg, None).err().unwrap().to_string();
    assert!(e.contains("tf_rate_hz"), "{e}");
}

#[test]
fn handles_cross_threads() {
    fn send<T: Send>() {}
    fn send_sync<T: Send + Sync + Clone>() {}
    send::<Recorder>();
    send::<cannula::record::LoopRecorder>();
    send_sync::<cannula::record::RecorderHandle>();
}

#[test]
fn a_panicking_backbone_callback_stops_only_the_backbone() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.state_ring_capacity = 200;
    let flaky: cannula::record::BackboneFn = Box::new(|s: &cannula::record::StateRecord| {
        if s.cycle >= 50 {
            panic!("equilibrium did not converge");
        }
        vec![vec![[0.0, 0.0, 0.0], [0.0, 0.0, 10.0]]]
    });
    let (recorder, mut rings) = Recorder::start(cfg, Some(flaky)).unwrap();
    for c in 0..200 {
        rings.push_state(&state(c));
    }
    let summary = recorder.finish().unwrap();
    assert_eq!(summary.messages[topics::STATE], 200);
    // Scenes at 30 Hz of state time: cycles 0, 17, 34; the call at cycle 50 (100 ms) panics.
    assert_eq!(summary.messages[topics::BACKBONE], 3);
    let buf = std::fs::read(&summary.path).unwrap();
    let msgs = messages(&buf);
    let errors: Vec<_> = by_topic(&msgs)[topics::EVENTS]
        .iter()
        .map(|m| json(m))
        .filter(|e| e["level"] == 4)
        .collect();
    assert_eq!(errors.len(), 1, "{errors:?}");
    let text = errors[0]["message"].as_str().unwrap();
    assert!(
        text.contains("equilibrium did not converge") && text.contains("cycle 50"),
        "{text}"
    );
}
