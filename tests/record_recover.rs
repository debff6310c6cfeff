//! A recording cut short at an arbitrary byte (as a crash leaves it) is recovered into a valid
//! indexed file holding every message of every complete chunk, byte for byte.

mod record_support;

use std::path::Path;
use std::sync::OnceLock;
use std::time::Duration;

use cannula::record::{recover, topics, Recorder};
use proptest::prelude::*;
use record_support::*;

struct Original {
    bytes: Vec<u8>,
    messages: Vec<mcap::Message<'static>>,
    /// (end offset of the chunk, messages in the file up to and including it)
    chunk_ends: Vec<(u64, usize)>,
    metadata_end: u64,
}

/// One recording with many chunks (short flush interval, paced pushes), made once.
fn original() -> &'static Original {
    static ORIGINAL: OnceLock<Original> = OnceLock::new();
    ORIGINAL.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = config(dir.path());
        // Small chunks: many chunk boundaries whatever the timing of the writer thread.
        cfg.chunk_size_bytes = 16 * 1024;
        cfg.state_ring_capacity = 1200;
        cfg.can_ring_capacity = 1200 * FRAMES_PER_CYCLE;
        let (recorder, mut rings) = Recorder::start(cfg, Some(backbone())).unwrap();
        let handle = recorder.handle();
        for c in 0..1200u64 {
            rings.push_state(&state(c));
            for k in 0..FRAMES_PER_CYCLE {
                rings.push_can(&frame(c, k));
            }
            if c % 100 == 0 {
                handle.mark(format!("cycle {c}")).unwrap();
            }
        }
        let summary = recorder.finish().unwrap();
        assert_eq!(summary.stats.state_dropped, 0, "rings sized for the run");
        let bytes = std::fs::read(&summary.path).unwrap();
        let messages = messages(&bytes);
        let index = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert!(
            index.chunk_indexes.len() >= 8,
            "{} chunks",
            index.chunk_indexes.len()
        );
        let mut chunk_ends = Vec::new();
        let mut total = 0;
        for ci in &index.chunk_indexes {
            total += index.stream_chunk(&bytes, ci).unwrap().count();
            chunk_ends.push((ci.chunk_start_offset + ci.chunk_length, total));
        }
        assert_eq!(total, messages.len());
        let metadata_end = index
            .metadata_indexes
            .iter()
            .map(|m| m.offset + m.length)
            .max()
            .unwrap();
        Original {
            bytes,
            messages,
            chunk_ends,
            metadata_end,
        }
    })
}

fn same(a: &mcap::Message<'_>, b: &mcap::Message<'_>) -> bool {
    a.channel.topic == b.channel.topic
        && a.sequence == b.sequence
        && a.log_time == b.log_time
        && a.publish_time == b.publish_time
        && a.data == b.data
}

/// Cuts the original at `cut`, recovers it, and checks the result against the original.
fn check_cut(cut: usize) -> Result<(), TestCaseError> {
    let o = original();
    let dir = tempfile::tempdir().unwrap();
    let partial = dir.path().join("run.mcap.partial");
    std::fs::write(&partial, &o.bytes[..cut]).unwrap();
    let output = recover::default_output(&partial);
    prop_assert_eq!(&output, &dir.path().join("run.mcap"));
    let report = recover::recover(&partial, &output).unwrap();

    let buf = std::fs::read(&output).unwrap();
    prop_assert!(
        mcap::Summary::read(&buf).unwrap().is_some(),
        "recovered file is indexed"
    );
    let got = messages(&buf); // strict reader: magic at both ends, every record valid
    prop_assert!(got.len() <= o.messages.len());
    for (i, (g, want)) in got.iter().zip(&o.messages).enumerate() {
        prop_assert!(same(g, want), "message {} differs", i);
    }
    let complete = o
        .chunk_ends
        .iter()
        .filter(|(end, _)| *end <= cut as u64)
        .map(|(_, n)| *n)
        .max()
        .unwrap_or(0);
    prop_assert!(
        got.len() >= complete,
        "cut at {}: kept {} < {} in complete chunks",
        cut,
        got.len(),
        complete
    );
    prop_assert_eq!(report.messages_kept(), got.len() as u64);
    prop_assert!(report.complete_bytes <= cut as u64);
    prop_assert_eq!(report.input_bytes, cut as u64);
    if cut as u64 >= o.metadata_end {
        prop_assert_eq!(report.metadata, 2);
        let index = mcap::Summary::read(&buf).unwrap().unwrap();
        let names: Vec<_> = index
            .metadata_indexes
            .iter()
            .map(|m| m.name.clone())
            .collect();
        prop_assert_eq!(names, vec!["cannula".to_string(), "cannula.config".into()]);
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, ..ProptestConfig::default() })]

    #[test]
    fn recover_keeps_every_message_of_the_complete_chunks(frac in 0.0f64..1.0) {
        let len = original().bytes.len();
        let cut = 8 + ((len - 8) as f64 * frac) as usize;
        check_cut(cut)?;
    }
}

