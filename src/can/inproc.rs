//! An in-process CAN bus: many endpoints, every frame delivered to every other endpoint.
//!
//! Like a real bus there is one total order: a send puts the frame into every other endpoint's
//! queue under one short lock, so all receivers see all senders' frames in the same order, and a
//! run with the same sends gives the same deliveries (deterministic). Endpoints can live on
//! different threads (the simulator on one, the master on another).
//!
//! Each endpoint has a fixed-capacity receive queue allocated when it joins; sending and
//! receiving never allocate. A full queue drops the frame and the receiver gets
//! [`CanError::FramesLost`] next, as a CAN controller reports an overrun.
//!
//! `inproc:NAME` opened twice in one process joins the same bus (a process-wide registry); the
//! bus lives as long as one of its endpoints does.

use std::collections::HashMap;
use std::sync::{Arc, Condvar, Mutex, MutexGuard, OnceLock, Weak};
use std::time::{Duration, Instant};

use super::{Bus, CanError, ErrorFrame, Frame, Received, Timestamp};

/// Receive queue size of each endpoint unless [`InprocBus::endpoint_with_capacity`] says otherwise.
pub const DEFAULT_QUEUE_CAPACITY: usize = 4096;

#[derive(Clone, Copy)]
enum Item {
    Empty,
    Frame(Received),
    Fault(ErrorFrame, Timestamp),
}

struct Queue {
    items: Box<[Item]>,
    head: usize,
    len: usize,
    lost: u64,
}

impl Queue {
    fn new(capacity: usize) -> Queue {
        Queue {
            items: vec![Item::Empty; capacity.max(1)].into_boxed_slice(),
            head: 0,
            len: 0,
            lost: 0,
        }
    }

    fn push(&mut self, item: Item) {
        if self.len == self.items.len() {
            self.lost += 1;
            return;
        }
        let tail = (self.head + self.len) % self.items.len();
        self.items[tail] = item;
        self.len += 1;
    }

    fn pop(&mut self) -> Option<Item> {
        if self.len == 0 {
            return None;
        }
        let item = std::mem::replace(&mut self.items[self.head], Item::Empty);
        self.head = (self.head + 1) % self.items.len();
        self.len -= 1;
        Some(item)
    }
}

/// Where receive timestamps come from: the wall clock, or a test's mock clock.
pub type Clock = Arc<dyn Fn() -> Timestamp + Send + Sync>;

struct Shared {
    label: Arc<str>,
    clock: Option<Clock>,
    /// One slot per endpoint ever joined; `None` once it left (slots are reused).
    queues: Mutex<Vec<Option<Queue>>>,
    wake: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Vec<Option<Queue>>> {
        // No code panics while holding the lock, so a poisoned state is still consistent.
        self.queues.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Put the item made from the delivery time into every other endpoint's queue. The time is
    /// read under the lock so timestamps never go backwards along the bus order.
    fn deliver(&self, from: usize, item: impl FnOnce(Timestamp) -> Item) {
        let mut queues = self.lock();
        let now = match &self.clock {
            Some(clock) => clock(),
            None => Timestamp::now(),
        };
        let item = item(now);
        for (slot, queue) in queues.iter_mut().enumerate() {
            if slot != from {
                if let Some(q) = queue {
                    q.push(item);
                }
            }
        }
        drop(queues);
        self.wake.notify_all();
    }
}

/// One endpoint on an in-process bus.
pub struct InprocBus {
    shared: Arc<Shared>,
    slot: usize,
}

fn registry() -> &'static Mutex<HashMap<String, Weak<Shared>>> {
    static REGISTRY: OnceLock<Mutex<HashMap<String, Weak<Shared>>>> = OnceLock::new();
    REGISTRY.get_or_init(Default::default)
}

impl InprocBus {
    /// A new private bus (not in the registry) and its first endpoint; more with [`Self::endpoint`].
    pub fn new(name: &str) -> InprocBus {
        InprocBus::create(name, None)
    }

    /// A new private bus whose receive timestamps come from `clock` (a mock clock makes a
    /// recorded run reproducible byte for byte).
    pub fn with_clock(name: &str, clock: Clock) -> InprocBus {
        InprocBus::create(name, Some(clock))
    }

    fn create(name: &str, clock: Option<Clock>) -> InprocBus {
        let shared = Arc::new(Shared {
            label: format!("inproc:{name}").into(),
            clock,
            queues: Mutex::new(Vec::new()),
            wake: Condvar::new(),
        });
        InprocBus::attach(shared, DEFAULT_QUEUE_CAPACITY)
    }

    /// An endpoint on the process-wide bus `name`, created if no endpoint of it is open.
    pub fn join(name: &str) -> InprocBus {
        let mut reg = registry().lock().unwrap_or_else(|e| e.into_inner());
        if let Some(shared) = reg.get(name).and_then(Weak::upgrade) {
            return InprocBus::attach(shared, DEFAULT_QUEUE_CAPACITY);
        }
        reg.retain(|_, weak| weak.strong_count() > 0);
        let bus = InprocBus::new(name);
        reg.insert(name.to_owned(), Arc::downgrade(&bus.shared));
        bus
    }

    /// Another endpoint on the same bus as `self`.
    pub fn endpoint(&self) -> InprocBus {
        self.endpoint_with_capacity(DEFAULT_QUEUE_CAPACITY)
    }

