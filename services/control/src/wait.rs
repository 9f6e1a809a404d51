//! The policy tick waits, a bounded time, for the action of its step.
//!
//! The tick lock ([`crate::lock`]) places a tick `lead` after the IMU sample that starts a
//! policy step, `lead` covering the 99th percentile of the measured sample → action cost. The
//! other percent of actions (a step preempted on the shared core, a sample held up on its way)
//! would be published just after that tick and wait a whole control period for the next one:
//! on the simulated set that was the action delay's p99 (1.7–2.0 ms against a p50 of 0.25 ms).
//! So the tick on which a step's action is *due* and not yet there waits for it, for at most
//! `action_wait_us`, asleep on the actions' arrival signal (`shm_types::arrival`, raised by
//! inference after each publish) and reading the topic when woken, or every [`RECHECK_NS`]
//! without a signal; the wait ends on the action or at that bound, and the tick goes on with
//! what it has (the action then goes out on the next tick, as before). Polling instead, as
//! this wait first did every 10 µs, held the pseudo-terminal worker off the control core
//! while it carried the very IMU frame the action needed (traced: that frame came about a
//! millisecond late).
//!
//! An action is due `period` after the sample of the last one, `period` being the median of
//! the last [`PERIOD_WINDOW`] intervals between the samples of successive actions (the
//! policy's own rate, whatever it is: a skipped step does not double it, and a sample that
//! came late, which makes one interval long and the next short, does not move it; with the
//! least interval it did, and the tick before the right one waited in vain). A tick waits once
//! per action at most, from [`EARLY_FRACTION`] of a control period before the due time on (a
//! sample stamped a little late moves the due time after the locked tick), so a policy that
//! stops costs one bounded wait, not one a tick. The wait sleeps, never spins: the control
//! core is shared with the kernel's workers (the ones that carry the serial ports' bytes),
//! and a spinning FIFO thread would hold them off.
//!
//! The tick's wake-up is not moved, so the jitter (its lateness) does not change; the
//! waiting shows in `tick_to_write` and in its own stage, `action_wait`. Nothing here
//! allocates.

/// How long the waiting tick sleeps between two reads of the action topic when it has no
/// arrival signal to sleep on (a stage on a mock clock), ns.
pub const POLL_NS: u64 = 10_000;
/// With the arrival signal: the longest sleep before the topic is read again though no
/// signal came, ns.
pub const RECHECK_NS: u64 = 200_000;
/// Intervals between successive actions' samples that give the policy's period.
pub const PERIOD_WINDOW: usize = 5;
/// How long before an action is due the tick already waits for it, in control periods.
pub const EARLY_FRACTION: f64 = 0.25;

/// What the waits came to.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WaitCounts {
    /// Ticks that waited.
    pub waits: u64,
    /// Waits that ended on the action.
    pub found: u64,
    /// Waits that ended at the bound without it.
    pub timeouts: u64,
}

/// When the tick waits for an action, and for how long.
#[derive(Debug, Clone)]
pub struct ActionWait {
    max_wait_ns: u64,
    early_ns: u64,
    /// The newest action taken: policy, sequence number, sample stamp.
    last: Option<(u32, u64, u64)>,
    intervals: [u64; PERIOD_WINDOW],
    n_intervals: usize,
    /// The sequence number of the action after which the tick already waited.
    waited_after: Option<(u32, u64)>,
    counts: WaitCounts,
}

impl ActionWait {
    /// Waits of at most `max_wait_ns` (0: never wait) on a control grid of `period_ns`.
    pub fn new(max_wait_ns: u64, period_ns: u64) -> ActionWait {
        ActionWait {
            max_wait_ns,
            early_ns: (period_ns as f64 * EARLY_FRACTION) as u64,
            last: None,
            intervals: [0; PERIOD_WINDOW],
            n_intervals: 0,
            waited_after: None,
            counts: WaitCounts::default(),
        }
    }

    /// The counts so far.
    pub fn counts(&self) -> WaitCounts {
        self.counts
    }

    /// The policy's period as measured, ns (`None` before two actions of one policy): the
    /// median of the recent intervals (the lower middle of an even count).
    pub fn policy_period_ns(&self) -> Option<u64> {
        let n = self.n_intervals.min(PERIOD_WINDOW);
        if n == 0 {
            return None;
        }
        let mut recent = self.intervals;
        let (_, median, _) = recent[..n].select_nth_unstable((n - 1) / 2);
        Some(*median)
    }

    /// Control took an action of `policy_id` with sequence number `seq`, whose observation's
    /// sample arrived at `sample_ns`.
    pub fn took(&mut self, policy_id: u32, seq: u64, sample_ns: u64) {
        match self.last {
            Some((p, s, t)) if p == policy_id => {
                if seq <= s {
                    // Not newer than the last: nothing to learn from it.
                    return;
                }
                if sample_ns > t {
                    self.intervals[self.n_intervals % PERIOD_WINDOW] = sample_ns - t;
                    self.n_intervals += 1;
                }
            }
            // Another policy (a swap): its rate is measured afresh.
            _ => self.n_intervals = 0,
        }
        self.last = Some((policy_id, seq, sample_ns));
    }

