//! SDO client and server, byte for byte against CiA 301's command specifiers, and against each
//! other (expedited and segmented both ways, aborts, toggle errors, timeouts, busy refusal).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use cannula::can::Frame;
use cannula::canopen::sdo::{
    AbortCode, Direction, ObjectDictionary, SdoClient, SdoError, SdoOutcome, SdoServer,
};
use cannula::canopen::NodeId;

/// A dictionary of byte values; 0x1000 is read-only.
#[derive(Default)]
struct MapOd(BTreeMap<(u16, u8), Vec<u8>>);

impl ObjectDictionary for MapOd {
    fn read(&mut self, index: u16, sub: u8, out: &mut [u8]) -> Result<usize, AbortCode> {
        let value = self
            .0
            .get(&(index, sub))
            .ok_or(AbortCode::OBJECT_DOES_NOT_EXIST)?;
        if value.len() > out.len() {
            return Err(AbortCode::OUT_OF_MEMORY);
        }
        out[..value.len()].copy_from_slice(value);
        Ok(value.len())
    }

    fn write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), AbortCode> {
        if index == 0x1000 {
            return Err(AbortCode::READ_ONLY);
        }
        self.0.insert((index, sub), data.to_vec());
        Ok(())
    }
}

fn node(id: u8) -> NodeId {
    NodeId::new(id).unwrap()
}

fn f(id: u16, data: &[u8]) -> Frame {
    Frame::new(id, data).unwrap()
}

fn od() -> MapOd {
    let mut od = MapOd::default();
    od.0.insert((0x1000, 0), vec![0x92, 0x01, 0x02, 0x00]);
    od.0.insert((0x1008, 0), b"cannula sim drive".to_vec());
    od.0.insert((0x6061, 0), vec![0x08]);
    od
}

fn send(outcome: Option<SdoOutcome>) -> Frame {
    match outcome {
        Some(SdoOutcome::Send(frame)) => frame,
        other => panic!("expected a frame to send, got {other:?}"),
    }
}

#[test]
fn expedited_upload_is_byte_exact() {
    let now = Instant::now();
    let mut client = SdoClient::new(node(5), Duration::from_millis(50));
    let mut server = SdoServer::new(node(5));
    let mut od = od();

    let request = client.upload(0x1000, 0, now).unwrap();
    assert_eq!(request, f(0x605, &[0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0]));
    let response = server.handle(&request, &mut od).unwrap();
    // scs = 2, n = 0, e = 1, s = 1: four data bytes.
    assert_eq!(
        response,
        f(0x585, &[0x43, 0x00, 0x10, 0x00, 0x92, 0x01, 0x02, 0x00])
    );
    assert_eq!(
        client.handle(&response, now),
        Some(SdoOutcome::Uploaded {
            index: 0x1000,
            sub: 0,
            len: 4
        })
    );
    assert_eq!(client.data(), &[0x92, 0x01, 0x02, 0x00]);

    // One byte: n = 3 -> 0x4F.
    let request = client.upload(0x6061, 0, now).unwrap();
    let response = server.handle(&request, &mut od).unwrap();
    assert_eq!(response, f(0x585, &[0x4F, 0x61, 0x60, 0x00, 0x08, 0, 0, 0]));
    client.handle(&response, now).unwrap();
    assert_eq!(client.data(), &[0x08]);
}

