//! When the policy steps: on a fixed grid, or aligned to the control tick that will apply the
//! action, optionally started by the arrival of the sensor sample it needs.
//!
//! Control ticks at multiples of its period on `CLOCK_MONOTONIC`, and the policy's period is a
//! multiple of control's, so the multiples of the policy's period are control ticks: the
//! *target* of a step. The schedules:
//!
//! - [`Schedule::Grid`]: deadlines `k·period + phase_offset` (a fixed phase, the old default:
//!   half-way between two control ticks).
//! - [`Schedule::BeforeTick`]: the step starts `lead` before its target, `lead = margin + the
//!   90th percentile of the last [`COST_WINDOW`] steps` (read, observation, models, publish;
//!   a rare preempted step does not push every later start earlier), or a fixed lead. The action is published a margin before the tick that applies it, and the
//!   observation is built from the samples newest at that moment.
//! - [`Schedule::OnImu`] / [`Schedule::OnJoints`]: as `BeforeTick`, but from `window` before
//!   that start the loop watches for a new IMU sample (or joint state) and starts the step on
//!   its arrival, so the sample's age is its transfer time, not a wait. Without one by the
//!   start, the step runs on time with what there is (counted).
//!
//! A step whose action is published after its target tick was late: control applies it at the
//! next tick (its stale checks unchanged); [`Counters::late_steps`] counts them. A wake-up so
//! late that the target has passed skips to the next target ([`Counters::skipped_targets`]).

use rt::clock::Clock;

/// Steps whose cost sets the adapted lead.
pub const COST_WINDOW: usize = 50;
/// The adapted lead before [`COST_WINDOW`] / 5 steps have been measured, on top of the margin.
pub const INITIAL_COST_NS: u64 = 1_000_000;
/// How often the sample trigger polls while waiting, ns.
pub const POLL_NS: u64 = 20_000;

/// How the policy loop is scheduled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Schedule {
    /// Fixed deadlines `k·period + phase_offset`.
    #[default]
    Grid,
    /// Start `lead` before the control tick that applies the action.
    BeforeTick,
    /// As `before-tick`, started by the arrival of a new IMU sample.
    OnImu,
    /// As `before-tick`, started by the arrival of a new joint state.
    OnJoints,
}

/// The schedule and its parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Timing {
    /// Which schedule.
    pub schedule: Schedule,
    /// [`Schedule::Grid`]'s phase, ns.
    pub phase_offset_ns: u64,
    /// The least time between an action's publication and its target tick, ns (covers the
    /// IPC and control's read).
    pub margin_ns: u64,
    /// A fixed lead, ns (`None`: margin + the recent steps' 90th percentile).
    pub lead_ns: Option<u64>,
    /// How long before the start a sample trigger watches, ns. Keep it shorter than the
    /// trigger's period (2 ms for a 500 Hz IMU), or an older sample can start the step, and
    /// shorter than the control period minus the lead, or the step serves an earlier tick.
    pub window_ns: u64,
}

impl Default for Timing {
    fn default() -> Self {
        Timing {
            schedule: Schedule::Grid,
            phase_offset_ns: 1_000_000,
            margin_ns: 50_000,
            lead_ns: None,
            window_ns: 1_000_000,
        }
    }
}

/// What the scheduler counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct Counters {
    /// Steps whose action was published after its target tick (applied one tick later).
    pub late_steps: u64,
    /// Targets skipped because the loop woke after them.
    pub skipped_targets: u64,
    /// Sample-triggered steps that started on a fresh sample.
    pub triggered: u64,
    /// Sample-triggered steps that started at the deadline without one.
    pub untriggered: u64,
}

/// One wake-up of the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wake {
    /// When the step was due to start (for a trigger: the latest start), ns.
    pub deadline_ns: u64,
    /// How late the loop woke against the time it slept to, ns.
    pub lateness_ns: u64,
    /// The control tick that is to apply this step's action (the grid deadline for
    /// [`Schedule::Grid`]), ns.
    pub target_ns: u64,
}

/// The policy loop's clock.
#[derive(Debug)]
pub struct Scheduler<C: Clock> {
    clock: C,
    timing: Timing,
    period_ns: u64,
    /// The next target tick.
    target_ns: u64,
    costs: [u64; COST_WINDOW],
    n_costs: usize,
    counters: Counters,
}

