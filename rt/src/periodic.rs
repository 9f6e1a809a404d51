//! A periodic loop on absolute deadlines.
//!
//! Deadlines are `start + k·period`, never "now + period", so lateness does not accumulate.
//! When a wake-up comes so late that whole periods passed, those ticks are counted as missed
//! (overruns) and the loop realigns to the next deadline still ahead, keeping its phase.
//!
//! Optionally ([`PeriodicLoop::with_spin_ns`]) the loop sleeps only until shortly before each
//! deadline and busy-waits the rest, so the work after the deadline starts on a CPU that is
//! already awake (on a VM, a vCPU woken from a halt runs its first microseconds slowly).

use crate::clock::Clock;

/// What one wake-up looked like.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Tick number, counting missed ticks too (so `index · period` is the tick's phase).
    pub index: u64,
    /// The deadline this wake-up was for.
    pub deadline_ns: u64,
    /// When the thread actually woke.
    pub woke_ns: u64,
    /// `woke_ns - deadline_ns`: the wake-up jitter.
    pub lateness_ns: u64,
    /// Deadlines skipped just before this tick because the loop was too late for them.
    pub missed: u64,
    /// How long the loop busy-waited before the deadline: 0 without spinning, and 0 when the
    /// early sleep itself woke after the deadline (the spin window was too short).
    pub spun_ns: u64,
}

/// A loop that wakes every `period_ns` on absolute deadlines.
#[derive(Debug)]
pub struct PeriodicLoop<C: Clock> {
    clock: C,
    period_ns: u64,
    start_ns: u64,
    next_index: u64,
    overruns: u64,
    ticks: u64,
    spin_ns: u64,
}

impl<C: Clock> PeriodicLoop<C> {
    /// A loop whose first deadline is one period from now.
    pub fn new(clock: C, period_ns: u64) -> PeriodicLoop<C> {
        let start = clock.now_ns();
        PeriodicLoop::starting_at(clock, period_ns, start)
    }

    /// A loop whose deadlines are `start_ns + k·period_ns`, k ≥ 1 (align several processes
    /// to one phase by giving them the same start).
    pub fn starting_at(clock: C, period_ns: u64, start_ns: u64) -> PeriodicLoop<C> {
        assert!(period_ns > 0, "a periodic loop needs a period > 0");
        PeriodicLoop {
            clock,
            period_ns,
            start_ns,
            next_index: 1,
            overruns: 0,
            ticks: 0,
            spin_ns: 0,
        }
    }

    /// Sleeps only until `spin_ns` before each deadline and busy-waits from there to the
    /// deadline, so the tick starts on a warm CPU instead of straight out of
    /// `clock_nanosleep`. Costs `spin_ns / period` of the core; 0 turns it off. Panics unless
    /// `spin_ns` is below the period (start-up only).
    pub fn with_spin_ns(mut self, spin_ns: u64) -> PeriodicLoop<C> {
        assert!(
            spin_ns < self.period_ns,
            "spinning {spin_ns} ns before each deadline needs a period above it ({} ns)",
            self.period_ns
        );
        self.spin_ns = spin_ns;
        self
    }

    /// How long before each deadline the loop stops sleeping and spins (0: it only sleeps).
    pub fn spin_ns(&self) -> u64 {
        self.spin_ns
    }

    /// The period.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The clock.
    pub fn clock(&self) -> &C {
        &self.clock
    }

    /// Deadline of the next tick.
    pub fn next_deadline_ns(&self) -> u64 {
        self.start_ns + self.next_index * self.period_ns
    }

    /// Sleeps until the next deadline (with [`PeriodicLoop::with_spin_ns`]: sleeps until
    /// shortly before it, then spins) and reports the wake-up.
    ///
    /// If the caller arrives after one or more deadlines already passed (its previous tick
    /// overran), the passed deadlines but the newest are counted as missed and the tick runs
    /// at once for the newest passed deadline, so the loop keeps its phase.
    pub fn wait_next(&mut self) -> Tick {
        let now = self.clock.now_ns();
        let mut deadline = self.next_deadline_ns();
        let mut missed = 0;
        let mut spun = 0;
        if now > deadline {
            // Deadlines in (deadline, now] are passed as well: skip all but the newest.
            let behind = (now - deadline) / self.period_ns;
            missed = behind;
            self.next_index += behind;
            deadline = self.next_deadline_ns();
        } else if self.spin_ns == 0 {
            self.clock.sleep_until(deadline);
        } else {
            self.clock
                .sleep_until(deadline.saturating_sub(self.spin_ns));
            spun = deadline.saturating_sub(self.clock.now_ns());
            self.clock.spin_until(deadline);
        }
        let woke = self.clock.now_ns();
        self.overruns += missed;
        self.ticks += 1;
        let tick = Tick {
            index: self.next_index,
            deadline_ns: deadline,
            woke_ns: woke,
            lateness_ns: woke.saturating_sub(deadline),
            missed,
            spun_ns: spun,
        };
        self.next_index += 1;
        tick
    }

