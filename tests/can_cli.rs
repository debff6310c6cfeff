//! `cannula can dump` / `cannula can send` as operators and scripts use them.

use std::process::Command;
use std::time::Duration;

use cannula::can::inproc::InprocBus;
use cannula::can::{Bus, ErrorFrame, Frame, Timestamp};
use cannula::cli::can::{dump, format_line};

fn cannula(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_cannula"))
        .args(args)
        .env_remove("RUST_BACKTRACE")
        .output()
        .expect("run cannula")
}

#[test]
fn dump_prints_candump_lines_and_reports_faults_inline() {
    let mut drive = InprocBus::new("cli-dump");
    let mut tap = drive.endpoint();
    drive.send(&"181#2706A0860100".parse().unwrap()).unwrap();
    drive.inject_fault(ErrorFrame::bus_off());
    drive.send(&"701#R".parse().unwrap()).unwrap();
    drive.send(&"080#".parse().unwrap()).unwrap();
    let mut out = Vec::new();
    dump(&mut tap, Some(3), Some(Duration::from_secs(5)), &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 4, "{text}");
    assert!(
        lines[0].ends_with(") inproc:cli-dump 181#2706A0860100"),
        "{text}"
    );
    assert_eq!(
        lines[1],
        "inproc:cli-dump error: CAN bus inproc:cli-dump: bus-off"
    );
    assert!(lines[2].ends_with(" 701#R"), "{text}");
    assert!(lines[3].ends_with(" 080#"), "{text}");
}

#[test]
fn dump_stops_at_its_timeout_on_a_quiet_bus() {
    let mut bus = InprocBus::new("cli-quiet");
    let mut out = Vec::new();
    dump(&mut bus, None, Some(Duration::from_millis(50)), &mut out).unwrap();
    assert!(out.is_empty());
}

#[test]
fn line_format_is_seconds_and_microseconds() {
    let r = cannula::can::Received {
        frame: Frame::new(0x601, &[0x40, 0x41, 0x60, 0]).unwrap(),
        timestamp: Timestamp::from_nanos(1_765_700_000_123_456_789),
    };
    assert_eq!(
        format_line("vcan0", &r),
        "(1765700000.123456) vcan0 601#40416000"
    );
}

#[test]
fn send_and_dump_on_an_inproc_bus_run_from_the_command_line() {
    let out = cannula(&[
        "can", "send", "--bus", "inproc:x", "601#00", "080#", "701#R1",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = cannula(&["can", "dump", "--bus", "inproc", "--timeout", "0.05"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("listening on inproc:default"));
}

#[test]
fn bad_frames_and_buses_are_refused_with_the_reason() {
    let out = cannula(&["can", "send", "--bus", "inproc", "6010#00"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("id \"6010\" is not 1-3 hex digits up to 7FF"),
        "{err}"
    );

    let out = cannula(&["can", "send", "--bus", "udp://10.1.2.3:43113", "601#00"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("must be a multicast group"), "{err}");

    let out = cannula(&["can", "dump", "--bus", "inproc", "--timeout", "nan"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--timeout"));
}

#[test]
fn a_missing_socketcan_backend_is_explained() {
    let out = cannula(&["can", "send", "--bus", "nosuchcan3", "601#00"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    // Build machines have no kernel CAN; a bench machine has CAN but no such interface.
    assert!(
        err.contains("CAN interface nosuchcan3: this kernel has no CAN support (socket(AF_CAN) failed: address family not supported); use inproc or udp:// or run the HIL VM")
            || err.contains("CAN interface nosuchcan3 does not exist"),
        "{err}"
    );
}