impl<C: Clock> Scheduler<C> {
    /// A scheduler for a policy of period `period_ns` (a multiple of control's), starting
    /// after `now_ns`.
    pub fn new(clock: C, timing: Timing, period_ns: u64) -> Scheduler<C> {
        let period_ns = period_ns.max(1);
        let now = clock.now_ns();
        let mut s = Scheduler {
            clock,
            timing,
            period_ns,
            target_ns: 0,
            costs: [0; COST_WINDOW],
            n_costs: 0,
            counters: Counters::default(),
        };
        s.target_ns = match timing.schedule {
            Schedule::Grid => {
                let phase = timing.phase_offset_ns % period_ns;
                (now.saturating_sub(phase) / period_ns + 1) * period_ns + phase
            }
            _ => s.first_target_after(now),
        };
        s
    }

    /// The smallest target whose start (window included) is still ahead of `now`.
    fn first_target_after(&self, now: u64) -> u64 {
        let ahead = self.lead_ns() + self.window_ns();
        let k = (now + ahead) / self.period_ns + 1;
        k * self.period_ns
    }

    fn window_ns(&self) -> u64 {
        match self.timing.schedule {
            Schedule::OnImu | Schedule::OnJoints => self.timing.window_ns,
            _ => 0,
        }
    }

    /// What the loop counted.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The timing it runs.
    pub fn timing(&self) -> Timing {
        self.timing
    }

    /// How long before its target a step starts now, ns: the fixed lead, or the margin plus
    /// the 90th percentile of the last [`COST_WINDOW`] steps (half the period at most).
    pub fn lead_ns(&self) -> u64 {
        if let Some(l) = self.timing.lead_ns {
            return l;
        }
        let cost = if self.n_costs < COST_WINDOW / 5 {
            INITIAL_COST_NS
        } else {
            let n = self.n_costs.min(COST_WINDOW);
            let mut recent = self.costs;
            let recent = &mut recent[..n];
            recent.sort_unstable();
            recent[(n * 9 / 10).min(n - 1)]
        };
        (self.timing.margin_ns + cost).min(self.period_ns / 2)
    }

    /// Sleeps until the next step is due. For a sample trigger, `fresh` is polled from the
    /// window's opening on: it reads the trigger's subscription and says whether a new sample
    /// arrived; the step starts on the first `true`.
    pub fn wait(&mut self, mut fresh: impl FnMut() -> bool) -> Wake {
        if self.timing.schedule == Schedule::Grid {
            let deadline = self.target_ns;
            self.clock.sleep_until(deadline);
            let now = self.clock.now_ns();
            let target = self.target_ns;
            // Late by whole periods: those deadlines are gone.
            let behind = now.saturating_sub(deadline) / self.period_ns;
            self.counters.skipped_targets += behind;
            self.target_ns += (behind + 1) * self.period_ns;
            return Wake {
                deadline_ns: deadline,
                lateness_ns: now.saturating_sub(deadline),
                target_ns: target,
            };
        }
        let mut now = self.clock.now_ns();
        let lead = self.lead_ns();
        if self.target_ns.saturating_sub(lead) < now {
            // Woke (or finished the last step) after this target's start: the next one.
            let next = self.first_target_after(now);
            self.counters.skipped_targets += (next - self.target_ns) / self.period_ns;
            self.target_ns = next;
        }
        let target = self.target_ns;
        let start = target - lead;
        let opens = start.saturating_sub(self.window_ns());
        self.clock.sleep_until(opens);
        let woke = self.clock.now_ns();
        let lateness = woke.saturating_sub(opens);
        if self.window_ns() > 0 {
            // Samples that arrived before the window opened are old news.
            fresh();
            let mut triggered = false;
            now = woke;
            while now < start {
                if fresh() {
                    triggered = true;
                    break;
                }
                self.clock.sleep_until((now + POLL_NS).min(start));
                now = self.clock.now_ns();
            }
            if triggered {
                self.counters.triggered += 1;
            } else {
                self.counters.untriggered += 1;
            }
        }
        self.target_ns = target + self.period_ns;
        Wake {
            deadline_ns: start,
            lateness_ns: lateness,
            target_ns: target,
        }
    }

