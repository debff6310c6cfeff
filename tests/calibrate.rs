//! `cannula calibrate`: the fit recovers a known perturbed model from noisy synthetic tip
//! measurements, says when the data cannot identify a parameter, refuses bad measurement files
//! naming the line and column, never panics on extreme values, and writes a calibrated
//! configuration that loads and, evaluated independently, reproduces the fitted tip error.

use std::path::{Path, PathBuf};
use std::process::Command;

use cannula::calibration::synthetic::{bench_truth, generate, SyntheticOptions};
use cannula::calibration::{
    calibrate, measurements, parse_fit_list, CalibrationError, CalibrationOptions,
    CalibrationReport, Measurements, DEFAULT_FIT,
};
use cannula::config::Config;
use cannula::kinematics::{Joints, Model};
use nalgebra::{UnitQuaternion, Vector3};

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

fn bench_config() -> Config {
    Config::load(repo("config/default.toml")).unwrap().0
}

fn names(model: &Model) -> Vec<String> {
    (0..model.tube_count())
        .map(|i| model.tube_name(i).to_owned())
        .collect()
}

fn fit(config: &Config, data: &Measurements, list: &str, folds: usize) -> CalibrationReport {
    let model = Model::from_config(config).unwrap();
    let fit = parse_fit_list(
        list,
        &names(&model),
        data.frame == measurements::Frame::Tracker,
    )
    .unwrap();
    calibrate(
        config,
        data,
        &CalibrationOptions {
            fit,
            folds,
            ..CalibrationOptions::default()
        },
    )
    .unwrap()
}

fn param<'a>(
    report: &'a CalibrationReport,
    name: &str,
) -> &'a cannula::calibration::FittedParameter {
    report
        .parameters
        .iter()
        .find(|p| p.name == name)
        .unwrap_or_else(|| panic!("no parameter {name} in {:?}", report.parameters))
}

/// `value` within three standard uncertainties of `truth`.
fn within_3_sigma(report: &CalibrationReport, name: &str, truth: f64) {
    let p = param(report, name);
    let u = p.uncertainty.expect("an uncertainty");
    assert!(
        (p.value - truth).abs() <= 3.0 * u,
        "{name}: fitted {} +- {u}, true {truth} ({:.1} sigma)",
        p.value,
        (p.value - truth).abs() / u
    );
    assert!(p.identifiable, "{name} flagged as not identified");
}

#[test]
fn fit_recovers_the_perturbed_bench_within_three_standard_uncertainties() {
    let config = bench_config();
    let model = Model::from_config(&config).unwrap();
    let truth = bench_truth(&config.tubes);
    let noise = 0.2;
    // Two independent data sets (seeds): recovering the truth once could be luck.
    for seed in [11, 12] {
        let csv = generate(
            &config,
            &truth,
            SyntheticOptions {
                rows: 200,
                sequence: 10,
                noise_mm: noise,
                seed,
            },
        )
        .unwrap();
        let data = measurements::parse(&csv, &model).unwrap();
        let report = fit(&config, &data, DEFAULT_FIT, 5);
        assert!(report.converged);
        assert!(report.warnings.is_empty(), "{:?}", report.warnings);
        let c = &truth.candidate;
        for (i, tube) in ["inner", "middle", "outer"].iter().enumerate() {
            within_3_sigma(
                &report,
                &format!("{tube}.precurvature_per_mm"),
                c.tubes[i].precurvature_per_mm,
            );
            within_3_sigma(
                &report,
                &format!("{tube}.extension_offset_mm"),
                c.extension_offset_mm[i],
            );
        }
        // The outer stage's rotation zero is the reference (a common turn is the tracker's):
        // the others are fitted relative to it, and the tracker absorbs its turn about z.
        let a3 = c.rotation_offset_rad[2];
        for (i, tube) in ["inner", "middle"].iter().enumerate() {
            within_3_sigma(
                &report,
                &format!("{tube}.rotation_offset_deg"),
                (c.rotation_offset_rad[i] - a3).to_degrees(),
            );
        }
        let turn = UnitQuaternion::from_scaled_axis(Vector3::z() * -a3);
        let r_expected = turn * truth.tracker_rotation;
        let t_expected = turn * truth.tracker_translation_mm;
        let pose = report.tracker_to_base.unwrap();
        // Small turn from the fitted to the true rotation, about the base axes.
        let err = (r_expected * pose.rotation().inverse()).scaled_axis();
        for (a, axis) in ["x", "y", "z"].iter().enumerate() {
            let p = param(&report, &format!("tracker.rotation_about_{axis}_deg"));
            let u = p.uncertainty.unwrap();
            assert!(
                err[a].to_degrees().abs() <= 3.0 * u,
                "tracker rotation about {axis}: off by {} deg, uncertainty {u}",
                err[a].to_degrees()
            );
            within_3_sigma(
                &report,
                &format!("tracker.translation_{axis}_mm"),
                t_expected[a],
            );
        }
        // Held-out error close to the noise (its 3-D RMS is sqrt(3) x 0.2 mm), far below the
        // nominal model's.
        let noise_3d = noise * 3f64.sqrt();
        let held = report.held_out.unwrap().errors.rms_mm;
        assert!(
            held > 0.85 * noise_3d && held < 1.2 * noise_3d,
            "held-out RMS {held} mm, noise {noise_3d} mm"
        );
        assert!(report.after.rms_mm < 1.1 * noise_3d, "{:?}", report.after);
        assert!(
            report.before.rms_mm > 5.0 * report.after.rms_mm,
            "{:?}",
            report.before
        );
    }
}

