//! "Never panics, never NaN", systematically: the configuration loader over mutated TOML
//! (every section's every key set to random and extreme values, keys removed, keys added),
//! the `kin fk|ik` line handlers over random and extreme lines, and the review reader over
//! random and truncated MCAP bytes.

mod review_support;

use cannula::cli::kin::{fk_line, IkSession};
use cannula::config::Config;
use cannula::kinematics::Model;
use proptest::prelude::*;
use serde_json::Value;

const DEFAULT_CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/config/default.toml");

/// Every key of every section, as the loader writes the default file back (defaults filled).
fn full_default() -> toml::Table {
    let text = std::fs::read_to_string(DEFAULT_CONFIG).unwrap();
    let (mut config, _) = Config::from_toml_str(&text).unwrap();
    // A fault schedule, so `[[sim.faults]]` keys are mutated too.
    config.sim.faults.push(cannula::sim::config::FaultSpec {
        node: 1,
        kind: cannula::sim::config::FaultKind::Mute,
        at_s: 5.0,
        code: None,
    });
    toml::to_string(&config).unwrap().parse().unwrap()
}

/// Paths to every leaf of `table` (array elements by index).
fn leaves(value: &toml::Value, path: Vec<String>, out: &mut Vec<Vec<String>>) {
    match value {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let mut p = path.clone();
                p.push(k.clone());
                leaves(v, p, out);
            }
        }
        toml::Value::Array(items) if items.iter().any(|v| v.is_table()) => {
            for (i, v) in items.iter().enumerate() {
                let mut p = path.clone();
                p.push(i.to_string());
                leaves(v, p, out);
            }
        }
        _ => out.push(path),
    }
}

fn get_mut<'a>(value: &'a mut toml::Value, path: &[String]) -> Option<&'a mut toml::Value> {
    let mut v = value;
    for key in path {
        v = match v {
            toml::Value::Table(t) => t.get_mut(key)?,
            toml::Value::Array(a) => a.get_mut(key.parse::<usize>().ok()?)?,
            _ => return None,
        };
    }
    Some(v)
}

#[derive(Debug, Clone)]
enum Mutation {
    Set(usize, toml::Value),
    Remove(usize),
    /// An unknown key next to leaf `usize`.
    Extra(usize, String),
}

/// Floats at the edges of every range a config key could have.
const EXTREME_FLOATS: [f64; 17] = [
    0.0,
    -0.0,
    1e-300,
    -1e-300,
    1e300,
    -1e300,
    f64::MAX,
    f64::MIN_POSITIVE,
    -f64::MIN_POSITIVE,
    f64::EPSILON,
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
    0.5,
    -1.0,
    2.0,
    1e-9,
];
const EXTREME_INTS: [i64; 7] = [0, -1, 1, 255, 65_536, i64::MAX, i64::MIN];

fn extreme_value() -> impl Strategy<Value = toml::Value> {
    prop_oneof![
        prop::sample::select(EXTREME_FLOATS.to_vec()).prop_map(toml::Value::Float),
        any::<f64>().prop_map(toml::Value::Float),
        prop::sample::select(EXTREME_INTS.to_vec()).prop_map(toml::Value::Integer),
        any::<i64>().prop_map(toml::Value::Integer),
        "[a-z0-9:/._ -]{0,16}".prop_map(toml::Value::String),
        any::<bool>().prop_map(toml::Value::Boolean),
        prop::collection::vec(any::<f64>().prop_map(toml::Value::Float), 0..5)
            .prop_map(toml::Value::Array),
    ]
}

fn mutation(leaf_count: usize) -> impl Strategy<Value = Mutation> {
    prop_oneof![
        6 => (0..leaf_count, extreme_value()).prop_map(|(i, v)| Mutation::Set(i, v)),
        1 => (0..leaf_count).prop_map(Mutation::Remove),
        1 => (0..leaf_count, "[a-z_]{1,10}").prop_map(|(i, k)| Mutation::Extra(i, k)),
    ]
}

/// What a loaded configuration is used for at start: none of it may panic or give NaN.
fn use_config(config: &Config) {
    let period = config.control.period();
    assert!(period.as_secs_f64() > 0.0 && period.as_secs_f64().is_finite());
    let _ = config.server.tcp_addr();
    if let Some(axes) = config.axes_in_loop_order() {
        for axis in axes {
            let node = config.sim.node(axis.clone());
            assert!(node.step.as_nanos() > 0, "a zero simulator step hangs");
            let _ = axis.to_counts(axis.min);
        }
    }
    // A configuration that loads must solve its home pose to a finite tip (or say why not):
    // a NaN there would reach the loop, the operator and the recording.
    if let Ok(model) = Model::from_config(config) {
        if let Ok(sol) = model.forward(&model.home(), None) {
            assert_finite_solution(&sol, "the model's home");
        }
        if let Ok(home) = cannula::control::daemon::home_joints(&model, &config.control) {
            if let Ok(sol) = model.forward(&home, None) {
                assert_finite_solution(&sol, "control.home");
            }
        }
    }
}

