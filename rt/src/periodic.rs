//! A periodic loop on absolute deadlines.
//!
//! Deadlines are `start + k·period`, never "now + period", so lateness does not accumulate.
//! When a wake-up comes so late that whole periods passed, those ticks are counted as missed
//! and the loop realigns to the next deadline still ahead, keeping its phase.
//!
//! Each miss is put down to one of two causes ([`MissCause`]): an **overrun** (the previous
//! tick's own work, or something it blocked on, ran past the work budget, by default the
//! period) or a **late wake-up** (the work was inside its budget: the thread was woken or run
//! late by the scheduler or the host). The loop judges by the [`WorkCost`] the caller reports for each
//! tick ([`PeriodicLoop::report_work`]; [`crate::thread::WorkMeter`] measures it); without a
//! report it takes the wall time from the wake-up to the next `wait_next` as the work, which
//! puts preemption down as an overrun.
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
    /// Whose fault the `missed` deadlines were (`None` when none was missed).
    pub cause: Option<MissCause>,
}

/// Why deadlines were missed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MissCause {
    /// The previous tick's own work (CPU time, or time it chose to block) passed the work
    /// budget: ours to fix.
    Overrun,
    /// The previous tick's own work was inside the work budget: the time went to a late
    /// wake-up or to preemption (another thread, the hypervisor), not to the tick.
    LateWakeup,
}

/// What one tick's work cost, from its wake-up to its end.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WorkCost {
    /// Wall time from the wake-up to the end of the work.
    pub wall_ns: u64,
    /// CPU time the thread used in it.
    pub cpu_ns: u64,
    /// The thread gave up the CPU of its own accord during the work (a blocking call, a
    /// lock, a page fault waiting for I/O, a stop signal): the whole wall time is then the
    /// tick's, since nothing tells waiting on a call from waiting for the CPU afterwards.
    pub blocked: bool,
}

impl WorkCost {
    /// The part of the wall time that was the tick's own: all of it when the thread
    /// blocked, else its CPU time (preemption by others is not the tick's).
    pub fn own_ns(&self) -> u64 {
        if self.blocked {
            self.wall_ns
        } else {
            self.cpu_ns.min(self.wall_ns)
        }
    }
}

