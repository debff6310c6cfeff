//! NMT (network management): commands from the master, node states, boot-up, and the heartbeat
//! protocol (producer on the slaves, consumer with per-node timeouts on the master).
//!
//! Wire formats: NMT command `0x000 [cmd, node]` (node 0 = all); heartbeat / boot-up
//! `0x700 + node [state]` with 0x00 boot-up, 0x04 stopped, 0x05 operational, 0x7F
//! pre-operational.

use std::time::{Duration, Instant};

use super::{cob, frame, node_of, FrameError, NodeId};
use crate::can::Frame;

/// An NMT command specifier.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum NmtCommand {
    /// 0x01: enter operational.
    Start,
    /// 0x02: enter stopped.
    Stop,
    /// 0x80: enter pre-operational.
    EnterPreOperational,
    /// 0x81: reset the application (and communication); the node boots up again.
    ResetNode,
    /// 0x82: reset communication; the node boots up again.
    ResetCommunication,
}

impl NmtCommand {
    /// The command specifier byte.
    pub const fn code(self) -> u8 {
        match self {
            NmtCommand::Start => 0x01,
            NmtCommand::Stop => 0x02,
            NmtCommand::EnterPreOperational => 0x80,
            NmtCommand::ResetNode => 0x81,
            NmtCommand::ResetCommunication => 0x82,
        }
    }

    /// The command of a specifier byte.
    pub const fn from_code(code: u8) -> Result<NmtCommand, FrameError> {
        Ok(match code {
            0x01 => NmtCommand::Start,
            0x02 => NmtCommand::Stop,
            0x80 => NmtCommand::EnterPreOperational,
            0x81 => NmtCommand::ResetNode,
            0x82 => NmtCommand::ResetCommunication,
            command => return Err(FrameError::UnknownNmtCommand { command }),
        })
    }
}

/// An NMT command with its addressee (`None` = all nodes, node byte 0).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct NmtRequest {
    pub command: NmtCommand,
    pub target: Option<NodeId>,
}

impl NmtRequest {
    /// The command to one node.
    pub const fn to_node(command: NmtCommand, node: NodeId) -> NmtRequest {
        NmtRequest {
            command,
            target: Some(node),
        }
    }

    /// The command to every node.
    pub const fn to_all(command: NmtCommand) -> NmtRequest {
        NmtRequest {
            command,
            target: None,
        }
    }

    /// Whether `node` must obey this request.
    pub fn applies_to(&self, node: NodeId) -> bool {
        self.target.is_none_or(|target| target == node)
    }

    /// The frame `0x000 [cmd, node]`.
    pub fn encode(&self) -> Frame {
        let node = self.target.map_or(0, NodeId::get);
        frame(cob::NMT, &[self.command.code(), node])
    }

    /// Decode an NMT command frame.
    pub fn decode(f: &Frame) -> Result<NmtRequest, FrameError> {
        if f.id() != cob::NMT {
            return Err(FrameError::WrongCobId {
                service: "NMT",
                id: f.id(),
            });
        }
        let &[code, node] = f.data() else {
            return Err(FrameError::WrongLength {
                service: "NMT",
                id: f.id(),
                expected: "2",
                actual: f.len(),
            });
        };
        let command = NmtCommand::from_code(code)?;
        let target = if node == 0 {
            None
        } else {
            Some(NodeId::new(node)?)
        };
        Ok(NmtRequest { command, target })
    }
}

/// The NMT state of a node as its heartbeat reports it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum NmtState {
    /// 0x00: initialising; sent once as the boot-up message, then the node is pre-operational.
    BootUp,
    /// 0x04.
    Stopped,
    /// 0x05.
    Operational,
    /// 0x7F.
    PreOperational,
}

impl NmtState {
    /// The heartbeat state byte.
    pub const fn byte(self) -> u8 {
        match self {
            NmtState::BootUp => 0x00,
            NmtState::Stopped => 0x04,
            NmtState::Operational => 0x05,
            NmtState::PreOperational => 0x7F,
        }
    }

    /// The state of a heartbeat byte (bit 7, the node-guarding toggle, is ignored).
    pub const fn from_byte(byte: u8) -> Option<NmtState> {
        Some(match byte & 0x7F {
            0x00 => NmtState::BootUp,
            0x04 => NmtState::Stopped,
            0x05 => NmtState::Operational,
            0x7F => NmtState::PreOperational,
            _ => return None,
        })
    }