#[test]
fn expedited_download_is_byte_exact() {
    let now = Instant::now();
    let mut client = SdoClient::new(node(3), Duration::from_millis(50));
    let mut server = SdoServer::new(node(3));
    let mut od = od();

    // u16 heartbeat producer time 100 ms: n = 2 -> 0x2B.
    let request = client
        .download(0x1017, 0, &100u16.to_le_bytes(), now)
        .unwrap();
    assert_eq!(
        request,
        f(0x603, &[0x2B, 0x17, 0x10, 0x00, 0x64, 0x00, 0, 0])
    );
    let response = server.handle(&request, &mut od).unwrap();
    assert_eq!(response, f(0x583, &[0x60, 0x17, 0x10, 0x00, 0, 0, 0, 0]));
    assert_eq!(
        client.handle(&response, now),
        Some(SdoOutcome::Downloaded {
            index: 0x1017,
            sub: 0
        })
    );
    assert_eq!(od.0[&(0x1017, 0)], vec![0x64, 0x00]);

    // u32 -> 0x23, i8 -> 0x2F.
    let request = client
        .download(0x1016, 1, &0x0001_00C8u32.to_le_bytes(), now)
        .unwrap();
    assert_eq!(
        request,
        f(0x603, &[0x23, 0x16, 0x10, 0x01, 0xC8, 0x00, 0x01, 0x00])
    );
    client
        .handle(&server.handle(&request, &mut od).unwrap(), now)
        .unwrap();
    let request = client.download(0x6060, 0, &[8], now).unwrap();
    assert_eq!(request, f(0x603, &[0x2F, 0x60, 0x60, 0x00, 0x08, 0, 0, 0]));
}

#[test]
fn segmented_upload_of_a_string_is_byte_exact() {
    let now = Instant::now();
    let mut client = SdoClient::new(node(1), Duration::from_millis(50));
    let mut server = SdoServer::new(node(1));
    let mut od = od();
    let name = b"cannula sim drive"; // 17 bytes: segments of 7, 7, 3

    let request = client.upload(0x1008, 0, now).unwrap();
    let response = server.handle(&request, &mut od).unwrap();
    assert_eq!(response, f(0x581, &[0x41, 0x08, 0x10, 0x00, 17, 0, 0, 0]));

    let seg = send(client.handle(&response, now));
    assert_eq!(seg, f(0x601, &[0x60, 0, 0, 0, 0, 0, 0, 0]));
    let response = server.handle(&seg, &mut od).unwrap();
    let mut expected = vec![0x00];
    expected.extend_from_slice(&name[0..7]);
    assert_eq!(response, f(0x581, &expected));

    let seg = send(client.handle(&response, now));
    assert_eq!(seg, f(0x601, &[0x70, 0, 0, 0, 0, 0, 0, 0]));
    let response = server.handle(&seg, &mut od).unwrap();
    let mut expected = vec![0x10];
    expected.extend_from_slice(&name[7..14]);
    assert_eq!(response, f(0x581, &expected));

    let seg = send(client.handle(&response, now));
    assert_eq!(seg, f(0x601, &[0x60, 0, 0, 0, 0, 0, 0, 0]));
    let response = server.handle(&seg, &mut od).unwrap();
    // toggle 0, n = 4 unused bytes, c = 1: 0x09.
    assert_eq!(response, f(0x581, &[0x09, b'i', b'v', b'e', 0, 0, 0, 0]));
    assert_eq!(
        client.handle(&response, now),
        Some(SdoOutcome::Uploaded {
            index: 0x1008,
            sub: 0,
            len: 17
        })
    );
    assert_eq!(client.data(), name);
    assert!(!server.is_busy());
}

#[test]
fn segmented_download_is_byte_exact() {
    let now = Instant::now();
    let mut client = SdoClient::new(node(2), Duration::from_millis(50));
    let mut server = SdoServer::new(node(2));
    let mut od = od();
    let value: Vec<u8> = (1..=10).collect();

    let request = client.download(0x2000, 1, &value, now).unwrap();
    assert_eq!(request, f(0x602, &[0x21, 0x00, 0x20, 0x01, 10, 0, 0, 0]));
    let response = server.handle(&request, &mut od).unwrap();
    assert_eq!(response, f(0x582, &[0x60, 0x00, 0x20, 0x01, 0, 0, 0, 0]));

    let seg = send(client.handle(&response, now));
    assert_eq!(seg, f(0x602, &[0x00, 1, 2, 3, 4, 5, 6, 7]));
    let response = server.handle(&seg, &mut od).unwrap();
    assert_eq!(response, f(0x582, &[0x20, 0, 0, 0, 0, 0, 0, 0]));

    let seg = send(client.handle(&response, now));
    // toggle 1, n = 4, c = 1: 0x19.
    assert_eq!(seg, f(0x602, &[0x19, 8, 9, 10, 0, 0, 0, 0]));
    let response = server.handle(&seg, &mut od).unwrap();
    assert_eq!(response, f(0x582, &[0x30, 0, 0, 0, 0, 0, 0, 0]));
    assert_eq!(
        client.handle(&response, now),
        Some(SdoOutcome::Downloaded {
            index: 0x2000,
            sub: 1
        })
    );
    assert_eq!(od.0[&(0x2000, 1)], value);
}

