//! Host time stamps for samples: `CLOCK_MONOTONIC` nanoseconds, the time base every shared-memory
//! header of the project uses, so a driver's arrival stamp compares directly with them.

/// A source of host time stamps. Injected into drivers so tests can use a mock clock.
pub trait Clock {
    /// Nanoseconds on a monotonic clock.
    fn now_ns(&self) -> u64;
}

/// `CLOCK_MONOTONIC`, the project's one time base.
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        monotonic_ns()
    }
}

/// `CLOCK_MONOTONIC` in nanoseconds.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec and CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_clock_never_goes_back() {
        let clock = MonotonicClock;
        let mut last = clock.now_ns();
        assert!(last > 0);
        for _ in 0..1000 {
            let now = clock.now_ns();
            assert!(now >= last);
            last = now;
        }
    }
}