    /// The state a slave in this state enters on `command` (reset commands restart it: it
    /// sends boot-up and is then pre-operational).
    pub const fn after(self, command: NmtCommand) -> NmtState {
        match command {
            NmtCommand::Start => NmtState::Operational,
            NmtCommand::Stop => NmtState::Stopped,
            NmtCommand::EnterPreOperational => NmtState::PreOperational,
            NmtCommand::ResetNode | NmtCommand::ResetCommunication => NmtState::BootUp,
        }
    }
}

impl std::fmt::Display for NmtState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            NmtState::BootUp => "boot-up",
            NmtState::Stopped => "stopped",
            NmtState::Operational => "operational",
            NmtState::PreOperational => "pre-operational",
        })
    }
}

/// The heartbeat frame `0x700 + node [state]`.
pub fn heartbeat_frame(node: NodeId, state: NmtState) -> Frame {
    frame(cob::HEARTBEAT + node.get() as u16, &[state.byte()])
}

/// The boot-up frame `0x700 + node [0x00]`.
pub fn bootup_frame(node: NodeId) -> Frame {
    heartbeat_frame(node, NmtState::BootUp)
}

/// Decode a heartbeat or boot-up frame.
pub fn decode_heartbeat(f: &Frame) -> Result<(NodeId, NmtState), FrameError> {
    let node = node_of(f.id(), cob::HEARTBEAT).ok_or(FrameError::WrongCobId {
        service: "heartbeat",
        id: f.id(),
    })?;
    let &[byte] = f.data() else {
        return Err(FrameError::WrongLength {
            service: "heartbeat",
            id: f.id(),
            expected: "1",
            actual: f.len(),
        });
    };
    let state = NmtState::from_byte(byte).ok_or(FrameError::UnknownNmtState {
        node: node.get(),
        state: byte,
    })?;
    Ok((node, state))
}

/// A consumer heartbeat entry for object 0x1016:n: node id in bits 16-23, time in ms in 0-15.
pub const fn consumer_heartbeat_entry(node: NodeId, time_ms: u16) -> u32 {
    ((node.get() as u32) << 16) | time_ms as u32
}

/// The (node id, time in ms) of a 0x1016:n entry; node 0 or time 0 means the entry is unused.
pub const fn decode_consumer_heartbeat_entry(entry: u32) -> (u8, u16) {
    (((entry >> 16) & 0xFF) as u8, (entry & 0xFFFF) as u16)
}

/// A slave's heartbeat producer (period from object 0x1017, 0 disables it).
#[derive(Clone, Copy, Debug)]
pub struct HeartbeatProducer {
    node: NodeId,
    period: Duration,
    next: Option<Instant>,
}

impl HeartbeatProducer {
    /// A producer for `node`; `period` zero disables it.
    pub fn new(node: NodeId, period: Duration) -> HeartbeatProducer {
        HeartbeatProducer {
            node,
            period,
            next: None,
        }
    }

    /// The configured period.
    pub fn period(&self) -> Duration {
        self.period
    }

    /// Change the period (a write to 0x1017); the next heartbeat goes one new period from `now`.
    pub fn set_period(&mut self, period: Duration, now: Instant) {
        self.period = period;
        self.next = (!period.is_zero()).then(|| now + period);
    }

    /// Restart the schedule (after boot-up): the first heartbeat goes one period from `now`.
    pub fn restart(&mut self, now: Instant) {
        self.next = (!self.period.is_zero()).then(|| now + self.period);
    }

    /// The heartbeat to send at `now`, if one is due.
    pub fn poll(&mut self, now: Instant, state: NmtState) -> Option<Frame> {
        if self.period.is_zero() {
            return None;
        }
        let due = *self.next.get_or_insert(now);
        if now < due {
            return None;
        }
        // Keep the schedule on its grid; if we fell far behind, restart from now.
        let mut next = due + self.period;
        if next <= now {
            next = now + self.period;
        }
        self.next = Some(next);
        Some(heartbeat_frame(self.node, state))
    }
}

/// What the heartbeat consumer noticed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeartbeatEvent {
    /// The node sent its boot-up message (after power-on or an NMT reset).
    BootUp { node: NodeId },
    /// The node reports a state other than the last one seen.
    StateChanged {
        node: NodeId,
        from: Option<NmtState>,
        to: NmtState,
    },
    /// A monitored node's heartbeat did not arrive within its consumer time.
    Lost {
        node: NodeId,
        last_state: Option<NmtState>,
        timeout: Duration,
        silent_for: Duration,
    },
    /// A node reported lost is heard again.
    Resumed { node: NodeId, state: NmtState },
}