#[test]
fn recover_at_chunk_boundaries_and_edges() {
    let o = original();
    let mut cuts = vec![8, 9, 30];
    for &(end, _) in o.chunk_ends.iter().take(4) {
        cuts.extend([end as usize - 1, end as usize, end as usize + 1]);
    }
    for cut in cuts {
        check_cut(cut).unwrap_or_else(|e| panic!("cut at {cut}: {e}"));
    }
    // A whole (finished) file recovers to the same messages, nothing lost.
    let dir = tempfile::tempdir().unwrap();
    let whole = dir.path().join("whole.mcap.partial");
    std::fs::write(&whole, &o.bytes).unwrap();
    let report = recover::recover(&whole, &dir.path().join("whole.mcap")).unwrap();
    assert!(report.reached_data_end);
    assert_eq!(report.bytes_lost(), 0);
    assert_eq!(report.messages_kept(), o.messages.len() as u64);
}

#[test]
fn bad_inputs_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.mcap.partial");
    std::fs::write(&junk, b"not an mcap file").unwrap();
    let e = recover::recover(&junk, &dir.path().join("junk.mcap"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("junk.mcap.partial") && e.contains("not an MCAP"),
        "{e}"
    );
    assert!(!dir.path().join("junk.mcap").exists());

    let good = dir.path().join("good.mcap.partial");
    std::fs::write(&good, &original().bytes[..5000]).unwrap();
    let taken = dir.path().join("taken.mcap");
    std::fs::write(&taken, b"keep me").unwrap();
    let e = recover::recover(&good, &taken).unwrap_err().to_string();
    assert!(
        e.contains("taken.mcap") && e.contains("already exists"),
        "{e}"
    );
    assert_eq!(std::fs::read(&taken).unwrap(), b"keep me");
}

/// A real mid-run file: copied while the recorder is still writing it (no summary, no footer,
/// possibly a chunk in progress), then recovered with the `cannula recover` command.
#[test]
fn live_partial_file_recovers_with_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.flush_interval = Duration::from_millis(20);
    let (recorder, mut rings) = Recorder::start(cfg, None).unwrap();
    for c in 0..200u64 {
        rings.push_state(&state(c));
    }
    // Long enough for the writer to drain and close the chunk on its timer.
    std::thread::sleep(Duration::from_millis(500));
    let snapshot = dir.path().join("crash.mcap.partial");
    std::fs::copy(recorder.partial_path(), &snapshot).unwrap();
    let snap_bytes = std::fs::read(&snapshot).unwrap();
    assert!(
        mcap::Summary::read(&snap_bytes).is_err()
            || mcap::Summary::read(&snap_bytes).unwrap().is_none(),
        "a running recording has no summary"
    );

    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cannula"))
        .arg("recover")
        .arg(&snapshot)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let state_line = stdout
        .lines()
        .find(|l| l.contains(topics::STATE))
        .unwrap_or_else(|| panic!("no state line in:\n{stdout}"));
    assert!(state_line.contains(" 200 messages"), "{state_line}");
    assert!(stdout.contains("kept "), "{stdout}");

    let recovered = std::fs::read(dir.path().join("crash.mcap")).unwrap();
    let msgs = messages(&recovered);
    assert_sequences_contiguous(&msgs);
    let cycles: Vec<u64> = by_topic(&msgs)[topics::STATE]
        .iter()
        .map(|m| json(m)["cycle"].as_u64().unwrap())
        .collect();
    assert_eq!(cycles, (0..200).collect::<Vec<_>>());
    let index = mcap::Summary::read(&recovered).unwrap().unwrap();
    let config = index
        .metadata_indexes
        .iter()
        .map(|i| mcap::read::metadata(&recovered, i).unwrap())
        .find(|m| m.name == "cannula.config")
        .unwrap();
    assert_eq!(config.metadata["text"], CONFIG_TOML);
    recorder.finish().unwrap();
    assert!(Path::new(&dir.path().join("test-run.mcap")).exists());
}
