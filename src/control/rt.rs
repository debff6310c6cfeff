//! The real-time side of the control loop: a periodic timer on absolute deadlines, the
//! scheduling privileges the loop asks for, and allocation-free timing statistics.
//!
//! tokio timers have millisecond granularity and share threads, so the loop runs on its own OS
//! thread and sleeps with `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`: an absolute deadline
//! does not drift when one cycle runs long (see shared/design/platform.md for measured lateness).

use std::time::Duration;

/// Nanoseconds on CLOCK_MONOTONIC, the loop's one time base.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        // EINTR: a signal arrived; the deadline is absolute, so sleeping again is exact.
        if rc != libc::EINTR {
            return;
        }
    }
}

/// What one wake-up of the periodic timer reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Cycle number, counting periods from 0: it jumps over the periods that were skipped, so
    /// `cycle * period` stays the time since the start.
    pub cycle: u64,
    /// The deadline the wake-up was due at: the first one missed when periods were skipped
    /// (CLOCK_MONOTONIC ns).
    pub deadline_ns: u64,
    /// How late the thread woke after that deadline: a stall that skipped periods counts in
    /// full, not only its remainder past the last skipped period.
    pub lateness_ns: u64,
    /// Whole periods skipped before this cycle (each one a period without a SYNC).
    pub missed: u64,
}

impl Tick {
    /// Whether this wake-up skipped periods (a stall).
    pub fn stalled(&self) -> bool {
        self.missed > 0
    }
}

/// A fixed-rate timer on absolute deadlines.
#[derive(Debug)]
pub struct PeriodicTimer {
    period_ns: u64,
    next_deadline_ns: u64,
    cycle: u64,
    overruns: u64,
}

impl PeriodicTimer {
    /// A timer whose first deadline is one period from now.
    pub fn new(period: Duration) -> Self {
        Self::starting_at(period, monotonic_ns() + period.as_nanos() as u64)
    }

    /// A timer whose first deadline is `first_deadline_ns`.
    pub fn starting_at(period: Duration, first_deadline_ns: u64) -> Self {
        let period_ns = (period.as_nanos() as u64).max(1);
        PeriodicTimer {
            period_ns,
            next_deadline_ns: first_deadline_ns,
            cycle: 0,
            overruns: 0,
        }
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Cycles in which one or more deadlines were missed, since the start.
    pub fn overruns(&self) -> u64 {
        self.overruns
    }

    /// Sleeps until the next deadline and reports how the wake-up went.
    pub fn wait(&mut self) -> Tick {
        sleep_until_ns(self.next_deadline_ns);
        self.advance(monotonic_ns())
    }

    /// Books a wake-up at `now_ns` against the current deadline and schedules the next one.
    /// Split from `wait` so the deadline arithmetic is testable without sleeping, and so a test
    /// can inject a stall by handing it a late `now_ns`.
    pub fn advance(&mut self, now_ns: u64) -> Tick {
        let deadline_ns = self.next_deadline_ns;
        let lateness_ns = now_ns.saturating_sub(deadline_ns);
        // A wake-up later than a whole period means those cycles are gone: skip them rather than
        // run a burst of catch-up cycles that would send stale targets back to back.
        let missed = lateness_ns / self.period_ns;
        if missed > 0 {
            self.overruns += 1;
        }
        let tick = Tick {
            cycle: self.cycle + missed,
            deadline_ns,
            lateness_ns,
            missed,
        };
        self.cycle = tick.cycle + 1;
        self.next_deadline_ns = deadline_ns + (missed + 1) * self.period_ns;
        tick
    }
}

/// Real-time privileges the loop thread asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RtRequest {
    /// SCHED_FIFO priority (1-99); `None` keeps the default scheduler.
    pub fifo_priority: Option<i32>,
    /// Lock all current and future pages so a page fault never stalls a cycle.
    pub lock_memory: bool,
}

/// What the operating system granted; a refusal is a warning for the operator, not a failure,
/// since the bench PC may run without the limits in config/cannula.service.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RtGrant {
    pub fifo_priority: Option<i32>,
    pub memory_locked: bool,
    pub warnings: Vec<String>,
}

/// Applies `request` to the calling thread (call it on the loop thread, before the loop).
pub fn acquire_realtime(request: RtRequest) -> RtGrant {
    let mut grant = RtGrant {
        fifo_priority: None,
        memory_locked: false,
        warnings: Vec::new(),
    };
    if request.lock_memory {
        // SAFETY: mlockall takes flags only.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            grant.memory_locked = true;
        } else {
            grant.warnings.push(format!(
                "mlockall failed ({}): page faults may delay cycles; raise LimitMEMLOCK",
                std::io::Error::last_os_error()
            ));
        }
    }
    if let Some(priority) = request.fifo_priority {
        let param = libc::sched_param {
            sched_priority: priority,
        };
        // SAFETY: `param` is valid; pid 0 is the calling thread.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if rc == 0 {
            grant.fifo_priority = Some(priority);
        } else {
            grant.warnings.push(format!(
                "SCHED_FIFO priority {priority} refused ({}): the loop runs on the normal \
                 scheduler and may miss deadlines under load; raise LimitRTPRIO",
                std::io::Error::last_os_error()
            ));
        }
    }
    grant
}

/// Percentiles of a duration distribution, in nanoseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Percentiles {
    pub count: u64,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
}

/// A duration histogram that records without allocating (fixed range, 3 significant digits),
/// so the loop can keep its own timing statistics inside the cycle.
#[derive(Debug, Clone)]
pub struct DurationHistogram {
    histogram: hdrhistogram::Histogram<u64>,
    clamped: u64,
}