#[test]
fn missing_object_aborts_with_decoded_code() {
    let now = Instant::now();
    let mut client = SdoClient::new(node(4), Duration::from_millis(50));
    let mut server = SdoServer::new(node(4));
    let mut od = od();

    let request = client.upload(0x6099, 2, now).unwrap();
    let response = server.handle(&request, &mut od).unwrap();
    assert_eq!(
        response,
        f(0x584, &[0x80, 0x99, 0x60, 0x02, 0x00, 0x00, 0x02, 0x06])
    );
    let Some(SdoOutcome::Failed { error, abort }) = client.handle(&response, now) else {
        panic!("expected a failure");
    };
    assert_eq!(abort, None, "the server aborted; nothing to send back");
    assert_eq!(
        error,
        SdoError::Aborted {
            node: node(4),
            direction: Direction::Upload,
            index: 0x6099,
            sub: 2,
            code: AbortCode::OBJECT_DOES_NOT_EXIST,
        }
    );
    assert_eq!(
        error.to_string(),
        "SDO upload (read) of 0x6099:02 on node 4 aborted by the server: \
         0x06020000 (object does not exist in the object dictionary)"
    );

    // Writing a read-only object.
    let request = client.download(0x1000, 0, &[1, 2, 3, 4], now).unwrap();
    let response = server.handle(&request, &mut od).unwrap();
    assert_eq!(
        response,
        f(0x584, &[0x80, 0x00, 0x10, 0x00, 0x02, 0x00, 0x01, 0x06])
    );
}

#[test]
fn second_request_while_outstanding_is_refused() {
    let now = Instant::now();
    let mut client = SdoClient::new(node(6), Duration::from_millis(50));
    client.upload(0x1008, 0, now).unwrap();
    let err = client.download(0x6040, 0, &[6, 0], now).unwrap_err();
    assert_eq!(
        err,
        SdoError::Busy {
            node: node(6),
            direction: Direction::Upload,
            index: 0x1008,
            sub: 0
        }
    );
    assert!(err.to_string().contains("still outstanding"));
}

#[test]
fn silent_server_times_out_and_client_sends_abort() {
    let now = Instant::now();
    let timeout = Duration::from_millis(20);
    let mut client = SdoClient::new(node(7), timeout);
    client.upload(0x1018, 1, now).unwrap();
    assert_eq!(client.poll(now + Duration::from_millis(19)), None);
    let Some(SdoOutcome::Failed { error, abort }) = client.poll(now + timeout) else {
        panic!("expected a timeout");
    };
    assert!(matches!(
        error,
        SdoError::Timeout {
            index: 0x1018,
            sub: 1,
            ..
        }
    ));
    assert_eq!(
        abort,
        Some(f(0x607, &[0x80, 0x18, 0x10, 0x01, 0x00, 0x00, 0x04, 0x05]))
    );
    assert!(!client.is_busy());
    client
        .upload(0x1018, 1, now)
        .expect("a new transfer may start");
}