fn assert_finite_solution(sol: &cannula::kinematics::ForwardSolution, what: &str) {
    let p = sol.position();
    let d = sol.direction();
    assert!(
        p.iter().chain(d.iter()).all(|v| v.is_finite()),
        "{what} solves to a non-finite tip {p:?} {d:?}"
    );
    assert!(
        sol.stability_margin.is_finite() || sol.stability_margin == f64::INFINITY,
        "{what}: stability margin {}",
        sol.stability_margin
    );
}

/// The value every extreme of [`extreme_value`] takes, one at a time, at every leaf: cheap and
/// exhaustive where the random search only samples (it found a 2.2e-308 that solved to NaN).
#[test]
fn every_leaf_at_every_extreme_loads_or_names_a_key_and_solves_finite() {
    let root = toml::Value::Table(full_default());
    let mut paths = Vec::new();
    leaves(&root, Vec::new(), &mut paths);
    assert!(paths.len() > 100, "only {} leaves", paths.len());
    let values = EXTREME_FLOATS
        .iter()
        .map(|&f| toml::Value::Float(f))
        .chain(EXTREME_INTS.iter().map(|&i| toml::Value::Integer(i)))
        .chain([
            toml::Value::String(String::new()),
            toml::Value::Boolean(true),
        ]);
    let values: Vec<toml::Value> = values.collect();
    for path in &paths {
        for v in &values {
            let mut root = root.clone();
            *get_mut(&mut root, path).unwrap() = v.clone();
            let Ok(text) = toml::to_string(&root) else {
                continue;
            };
            let loaded = std::panic::catch_unwind(|| Config::from_toml_str(&text));
            let Ok(loaded) = loaded else {
                panic!("{} = {v} panics the loader", path.join("."));
            };
            if let Ok((config, _)) = loaded {
                let used = std::panic::catch_unwind(|| use_config(&config));
                assert!(
                    used.is_ok(),
                    "{} = {v} loads and then fails",
                    path.join(".")
                );
            }
        }
    }
}

fn first_null(value: &Value) -> bool {
    match value {
        Value::Null => true,
        Value::Array(a) => a.iter().any(first_null),
        Value::Object(m) => m.values().any(first_null),
        _ => false,
    }
}

/// An output line is one JSON object: an error, or an answer with no null (NaN) anywhere.
fn check_output(line: &str) -> Result<(), TestCaseError> {
    let value: Value = serde_json::from_str(line)
        .map_err(|e| TestCaseError::fail(format!("not JSON: {line}: {e}")))?;
    let Value::Object(map) = &value else {
        return Err(TestCaseError::fail(format!("not an object: {line}")));
    };
    if let Some(error) = map.get("error") {
        prop_assert!(error.is_string() && map.len() == 1, "{line}");
    } else {
        prop_assert!(!first_null(&value), "a non-finite number in {line}");
    }
    Ok(())
}

fn number() -> impl Strategy<Value = Value> {
    prop_oneof![
        prop::sample::select(vec![
            0.0, -0.0, 1e-300, 1e300, -1e300, 1.7e308, -1.7e308, 0.5, -100.0, 7.0
        ])
        .prop_map(|x| serde_json::json!(x)),
        (-300.0f64..300.0).prop_map(|x| serde_json::json!(x)),
        Just(Value::String("x".into())),
        Just(Value::Null),
    ]
}

fn numbers(len: std::ops::Range<usize>) -> impl Strategy<Value = Value> {
    prop::collection::vec(number(), len).prop_map(Value::Array)
}

fn model() -> Model {
    let text = std::fs::read_to_string(DEFAULT_CONFIG).unwrap();
    Model::from_config(&Config::from_toml_str(&text).unwrap().0).unwrap()
}