/// A loop that wakes every `period_ns` on absolute deadlines.
#[derive(Debug)]
pub struct PeriodicLoop<C: Clock> {
    clock: C,
    period_ns: u64,
    start_ns: u64,
    next_index: u64,
    overrun_misses: u64,
    late_wakeup_misses: u64,
    ticks: u64,
    spin_ns: u64,
    work_budget_ns: u64,
    last_woke_ns: Option<u64>,
    reported: Option<WorkCost>,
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
            overrun_misses: 0,
            late_wakeup_misses: 0,
            ticks: 0,
            spin_ns: 0,
            work_budget_ns: period_ns,
            last_woke_ns: None,
            reported: None,
        }
    }

    /// Sets the work budget: a miss after a tick whose own work took longer is an
    /// [`MissCause::Overrun`], after a shorter one a [`MissCause::LateWakeup`]. The default
    /// is the period: an overrun is a tick whose own work alone ran past the next deadline.
    ///
    /// A thread's CPU time is not all its own work: without `CONFIG_IRQ_TIME_ACCOUNTING` the
    /// interrupts and soft interrupts that land while it runs are charged to it, and on a
    /// virtual machine so is the host's handling of the exits its system calls cause. On this
    /// project's 2-core test VM a fixed 150 µs compute loop at 500 Hz read up to 676 µs of
    /// CPU while an `apf up` set ran beside it, and control's costliest tick read 1.3–1.5 ms
    /// of CPU inside a 50 µs serial write. A budget of half the period counted such ticks,
    /// followed by a late wake-up, as overruns; one of the period does not, and still counts
    /// every tick whose work took the whole period.
    pub fn with_work_budget_ns(mut self, budget_ns: u64) -> PeriodicLoop<C> {
        self.work_budget_ns = budget_ns;
        self
    }

    /// The work budget ([`PeriodicLoop::with_work_budget_ns`]).
    pub fn work_budget_ns(&self) -> u64 {
        self.work_budget_ns
    }

    /// Reports what the tick just run cost; the next [`PeriodicLoop::wait_next`] judges a
    /// miss by it. Call once per tick, after its work.
    pub fn report_work(&mut self, cost: WorkCost) {
        self.reported = Some(cost);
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

    /// Moves every deadline from the next one on by `delta_ns` (negative: earlier), keeping
    /// the period: a phase-locked loop's correction. The next interval becomes
    /// `period + delta_ns`; a deadline moved into the past runs at once, so keep the steps
    /// small beside the time left to the next deadline. Panics unless `|delta_ns|` is below
    /// half the period.
    pub fn shift_ns(&mut self, delta_ns: i64) {
        assert!(
            delta_ns.unsigned_abs() < self.period_ns / 2,
            "a shift of {delta_ns} ns needs a period above twice it ({} ns)",
            self.period_ns
        );
        self.start_ns = self.start_ns.saturating_add_signed(delta_ns);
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
        let mut cause = None;
        if now > deadline {
            // Deadlines in (deadline, now] are passed as well: skip all but the newest.
            let behind = (now - deadline) / self.period_ns;
            missed = behind;
            self.next_index += behind;
            deadline = self.next_deadline_ns();
            if behind > 0 {
                let own = match (self.reported, self.last_woke_ns) {
                    (Some(c), _) => c.own_ns(),
                    (None, Some(w)) => now.saturating_sub(w),
                    (None, None) => 0,
                };
                let c = if own > self.work_budget_ns {
                    self.overrun_misses += behind;
                    MissCause::Overrun
                } else {
                    self.late_wakeup_misses += behind;
                    MissCause::LateWakeup
                };
                cause = Some(c);
            }
        } else if self.spin_ns == 0 {
            self.clock.sleep_until(deadline);
        } else {
            self.clock
                .sleep_until(deadline.saturating_sub(self.spin_ns));
            spun = deadline.saturating_sub(self.clock.now_ns());
            self.clock.spin_until(deadline);
        }
        let woke = self.clock.now_ns();
        self.last_woke_ns = Some(woke);
        self.reported = None;
        self.ticks += 1;
        let tick = Tick {
            index: self.next_index,
            deadline_ns: deadline,
            woke_ns: woke,
            lateness_ns: woke.saturating_sub(deadline),
            missed,
            spun_ns: spun,
            cause,
        };
        self.next_index += 1;
        tick
    }

    /// Deadlines missed so far, whatever the cause.
    pub fn missed(&self) -> u64 {
        self.overrun_misses + self.late_wakeup_misses
    }

    /// Deadlines missed so far because a tick's own work ran past the work budget.
    pub fn overrun_misses(&self) -> u64 {
        self.overrun_misses
    }

    /// Deadlines missed so far with the tick's own work inside its budget (late wake-ups).
    pub fn late_wakeup_misses(&self) -> u64 {
        self.late_wakeup_misses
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
        assert_eq!(lp.missed(), 0);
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
        // No work reported: the wall time since the wake-up (7.5 ms) was the work.
        assert_eq!(t.cause, Some(MissCause::Overrun));
        let t = lp.wait_next();
        assert_eq!(t.deadline_ns, 10_000_000);
        assert_eq!(t.missed, 0);
        assert_eq!(t.cause, None);
        assert_eq!(lp.missed(), 2);
        assert_eq!(lp.overrun_misses(), 2);
        assert_eq!(lp.late_wakeup_misses(), 0);
    }

    #[test]
    fn a_miss_after_work_inside_its_budget_is_a_late_wakeup() {
        let c = MockClock::new(0);
        let mut lp = PeriodicLoop::new(c.clone(), P);
        assert_eq!(lp.work_budget_ns(), P);
        lp.wait_next(); // tick 1 at 2 ms
        // 5.1 ms pass before the next wait, but the thread ran only 1.5 ms of it: it was
        // preempted (never blocked), and its work alone would have made the 4 ms deadline.
        c.advance(5_100_000);
        lp.report_work(WorkCost {
            wall_ns: 5_100_000,
            cpu_ns: 1_500_000,
            blocked: false,
        });
        let t = lp.wait_next();
        assert_eq!(t.missed, 1, "4 ms skipped, 6 ms run late");
        assert_eq!(t.cause, Some(MissCause::LateWakeup));
        assert_eq!((lp.overrun_misses(), lp.late_wakeup_misses()), (0, 1));
        // The sleep itself comes back 4.5 ms late, then 60 µs of work: the next deadline
        // (10 ms) has passed too. Still the host's, not the tick's.
        c.push_lateness(4_500_000);
        let t = lp.wait_next();
        assert_eq!(t.deadline_ns, 8_000_000);
        c.advance(60_000);
        lp.report_work(WorkCost {
            wall_ns: 60_000,
            cpu_ns: 55_000,
            blocked: false,
        });
        let t = lp.wait_next();
        assert_eq!(t.missed, 1);
        assert_eq!(t.cause, Some(MissCause::LateWakeup));
        assert_eq!((lp.overrun_misses(), lp.late_wakeup_misses()), (0, 2));
        assert_eq!(lp.missed(), 2);
    }

    #[test]
    fn a_miss_after_heavy_or_blocking_work_is_an_overrun() {
        let c = MockClock::new(0);
        let mut lp = PeriodicLoop::new(c.clone(), P);
        lp.wait_next();
        // 5 ms of CPU: past the 2 ms budget (the 4 ms deadline is skipped).
        c.advance(5_000_000);
        lp.report_work(WorkCost {
            wall_ns: 5_000_000,
            cpu_ns: 5_000_000,
            blocked: false,
        });
        assert_eq!(lp.wait_next().cause, Some(MissCause::Overrun));
        // 40 µs of CPU, but the tick blocked in a call for 4 ms: ours too.
        c.advance(4_040_000);
        lp.report_work(WorkCost {
            wall_ns: 4_040_000,
            cpu_ns: 40_000,
            blocked: true,
        });
        let t = lp.wait_next();
        assert_eq!(t.cause, Some(MissCause::Overrun));
        assert_eq!(lp.late_wakeup_misses(), 0);
        assert_eq!(lp.overrun_misses(), 1 + t.missed);
        // A report is for one tick only: the next miss without one falls back to wall time.
        c.advance(100_000);
        let t = lp.wait_next();
        assert_eq!(t.missed, 0);
    }

    #[test]
    fn own_work_is_cpu_time_unless_the_thread_blocked() {
        let preempted = WorkCost {
            wall_ns: 900,
            cpu_ns: 100,
            blocked: false,
        };
        assert_eq!(preempted.own_ns(), 100);
        assert_eq!(
            WorkCost {
                blocked: true,
                ..preempted
            }
            .own_ns(),
            900
        );
        // CPU time read at a coarser grain than the wall clock never exceeds it.
        let coarse = WorkCost {
            wall_ns: 90,
            cpu_ns: 1000,
            blocked: false,
        };
        assert_eq!(coarse.own_ns(), 90);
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
        assert_eq!(lp.missed(), 0);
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
        assert_eq!(lp.missed(), 0);
    }

    #[test]
    fn a_shift_moves_every_later_deadline_and_keeps_the_period() {
        let c = MockClock::new(10 * P);
        let mut lp = PeriodicLoop::new(c.clone(), P);
        assert_eq!(lp.wait_next().deadline_ns, 11 * P);
        lp.shift_ns(-30_000);
        lp.shift_ns(10_000);
        let t = lp.wait_next();
        assert_eq!(
            (t.deadline_ns, t.lateness_ns, t.missed),
            (12 * P - 20_000, 0, 0)
        );
        assert_eq!(lp.wait_next().deadline_ns, 13 * P - 20_000);
        lp.shift_ns(5_000);
        assert_eq!(lp.next_deadline_ns(), 14 * P - 15_000);
    }

    #[test]
    #[should_panic(expected = "needs a period above twice it")]
    fn a_shift_of_half_a_period_is_refused() {
        PeriodicLoop::new(MockClock::new(0), P).shift_ns(-(P as i64) / 2);
    }
}