#[derive(Clone, Copy, Debug, Default)]
struct Monitor {
    timeout: Option<Duration>,
    last_seen: Option<Instant>,
    state: Option<NmtState>,
    lost: bool,
}

/// The master's heartbeat consumer: tracks every node's NMT state from its heartbeats and
/// reports nodes whose heartbeat stops, each with its own timeout.
///
/// Monitoring of a node starts with its first heartbeat (or boot-up) after [`watch`](Self::watch)
/// (CiA 301 behaviour), or immediately with [`watch_from`](Self::watch_from). Fixed-size, no
/// allocation.
#[derive(Clone, Debug)]
pub struct HeartbeatConsumer {
    nodes: [Monitor; 127],
}

impl Default for HeartbeatConsumer {
    fn default() -> Self {
        HeartbeatConsumer {
            nodes: [Monitor::default(); 127],
        }
    }
}

impl HeartbeatConsumer {
    /// A consumer watching no node yet.
    pub fn new() -> HeartbeatConsumer {
        HeartbeatConsumer::default()
    }

    /// Monitor `node` with consumer time `timeout`, from its next heartbeat on.
    pub fn watch(&mut self, node: NodeId, timeout: Duration) {
        let m = &mut self.nodes[node.slot()];
        m.timeout = Some(timeout);
        m.lost = false;
    }

    /// Monitor `node` with consumer time `timeout`, counting from `now` even if it never speaks.
    pub fn watch_from(&mut self, node: NodeId, timeout: Duration, now: Instant) {
        self.watch(node, timeout);
        self.nodes[node.slot()].last_seen = Some(now);
    }

    /// Stop monitoring `node` (its state is still tracked).
    pub fn unwatch(&mut self, node: NodeId) {
        let m = &mut self.nodes[node.slot()];
        m.timeout = None;
        m.lost = false;
    }

    /// The last state `node` reported, if any.
    pub fn state(&self, node: NodeId) -> Option<NmtState> {
        self.nodes[node.slot()].state
    }

    /// Whether `node` is currently reported lost.
    pub fn is_lost(&self, node: NodeId) -> bool {
        self.nodes[node.slot()].lost
    }

    /// When `node` was last heard.
    pub fn last_seen(&self, node: NodeId) -> Option<Instant> {
        self.nodes[node.slot()].last_seen
    }

    /// Feed a received frame. `Ok(None)` for frames that are not heartbeats or change nothing;
    /// an error for a heartbeat frame that is malformed.
    pub fn handle(
        &mut self,
        f: &Frame,
        now: Instant,
    ) -> Result<Option<HeartbeatEvent>, FrameError> {
        if node_of(f.id(), cob::HEARTBEAT).is_none() {
            return Ok(None);
        }
        let (node, state) = decode_heartbeat(f)?;
        let m = &mut self.nodes[node.slot()];
        let previous = m.state;
        let was_lost = m.lost;
        m.last_seen = Some(now);
        m.lost = false;
        // After boot-up a node is pre-operational without saying so again.
        m.state = Some(if state == NmtState::BootUp {
            NmtState::PreOperational
        } else {
            state
        });
        Ok(if state == NmtState::BootUp {
            Some(HeartbeatEvent::BootUp { node })
        } else if was_lost {
            Some(HeartbeatEvent::Resumed { node, state })
        } else if previous != Some(state) {
            Some(HeartbeatEvent::StateChanged {
                node,
                from: previous,
                to: state,
            })
        } else {
            None
        })
    }

    /// The next monitored node whose heartbeat is overdue at `now` (each loss is reported once,
    /// until the node is heard again). Call until `None`.
    pub fn poll(&mut self, now: Instant) -> Option<HeartbeatEvent> {
        for (slot, m) in self.nodes.iter_mut().enumerate() {
            let (Some(timeout), Some(last_seen)) = (m.timeout, m.last_seen) else {
                continue;
            };
            if m.lost || timeout.is_zero() {
                continue;
            }
            let silent_for = now.saturating_duration_since(last_seen);
            if silent_for >= timeout {
                m.lost = true;
                let node = NodeId(slot as u8 + 1);
                return Some(HeartbeatEvent::Lost {
                    node,
                    last_state: m.state,
                    timeout,
                    silent_for,
                });
            }
        }
        None
    }
}
