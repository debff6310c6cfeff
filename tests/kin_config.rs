//! Loading the robot description: the shipped files load clean, and each rule breaks with an
//! error that names the key path and the rule.

use cannula::config::{Config, ConfigError};

const DEFAULT: &str = include_str!("../config/default.toml");

fn err(text: &str) -> String {
    match Config::from_toml_str(text) {
        Ok(_) => panic!("accepted:\n{text}"),
        Err(e) => e.to_string(),
    }
}

/// The default file with the `nth` occurrence (0-based) of `from` replaced.
fn edit(from: &str, to: &str, nth: usize) -> String {
    let mut out = String::new();
    let mut rest = DEFAULT;
    for _ in 0..nth {
        let i = rest.find(from).expect("occurrence") + from.len();
        out.push_str(&rest[..i]);
        rest = &rest[i..];
    }
    out.push_str(&rest.replacen(from, to, 1));
    out
}

#[test]
fn shipped_configs_load_without_warnings() {
    for f in ["default.toml", "seed-rotation.toml"] {
        let (c, w) = Config::load(format!("{}/config/{f}", env!("CARGO_MANIFEST_DIR"))).unwrap();
        assert!(w.is_empty(), "{f}: {w:?}");
        assert!((2..=3).contains(&c.tubes.len()));
    }
}

#[test]
fn tube_that_does_not_fit_names_both_keys() {
    // The middle tube's OD 1.27 against the outer tube's ID 2.01: make the ID too small.
    let e = err(&edit(
        "inner_diameter_mm = 2.010",
        "inner_diameter_mm = 1.200",
        0,
    ));
    assert!(e.contains("tubes[1].outer_diameter_mm"), "{e}");
    assert!(
        e.contains("does not fit inside") && e.contains("tubes[2].inner_diameter_mm"),
        "{e}"
    );
}

#[test]
fn non_positive_lengths_are_rejected() {
    let e = err(&edit(
        "straight_length_mm = 150.0",
        "straight_length_mm = 0.0",
        0,
    ));
    assert!(
        e.contains("tubes[1].straight_length_mm") && e.contains("> 0"),
        "{e}"
    );
    let e = err(&edit(
        "curved_length_mm = 40.0",
        "curved_length_mm = -1.0",
        0,
    ));
    assert!(
        e.contains("tubes[0].curved_length_mm") && e.contains(">= 0"),
        "{e}"
    );
    let e = err(&edit(
        "outer_diameter_mm = 0.800",
        "outer_diameter_mm = -0.8",
        0,
    ));
    assert!(e.contains("tubes[0].outer_diameter_mm"), "{e}");
}

#[test]
fn unknown_keys_and_missing_units_get_hints() {
    let e = err(&edit("curved_length_mm = 50.0", "curved_length = 50.0", 0));
    assert!(e.contains("tubes[1].curved_length"), "{e}");
    assert!(e.contains("lengths need a unit: curved_length_mm"), "{e}");
    let e = err(&edit(
        "youngs_modulus_gpa = 60.0",
        "youngs_modulus = 60.0",
        2,
    ));
    assert!(
        e.contains("tubes[2].youngs_modulus") && e.contains("youngs_modulus_gpa"),
        "{e}"
    );
    let e = err(&edit(
        "poisson_ratio = 0.33",
        "poisson_ratio = 0.33\ncolour = 1",
        0,
    ));
    assert!(
        e.contains("tubes[0].colour") && e.contains("expected one of"),
        "{e}"
    );
    let e = err(&format!("{DEFAULT}\n[nonsense]\nx = 1\n"));
    assert!(e.contains("nonsense"), "{e}");
    let e = err(&edit(
        "equilibrium_max_iterations = 60",
        "max_iterations = 60",
        0,
    ));
    assert!(e.contains("model.max_iterations"), "{e}");
}

#[test]
fn missing_key_and_wrong_type_are_parse_errors() {
    let e = err(&edit("strain_limit = 0.08\n", "", 1));
    assert!(e.contains("strain_limit"), "{e}");
    let e = err(&edit(
        "poisson_ratio = 0.33",
        "poisson_ratio = \"a third\"",
        0,
    ));
    assert!(
        e.contains("poisson_ratio") || e.contains("invalid type"),
        "{e}"
    );
}

#[test]
fn travel_limits_are_checked() {
    let e = err(&edit("extension_max_mm = 0.0", "extension_max_mm = 5.0", 1));
    assert!(
        e.contains("tubes[1].extension_max_mm") && e.contains("beta <= 0"),
        "{e}"
    );
    let e = err(&edit(
        "extension_min_mm = -130.0",
        "extension_min_mm = 1.0",
        0,
    ));
    assert!(e.contains("tubes[2].extension_min_mm"), "{e}");
}

#[test]
fn tube_count_is_one_to_six() {
    let e = err("tubes = []\n");
    assert!(e.contains("tubes") && e.contains("between 1 and 6"), "{e}");
    let one = DEFAULT.split("[[tubes]]").nth(1).unwrap();
    let seven = format!(
        "{}\n",
        (0..7)
            .map(|_| format!("[[tubes]]{one}"))
            .collect::<String>()
    );
    let e = err(&seven);
    assert!(e.contains("found 7"), "{e}");
}

#[test]
fn eq3_violation_is_a_warning_not_an_error() {
    // Bound for the 0.80 mm tube at 8 %: 0.185 /mm.
    let text = edit(
        "precurvature_per_mm = 0.044",
        "precurvature_per_mm = 0.2",
        0,
    );
    let (_, w) = Config::from_toml_str(&text).unwrap();
    assert_eq!(w.len(), 1, "{w:?}");
    assert_eq!(w[0].key, "tubes[0].precurvature_per_mm");
    assert!(w[0].message.contains("eq. 3"), "{}", w[0]);
}

#[test]
fn io_error_names_the_file() {
    match Config::load("/nonexistent/robot.toml") {
        Err(ConfigError::Io { path, .. }) => assert!(path.ends_with("robot.toml")),
        other => panic!("{other:?}"),
    }
}
