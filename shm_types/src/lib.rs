//! Every message the Agile-PF process set exchanges over iceoryx2 shared memory, and the one
//! place where service names and quality-of-service settings are defined.
//!
//! What this crate is for:
//! - the wire layout of each message (`#[repr(C)]`, `ZeroCopySend`, an explicit type name,
//!   a compile-time size check), all sharing one [`Header`] with the stamps latency is computed
//!   from: sequence number, the monotonic time the data was *sampled*, the time it was
//!   *published*, the publisher id and the [`LAYOUT_VERSION`];
//! - [`Bus`]: one function per service ([`Bus::imu`], [`Bus::joint_state`], ...) that opens or
//!   creates it with its QoS, so no two processes can disagree on a setting. A process built
//!   with another layout version is refused with [`BusError::LayoutMismatch`].
//!
//! What it must never do: allocate or block on the publish/receive path, or know anything about
//! the services that use it (it sits at the bottom of the dependency graph).
//!
//! ```no_run
//! use shm_types::{Bus, JointState, monotonic_ns};
//!
//! let bus = Bus::from_env("sensing")?;
//! let mut publisher = bus.joint_state()?.publisher(shm_types::PublisherId::MOTOR_BUS)?;
//! let sampled = monotonic_ns();
//! publisher.publish(JointState::default(), sampled)?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod arrival;
pub mod background;
mod bus;
mod error;
mod messages;
pub mod place;
pub mod trust;

pub use arrival::{ArrivalListener, ArrivalNotifier};
pub use background::Background;
pub use bus::{Bus, BusError, PubSub, PublishError, Publisher, Rejected, Subscriber};
pub use messages::*;
pub use place::BusPlace;
pub use trust::{PeerWatch, Peers};

/// Layout version of every message in this crate. Bump it on any change to a message's fields,
/// their order or their meaning: processes with different versions refuse to connect.
pub const LAYOUT_VERSION: u32 = 13;

/// Number of actuated joints. Every array of six in this crate is in the robot profile's joint
/// order (`robots::RobotProfile::joints`, `rt/robots/*.toml`): the names are the profile's,
/// not the wire's.
pub const JOINT_COUNT: usize = 6;

/// The project's one time base: `CLOCK_MONOTONIC` in nanoseconds (from `apf-clock`). Every
/// stamp in every header is on this clock, so stamps from different processes on one machine
/// compare directly.
pub use apf_clock::monotonic_ns;

/// How far a stamp may lie ahead of the reader's clock and still be believed: a sample
/// published just after the reader took its `now` (the same clock, read a little later), 1 ms.
pub const FUTURE_STAMP_TOLERANCE_NS: u64 = 1_000_000;

/// The age at `now_ns` of something stamped `stamp_ns` on [`monotonic_ns`]'s clock, or `None`
/// when the stamp lies further in the future than [`FUTURE_STAMP_TOLERANCE_NS`]: such a sample
/// is invalid, never young (an age clamped at 0 would keep a stale-input watchdog quiet for as
/// long as the false stamp is ahead). A stamp within the tolerance ahead reads as age 0.
///
/// ```
/// use shm_types::stamp_age_ns;
/// assert_eq!(stamp_age_ns(10_000_000, 4_000_000), Some(6_000_000));
/// assert_eq!(stamp_age_ns(10_000_000, 10_500_000), Some(0));
/// assert_eq!(stamp_age_ns(10_000_000, 3_600_000_000_000), None);
/// ```
pub fn stamp_age_ns(now_ns: u64, stamp_ns: u64) -> Option<u64> {
    if stamp_ns > now_ns.saturating_add(FUTURE_STAMP_TOLERANCE_NS) {
        None
    } else {
        Some(now_ns.saturating_sub(stamp_ns))
    }
}

/// Whether something stamped `stamp_ns` is at most `max_age_ns` old at `now_ns`
/// ([`stamp_age_ns`]: a stamp from the future is never fresh).
pub fn stamp_fresh(now_ns: u64, stamp_ns: u64, max_age_ns: u64) -> bool {
    stamp_age_ns(now_ns, stamp_ns).is_some_and(|age| age <= max_age_ns)
}

/// Writes `s` into a fixed, NUL-padded byte array (truncating at a char boundary).
pub fn fixed_str<const N: usize>(s: &str) -> [u8; N] {
    let mut out = [0u8; N];
    let mut end = s.len().min(N);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    out[..end].copy_from_slice(&s.as_bytes()[..end]);
    out
}

/// Reads a NUL-padded byte array written by [`fixed_str`].
pub fn str_from_fixed(bytes: &[u8]) -> &str {
    let end = bytes.iter().position(|b| *b == 0).unwrap_or(bytes.len());
    match std::str::from_utf8(&bytes[..end]) {
        Ok(s) => s,
        Err(e) => std::str::from_utf8(&bytes[..e.valid_up_to()]).unwrap_or(""),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_strings_round_trip_and_truncate_at_char_boundaries() {
        let a: [u8; 8] = fixed_str("inference");
        assert_eq!(str_from_fixed(&a), "inferenc");
        let b: [u8; 4] = fixed_str("aé");
        assert_eq!(str_from_fixed(&b), "aé");
        let c: [u8; 2] = fixed_str("aé");
        assert_eq!(str_from_fixed(&c), "a");
    }

    #[test]
    fn monotonic_clock_does_not_go_back() {
        let a = monotonic_ns();
        let b = monotonic_ns();
        assert!(b >= a);
    }
}