impl DurationHistogram {
    /// Highest value tracked exactly: 10 s; longer values are clamped and counted.
    const HIGHEST_NS: u64 = 10_000_000_000;

    pub fn new() -> Self {
        let mut histogram = hdrhistogram::Histogram::new_with_bounds(1, Self::HIGHEST_NS, 3)
            .expect("static histogram bounds are valid");
        histogram.auto(false);
        DurationHistogram {
            histogram,
            clamped: 0,
        }
    }

    pub fn record(&mut self, ns: u64) {
        let value = ns.clamp(1, Self::HIGHEST_NS);
        if value != ns && ns != 0 {
            self.clamped += 1;
        }
        // Cannot fail: the value is inside the histogram's fixed bounds.
        let _ = self.histogram.record(value);
    }

    pub fn percentiles(&self) -> Percentiles {
        let h = &self.histogram;
        Percentiles {
            count: h.len(),
            p50_ns: h.value_at_quantile(0.5),
            p99_ns: h.value_at_quantile(0.99),
            p999_ns: h.value_at_quantile(0.999),
            max_ns: h.max(),
        }
    }

    pub fn reset(&mut self) {
        self.histogram.reset();
        self.clamped = 0;
    }
}

impl Default for DurationHistogram {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn on_time_wakeups_count_every_cycle() {
        let mut t = PeriodicTimer::starting_at(Duration::from_millis(2), 10 * MS);
        let a = t.advance(10 * MS + 30_000);
        let b = t.advance(12 * MS + 10_000);
        assert_eq!((a.cycle, a.lateness_ns, a.missed), (0, 30_000, 0));
        assert_eq!(
            (b.cycle, b.deadline_ns, b.lateness_ns),
            (1, 12 * MS, 10_000)
        );
        assert_eq!(t.overruns(), 0);
    }

    #[test]
    fn a_late_wakeup_skips_missed_cycles_instead_of_bursting() {
        let mut t = PeriodicTimer::starting_at(Duration::from_millis(2), 10 * MS);
        t.advance(10 * MS);
        // Woke 5.5 ms after the 12 ms deadline: cycles 1 and 2 (12 and 14 ms) never run; this
        // wake-up runs as cycle 3, the 16 ms slot.
        let late = t.advance(17 * MS + 500_000);
        assert_eq!(late.missed, 2);
        assert_eq!(late.cycle, 3);
        assert!(late.stalled());
        // Lateness counts from the deadline that was missed, all of the stall.
        assert_eq!(late.deadline_ns, 12 * MS);
        assert_eq!(late.lateness_ns, 5_500_000);
        assert_eq!(t.overruns(), 1);
        let next = t.advance(18 * MS);
        assert_eq!((next.cycle, next.deadline_ns, next.missed), (4, 18 * MS, 0));
        assert!(!next.stalled());
    }

    #[test]
    fn a_60_ms_stall_reports_60_ms_and_its_periods() {
        // The incident of issue 9: a 60 ms stall at 500 Hz showed as 1.8 ms of lateness.
        let mut t = PeriodicTimer::starting_at(Duration::from_millis(2), 10 * MS);
        t.advance(10 * MS);
        let late = t.advance(12 * MS + 60 * MS);
        assert_eq!(late.lateness_ns, 60 * MS);
        assert_eq!(late.missed, 30);
        assert_eq!(late.cycle, 31);
        // Still on the grid: the next deadline is one period after the slot this cycle took.
        let next = t.advance(74 * MS);
        assert_eq!((next.cycle, next.lateness_ns, next.missed), (32, 0, 0));
    }

    #[test]
    fn a_wakeup_late_by_less_than_a_period_is_not_a_stall() {
        let mut t = PeriodicTimer::starting_at(Duration::from_millis(2), 10 * MS);
        let tick = t.advance(10 * MS + 1_999_999);
        assert_eq!((tick.missed, tick.lateness_ns), (0, 1_999_999));
        assert!(!tick.stalled());
        assert_eq!(t.overruns(), 0);
    }

    #[test]
    fn the_timer_really_waits_for_absolute_deadlines() {
        let mut t = PeriodicTimer::new(Duration::from_millis(1));
        let start = monotonic_ns();
        for _ in 0..5 {
            t.wait();
        }
        // Five deadlines one period apart cannot pass in less than five periods.
        assert!(monotonic_ns() - start >= 5 * MS);
    }

    #[test]
    fn histogram_percentiles_follow_the_recorded_values() {
        let mut h = DurationHistogram::new();
        for v in 1..=1000u64 {
            h.record(v * 1000);
        }
        let p = h.percentiles();
        assert_eq!(p.count, 1000);
        assert!((499_000..=501_000).contains(&p.p50_ns), "{p:?}");
        assert!((989_000..=991_000).contains(&p.p99_ns), "{p:?}");
        assert!(p.max_ns >= 999_000 && p.max_ns <= 1_001_000, "{p:?}");
    }

    #[test]
    fn refused_privileges_are_warnings_not_failures() {
        // Priority 0 is invalid for SCHED_FIFO: always refused, whoever runs the test.
        let grant = acquire_realtime(RtRequest {
            fifo_priority: Some(0),
            lock_memory: false,
        });
        assert_eq!(grant.fifo_priority, None);
        assert_eq!(grant.warnings.len(), 1);
        assert!(
            grant.warnings[0].contains("SCHED_FIFO"),
            "{:?}",
            grant.warnings
        );
    }
}