#[test]
fn toggle_errors_are_detected_on_both_sides() {
    let now = Instant::now();
    let mut server = SdoServer::new(node(1));
    let mut od = od();
    // Client side: a server answering the first upload segment with toggle 1.
    let mut client = SdoClient::new(node(1), Duration::from_millis(50));
    let request = client.upload(0x1008, 0, now).unwrap();
    let response = server.handle(&request, &mut od).unwrap();
    send(client.handle(&response, now));
    let bad = f(0x581, &[0x10, 1, 2, 3, 4, 5, 6, 7]);
    let Some(SdoOutcome::Failed { error, abort }) = client.handle(&bad, now) else {
        panic!("expected a toggle failure");
    };
    assert!(matches!(
        error,
        SdoError::ToggleMismatch { expected: 0, .. }
    ));
    assert_eq!(
        abort,
        Some(f(0x601, &[0x80, 0x08, 0x10, 0x00, 0x00, 0x00, 0x03, 0x05]))
    );

    // Server side: a client repeating toggle 0 on its second segment.
    let mut server = SdoServer::new(node(1));
    server
        .handle(&f(0x601, &[0x21, 0x00, 0x20, 0x00, 14, 0, 0, 0]), &mut od)
        .unwrap();
    server
        .handle(&f(0x601, &[0x00, 1, 2, 3, 4, 5, 6, 7]), &mut od)
        .unwrap();
    let response = server
        .handle(&f(0x601, &[0x01, 1, 2, 3, 4, 5, 6, 7]), &mut od)
        .unwrap();
    assert_eq!(
        response,
        f(0x581, &[0x80, 0x00, 0x20, 0x00, 0x00, 0x00, 0x03, 0x05])
    );
    assert!(!server.is_busy());
}

#[test]
fn server_ignores_other_nodes_and_rejects_block_transfer() {
    let mut server = SdoServer::new(node(1));
    let mut od = od();
    assert_eq!(
        server.handle(&f(0x602, &[0x40, 0, 0x10, 0, 0, 0, 0, 0]), &mut od),
        None
    );
    assert_eq!(
        server.handle(&f(0x581, &[0x40, 0, 0x10, 0, 0, 0, 0, 0]), &mut od),
        None
    );
    // Block upload initiate (ccs = 5) is not supported.
    let response = server
        .handle(&f(0x601, &[0xA0, 0x08, 0x10, 0x00, 0, 0, 0, 0]), &mut od)
        .unwrap();
    assert_eq!(
        response,
        f(0x581, &[0x80, 0x08, 0x10, 0x00, 0x01, 0x00, 0x04, 0x05])
    );
}

#[test]
fn client_ignores_frames_from_other_nodes() {
    let now = Instant::now();
    let mut client = SdoClient::new(node(1), Duration::from_millis(50));
    client.upload(0x1000, 0, now).unwrap();
    assert_eq!(
        client.handle(&f(0x582, &[0x43, 0, 0x10, 0, 1, 2, 3, 4]), now),
        None
    );
    assert!(client.is_busy());
}

/// Run a transfer between a client and a server to completion, returning the final outcome.
fn run(client: &mut SdoClient, server: &mut SdoServer, od: &mut MapOd, first: Frame) -> SdoOutcome {
    let now = Instant::now();
    let mut request = first;
    for _ in 0..1000 {
        let response = server.handle(&request, od).expect("server answers");
        match client.handle(&response, now).expect("client reacts") {
            SdoOutcome::Send(next) => request = next,
            done => return done,
        }
    }
    panic!("transfer did not finish");
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(128))]

    #[test]
    fn any_value_round_trips_through_download_then_upload(
        value in proptest::collection::vec(proptest::prelude::any::<u8>(), 1..300),
        index in 0x2000u16..0x5FFF,
        sub in proptest::prelude::any::<u8>(),
    ) {
        let now = Instant::now();
        let mut client = SdoClient::new(node(9), Duration::from_millis(50));
        let mut server = SdoServer::new(node(9));
        let mut od = MapOd::default();
        let first = client.download(index, sub, &value, now).unwrap();
        proptest::prop_assert_eq!(
            run(&mut client, &mut server, &mut od, first),
            SdoOutcome::Downloaded { index, sub }
        );
        let first = client.upload(index, sub, now).unwrap();
        proptest::prop_assert_eq!(
            run(&mut client, &mut server, &mut od, first),
            SdoOutcome::Uploaded { index, sub, len: value.len() }
        );
        proptest::prop_assert_eq!(client.data(), &value[..]);
        proptest::prop_assert!(!server.is_busy() && !client.is_busy());
    }
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(256))]

    /// Garbage on the SDO COB-IDs never panics either side and never leaves the client stuck:
    /// it either ignores the frame, continues, or fails with an error.
    #[test]
    fn arbitrary_frames_never_panic(
        frames in proptest::collection::vec(
            (proptest::prelude::any::<bool>(), proptest::collection::vec(proptest::prelude::any::<u8>(), 0..=8)),
            1..20,
        ),
        upload in proptest::prelude::any::<bool>(),
    ) {
        let now = Instant::now();
        let mut client = SdoClient::new(node(3), Duration::from_millis(10));
        let mut server = SdoServer::new(node(3));
        let mut od = od();
        if upload {
            client.upload(0x1008, 0, now).unwrap();
        } else {
            client.download(0x2000, 0, &[1, 2, 3, 4, 5, 6, 7, 8, 9], now).unwrap();
        }
        for (to_server, data) in frames {
            if to_server {
                let _ = server.handle(&f(0x603, &data), &mut od);
            } else {
                let _ = client.handle(&f(0x583, &data), now);
            }
        }
        // Whatever happened, the timeout frees the client.
        let _ = client.poll(now + Duration::from_millis(10));
        proptest::prop_assert!(!client.is_busy());
    }
}