proptest! {
    // Cheap cases (about 0.1 ms each): many, so that single mutations of each of the ~200
    // leaves to each kind of extreme are all likely to be tried.
    #![proptest_config(ProptestConfig::with_cases(4000))]

    #[test]
    fn mutated_configurations_load_or_name_a_key_and_never_panic(
        mutations in prop::collection::vec(mutation(1000), 1..3)
    ) {
        let mut root = toml::Value::Table(full_default());
        let mut paths = Vec::new();
        leaves(&root, Vec::new(), &mut paths);
        for m in mutations {
            match m {
                Mutation::Set(i, v) => {
                    if let Some(slot) = get_mut(&mut root, &paths[i % paths.len()]) {
                        *slot = v;
                    }
                }
                Mutation::Remove(i) | Mutation::Extra(i, _) => {
                    let path = &paths[i % paths.len()];
                    let (last, parent) = path.split_last().unwrap();
                    if let Some(toml::Value::Table(t)) = get_mut(&mut root, parent) {
                        if let Mutation::Extra(_, key) = m {
                            t.insert(key, toml::Value::Integer(1));
                        } else {
                            t.remove(last);
                        }
                    }
                }
            }
        }
        let Ok(text) = toml::to_string(&root) else {
            return Ok(());
        };
        match Config::from_toml_str(&text) {
            Ok((config, _)) => use_config(&config),
            Err(cannula::config::ConfigError::Invalid { key, rule }) => {
                // A rule names the key and the range or rule it breaks.
                prop_assert!(!key.is_empty() && !rule.is_empty(), "{key}: {rule}");
                prop_assert!(rule.len() < 1_000, "one sentence, not a dump: {rule}");
            }
            // The TOML library's errors quote the offending line and name the key.
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    #[test]
    fn fk_lines_answer_with_finite_numbers_or_an_error(
        beta in numbers(2..5),
        alpha in numbers(2..5),
        theta in prop::option::of(numbers(3..4)),
        step in prop::option::of(number()),
        garbage in prop::option::of(prop::collection::vec(any::<u8>(), 0..40)),
    ) {
        let model = model();
        let mut request = serde_json::json!({"beta_mm": beta, "alpha_rad": alpha});
        if let Some(t) = theta {
            request["theta_init_rad"] = t;
        }
        if let Some(s) = step {
            request["backbone_step_mm"] = s;
        }
        let line = match garbage {
            Some(bytes) => String::from_utf8_lossy(&bytes).into_owned(),
            None => request.to_string(),
        };
        check_output(&fk_line(&model, &line))?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn ik_lines_answer_with_finite_numbers_or_an_error(
        lines in prop::collection::vec(
            (numbers(3..4), prop::option::of(numbers(3..4)), prop::option::of(number())),
            1..4,
        )
    ) {
        let model = model();
        let (config, _) = Config::from_toml_str(&std::fs::read_to_string(DEFAULT_CONFIG).unwrap()).unwrap();
        let home = cannula::control::daemon::home_joints(&model, &config.control).unwrap();
        let mut session = IkSession::new(&model, home);
        for (position, direction, roll) in lines {
            let mut request = serde_json::json!({"position_mm": position});
            if let Some(d) = direction {
                request["direction"] = d;
            }
            if let Some(r) = roll {
                request["roll_rad"] = r;
            }
            let out = session.line(&request.to_string());
            check_output(&out)?;
            let answer: Value = serde_json::from_str(&out).unwrap();
            if answer["reachable"] == true {
                // Reachable means the tip is where it was asked to be.
                let err = answer["position_error_mm"].as_f64().unwrap();
                prop_assert!(err < 0.1, "{out}");
                if answer.get("direction_error_rad").is_some() {
                    prop_assert!(answer["direction_error_rad"].as_f64().unwrap() < 0.01, "{out}");
                }
            }
        }
    }
}

/// A small finished recording of a run (states, commands, CAN frames).
fn recording() -> &'static [u8] {
    static BYTES: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    BYTES.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let spec = review_support::Spec {
            cycles: 400,
            paced: false,
            stall: false,
            can: true,
        };
        review_support::record_run(dir.path(), &spec);
        let path = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.extension().is_some_and(|e| e == "mcap"))
            .expect("a finished recording");
        std::fs::read(path).unwrap()
    })
}

fn review(bytes: &[u8]) {
    let options = cannula::review::ReviewOptions {
        plots: true,
        ..Default::default()
    };
    if let Ok(review) =
        cannula::review::review_bytes(std::path::Path::new("x.mcap"), bytes, &options)
    {
        // Whatever it read, it can report.
        let _ = format!("{:?}", review.summary);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn the_review_reader_survives_random_bytes(
        bytes in prop::collection::vec(any::<u8>(), 0..4096),
        with_magic in any::<bool>(),
    ) {
        let mut data = Vec::new();
        if with_magic {
            data.extend_from_slice(b"\x89MCAP0\r\n");
        }
        data.extend_from_slice(&bytes);
        review(&data);
    }

    #[test]
    fn the_review_reader_survives_truncated_and_corrupted_recordings(
        cut in 0.0f64..1.0,
        flips in prop::collection::vec((0.0f64..1.0, any::<u8>()), 0..8),
    ) {
        let full = recording();
        let mut data = full[..(full.len() as f64 * cut) as usize].to_vec();
        for (at, byte) in flips {
            if !data.is_empty() {
                let i = ((data.len() - 1) as f64 * at) as usize;
                data[i] ^= byte;
            }
        }
        review(&data);
    }
}
