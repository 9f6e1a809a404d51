//! Clocks: the real monotonic clock and a mock one for tests (the `apf-clock` crate, the
//! project's one time base, re-exported).

pub use apf_clock::{Clock, MockClock, MonotonicClock, monotonic_ns};