#[test]
fn the_measurement_file_in_tests_data_is_the_generators_output_of_the_stated_truth() {
    let config = bench_config();
    let expected = generate(
        &config,
        &bench_truth(&config.tubes),
        SyntheticOptions::default(),
    )
    .unwrap();
    let file = std::fs::read_to_string(repo("tests/data/calibration_bench.csv")).unwrap();
    assert!(
        file == expected,
        "tests/data/calibration_bench.csv is stale: regenerate it with \
         `cargo run --release --example calibration_data > tests/data/calibration_bench.csv`"
    );
    assert!(file.contains("inner: precurvature_per_mm 0.046200 (configured 0.044)"));
}

/// Rows measured in the base frame without noise, from the nominal model along its own branch.
fn exact_rows(config: &Config, joints: &[Joints]) -> String {
    let model = Model::from_config(config).unwrap();
    let n = model.tube_count();
    let mut csv = String::from("# frame: base\n");
    let mut header: Vec<String> = (1..=n).map(|i| format!("beta{i}_mm")).collect();
    header.extend((1..=n).map(|i| format!("alpha{i}_rad")));
    header.extend(["x_mm", "y_mm", "z_mm"].map(String::from));
    csv.push_str(&header.join(","));
    csv.push('\n');
    for q in joints {
        let p = model.forward(q, None).unwrap().position();
        let cells: Vec<String> = q
            .beta()
            .iter()
            .chain(q.alpha())
            .chain([p.x, p.y, p.z].iter())
            .map(|v| format!("{v}"))
            .collect();
        csv.push_str(&cells.join(","));
        csv.push('\n');
    }
    csv
}

#[test]
fn planar_data_cannot_identify_the_torsional_stiffness_and_the_fit_says_so() {
    // Every row with all tubes turned alike: the cannula is planar, no tube twists, and no tip
    // depends on the Poisson ratios (torsional stiffness).
    let config = bench_config();
    let model = Model::from_config(&config).unwrap();
    let joints: Vec<Joints> = (0..30)
        .map(|k| {
            let f = k as f64 / 29.0;
            let a = -2.0 + 4.0 * f;
            model.joints_from_unit(&[0.1 + 0.8 * f, 0.9 - 0.8 * f, 0.5], &[a, a, a])
        })
        .collect();
    let data = measurements::parse(&exact_rows(&config, &joints), &model).unwrap();
    let report = fit(&config, &data, "curvature,poisson", 0);
    for tube in ["inner", "middle", "outer"] {
        let p = param(&report, &format!("{tube}.poisson_ratio"));
        assert!(!p.identifiable, "{p:?}");
        assert!(
            report
                .warnings
                .iter()
                .any(|w| w.starts_with(&format!("{tube}.poisson_ratio"))
                    && w.contains("cannot identify")),
            "{:?}",
            report.warnings
        );
        // The curvatures are still identified (exact data: the nominal values).
        let k = param(&report, &format!("{tube}.precurvature_per_mm"));
        assert!(k.identifiable, "{k:?}");
        assert!((k.value - k.nominal.unwrap()).abs() < 1e-6, "{k:?}");
    }
}