    /// The step that woke at `wake` began at `began_ns` and published at `published_ns`:
    /// its cost feeds the lead; published after its target, it was late.
    pub fn finished(&mut self, wake: &Wake, began_ns: u64, published_ns: u64) {
        self.costs[self.n_costs % COST_WINDOW] = published_ns.saturating_sub(began_ns);
        self.n_costs += 1;
        if self.timing.schedule != Schedule::Grid && published_ns > wake.target_ns {
            self.counters.late_steps += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rt::clock::MockClock;

    fn set(c: &MockClock, t: u64) {
        c.set(t);
    }

    const MS: u64 = 1_000_000;

    fn timing(schedule: Schedule) -> Timing {
        Timing {
            schedule,
            lead_ns: Some(300_000),
            ..Timing::default()
        }
    }

    #[test]
    fn grid_deadlines_keep_their_phase_and_skip_what_passed() {
        let clock = MockClock::new(5 * MS + 3);
        let mut s = Scheduler::new(clock.clone(), Timing::default(), 20 * MS);
        let w = s.wait(|| false);
        assert_eq!(w.deadline_ns, 21 * MS);
        assert_eq!(clock.now_ns(), 21 * MS);
        set(&clock, 85 * MS);
        let w = s.wait(|| false);
        assert_eq!(w.deadline_ns, 41 * MS);
        assert_eq!(w.lateness_ns, 44 * MS);
        assert_eq!(s.counters().skipped_targets, 2);
        assert_eq!(s.wait(|| false).deadline_ns, 101 * MS);
    }

    #[test]
    fn before_tick_starts_a_lead_before_each_policy_tick() {
        let clock = MockClock::new(5 * MS);
        let mut s = Scheduler::new(clock.clone(), timing(Schedule::BeforeTick), 20 * MS);
        let w = s.wait(|| false);
        assert_eq!((w.target_ns, w.deadline_ns), (20 * MS, 20 * MS - 300_000));
        s.finished(&w, w.deadline_ns, w.deadline_ns + 50_000);
        let w = s.wait(|| false);
        assert_eq!(w.target_ns, 40 * MS);
        // Published after its target: late.
        s.finished(&w, w.deadline_ns, 40 * MS + 1);
        assert_eq!(s.counters().late_steps, 1);
        // A step that ran into the next start: that target is skipped.
        set(&clock, 60 * MS - 100_000);
        let w = s.wait(|| false);
        assert_eq!(w.target_ns, 80 * MS);
        assert_eq!(s.counters().skipped_targets, 1);
    }

    #[test]
    fn the_adapted_lead_is_the_margin_plus_the_recent_steps_90th_percentile() {
        let clock = MockClock::new(0);
        let t = Timing {
            schedule: Schedule::BeforeTick,
            ..Timing::default()
        };
        let mut s = Scheduler::new(clock.clone(), t, 20 * MS);
        assert_eq!(s.lead_ns(), t.margin_ns + INITIAL_COST_NS);
        // Two steps in fifty preempted (400 µs): the lead ignores them; ten slow ones
        // (90 µs) set it.
        for k in 0..COST_WINDOW as u64 {
            let w = s.wait(|| false);
            let cost = match k {
                7 | 30 => 400_000,
                10..20 => 90_000,
                _ => 30_000,
            };
            s.finished(&w, w.deadline_ns, w.deadline_ns + cost);
        }
        assert_eq!(s.lead_ns(), t.margin_ns + 90_000);
        // The slow steps leave the window.
        for _ in 0..COST_WINDOW {
            let w = s.wait(|| false);
            s.finished(&w, w.deadline_ns, w.deadline_ns + 30_000);
        }
        assert_eq!(s.lead_ns(), t.margin_ns + 30_000);
    }

    #[test]
    fn a_sample_trigger_starts_on_arrival_or_at_the_deadline() {
        let clock = MockClock::new(5 * MS);
        let mut s = Scheduler::new(clock.clone(), timing(Schedule::OnImu), 20 * MS);
        // The sample arrives 0.5 ms into the window (the first poll is the old news).
        let c = clock.clone();
        let opens = 20 * MS - 300_000 - 1_000_000;
        let mut polls = 0;
        let w = s.wait(|| {
            polls += 1;
            polls > 1 && c.now_ns() >= opens + MS / 2
        });
        assert_eq!(w.target_ns, 20 * MS);
        let t = clock.now_ns();
        assert!(t >= opens + MS / 2 && t < opens + MS / 2 + POLL_NS, "{t}");
        assert_eq!(s.counters().triggered, 1);
        // None arrives: the step starts at the deadline.
        let w = s.wait(|| false);
        assert_eq!(clock.now_ns(), w.deadline_ns);
        assert_eq!(w.deadline_ns, 40 * MS - 300_000);
        assert_eq!(s.counters().untriggered, 1);
    }
}
