//! The shipped configuration files: the bench file describes the same robot as the default
//! (simulator) one, every daemon section validates, and a bench run on a machine without kernel
//! CAN says so instead of failing obscurely.

use cannula::config::Config;

fn load(name: &str) -> Config {
    let path = format!("{}/config/{name}", env!("CARGO_MANIFEST_DIR"));
    Config::load(&path)
        .unwrap_or_else(|e| panic!("{path}: {e}"))
        .0
}

#[test]
fn bench_and_default_describe_the_same_robot() {
    let bench = load("bench.toml");
    let default = load("default.toml");
    assert_eq!(bench.tubes, default.tubes, "tubes differ");
    assert_eq!(bench.axes, default.axes, "stages differ");
    assert_eq!(bench.control, default.control, "[control] differs");
    assert_eq!(bench.safety, default.safety, "[safety] differs");
    assert_eq!(bench.bus.interface.to_string(), "can0");
    assert_eq!(default.bus.interface.to_string(), "inproc:default");
}

#[test]
fn every_tube_has_its_two_stages_in_loop_order() {
    let config = load("default.toml");
    let axes = config
        .axes_in_loop_order()
        .expect("default.toml has [[axes]]");
    assert_eq!(axes.len(), 6);
    for (j, axis) in axes.iter().enumerate() {
        let tube = (j % 3) as u8 + 1;
        assert_eq!(axis.tube, Some(tube), "{}", axis.name);
        let linear = j < 3;
        assert_eq!(
            axis.kind == cannula::cia402::AxisKind::Linear,
            linear,
            "{}",
            axis.name
        );
    }
}

#[test]
fn a_stage_without_its_tube_is_named_in_the_error() {
    let text = std::fs::read_to_string(format!(
        "{}/config/default.toml",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let broken = text.replacen("tube = 2\nnode_id = 5", "node_id = 5", 1);
    assert_ne!(broken, text);
    let err = Config::from_toml_str(&broken).unwrap_err().to_string();
    assert!(err.contains("axes[4].tube"), "{err}");
    let duplicate = text.replacen("node_id = 6", "node_id = 5", 1);
    let err = Config::from_toml_str(&duplicate).unwrap_err().to_string();
    assert!(
        err.contains("axes[5].node_id") && err.contains("node 5"),
        "{err}"
    );
    let slow = text.replacen("rate_hz = 500.0", "rate_hz = 0.0", 1);
    let err = Config::from_toml_str(&slow).unwrap_err().to_string();
    assert!(err.contains("control.rate_hz"), "{err}");
}

#[test]
fn a_bench_run_without_kernel_can_says_so() {
    // These machines have no AF_CAN (shared/design/platform.md); on a bench PC with can0 this
    // test would try to bring up real drives, so it only runs where CAN is absent.
    if std::path::Path::new("/proc/net/can").exists() {
        eprintln!("SKIPPED: this kernel has CAN; not starting a bench run");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cannula"))
        .args(["run", "--config"])
        .arg(format!("{}/config/bench.toml", env!("CARGO_MANIFEST_DIR")))
        .arg("--socket")
        .arg(dir.path().join("s.sock"))
        .arg("--record-dir")
        .arg(dir.path())
        .arg("--no-realtime")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("no CAN support") && stderr.contains("can0"),
        "{stderr}"
    );
}
