//! Loading the simulator's configuration from a file shared with the controller.

use std::io::Write;
use std::time::Duration;

use cannula::cia402::{AxisKind, HomingMethod};
use cannula::sim::{SimConfigError, SimFile};

fn load(text: &str) -> Result<SimFile, SimConfigError> {
    let mut file = tempfile::NamedTempFile::new().unwrap();
    file.write_all(text.as_bytes()).unwrap();
    SimFile::load(file.path())
}

const TWO_AXES: &str = r#"
[controller]
rate_hz = 500

[[axes]]
name = "tube1_extension"
node_id = 1
kind = "linear"
counts_per_mm = 1000
min_mm = -200
max_mm = 50
max_velocity_mm_s = 20
max_acceleration_mm_s2 = 200

[[axes]]
name = "tube1_rotation"
node_id = 4
kind = "rotary"
direction = "inverted"
counts_per_rev = 16384
min_rad = -12.5
max_rad = 12.5
max_velocity_rad_s = 6
max_acceleration_rad_s2 = 60
homing_method = 35

[sim]
heartbeat_ms = 50
lag_ms = 3.0

[[sim.faults]]
node = 4
kind = "mute"
at_s = 3
"#;

#[test]
fn axes_and_sim_tables_are_read_and_other_tables_ignored() {
    let nodes = load(TWO_AXES).unwrap().nodes().unwrap();
    assert_eq!(nodes.len(), 2);
    assert_eq!(nodes[0].axis.kind, AxisKind::Linear);
    assert_eq!(nodes[1].axis.node_id, 4);
    assert_eq!(nodes[1].axis.homing_method, HomingMethod(35));
    assert_eq!(nodes[1].heartbeat_ms, 50);
    assert_eq!(nodes[1].lag, Duration::from_millis(3));
    assert_eq!(nodes[1].faults.mute_at, Some(Duration::from_secs(3)));
    assert_eq!(nodes[0].faults.mute_at, None);
}

#[test]
fn errors_name_the_file_and_key() {
    let err = load(&TWO_AXES.replace("counts_per_rev", "counts_per_mm"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("counts_per_mm") && err.contains("counts_per_rev"),
        "{err}"
    );
    let err = load(&TWO_AXES.replace("node_id = 4", "node_id = 1"))
        .unwrap()
        .nodes()
        .unwrap_err()
        .to_string();
    assert!(err.contains("node id 1"), "{err}");
    let err = SimFile::load(std::path::Path::new("/nonexistent/sim.toml"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("/nonexistent/sim.toml"), "{err}");
}
