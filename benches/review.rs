//! Review speed on a ten-minute run: 300,000 cycles at 500 Hz with 13 CAN frames a cycle
//! (about 4.2 million messages), made once with the recorder and kept under
//! `target/review-bench/`. Prints the wall time of a full review (summary and plot data), of
//! the HTML report on top, and of a summary-only review.
//!
//! `cargo bench --bench review` (`REVIEW_BENCH_CYCLES=N` for another length).

#[path = "../tests/review_support/mod.rs"]
mod review_support;

use std::path::PathBuf;
use std::time::Instant;

use cannula::review::{html, review, ReviewOptions};
use review_support::{record_run, Spec};

fn main() {
    let cycles: u64 = std::env::var("REVIEW_BENCH_CYCLES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300_000);
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("target")
        .join("review-bench")
        .join(format!("{cycles}"));
    let path = dir.join("bench-run.mcap");
    if !path.exists() {
        std::fs::create_dir_all(&dir).unwrap();
        let t = Instant::now();
        let truth = record_run(
            &dir,
            &Spec {
                cycles,
                paced: false,
                stall: false,
                can: true,
            },
        );
        println!(
            "recorded {} cycles and {} CAN frames in {:.1} s -> {}",
            truth.states.len(),
            truth.frames,
            t.elapsed().as_secs_f64(),
            truth.path.display()
        );
    }
    let bytes = std::fs::metadata(&path).unwrap().len();
    println!(
        "recording: {} ({:.1} MB)",
        path.display(),
        bytes as f64 / 1e6
    );

    let mut full = Vec::new();
    let mut report = Vec::new();
    let mut summary_only = Vec::new();
    for _ in 0..3 {
        let t = Instant::now();
        let r = review(&path, &ReviewOptions::default()).unwrap();
        full.push(t.elapsed().as_secs_f64());
        assert!(
            r.summary.timing.cycles + 3 >= cycles,
            "every cycle reviewed"
        );
        let t = Instant::now();
        let page = html::report(&r).unwrap();
        report.push(t.elapsed().as_secs_f64());
        assert!(page.len() > 10_000);

        let t = Instant::now();
        let opts = ReviewOptions {
            plots: false,
            ..ReviewOptions::default()
        };
        let r = review(&path, &opts).unwrap();
        summary_only.push(t.elapsed().as_secs_f64());
        assert!(
            r.summary.timing.cycles + 3 >= cycles,
            "every cycle reviewed"
        );
    }
    let show = |name: &str, v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        println!(
            "{name:<34} min {:.3} s  median {:.3} s  max {:.3} s  ({} runs)",
            v[0],
            v[v.len() / 2],
            v[v.len() - 1],
            v.len()
        );
    };
    let r = review(&path, &ReviewOptions::default()).unwrap();
    println!(
        "review of {} messages, {} cycles, {:.1} s of run:",
        r.summary.file.messages, r.summary.timing.cycles, r.summary.timing.duration_s
    );
    show("review (summary + plot data)", &mut full);
    show("  + HTML report with plots", &mut report);
    show("review, summary only", &mut summary_only);
}
