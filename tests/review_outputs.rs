//! What `cannula review` writes: the JSON summary, the SVG plots, the self-contained HTML
//! report (rendered in headless Chromium when it is installed) and the CSV files.
//!
//! Set `CANNULA_REVIEW_KEEP=DIR` to keep the recording and every output there for a look.

mod review_support;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use review_support::*;

struct Run {
    _dir: tempfile::TempDir,
    out: PathBuf,
    truth: Truth,
}

fn run() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let out = match std::env::var_os("CANNULA_REVIEW_KEEP") {
            Some(d) => PathBuf::from(d),
            None => dir.path().join("out"),
        };
        std::fs::create_dir_all(&out).unwrap();
        let truth = record_run(&out, &Spec::TEST);
        Run {
            _dir: dir,
            out,
            truth,
        }
    })
}

fn cannula(args: &[&str]) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_cannula"))
        .args(args)
        .output()
        .expect("run cannula");
    assert!(
        out.status.success(),
        "cannula {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn json_summary_from_the_command_line() {
    let r = run();
    let out = cannula(&["review", s(&r.truth.path), "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("stdout is JSON");
    assert_eq!(v["timing"]["cycles"], r.truth.states.len() as u64);
    assert_eq!(v["timing"]["missing_cycles"], 3 + DROPPED);
    assert_eq!(v["timing"]["skipped_cycles"], 3);
    assert_eq!(v["timing"]["lost_records"], DROPPED);
    assert!(v["timing"]["lateness_us"]["p99_9"].as_f64().unwrap() > 0.0);
    assert_eq!(v["tracking"][0]["axis"], "inner translation");
    assert_eq!(v["ik"]["failures"], 5);
    assert_eq!(v["health"]["recorder"]["state_dropped"], DROPPED);
    assert_eq!(v["modes"].as_array().unwrap().len(), SCHEDULE.len());
    assert!(v["events"]
        .as_array()
        .unwrap()
        .iter()
        .any(|e| e["message"] == "EMCY (node 4, code 0x8611)" && e["level"] == 4));
    assert_eq!(v["commands"][3]["ok"], false);
    assert_eq!(v["file"]["finished"], true);

    // The text summary by default, with a window given by a mark.
    let out = cannula(&[
        "review",
        s(&r.truth.path),
        "--from",
        "start of sweep",
        "--to",
        "2.5",
    ]);
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("window") && text.contains("mark \"start of sweep\""),
        "{text}"
    );
    assert!(text.contains("move_tip"));
    assert!(!text.contains("move_joints"), "after the window:\n{text}");
}

fn count(hay: &str, needle: &str) -> usize {
    hay.matches(needle).count()
}

#[test]
fn plots_are_svg_files_with_their_data_drawn() {
    let r = run();
    let dir = r.out.join("plots");
    cannula(&[
        "review",
        s(&r.truth.path),
        "--plot",
        s(&dir),
        "--shapes-at",
        "0.5,2,4.5",
    ]);
    for name in ["joints", "tip_error", "lateness", "backbone"] {
        let svg = std::fs::read_to_string(dir.join(format!("{name}.svg"))).unwrap();
        assert!(svg.starts_with("<svg"), "{name}");
        assert!(svg.trim_end().ends_with("</svg>"), "{name}");
        assert!(!svg.contains("no data"), "{name} has data");
    }
    let joints = std::fs::read_to_string(dir.join("joints.svg")).unwrap();
    // 6 panels x (commanded + measured) lines, plus one red line per fault event.
    assert!(
        count(&joints, "<polyline") >= 12,
        "{}",
        count(&joints, "<polyline")
    );
    for label in [
        "inner translation",
        "outer rotation",
        "commanded",
        "measured",
    ] {
        assert!(joints.contains(label), "joints plot lacks {label}");
    }
    let backbone = std::fs::read_to_string(dir.join("backbone.svg")).unwrap();
    // The scene closest to each time asked for (scenes come at 30 Hz).
    let shown: Vec<f64> = backbone
        .split("t = ")
        .skip(1)
        .map(|rest| rest.split(' ').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(shown.len(), 3, "{shown:?}");
    for (t, want) in shown.iter().zip([0.5, 2.0, 4.5]) {
        assert!(
            (t - want).abs() <= 1.0 / 30.0,
            "shape at {t} s for {want} s"
        );
    }
    let lateness = std::fs::read_to_string(dir.join("lateness.svg")).unwrap();
    assert!(lateness.contains("p99.9") && count(&lateness, "<rect") > 5);
}

#[test]
fn csv_files_have_one_row_per_message_and_one_column_per_field() {
    let r = run();
    let dir = r.out.join("csv");
    cannula(&["review", s(&r.truth.path), "--csv", s(&dir)]);
    let state = std::fs::read_to_string(dir.join("state.csv")).unwrap();
    let mut lines = state.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(
        &header[..5],
        ["log_time_ns", "t_s", "cycle", "lateness_ns", "mode"]
    );
    assert!(header.contains(&"measured_translation_mm_inner"));
    assert!(header.contains(&"commanded_rotation_rad_outer"));
    assert!(header.contains(&"drive6_position"));
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), r.truth.states.len());
    assert!(rows.iter().all(|row| row.len() == header.len()));
    // A row holds the values recorded for its cycle.
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let k = 700;
    let expect = &r.truth.states[k];
    let row = &rows[k];
    assert_eq!(row[col("cycle")].parse::<u64>().unwrap(), expect.cycle);
    assert_eq!(
        row[col("log_time_ns")].parse::<u64>().unwrap(),
        expect.time_ns
    );
    assert_eq!(row[col("mode")], expect.mode.as_str());
    assert_eq!(
        row[col("measured_translation_mm_middle")]
            .parse::<f64>()
            .unwrap(),
        expect.measured.translation_mm[1]
    );
    assert_eq!(row[col("drive4_state")], expect.drives[3].state);
    assert_eq!(row[col("drive4_statusword")], "0x0637");
    // NaN (no IK this cycle) is an empty cell.
    let idle = &rows[10];
    assert_eq!(idle[col("ik_residual")], "");

    let can = std::fs::read_to_string(dir.join("can.csv")).unwrap();
    assert_eq!(can.lines().count() as u64, r.truth.frames + 1);
    assert_eq!(
        can.lines().next().unwrap(),
        "log_time_ns,t_s,direction,id,len,data"
    );
    assert!(can
        .lines()
        .nth(1)
        .unwrap()
        .ends_with(",rx,0x181,8,00 00 37 06 00 00 00 00"));

    let events = std::fs::read_to_string(dir.join("events.csv")).unwrap();
    assert!(events.lines().any(
        |l| l.contains(",4,error,control,EMCY (node 4, code 0x8611)")
            || l.contains(",4,error,control,\"EMCY (node 4, code 0x8611)\"")
    ));
    let commands = std::fs::read_to_string(dir.join("command.csv")).unwrap();
    assert_eq!(commands.lines().count(), r.truth.commands.len() + 1);
    assert!(commands.contains("in fault: reset_fault first"));
    for f in ["tf.csv", "backbone.csv", "recorder.csv"] {
        assert!(
            std::fs::read_to_string(dir.join(f))
                .unwrap()
                .lines()
                .count()
                > 1,
            "{f}"
        );
    }

    // A window exports only its rows.
    let part = r.out.join("csv-window");
    cannula(&[
        "review",
        s(&r.truth.path),
        "--csv",
        s(&part),
        "--from",
        "1",
        "--to",
        "2",
    ]);
    let state = std::fs::read_to_string(part.join("state.csv")).unwrap();
    let cycles: Vec<u64> = state
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    let expect: Vec<u64> = r
        .truth
        .states
        .iter()
        .map(|st| st.cycle)
        .filter(|c| (500..=1000).contains(c))
        .collect();
    assert_eq!(cycles, expect);
}

