//! Time on `CLOCK_MONOTONIC` and an absolute-deadline sleep, for the implementations that
//! bring no periodic loop of their own.

pub use apf_clock::monotonic_ns;

/// Sleeps until `deadline_ns` on `CLOCK_MONOTONIC` (absolute, so lateness does not add up).
pub fn sleep_until(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: valid timespec; a null remainder is allowed with TIMER_ABSTIME.
    while unsafe {
        libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            std::ptr::null_mut(),
        )
    } == libc::EINTR
    {}
}

/// A 500 Hz tick source on absolute deadlines: `start + k·period`; a wake-up later than whole
/// periods skips them and counts them as missed.
#[derive(Debug)]
pub struct Ticker {
    next_ns: u64,
    period_ns: u64,
    /// Deadlines skipped.
    pub missed: u64,
}

impl Ticker {
    /// First deadline one period from now.
    pub fn new(period_ns: u64) -> Ticker {
        Ticker {
            next_ns: monotonic_ns() + period_ns,
            period_ns,
            missed: 0,
        }
    }

    /// Sleeps to the next deadline; returns the wake-up's lateness, ns.
    pub fn wait(&mut self) -> u64 {
        sleep_until(self.next_ns);
        let now = monotonic_ns();
        let late = now.saturating_sub(self.next_ns);
        let skipped = late / self.period_ns;
        self.missed += skipped;
        self.next_ns += (skipped + 1) * self.period_ns;
        late
    }
}
