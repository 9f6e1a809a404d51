//! The Agile-PF runtime's one time base.
//!
//! [`monotonic_ns`] is `CLOCK_MONOTONIC` in nanoseconds: every header stamp, every driver's
//! arrival stamp and every deadline is on it. [`Clock`] is what a periodic loop or a driver
//! takes, so a test can hand it a [`MockClock`] instead of [`MonotonicClock`]. This crate
//! depends on nothing of the project: `shm_types`, `rt` and the `devices` drivers re-export
//! it rather than keeping clocks of their own.
//!
//! ```
//! use apf_clock::{Clock, MockClock};
//!
//! let clock = MockClock::new(0);
//! clock.push_lateness(50);
//! clock.sleep_until(1_000);
//! assert_eq!(clock.now_ns(), 1_050); // woken 50 ns late, as scheduled
//! ```

use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

/// A source of monotonic time that can sleep until an absolute deadline.
pub trait Clock {
    /// Now, in nanoseconds on the clock's time base.
    fn now_ns(&self) -> u64;
    /// Sleeps until `deadline_ns` (absolute). Returns immediately if it has passed.
    fn sleep_until(&self, deadline_ns: u64);
    /// Busy-waits until `deadline_ns` (absolute) without giving up the CPU. Returns
    /// immediately if it has passed.
    fn spin_until(&self, deadline_ns: u64) {
        while self.now_ns() < deadline_ns {
            core::hint::spin_loop();
        }
    }
}

/// The project's one time base: `CLOCK_MONOTONIC` in nanoseconds. Every stamp in every header
/// is on this clock, so stamps from different processes on one machine compare directly.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC is always supported on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// `CLOCK_MONOTONIC`, the time base of every header stamp ([`monotonic_ns`]).
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        monotonic_ns()
    }

    fn sleep_until(&self, deadline_ns: u64) {
        let ts = libc::timespec {
            tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
            tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
        };
        loop {
            // SAFETY: `ts` is a valid timespec; the remainder pointer may be null with
            // TIMER_ABSTIME.
            let rc = unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &ts,
                    std::ptr::null_mut(),
                )
            };
            // EINTR: a signal arrived; the deadline is absolute, so just sleep again.
            if rc != libc::EINTR {
                break;
            }
        }
    }
}

/// A clock that only moves when told to. `sleep_until` jumps to the deadline, plus any
/// lateness scheduled with [`MockClock::push_lateness`] (to simulate a late wake-up).
#[derive(Debug, Clone)]
pub struct MockClock {
    now: Arc<AtomicU64>,
    lateness: Arc<Mutex<std::collections::VecDeque<u64>>>,
}

impl MockClock {
    /// A mock clock starting at `start_ns`.
    pub fn new(start_ns: u64) -> MockClock {
        MockClock {
            now: Arc::new(AtomicU64::new(start_ns)),
            lateness: Arc::new(Mutex::new(Default::default())),
        }
    }

    /// Moves time forward by `dt_ns`.
    pub fn advance(&self, dt_ns: u64) {
        self.now.fetch_add(dt_ns, Ordering::SeqCst);
    }

    /// Sets the time (never backwards).
    pub fn set(&self, t_ns: u64) {
        self.now.fetch_max(t_ns, Ordering::SeqCst);
    }

    /// The next `sleep_until` wakes `late_ns` after its deadline (queued, one per sleep).
    pub fn push_lateness(&self, late_ns: u64) {
        self.lateness
            .lock()
            .expect("mock clock lock poisoned")
            .push_back(late_ns);
    }
}

impl Clock for MockClock {
    fn now_ns(&self) -> u64 {
        self.now.load(Ordering::SeqCst)
    }

    fn sleep_until(&self, deadline_ns: u64) {
        let late = self
            .lateness
            .lock()
            .expect("mock clock lock poisoned")
            .pop_front()
            .unwrap_or(0);
        self.set(deadline_ns.saturating_add(late));
    }

    /// Jumps to the deadline (time only moves when told to, so a real spin would never end).
    fn spin_until(&self, deadline_ns: u64) {
        self.set(deadline_ns);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mock_clock_sleeps_to_the_deadline_plus_scheduled_lateness() {
        let c = MockClock::new(100);
        c.sleep_until(1_000);
        assert_eq!(c.now_ns(), 1_000);
        c.push_lateness(50);
        c.sleep_until(2_000);
        assert_eq!(c.now_ns(), 2_050);
        // A deadline in the past does not move time backwards.
        c.sleep_until(10);
        assert_eq!(c.now_ns(), 2_050);
    }

    #[test]
    fn spinning_reaches_the_deadline_on_both_clocks() {
        let c = MockClock::new(100);
        c.spin_until(1_000);
        assert_eq!(c.now_ns(), 1_000);
        c.spin_until(10);
        assert_eq!(
            c.now_ns(),
            1_000,
            "a passed deadline does not move time backwards"
        );
        let m = MonotonicClock;
        let deadline = m.now_ns() + 200_000;
        m.spin_until(deadline);
        assert!(m.now_ns() >= deadline);
    }

    #[test]
    fn the_monotonic_clock_never_goes_back() {
        let mut last = monotonic_ns();
        assert!(last > 0);
        for _ in 0..1000 {
            let now = MonotonicClock.now_ns();
            assert!(now >= last);
            last = now;
        }
    }

    #[test]
    fn monotonic_clock_sleeps_at_least_until_the_deadline() {
        let c = MonotonicClock;
        let deadline = c.now_ns() + 2_000_000;
        c.sleep_until(deadline);
        assert!(c.now_ns() >= deadline);
    }
}