/// Chromium's binary, if installed.
fn chromium() -> Option<PathBuf> {
    ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .find_map(|name| {
            std::env::var_os("PATH").and_then(|paths| {
                std::env::split_paths(&paths)
                    .map(|d| d.join(name))
                    .find(|p| p.is_file())
            })
        })
}

fn chromium_args(profile: &Path) -> Vec<String> {
    [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([format!("--user-data-dir={}", profile.display())])
    .collect()
}

#[test]
fn html_report_is_self_contained_and_renders_its_plots_in_chromium() {
    let r = run();
    let report = r.out.join("report.html");
    cannula(&["review", s(&r.truth.path), "--report", s(&report)]);
    let html = std::fs::read_to_string(&report).unwrap();
    assert!(html.starts_with("<!DOCTYPE html>"));
    // Self-contained: nothing to fetch.
    for external in [
        "http://", "https://", "src=", "<link", "<script", "@import", "url(",
    ] {
        assert!(!html.contains(external), "the report refers to {external}");
    }
    assert_eq!(count(&html, "<svg"), 4);
    for section in [
        "id=\"overview\"",
        "id=\"tracking\"",
        "id=\"modes\"",
        "id=\"events\"",
        "id=\"commands\"",
        "id=\"health\"",
    ] {
        assert!(html.contains(section), "{section}");
    }
    assert!(html.contains("EMCY (node 4, code 0x8611)"));

    let Some(chromium) = chromium() else {
        if std::env::var("CANNULA_REQUIRE_CHROMIUM").as_deref() == Ok("1") {
            panic!("CANNULA_REQUIRE_CHROMIUM=1 but chromium is not installed (apt-get install -y chromium)");
        }
        // Written to the process's stderr directly: the test harness does not capture it, so
        // the skip shows in a plain `cargo test`.
        use std::io::Write;
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED: chromium is not installed, the HTML report was not rendered \
             (apt-get install -y chromium; CANNULA_REQUIRE_CHROMIUM=1 makes this a failure)"
        );
        return;
    };
    let profile = tempfile::tempdir().unwrap();
    let url = format!("file://{}", report.canonicalize().unwrap().display());
    // The DOM after the browser parsed the page: the four figures hold parsed SVG with lines.
    let out = Command::new(&chromium)
        .args(chromium_args(profile.path()))
        .arg("--dump-dom")
        .arg(&url)
        .output()
        .expect("run chromium");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let dom = String::from_utf8_lossy(&out.stdout);
    for name in ["joints", "tip_error", "lateness", "backbone"] {
        let at = dom
            .find(&format!("id=\"plot-{name}\""))
            .unwrap_or_else(|| panic!("the rendered page lacks the {name} plot"));
        let figure = &dom[at..at + dom[at..].find("</figure>").unwrap()];
        assert!(figure.contains("<svg"), "{name}: no svg element");
        assert!(
            figure.contains("<polyline") || figure.contains("<rect"),
            "{name}: nothing drawn"
        );
    }
    // A screenshot a person can look at.
    let shot = r.out.join("report.png");
    let out = Command::new(&chromium)
        .args(chromium_args(profile.path()))
        .arg(format!("--screenshot={}", shot.display()))
        .arg("--window-size=1300,2400")
        .arg("--hide-scrollbars")
        .arg(&url)
        .output()
        .expect("run chromium");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let png = std::fs::read(&shot).unwrap();
    assert!(png.starts_with(b"\x89PNG"));
    assert!(
        png.len() > 50_000,
        "a blank page would be tiny: {} bytes",
        png.len()
    );
}
