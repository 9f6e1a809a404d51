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

/// The deadline grid of a tick source this code does not own (dora's timer, copper's rate
/// limiter): first deadline one period after the first tick seen, then `k·period`, a tick later
/// than whole periods skipping them as both runtimes skip them. Lateness is measured against it
/// on the clock the runtime schedules by.
#[derive(Debug, Default)]
pub struct Grid {
    next_ns: u64,
    /// Deadlines skipped.
    pub missed: u64,
}

impl Grid {
    /// A tick seen at `now_ns`: its lateness, ns; `None` for the first tick (it sets the grid).
    pub fn tick(&mut self, now_ns: u64, period_ns: u64) -> Option<u64> {
        if self.next_ns == 0 {
            self.next_ns = now_ns + period_ns;
            return None;
        }
        let late = now_ns.saturating_sub(self.next_ns);
        let skipped = late / period_ns;
        self.missed += skipped;
        self.next_ns += (skipped + 1) * period_ns;
        Some(late)
    }
}

#[cfg(test)]
mod tests {
    use super::Grid;

    #[test]
    fn the_grid_keeps_its_phase_and_counts_skipped_deadlines() {
        let mut g = Grid::default();
        assert_eq!(g.tick(1_000, 100), None);
        assert_eq!(g.tick(1_105, 100), Some(5));
        assert_eq!(g.tick(1_200, 100), Some(0));
        // 250 µs past the 1300 deadline: this tick serves one of 1300, 1400, 1500, two are
        // skipped, the next deadline is 1600.
        assert_eq!(g.tick(1_550, 100), Some(250));
        assert_eq!(g.missed, 2);
        assert_eq!(g.tick(1_590, 100), Some(0));
    }
}