#[test]
fn a_common_turn_of_every_stage_and_of_the_tracker_is_reported_as_inseparable() {
    // Asking for the outer stage's rotation zero as well, with the tracker pose fitted: turning
    // all stages and the tracker together moves no tip.
    let config = bench_config();
    let model = Model::from_config(&config).unwrap();
    let csv = std::fs::read_to_string(repo("tests/data/calibration_bench.csv")).unwrap();
    let data = measurements::parse(&csv, &model).unwrap();
    let report = fit(
        &config,
        &data,
        "curvature,rotation_offset:inner,rotation_offset:middle,rotation_offset:outer",
        0,
    );
    let combo = report
        .warnings
        .iter()
        .find(|w| w.contains("cannot identify the combination"))
        .unwrap_or_else(|| panic!("{:?}", report.warnings));
    for name in [
        "inner.rotation_offset_deg",
        "middle.rotation_offset_deg",
        "outer.rotation_offset_deg",
        "tracker.rotation_about_z_deg",
    ] {
        assert!(combo.contains(name), "{combo}");
        assert!(!param(&report, name).identifiable, "{name}");
    }
    assert!(param(&report, "inner.precurvature_per_mm").identifiable);
}

const GOOD_HEADER: &str =
    "beta1_mm,beta2_mm,beta3_mm,alpha1_rad,alpha2_rad,alpha3_rad,x_mm,y_mm,z_mm";
const GOOD_ROW: &str = "-150,-110,-70,0.3,1.9,-0.7,10,20,100";