/// Found by the HIL suite on a loaded machine: a drive answered an SDO write after the client's
/// timeout; the client had aborted, written again and moved on, so the late answers arrived
/// while the next transfer waited, and it failed with "response names another object". A late
/// answer for another object is ignored (without extending the deadline); the right one
/// completes the transfer, and a garbled one for the right object is still an error.
#[test]
fn a_late_answer_to_an_earlier_request_is_ignored_not_fatal() {
    let now = Instant::now();
    let timeout = Duration::from_millis(50);
    let mut client = SdoClient::new(node(2), timeout);
    let mut server = SdoServer::new(node(2));
    let mut od = od();
    let earlier = client.download(0x1600, 0, &[0], now).unwrap();
    let late = server.handle(&earlier, &mut od).unwrap();
    // The client timed out on it (abort sent) before `late` arrived.
    assert!(matches!(
        client.poll(now + timeout),
        Some(SdoOutcome::Failed { .. })
    ));
    let t = now + timeout;
    client
        .download(0x1400, 1, &0x0202u32.to_le_bytes(), t)
        .unwrap();
    assert_eq!(client.handle(&late, t + Duration::from_millis(40)), None);
    assert!(client.is_busy(), "still waiting for its own answer");
    // The deadline still counts from the request, not from the stale answer.
    assert!(matches!(
        client.poll(t + timeout),
        Some(SdoOutcome::Failed {
            error: SdoError::Timeout { .. },
            ..
        })
    ));
    let request = client
        .download(0x1400, 1, &0x0202u32.to_le_bytes(), t + timeout)
        .unwrap();
    assert_eq!(client.handle(&late, t + timeout), None);
    let answer = server.handle(&request, &mut od).unwrap();
    assert_eq!(
        client.handle(&answer, t + timeout),
        Some(SdoOutcome::Downloaded {
            index: 0x1400,
            sub: 1
        })
    );
    // An upload answered for another object is ignored too; its own answer completes it.
    let read = client.upload(0x1400, 1, t + timeout).unwrap();
    let other = server.handle(&client_request_for(0x1600), &mut od).unwrap();
    assert_eq!(client.handle(&other, t + timeout), None);
    let answer = server.handle(&read, &mut od).unwrap();
    assert!(matches!(
        client.handle(&answer, t + timeout),
        Some(SdoOutcome::Uploaded { .. })
    ));
}

/// An expedited upload request of `index`:0 to node 2.
fn client_request_for(index: u16) -> Frame {
    let [lo, hi] = index.to_le_bytes();
    f(0x602, &[0x40, lo, hi, 0, 0, 0, 0, 0])
}
