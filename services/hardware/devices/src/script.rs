//! The engine of the scripted fakes ([`crate::imu::ScriptedImu`],
//! [`crate::joint_bus::ScriptedJointBus`], [`crate::can_mit::ScriptedMotorBus`],
//! [`crate::joystick::ScriptedJoystick`]), embedded-hal-mock style: a fake plays a script of
//! steps, one driver call at a time. What every fake does the same way is here, once: a call
//! past the end of the script panics naming the fake and the call; a `Disconnect` step makes
//! this call and every later one fail; dropping a fake with steps left panics unless
//! [`Script::done`] was called (or the test is already panicking); the link counters a fake
//! reports. A fake only says what each of its steps does to a call.
//!
//! Built for tests only: with `cfg(test)` inside this crate, with the `test-support` feature
//! for other crates' tests (`devices = { ..., features = ["test-support"] }` in their
//! dev-dependencies).

use crate::link::LinkStats;
use std::collections::VecDeque;

/// A step of a script.
pub trait Step: core::fmt::Debug {
    /// Whether the step is the device going away.
    fn is_disconnect(&self) -> bool;
}

/// What a step did to the call that played it.
#[derive(Debug)]
pub enum Play<T, E> {
    /// The call returns this.
    Return(Result<T, E>),
    /// The step was consumed without ending the call (a corrupt frame, garbage): play the
    /// next one.
    Skip,
}

/// A script being played: the steps left, the link counters, and whether the device is gone.
#[derive(Debug)]
pub struct Script<S: Step> {
    fake: &'static str,
    steps: VecDeque<S>,
    stats: LinkStats,
    disconnected: bool,
    done_called: bool,
}

impl<S: Step> Script<S> {
    /// The script of the fake named `fake` (for panic messages).
    pub fn new(fake: &'static str, steps: impl IntoIterator<Item = S>) -> Self {
        Script {
            fake,
            steps: steps.into_iter().collect(),
            stats: LinkStats::default(),
            disconnected: false,
            done_called: false,
        }
    }

    /// The link counters the steps played so far added up to.
    pub fn stats(&self) -> LinkStats {
        self.stats
    }

    /// Whether a `Disconnect` step was played (every call fails from then on).
    pub fn disconnected(&self) -> bool {
        self.disconnected
    }

    /// Asserts that the whole script was played.
    pub fn done(&mut self) {
        self.done_called = true;
        assert!(
            self.steps.is_empty(),
            "{}: {} step(s) not played: {:?}",
            self.fake,
            self.steps.len(),
            self.steps
        );
    }

    /// One driver call named `call`: fails with `gone()` once the device disconnected;
    /// otherwise plays steps through `play` until one returns. A `Disconnect` step
    /// disconnects and fails this call. Panics when the script ends first.
    pub fn call<T, E>(
        &mut self,
        call: &str,
        gone: impl Fn() -> E,
        mut play: impl FnMut(S, &mut LinkStats) -> Play<T, E>,
    ) -> Result<T, E> {
        if self.disconnected {
            return Err(gone());
        }
        loop {
            let Some(step) = self.steps.pop_front() else {
                panic!("{}: {call} called after the script ended", self.fake);
            };
            if step.is_disconnect() {
                self.disconnected = true;
                return Err(gone());
            }
            if let Play::Return(r) = play(step, &mut self.stats) {
                return r;
            }
        }
    }
}

impl<S: Step> Drop for Script<S> {
    fn drop(&mut self) {
        if !std::thread::panicking() && !self.done_called {
            assert!(
                self.steps.is_empty(),
                "{} dropped with steps left: {:?}",
                self.fake,
                self.steps
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq)]
    enum S {
        Value(u32),
        Noise,
        Gone,
    }
    impl Step for S {
        fn is_disconnect(&self) -> bool {
            *self == S::Gone
        }
    }

    fn read(s: &mut Script<S>) -> Result<u32, &'static str> {
        s.call(
            "read",
            || "gone",
            |step, stats| match step {
                S::Value(v) => {
                    stats.frames += 1;
                    Play::Return(Ok(v))
                }
                S::Noise => {
                    stats.crc_errors += 1;
                    Play::Skip
                }
                S::Gone => unreachable!(),
            },
        )
    }

    #[test]
    fn steps_play_in_order_skips_count_and_a_disconnect_is_for_good() {
        let mut s = Script::new("Fake", [S::Noise, S::Value(7), S::Gone]);
        assert_eq!(read(&mut s), Ok(7));
        assert_eq!((s.stats().frames, s.stats().crc_errors), (1, 1));
        assert_eq!(read(&mut s), Err("gone"));
        assert_eq!(read(&mut s), Err("gone"), "still gone, no step needed");
        s.done();
    }

    #[test]
    #[should_panic(expected = "Fake: read called after the script ended")]
    fn a_call_past_the_end_panics_naming_the_fake_and_the_call() {
        let mut s = Script::new("Fake", [S::Value(1)]);
        let _ = read(&mut s);
        let _ = read(&mut s);
    }

    #[test]
    #[should_panic(expected = "Fake dropped with steps left")]
    fn steps_left_at_drop_panic() {
        let _s = Script::new("Fake", [S::Value(1)]);
    }

    #[test]
    #[should_panic(expected = "Fake: 1 step(s) not played")]
    fn done_checks_the_script_was_played() {
        Script::new("Fake", [S::Value(1)]).done();
    }
}
