//! What the cyclic exchange noticed, reported to the control loop as plain data.

use std::time::Duration;

use crate::can::ErrorKind;
use crate::canopen::emcy::Emcy;
use crate::canopen::nmt::NmtState;
use crate::cia402::State;

/// One observation of the drive network. `Copy`, so the exchange can queue it without allocating.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum DriveEvent {
    /// A drive sent an emergency message (code 0x0000 = its errors were reset).
    Emcy { node: u8, emcy: Emcy },
    /// A drive entered fault (or fault reaction active).
    Fault {
        node: u8,
        state: State,
        statusword: u16,
    },
    /// A drive left fault after a reset.
    FaultCleared { node: u8, state: State },
    /// Statusword bit 13 in CSP: the drive's following error exceeds its window.
    FollowingError {
        node: u8,
        actual_position: i32,
        target_position: i32,
    },
    /// A drive's heartbeat did not arrive within the consumer time.
    HeartbeatLost {
        node: u8,
        last_state: Option<NmtState>,
        silent_for: Duration,
    },
    /// A drive whose heartbeat was lost is heard again.
    HeartbeatResumed { node: u8, state: NmtState },
    /// A drive reports an NMT state it should not be in (e.g. it left operational).
    NmtStateChanged {
        node: u8,
        from: Option<NmtState>,
        to: NmtState,
    },
    /// A drive sent boot-up outside bring-up: it restarted and lost its configuration.
    UnexpectedBootUp { node: u8 },
    /// A CiA 402 transition requested by the master (e.g. a fault reset) did not succeed.
    TransitionFailed {
        node: u8,
        stuck_in: Option<State>,
        target: State,
    },
    /// A malformed frame from a drive (wrong length for its TPDO, EMCY or heartbeat).
    Malformed { node: u8, cob_id: u16 },
    /// The CAN controller reported a problem (error frame, error passive, bus-off, lost frames).
    Bus { kind: ErrorKind },
}