    /// The tick at `now_ns` found no new action: until when it waits for one (`None`: not
    /// now). Each action is waited for once.
    pub fn due(&mut self, now_ns: u64) -> Option<u64> {
        if self.max_wait_ns == 0 {
            return None;
        }
        let (policy_id, seq, sample_ns) = self.last?;
        let period = self.policy_period_ns()?;
        if self.waited_after == Some((policy_id, seq)) {
            return None;
        }
        let due = sample_ns + period;
        if now_ns + self.early_ns < due {
            return None;
        }
        // Long past due (the policy stopped, or the grid is far from it): no wait.
        if now_ns > due + period / 2 {
            return None;
        }
        self.waited_after = Some((policy_id, seq));
        self.counts.waits += 1;
        Some(now_ns + self.max_wait_ns)
    }

    /// The wait that [`ActionWait::due`] started ended, with the action or without.
    pub fn ended(&mut self, found: bool) {
        if found {
            self.counts.found += 1;
        } else {
            self.counts.timeouts += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const US: u64 = 1_000;

    /// Actions of one policy every 20 ms, sampled at `k·20 ms + 0.3 ms`.
    fn flowing(w: &mut ActionWait, n: u64) {
        for k in 0..n {
            w.took(7, k + 1, k * 20 * MS + 300 * US);
        }
    }

    #[test]
    fn the_tick_after_the_next_sample_waits_once_and_the_others_not() {
        let mut w = ActionWait::new(500 * US, 2 * MS);
        flowing(&mut w, 3);
        assert_eq!(w.policy_period_ns(), Some(20 * MS));
        // The next sample is due at 60.3 ms; the ticks before it do not wait.
        assert_eq!(w.due(58 * MS + 500 * US), None);
        // The locked tick, 0.2 ms after it, waits 0.5 ms at most.
        let now = 60 * MS + 500 * US;
        assert_eq!(w.due(now), Some(now + 500 * US));
        w.ended(true);
        // Once per action: the next tick without it does not wait again.
        assert_eq!(w.due(62 * MS + 500 * US), None);
        // The next action re-arms it.
        w.took(7, 4, 60 * MS + 300 * US);
        assert_eq!(w.due(80 * MS + 500 * US), Some(81 * MS));
        w.ended(false);
        assert_eq!(
            w.counts(),
            WaitCounts {
                waits: 2,
                found: 1,
                timeouts: 1
            }
        );
    }

    #[test]
    fn a_sample_stamped_late_still_leaves_the_locked_tick_waiting() {
        let mut w = ActionWait::new(500 * US, 2 * MS);
        flowing(&mut w, 2);
        // The last action's sample came 0.4 ms late: due at 60.7 ms, the tick at 60.5 ms
        // is within a quarter period before it.
        w.took(7, 3, 40 * MS + 700 * US);
        assert_eq!(w.policy_period_ns(), Some(20 * MS));
        assert!(w.due(60 * MS + 500 * US).is_some());
    }

    #[test]
    fn a_stopped_policy_costs_one_wait_and_long_past_due_none() {
        let mut w = ActionWait::new(500 * US, 2 * MS);
        flowing(&mut w, 3);
        let waits: usize = (0..50)
            .filter(|k| w.due(60 * MS + k * 2 * MS + 500 * US).is_some())
            .count();
        assert_eq!(waits, 1);
        let mut w = ActionWait::new(500 * US, 2 * MS);
        flowing(&mut w, 3);
        assert_eq!(w.due(75 * MS), None, "half a policy period past due");
    }

    #[test]
    fn the_period_is_the_median_recent_interval_and_a_swap_measures_afresh() {
        let mut w = ActionWait::new(500 * US, 2 * MS);
        flowing(&mut w, 4);
        // A skipped step: 40 ms between two actions does not make the period 40 ms.
        w.took(7, 6, 100 * MS + 300 * US);
        assert_eq!(w.policy_period_ns(), Some(20 * MS));
        // A sample 1.3 ms late (one interval 21.3 ms, the next 18.7 ms) does not move it,
        // so the tick 2 ms before the next step's does not wait.
        w.took(7, 7, 121_600 * US);
        w.took(7, 8, 140_300 * US);
        assert_eq!(w.policy_period_ns(), Some(20 * MS));
        assert_eq!(w.due(158_500 * US), None);
        assert!(w.due(160_500 * US).is_some());
        // Another policy: no period until two of its actions.
        w.took(9, 1, 200 * MS);
        assert_eq!(w.policy_period_ns(), None);
        assert_eq!(w.due(220 * MS + 200 * US), None);
        w.took(9, 2, 210 * MS);
        assert_eq!(w.policy_period_ns(), Some(10 * MS));
    }

    #[test]
    fn off_never_waits() {
        let mut w = ActionWait::new(0, 2 * MS);
        flowing(&mut w, 3);
        assert_eq!(w.due(60 * MS + 500 * US), None);
    }
}