    /// Another endpoint whose receive queue holds `capacity` frames before it overruns.
    pub fn endpoint_with_capacity(&self, capacity: usize) -> InprocBus {
        InprocBus::attach(self.shared.clone(), capacity)
    }

    fn attach(shared: Arc<Shared>, capacity: usize) -> InprocBus {
        let mut queues = shared.lock();
        let queue = Some(Queue::new(capacity));
        let slot = match queues.iter().position(Option::is_none) {
            Some(free) => {
                queues[free] = queue;
                free
            }
            None => {
                queues.push(queue);
                queues.len() - 1
            }
        };
        drop(queues);
        InprocBus { shared, slot }
    }

    /// Number of endpoints currently on this bus (this one included).
    pub fn endpoint_count(&self) -> usize {
        self.shared.lock().iter().filter(|q| q.is_some()).count()
    }

    /// Deliver a controller error report to every other endpoint, as if the bus went bad
    /// (fault injection: bus-off, error-passive).
    pub fn inject_fault(&self, fault: ErrorFrame) {
        self.shared
            .deliver(self.slot, |now| Item::Fault(fault, now));
    }

    fn take(&self, queues: &mut [Option<Queue>]) -> Option<Result<Received, CanError>> {
        let queue = queues[self.slot].as_mut()?;
        if queue.lost > 0 {
            let lost = std::mem::take(&mut queue.lost);
            return Some(Err(CanError::FramesLost {
                bus: self.shared.label.clone(),
                lost,
            }));
        }
        match queue.pop()? {
            Item::Frame(received) => Some(Ok(received)),
            Item::Fault(fault, timestamp) => Some(Err(CanError::BusFault {
                bus: self.shared.label.clone(),
                fault,
                timestamp,
            })),
            Item::Empty => None,
        }
    }
}

impl Drop for InprocBus {
    fn drop(&mut self) {
        let mut queues = self.shared.lock();
        queues[self.slot] = None;
    }
}

impl Bus for InprocBus {
    fn send(&mut self, frame: &Frame) -> Result<(), CanError> {
        let frame = *frame;
        self.shared.deliver(self.slot, |timestamp| {
            Item::Frame(Received { frame, timestamp })
        });
        Ok(())
    }

    fn try_recv(&mut self) -> Result<Option<Received>, CanError> {
        let mut queues = self.shared.lock();
        self.take(&mut queues).transpose()
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Received>, CanError> {
        let deadline = Instant::now().checked_add(timeout);
        let mut queues = self.shared.lock();
        loop {
            if let Some(result) = self.take(&mut queues) {
                return result.map(Some);
            }
            let remaining = match deadline {
                Some(d) => d.saturating_duration_since(Instant::now()),
                None => Duration::from_secs(3600),
            };
            if remaining.is_zero() {
                return Ok(None);
            }
            queues = self
                .shared
                .wake
                .wait_timeout(queues, remaining)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
    }

    fn name(&self) -> &str {
        &self.shared.label
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(id: u16, b: u8) -> Frame {
        Frame::new(id, &[b]).unwrap()
    }

    #[test]
    fn sender_does_not_receive_its_own_frames() {
        let mut a = InprocBus::new("t1");
        let mut b = a.endpoint();
        a.send(&frame(0x100, 1)).unwrap();
        assert_eq!(a.try_recv().unwrap(), None);
        assert_eq!(b.try_recv().unwrap().unwrap().frame, frame(0x100, 1));
        assert_eq!(b.try_recv().unwrap(), None);
    }

    #[test]
    fn overrun_is_reported_then_reception_continues() {
        let mut a = InprocBus::new("t2");
        let mut b = a.endpoint_with_capacity(2);
        for i in 0..5 {
            a.send(&frame(0x100, i)).unwrap();
        }
        let err = b.try_recv().unwrap_err();
        assert!(matches!(err, CanError::FramesLost { lost: 3, .. }), "{err}");
        assert_eq!(b.try_recv().unwrap().unwrap().frame, frame(0x100, 0));
        assert_eq!(b.try_recv().unwrap().unwrap().frame, frame(0x100, 1));
        assert_eq!(b.try_recv().unwrap(), None);
    }

    #[test]
    fn timestamps_come_from_the_bus_clock() {
        use std::sync::atomic::{AtomicU64, Ordering};
        let ticks = Arc::new(AtomicU64::new(1000));
        let t = ticks.clone();
        let mut a = InprocBus::with_clock(
            "t4",
            Arc::new(move || Timestamp::from_nanos(t.fetch_add(1, Ordering::SeqCst))),
        );
        let mut b = a.endpoint();
        a.send(&frame(0x100, 1)).unwrap();
        b.send(&frame(0x101, 2)).unwrap();
        assert_eq!(
            b.try_recv().unwrap().unwrap().timestamp,
            Timestamp::from_nanos(1000)
        );
        assert_eq!(
            a.try_recv().unwrap().unwrap().timestamp,
            Timestamp::from_nanos(1001)
        );
    }

    #[test]
    fn slots_are_reused_after_drop() {
        let a = InprocBus::new("t3");
        let b = a.endpoint();
        assert_eq!(a.endpoint_count(), 2);
        drop(b);
        assert_eq!(a.endpoint_count(), 1);
        let _c = a.endpoint();
        assert_eq!(a.shared.lock().len(), 2);
    }
}
