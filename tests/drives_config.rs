//! DriveNetwork configuration checks and bring-up failures that need no drive on the bus.

use std::time::Duration;

use cannula::can::inproc::InprocBus;
use cannula::canopen::busload::BusLoadError;
use cannula::canopen::NodeId;
use cannula::drives::{DriveNetwork, DrivesError, NetworkConfig, Phase};

fn nodes(ids: &[u8]) -> Vec<NodeId> {
    ids.iter().map(|&id| NodeId::new(id).unwrap()).collect()
}

#[test]
fn six_drives_at_1khz_are_refused_for_bus_load() {
    let config = NetworkConfig::new(nodes(&[1, 2, 3, 4, 5, 6]), Duration::from_millis(1));
    let err = DriveNetwork::new(Box::new(InprocBus::new("load")), config).unwrap_err();
    assert!(
        matches!(err, DrivesError::BusLoad(BusLoadError::OverCeiling { .. })),
        "{err:?}"
    );
    assert!(err.to_string().contains("143.5 %"), "{err}");
    let ok = NetworkConfig::new(nodes(&[1, 2, 3, 4, 5, 6]), Duration::from_millis(2));
    assert!(DriveNetwork::new(Box::new(InprocBus::new("load2")), ok).is_ok());
}

#[test]
fn invalid_configurations_name_the_key() {
    let bus = || Box::new(InprocBus::new("cfg"));
    let dup = NetworkConfig::new(nodes(&[1, 2, 1]), Duration::from_millis(2));
    let err = DriveNetwork::new(bus(), dup).unwrap_err();
    assert!(
        matches!(err, DrivesError::InvalidConfig { key: "nodes", .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("node 1 is listed twice"), "{err}");

    let mut hb = NetworkConfig::new(nodes(&[1]), Duration::from_millis(2));
    hb.heartbeat_timeout = hb.drive_heartbeat;
    let err = DriveNetwork::new(bus(), hb).unwrap_err();
    assert!(
        matches!(
            err,
            DrivesError::InvalidConfig {
                key: "heartbeat_timeout",
                ..
            }
        ),
        "{err:?}"
    );

    let empty = NetworkConfig::new(vec![], Duration::from_millis(2));
    assert!(DriveNetwork::new(bus(), empty).is_err());

    let master_clash = NetworkConfig::new(nodes(&[1, 127]), Duration::from_millis(2));
    let err = DriveNetwork::new(bus(), master_clash).unwrap_err();
    assert!(
        matches!(
            err,
            DrivesError::InvalidConfig {
                key: "master_heartbeat.node",
                ..
            }
        ),
        "{err:?}"
    );
}

#[test]
fn boot_timeout_names_the_missing_nodes() {
    let bus = InprocBus::new("boot");
    // Node 2 boots (we play it by hand on another endpoint); 1 and 3 stay silent.
    let mut drive2 = bus.endpoint();
    let mut config = NetworkConfig::new(nodes(&[1, 2, 3]), Duration::from_millis(2));
    config.boot_timeout = Duration::from_millis(100);
    let mut network = DriveNetwork::new(Box::new(bus), config).unwrap();
    let player = std::thread::spawn(move || {
        use cannula::can::Bus;
        // Wait for the NMT reset addressed to node 2, then answer with its boot-up.
        let deadline = std::time::Instant::now() + Duration::from_secs(2);
        while std::time::Instant::now() < deadline {
            if let Ok(Some(r)) = drive2.recv_timeout(Duration::from_millis(10)) {
                if r.frame.id() == 0 && r.frame.data() == [0x81, 2] {
                    drive2
                        .send(&cannula::canopen::nmt::bootup_frame(
                            NodeId::new(2).unwrap(),
                        ))
                        .unwrap();
                    return true;
                }
            }
        }
        false
    });
    let err = network.bring_up().unwrap_err();
    assert!(player.join().unwrap(), "node 2 saw its NMT reset");
    match &err {
        DrivesError::BootTimeout { missing, timeout } => {
            assert_eq!(missing, &vec![1, 3]);
            assert_eq!(*timeout, Duration::from_millis(100));
        }
        other => panic!("expected BootTimeout, got {other:?}"),
    }
    assert!(err.to_string().contains("[1, 3]"), "{err}");
    assert_eq!(network.phase(), Phase::Unconfigured);
    assert!(
        network.exchange(std::time::Instant::now()).is_err(),
        "no cycle before bring-up"
    );
}