fn parse_error(text: &str) -> String {
    let model = Model::from_config(&bench_config()).unwrap();
    match measurements::parse(text, &model) {
        Ok(m) => panic!("accepted {text:?}: {m:?}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn bad_measurement_files_are_refused_naming_the_line_and_column() {
    let cases: Vec<(String, &str)> = vec![
        (String::new(), "no header"),
        ("# only a comment\n".into(), "no header"),
        (format!("{GOOD_HEADER}\n"), "no data rows"),
        (
            format!("beta1_mm,beta2_mm,beta3_mm,alpha1_rad,alpha2_rad,alpha3_rad,x_mm,y_mm\n{GOOD_ROW}\n"),
            "line 1: missing column(s): z_mm",
        ),
        (
            "beta1_mm,beta2_mm,alpha1_rad,alpha2_rad,alpha3_rad,x_mm,y_mm,z_mm\n".into(),
            "missing column(s): beta3_mm",
        ),
        (
            format!("{GOOD_HEADER}\n{GOOD_ROW}\n-150,-110,-70,0.3,1.9,-0.7,NaN,20,100\n"),
            "line 3, column 7 (`x_mm`): NaN is not a finite number",
        ),
        (
            format!("{GOOD_HEADER}\n-150,-110,-70,0.3,1.9,-0.7,10,inf,100\n"),
            "line 2, column 8 (`y_mm`): inf is not a finite number",
        ),
        (
            "beta1_mm,beta2_mm,beta3_mm,alpha1_rad,alpha2_deg,alpha3_rad,x_mm,y_mm,z_mm\n".into(),
            "line 1, column 5 (`alpha2_deg`): wrong unit `deg`",
        ),
        (
            "beta1_m,beta2_mm,beta3_mm,alpha1_rad,alpha2_rad,alpha3_rad,x_mm,y_mm,z_mm\n".into(),
            "line 1, column 1 (`beta1_m`): wrong unit `m`",
        ),
        (
            "beta1_mm,beta2_mm,beta3_mm,alpha1_rad,alpha2_rad,alpha3_rad,x_cm,y_mm,z_mm\n".into(),
            "line 1, column 7 (`x_cm`): wrong unit `cm`",
        ),
        (
            "beta1_mm,beta2_mm,beta3_mm,beta4_mm,alpha1_rad,alpha2_rad,alpha3_rad,x_mm,y_mm,z_mm\n".into(),
            "column 4 (`beta4_mm`): tube 4 does not exist",
        ),
        (
            format!("{GOOD_HEADER},x_mm\n"),
            "column 10 (`x_mm`): appears twice (also column 7)",
        ),
        (
            format!("{GOOD_HEADER},colour\n"),
            "column 10 (`colour`): unknown column",
        ),
        (
            format!("{GOOD_HEADER}\n{GOOD_ROW}\n\u{1F600} garbage ;;; \\x00\n"),
            "line 3: 1 fields, the header has 9 columns",
        ),
        (
            format!("{GOOD_HEADER}\n-150,-110,-70,0.3,1.9,-0.7,10,abc,100\n"),
            "line 2, column 8 (`y_mm`): `abc` is not a number",
        ),
        (
            format!("{GOOD_HEADER}\n-150,-110,-70,0.3,1.9,-0.7,10,,100\n"),
            "line 2, column 8 (`y_mm`): `` is not a number",
        ),
        (
            format!("{GOOD_HEADER}\n-150,-110,-70,0.3,1.9,-0.7,1e308,20,100\n"),
            "line 2, column 7 (`x_mm`): 1e308 is outside [-100000, 100000]",
        ),
        (
            format!("{GOOD_HEADER}\n-150,-110,-70,0.3,1e300,-0.7,10,20,100\n"),
            "line 2, column 5 (`alpha2_rad`)",
        ),
        (
            format!("{GOOD_HEADER}\n-300,-110,-70,0.3,1.9,-0.7,10,20,100\n"),
            "line 2: joints outside the configured limits: tubes[0]: beta_mm = -300",
        ),
        (
            format!("{GOOD_HEADER},path_start\n{GOOD_ROW},1\n"),
            "line 2: path_start = 1 on the first row",
        ),
        (
            format!("{GOOD_HEADER},path_start\n{GOOD_ROW},yes\n"),
            "line 2, column 10 (`path_start`): `yes` is not 0 or 1",
        ),
        (
            format!("{GOOD_HEADER},dir_x,dir_y,dir_z\n{GOOD_ROW},0,0,0.5\n"),
            "line 2: dir_x, dir_y, dir_z has norm 0.5000, not a unit vector",
        ),
        (
            format!("{GOOD_HEADER},dir_x,dir_y\n"),
            "missing column(s): dir_z",
        ),
        (
            format!("# frame: camera\n{GOOD_HEADER}\n"),
            "line 1: `# frame: camera`",
        ),
    ];
    for (text, expected) in cases {
        let e = parse_error(&text);
        assert!(
            e.contains(expected),
            "{text:?}\n  gave: {e}\n  expected: {expected}"
        );
    }
}

#[test]
fn extreme_values_and_options_give_errors_never_panics_or_non_finite_reports() {
    let config = bench_config();
    let model = Model::from_config(&config).unwrap();
    let base: Vec<Joints> = (0..12)
        .map(|k| {
            let f = k as f64 / 11.0;
            model.joints_from_unit(&[0.2 + 0.6 * f, 0.5, 0.8 - 0.6 * f], &[f, 2.0 - f, -f])
        })
        .collect();
    let good = exact_rows(&config, &base);
    let extremes = [
        "0", "-0", "1e-300", "-1e-300", "1e5", "-1e5", "99999.9", "1e308", "-1e308", "NaN", "inf",
        "-inf", "1e-320", "0x10", "", "1,2",
    ];
    let lines: Vec<&str> = good.lines().collect();
    for column in 0..9 {
        for value in extremes {
            let mut rows: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
            let mut cells: Vec<String> = rows[3].split(',').map(String::from).collect();
            cells[column] = value.to_string();
            rows[3] = cells.join(",");
            let text = rows.join("\n");
            let Ok(data) = measurements::parse(&text, &model) else {
                continue;
            };
            let options = CalibrationOptions {
                fit: parse_fit_list("curvature,extension_offset", &names(&model), false).unwrap(),
                folds: 3,
                ..CalibrationOptions::default()
            };
            // Either a refusal or a report whose every number is finite.
            if let Ok(report) = calibrate(&config, &data, &options) {
                let errors = [report.before, report.after, report.held_out.unwrap().errors];
                for e in errors {
                    assert!(
                        e.rms_mm.is_finite() && e.max_mm.is_finite(),
                        "{value}: {e:?}"
                    );
                }
                for p in &report.parameters {
                    assert!(
                        p.value.is_finite() && p.uncertainty.is_none_or(f64::is_finite),
                        "{value} in column {column}: {p:?}"
                    );
                }
            }
        }
    }
    let data = measurements::parse(&good, &model).unwrap();
    let refused = |options: CalibrationOptions| match calibrate(&config, &data, &options) {
        Err(CalibrationError::Options(m)) => m,
        other => panic!("{options:?} gave {other:?}"),
    };
    let fit = parse_fit_list("curvature", &names(&model), false).unwrap();
    let with = |folds, w| CalibrationOptions {
        fit: fit.clone(),
        folds,
        direction_weight_mm: w,
    };
    assert!(refused(with(13, 10.0)).contains("13 folds for 12 rows"));
    for w in [f64::NAN, f64::INFINITY, 0.0, -1.0, 1e308] {
        assert!(refused(with(2, w)).contains("direction weight"));
    }
    // Two rows (6 residuals) cannot determine 9 parameters.
    let few = measurements::parse(&exact_rows(&config, &base[..2]), &model).unwrap();
    let all = parse_fit_list("curvature,extension_offset,poisson", &names(&model), false).unwrap();
    match calibrate(
        &config,
        &few,
        &CalibrationOptions {
            fit: all,
            folds: 0,
            ..CalibrationOptions::default()
        },
    ) {
        Err(CalibrationError::Options(m)) => {
            assert!(m.contains("more measurements are needed"), "{m}")
        }
        other => panic!("{other:?}"),
    }
    // Bad --fit lists name the item.
    for (list, expected) in [
        ("curvatur", "unknown parameter `curvatur`"),
        ("curvature:7", "no tube `7`"),
        ("stiffness:inner", "stiffness reference"),
        ("poisson:", "no tube ``"),
    ] {
        let e = parse_fit_list(list, &names(&model), true).unwrap_err();
        assert!(e.contains(expected), "{list}: {e}");
    }
}

fn cannula() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cannula"))
}

/// The tip of the model of `config` at each row's joints plus `offsets`, following the branch
/// along path rows with many small warm-started steps (an integrator of its own, far finer than
/// the calibration's).
fn independent_tips(
    config: &Config,
    data: &Measurements,
    d_beta: &[f64],
    d_alpha: &[f64],
) -> Vec<Vector3<f64>> {
    let model = Model::from_config(config).unwrap();
    let n = model.tube_count();
    let mut out = Vec::new();
    let mut prev: Option<(Joints, Vec<f64>)> = None;
    for row in &data.rows {
        let mut q = row.joints;
        for i in 0..n {
            q.beta_mm[i] += d_beta[i];
            q.alpha_rad[i] += d_alpha[i];
        }
        let sol = match (&prev, row.path_from_previous) {
            (Some((p, theta)), true) => {
                let mut theta = theta.clone();
                let mut sol = None;
                for s in 1..=400 {
                    let f = s as f64 / 400.0;
                    let mut x = *p;
                    for i in 0..n {
                        x.beta_mm[i] = p.beta_mm[i] + f * (q.beta_mm[i] - p.beta_mm[i]);
                        x.alpha_rad[i] = p.alpha_rad[i] + f * (q.alpha_rad[i] - p.alpha_rad[i]);
                    }
                    let s = model.forward_unchecked(&x, Some(&theta)).unwrap();
                    theta = s.theta().to_vec();
                    sol = Some(s);
                }
                sol.unwrap()
            }
            _ => model.forward_unchecked(&q, None).unwrap(),
        };
        prev = Some((q, sol.theta().to_vec()));
        out.push(sol.position());
    }
    out
}

fn axis_offsets(config: &Config) -> (Vec<f64>, Vec<f64>) {
    let axes = config.axes_in_loop_order().unwrap();
    let n = config.tubes.len();
    (
        axes[..n].iter().map(|a| a.offset).collect(),
        axes[n..].iter().map(|a| a.offset).collect(),
    )
}

#[test]
fn calibrate_writes_a_config_that_loads_keeps_the_comments_and_reproduces_the_fit() {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("calibrated.toml");
    let out = cannula()
        .args(["calibrate", "--config"])
        .arg(repo("config/default.toml"))
        .arg("--measurements")
        .arg(repo("tests/data/calibration_bench.csv"))
        .arg("--out")
        .arg(&out_path)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();

    let original_text = std::fs::read_to_string(repo("config/default.toml")).unwrap();
    let text = std::fs::read_to_string(&out_path).unwrap();
    assert!(
        text.starts_with("# Calibrated by `cannula calibrate` at 20"),
        "{text}"
    );
    assert!(text.contains("calibration_bench.csv (200 rows)"));
    // Every comment line of the original is still there, in order.
    let comments: Vec<&str> = original_text
        .lines()
        .filter(|l| l.trim_start().starts_with('#'))
        .collect();
    let mut rest = text.as_str();
    for c in comments {
        let at = rest.find(c).unwrap_or_else(|| panic!("comment lost: {c}"));
        rest = &rest[at + c.len()..];
    }
    assert!(text.contains("     # Table I, tube 1 (r = 22.7 mm)"));

    // Loads with the project's loader, and the loaded values are the fitted ones.
    let (calibrated, _) = Config::load(&out_path).unwrap();
    let original = bench_config();
    let params = report["parameters"].as_array().unwrap();
    let value = |name: &str| {
        params.iter().find(|p| p["name"] == name).unwrap()["value"]
            .as_f64()
            .unwrap()
    };
    for (i, tube) in ["inner", "middle", "outer"].iter().enumerate() {
        assert_eq!(
            calibrated.tubes[i].precurvature_per_mm,
            value(&format!("{tube}.precurvature_per_mm"))
        );
    }
    // Offsets: the written stage zeros minus the original ones are the fitted offsets.
    let (b0, a0) = axis_offsets(&original);
    let (b1, a1) = axis_offsets(&calibrated);
    let d_beta: Vec<f64> = b1.iter().zip(&b0).map(|(a, b)| a - b).collect();
    let d_alpha: Vec<f64> = a1.iter().zip(&a0).map(|(a, b)| a - b).collect();
    assert!((d_beta[0] - value("inner.extension_offset_mm")).abs() < 1e-9);
    assert!((d_alpha[1].to_degrees() - value("middle.rotation_offset_deg")).abs() < 1e-9);
    assert_eq!(d_alpha[2], 0.0);

    // The written model, driven along the rows by an integrator of this test and seen through
    // the reported tracker pose, has the reported tip error.
    let model = Model::from_config(&calibrated).unwrap();
    let csv = std::fs::read_to_string(repo("tests/data/calibration_bench.csv")).unwrap();
    let data = measurements::parse(&csv, &model).unwrap();
    let tips = independent_tips(&calibrated, &data, &d_beta, &d_alpha);
    let pose = &report["tracker_to_base"];
    let q: Vec<f64> = pose["quaternion_wxyz"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let t: Vec<f64> = pose["translation_mm"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let r = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
    let t = Vector3::new(t[0], t[1], t[2]);
    let sq: f64 = data
        .rows
        .iter()
        .zip(&tips)
        .map(|(row, tip)| (r * row.position_mm + t - tip).norm_squared())
        .sum();
    let rms = (sq / data.rows.len() as f64).sqrt();
    let reported = report["after"]["rms_mm"].as_f64().unwrap();
    assert!(
        (rms - reported).abs() < 1e-3,
        "independent RMS {rms} mm, reported {reported} mm"
    );
    assert!(rms < 0.4, "{rms}");
    let held = report["held_out"]["errors"]["rms_mm"].as_f64().unwrap();
    assert!(held > rms && held < 0.45, "{held}");
    // Through the nominal model the same rows are far off: the calibration changed something real.
    let nominal_tips = independent_tips(&original, &data, &[0.0; 3], &[0.0; 3]);
    let nominal_rms = (data
        .rows
        .iter()
        .zip(&nominal_tips)
        .map(|(row, tip)| (r * row.position_mm + t - tip).norm_squared())
        .sum::<f64>()
        / 200.0)
        .sqrt();
    assert!(nominal_rms > 3.0, "{nominal_rms}");
}

#[test]
fn calibrate_prints_the_errors_parameters_and_held_out_error_for_people() {
    let out = cannula()
        .args(["calibrate", "--config"])
        .arg(repo("config/default.toml"))
        .arg("--measurements")
        .arg(repo("tests/data/calibration_bench.csv"))
        .args(["--folds", "3"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    for expected in [
        "200 rows (600 residuals)",
        "before (nominal model)",
        "after (calibrated)",
        "held out (3-fold)",
        "inner.precurvature_per_mm",
        "tracker.translation_z_mm",
        "std. unc.",
    ] {
        assert!(text.contains(expected), "missing {expected:?} in\n{text}");
    }
    assert!(
        !text.contains("NOT IDENTIFIED") && !text.contains("warnings:"),
        "{text}"
    );
}

#[test]
fn calibrate_refuses_bad_input_before_fitting_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.csv");
    std::fs::write(
        &bad,
        format!("{GOOD_HEADER}\n{GOOD_ROW}\n-150,-110,-70,0.3,1.9,-0.7,10,20,nan\n"),
    )
    .unwrap();
    let out_path = dir.path().join("out.toml");
    let run = |config: &Path, measurements: &Path, extra: &[&str]| {
        cannula()
            .args(["calibrate", "--config"])
            .arg(config)
            .arg("--measurements")
            .arg(measurements)
            .arg("--out")
            .arg(&out_path)
            .args(extra)
            .output()
            .unwrap()
    };
    let out = run(&repo("config/default.toml"), &bad, &[]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("line 3, column 9 (`z_mm`): nan is not a finite number"),
        "{err}"
    );
    assert!(err.contains("bad.csv"), "{err}");

    let out = run(
        &repo("config/default.toml"),
        &repo("tests/data/calibration_bench.csv"),
        &["--fit", "curvature,wobble"],
    );
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown parameter `wobble`"));

    // A configuration without [[axes]] has no place for a stage zero: refused before the fit.
    let original = std::fs::read_to_string(repo("config/default.toml")).unwrap();
    let tubes_only: String = original.split("# -----").next().unwrap().to_string();
    let config = dir.path().join("tubes.toml");
    std::fs::write(&config, tubes_only).unwrap();
    Config::load(&config).unwrap();
    let out = run(&config, &repo("tests/data/calibration_bench.csv"), &[]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no [[axes]] entry with tube = 1 and kind = \"linear\""),
        "{err}"
    );
    assert!(
        out.stdout.is_empty(),
        "fitted anyway: {}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert!(!out_path.exists());
    // Curvatures alone have their place in [[tubes]].
    let out = run(
        &config,
        &repo("tests/data/calibration_bench.csv"),
        &["--fit", "curvature", "--folds", "0"],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    Config::load(&out_path).unwrap();
}

#[test]
fn measured_directions_enter_the_fit_and_recover_a_curvature_exactly() {
    // Noise-free positions and directions of a model whose middle tube is 5 % more curved,
    // in the base frame: the fit uses 6 residuals a row and finds the curvature exactly.
    let config = bench_config();
    let model = Model::from_config(&config).unwrap();
    let mut truth = config.clone();
    truth.tubes[1].precurvature_per_mm *= 1.05;
    let true_model = Model::from_config(&truth).unwrap();
    let mut csv = String::from(
        "# frame: base\nbeta1_mm,beta2_mm,beta3_mm,alpha1_rad,alpha2_rad,alpha3_rad,x_mm,y_mm,z_mm,dir_x,dir_y,dir_z\n",
    );
    for k in 0..20 {
        let f = k as f64 / 19.0;
        let q = model.joints_from_unit(
            &[0.2 + 0.6 * f, 0.3 + 0.4 * f, 0.7],
            &[f, 1.5 - f, -0.5 * f],
        );
        let sol = true_model.forward(&q, None).unwrap();
        let (p, d) = (sol.position(), sol.direction());
        let cells: Vec<String> = q
            .beta()
            .iter()
            .chain(q.alpha())
            .chain([p.x, p.y, p.z, d.x, d.y, d.z].iter())
            .map(|v| format!("{v}"))
            .collect();
        csv.push_str(&cells.join(","));
        csv.push('\n');
    }
    let data = measurements::parse(&csv, &model).unwrap();
    assert!(data.rows.iter().all(|r| r.direction.is_some()));
    let report = fit(&config, &data, "curvature", 4);
    assert_eq!(report.residuals, 20 * 6);
    let k = param(&report, "middle.precurvature_per_mm");
    assert!(
        (k.value - truth.tubes[1].precurvature_per_mm).abs() < 1e-7,
        "{k:?}"
    );
    assert!(report.after.rms_mm < 1e-4, "{:?}", report.after);
    assert!(report.before.rms_mm > 0.5, "{:?}", report.before);
}