    /// Deadlines missed so far.
    pub fn overruns(&self) -> u64 {
        self.overruns
    }

    /// Ticks run so far.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::MockClock;

    const P: u64 = 2_000_000;

    #[test]
    fn on_time_ticks_follow_absolute_deadlines() {
        let c = MockClock::new(10);
        let mut lp = PeriodicLoop::new(c.clone(), P);
        for k in 1..=5 {
            let t = lp.wait_next();
            assert_eq!(t.deadline_ns, 10 + k * P);
            assert_eq!(t.lateness_ns, 0);
            assert_eq!(t.missed, 0);
            // Work that takes less than a period does not shift the phase.
            c.advance(P / 3);
        }
        assert_eq!(lp.overruns(), 0);
        assert_eq!(lp.ticks(), 5);
    }

    #[test]
    fn late_wakeups_are_measured_as_jitter_without_drift() {
        let c = MockClock::new(0);
        let mut lp = PeriodicLoop::new(c.clone(), P);
        c.push_lateness(150_000);
        let t = lp.wait_next();
        assert_eq!(t.lateness_ns, 150_000);
        let t = lp.wait_next();
        assert_eq!(
            t.deadline_ns,
            2 * P,
            "lateness must not push later deadlines"
        );
        assert_eq!(t.lateness_ns, 0);
    }

    #[test]
    fn an_overrun_counts_every_skipped_deadline_and_keeps_the_phase() {
        let c = MockClock::new(0);
        let mut lp = PeriodicLoop::new(c.clone(), P);
        lp.wait_next(); // tick 1 at 2 ms
        // Tick 1's work takes 7.5 ms: deadlines at 4, 6 and 8 ms pass.
        c.advance(7_500_000);
        let t = lp.wait_next();
        assert_eq!(t.missed, 2, "4 ms and 6 ms skipped, 8 ms run late");
        assert_eq!(t.deadline_ns, 8_000_000);
        assert_eq!(t.lateness_ns, 1_500_000);
        assert_eq!(t.index, 4);
        let t = lp.wait_next();
        assert_eq!(t.deadline_ns, 10_000_000);
        assert_eq!(t.missed, 0);
        assert_eq!(lp.overruns(), 2);
    }

    #[test]
    fn spinning_sleeps_short_of_the_deadline_and_spins_the_rest() {
        let c = MockClock::new(0);
        let mut lp = PeriodicLoop::new(c.clone(), P).with_spin_ns(50_000);
        assert_eq!(lp.spin_ns(), 50_000);
        let t = lp.wait_next();
        assert_eq!((t.deadline_ns, t.woke_ns, t.lateness_ns), (P, P, 0));
        assert_eq!(t.spun_ns, 50_000);
        // The early sleep overshoots by 20 µs: 30 µs of spinning are left.
        c.push_lateness(20_000);
        let t = lp.wait_next();
        assert_eq!((t.lateness_ns, t.spun_ns), (0, 30_000));
        // It overshoots past the deadline: no spinning, the lateness shows.
        c.push_lateness(80_000);
        let t = lp.wait_next();
        assert_eq!((t.lateness_ns, t.spun_ns), (30_000, 0));
        assert_eq!(t.deadline_ns, 3 * P, "spinning keeps the phase");
        assert_eq!(lp.overruns(), 0);
    }

    #[test]
    fn without_spinning_nothing_is_spun() {
        let c = MockClock::new(0);
        let mut lp = PeriodicLoop::new(c.clone(), P);
        assert_eq!(lp.wait_next().spun_ns, 0);
    }

    #[test]
    #[should_panic(expected = "needs a period above it")]
    fn a_spin_window_of_a_whole_period_is_refused() {
        let _ = PeriodicLoop::new(MockClock::new(0), P).with_spin_ns(P);
    }

    #[test]
    fn arriving_exactly_on_a_deadline_is_not_an_overrun() {
        let c = MockClock::new(0);
        let mut lp = PeriodicLoop::new(c.clone(), P);
        lp.wait_next();
        c.advance(P);
        let t = lp.wait_next();
        assert_eq!(t.missed, 0);
        assert_eq!(lp.overruns(), 0);
    }
}
