//! Whatever arrives on the bus, the simulated drive neither panics nor reports an impossible
//! state: random frames aimed at its COB-IDs, with time passing in between.

use std::time::{Duration, Instant};

use cannula::can::Frame;
use cannula::cia402::{AxisConfig, State};
use cannula::sim::{NodeConfig, SimNode};
use proptest::prelude::*;

/// COB-IDs that concern node 1, and a few that do not.
fn cob_id() -> impl Strategy<Value = u16> {
    prop::sample::select(vec![
        0x000, 0x080, 0x081, 0x181, 0x201, 0x301, 0x401, 0x501, 0x581, 0x601, 0x701, 0x77F, 0x602,
        0x123,
    ])
}

/// SDO requests biased toward the drive's own objects, so writes get past the lookup.
fn payload() -> impl Strategy<Value = Vec<u8>> {
    let index = prop::sample::select(vec![
        0x1016u16, 0x1017, 0x1400, 0x1401, 0x1600, 0x1601, 0x1800, 0x1801, 0x1A00, 0x1A01, 0x6040,
        0x6060, 0x607A, 0x607D, 0x6065, 0x6098, 0x60C2, 0x1008, 0x2000,
    ]);
    prop_oneof![
        prop::collection::vec(any::<u8>(), 0..=8),
        (
            prop::sample::select(vec![
                0x20u8, 0x22, 0x23, 0x2B, 0x2F, 0x40, 0x60, 0x70, 0x00, 0x80, 0xC0
            ]),
            index,
            0u8..=9,
            any::<[u8; 4]>()
        )
            .prop_map(|(cs, index, sub, d)| {
                let i = index.to_le_bytes();
                vec![cs, i[0], i[1], sub, d[0], d[1], d[2], d[3]]
            }),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    #[test]
    fn random_traffic_never_breaks_the_drive(
        frames in prop::collection::vec((cob_id(), payload(), 0u64..5_000), 1..150)
    ) {
        let axis = AxisConfig::linear(1, "fuzz", 1000.0, -200.0, 50.0);
        let mut t = Instant::now();
        let mut node = SimNode::new(NodeConfig::new(axis), t).unwrap();
        let mut out = Vec::new();
        for (id, data, dt_us) in frames {
            let Some(frame) = Frame::new(id, &data) else { continue };
            node.handle(&frame, t, &mut out);
            t += Duration::from_micros(dt_us);
            node.tick(t, &mut out);
            prop_assert!(State::from_statusword(node.statusword()).is_some(),
                "statusword 0x{:04X}", node.statusword());
            prop_assert_eq!(State::from_statusword(node.statusword()), Some(node.state()));
            prop_assert!(node.demand_position().is_finite());
            for f in out.drain(..) {
                prop_assert!(f.len() <= 8);
            }
        }
    }
}
