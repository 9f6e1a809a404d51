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
//! - [`Schedule::Locked`] (the default): the step starts on the arrival of every
//!   `period`-th IMU sample, whatever the sensor's phase and drift, and control's tick grid
//!   locks to the same samples (`control::lock`: the tick comes the measured sample → action
//!   cost plus a margin after the sample), so nothing here aims at a tick. The sample is
//!   awaited in a window from half a `window` before it is due to one and a half after (a
//!   sample held up on its way, up to 1.5 ms with the default 1 ms, still starts its step,
//!   and the next sample of a 500 Hz IMU is still 0.5 ms away; one never comes early by more
//!   than the jitter of the due time). The due time follows the triggers like a phase-locked loop: a
//!   [`DUE_GAIN`] share of each trigger's offset, offsets past [`DUE_GATE_NS`] (a late
//!   sample) not followed unless [`DUE_OUTLIERS`] come in a row (the IMU's phase moved), so
//!   one late sample does not move the next window past its sample. The IMU's own clock,
//!   tens of ppm off, moves the due time < 2 µs a step. The window is polled by sleeping
//!   [`POLL_NS`] between reads, never by spinning: this loop shares its core with the
//!   kernel's workers that carry the serial port's bytes to sensing, and a spinning FIFO
//!   thread holds them off (measured on the simulated set: 44 of 131 samples more than
//!   200 µs late were the trigger samples, and the sensor age's p99 was 1.5 ms; polling by
//!   sleep: no trigger sample more often late than the others, p99 85 µs). Without a
//!   sample in the window the step runs at the window's end with what there is (counted),
//!   and the next window keeps the period; [`LOST_AFTER`] of those in a row and the next
//!   step waits for any sample again, up to a period.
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
///
/// Polled, not woken by an arrival signal from sensing (`shm_types::arrival`, as control's
/// wait for its action is): tried on the simulated set (README's command, 30 s, three runs
/// each, interleaved with the polling build, quiet), sleeping on the IMU topic's signal
/// raised the sensor age p50 from 17–28 µs to 51–64 µs and the action delay p50 from
/// 154–194 to 212–236 µs, its p99 no better (276–350 against 293–337 µs), and left the
/// trigger frames late as often (0.4–0.8 %). On this VM a wake-up by another core's signal
/// costs more than a poll's sleep on the waiting core, and a 20 µs poll at FIFO 50 did not
/// hold the frames up the way control's 10 µs poll at FIFO 80 did.
pub const POLL_NS: u64 = 20_000;
/// [`Schedule::Locked`]: the share of a trigger's offset from its due time that moves the next
/// due time.
pub const DUE_GAIN: i64 = 4;
/// [`Schedule::Locked`]: a trigger further than this from its due time is an outlier, ns.
pub const DUE_GATE_NS: i64 = 200_000;
/// [`Schedule::Locked`]: outliers in a row that the due time follows whole.
pub const DUE_OUTLIERS: u32 = 3;
/// [`Schedule::Locked`]: steps in a row without their sample after which the next one waits
/// for any sample.
pub const LOST_AFTER: u32 = 3;

/// How the policy loop is scheduled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Schedule {
    /// Started by every `period`-th IMU sample; control's ticks lock to the same samples.
    #[default]
    Locked,
    /// Fixed deadlines `k·period + phase_offset`.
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
    /// [`Schedule::Locked`]: the window opens half of this before the sample is due and
    /// closes one and a half of it after.
    pub window_ns: u64,
}

impl Default for Timing {
    fn default() -> Self {
        Timing {
            schedule: Schedule::Locked,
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
    /// [`Schedule::Locked`]: when the next trigger sample is due (`None`: before the first,
    /// or after [`LOST_AFTER`] steps without their sample).
    due_ns: Option<u64>,
    /// [`Schedule::Locked`]: triggers in a row past [`DUE_GATE_NS`].
    outliers_in_row: u32,
    /// [`Schedule::Locked`]: steps in a row without their sample.
    missed_in_row: u32,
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
            due_ns: None,
            outliers_in_row: 0,
            missed_in_row: 0,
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
            Schedule::OnImu | Schedule::OnJoints | Schedule::Locked => self.timing.window_ns,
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
    /// window's opening on: it reads the trigger's subscription and returns a new sample's
    /// stamp (when it arrived), `None` without one; the step starts on the first.
    pub fn wait(&mut self, mut fresh: impl FnMut() -> Option<u64>) -> Wake {
        if self.timing.schedule == Schedule::Locked {
            return self.wait_locked(fresh);
        }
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
                if fresh().is_some() {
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

    /// [`Schedule::Locked`]'s wait: for the first sample (at most a period), or in the
    /// window around the next one due. The wake's target is the window's end (the tick that
    /// applies the action is control's to place).
    fn wait_locked(&mut self, mut fresh: impl FnMut() -> Option<u64>) -> Wake {
        let (before, after) = (self.timing.window_ns / 2, self.timing.window_ns * 3 / 2);
        let now = self.clock.now_ns();
        let (opens, due, closes) = match self.due_ns {
            None => (now, None, now + self.period_ns),
            Some(mut due) => {
                if due + after < now {
                    // The last step ran past this window: the next one still ahead.
                    let behind = (now - due - after).div_ceil(self.period_ns);
                    self.counters.skipped_targets += behind;
                    due += behind * self.period_ns;
                }
                (due.saturating_sub(before), Some(due), due + after)
            }
        };
        self.clock.sleep_until(opens);
        let woke = self.clock.now_ns();
        // A sample that arrived before the window opened is old news; one stamped inside it
        // (this loop woke late) is the trigger.
        let mut arrived = fresh().filter(|&at| at >= opens);
        let mut now = woke;
        while arrived.is_none() && now < closes {
            self.clock.sleep_until((now + POLL_NS).min(closes));
            now = self.clock.now_ns();
            arrived = fresh();
        }
        let start = now.min(closes.max(woke));
        // The due time follows the sample's own stamp (no later than its detection).
        self.next_due(due, arrived.map(|at| at.min(now)));
        Wake {
            deadline_ns: start,
            lateness_ns: woke.saturating_sub(opens),
            target_ns: closes,
        }
    }

    /// [`Schedule::Locked`]: the next due time after a step that was due at `due` (`None`:
    /// the first) and started on a sample at `triggered` (`None`: without one).
    fn next_due(&mut self, due: Option<u64>, triggered: Option<u64>) {
        let period = self.period_ns;
        if triggered.is_some() {
            self.counters.triggered += 1;
            self.missed_in_row = 0;
        } else {
            self.counters.untriggered += 1;
            self.missed_in_row += 1;
        }
        self.due_ns = match (due, triggered) {
            (None, None) => None,
            (None, Some(at)) => Some(at + period),
            (Some(due), Some(at)) => {
                let offset = at as i64 - due as i64;
                let step = if offset.abs() <= DUE_GATE_NS {
                    self.outliers_in_row = 0;
                    offset / DUE_GAIN
                } else {
                    self.outliers_in_row += 1;
                    if self.outliers_in_row >= DUE_OUTLIERS {
                        self.outliers_in_row = 0;
                        offset
                    } else {
                        0
                    }
                };
                Some(due.saturating_add_signed(step) + period)
            }
            (Some(_), None) if self.missed_in_row >= LOST_AFTER => {
                self.missed_in_row = 0;
                None
            }
            (Some(due), None) => Some(due + period),
        };
    }

    /// The step that woke at `wake` began at `began_ns` and published at `published_ns`:
    /// its cost feeds the lead; published after its target, it was late.
    pub fn finished(&mut self, wake: &Wake, began_ns: u64, published_ns: u64) {
        self.costs[self.n_costs % COST_WINDOW] = published_ns.saturating_sub(began_ns);
        self.n_costs += 1;
        let aimed = !matches!(self.timing.schedule, Schedule::Grid | Schedule::Locked);
        if aimed && published_ns > wake.target_ns {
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
        let grid = Timing {
            schedule: Schedule::Grid,
            ..Timing::default()
        };
        let mut s = Scheduler::new(clock.clone(), grid, 20 * MS);
        let w = s.wait(|| None);
        assert_eq!(w.deadline_ns, 21 * MS);
        assert_eq!(clock.now_ns(), 21 * MS);
        set(&clock, 85 * MS);
        let w = s.wait(|| None);
        assert_eq!(w.deadline_ns, 41 * MS);
        assert_eq!(w.lateness_ns, 44 * MS);
        assert_eq!(s.counters().skipped_targets, 2);
        assert_eq!(s.wait(|| None).deadline_ns, 101 * MS);
    }

    #[test]
    fn before_tick_starts_a_lead_before_each_policy_tick() {
        let clock = MockClock::new(5 * MS);
        let mut s = Scheduler::new(clock.clone(), timing(Schedule::BeforeTick), 20 * MS);
        let w = s.wait(|| None);
        assert_eq!((w.target_ns, w.deadline_ns), (20 * MS, 20 * MS - 300_000));
        s.finished(&w, w.deadline_ns, w.deadline_ns + 50_000);
        let w = s.wait(|| None);
        assert_eq!(w.target_ns, 40 * MS);
        // Published after its target: late.
        s.finished(&w, w.deadline_ns, 40 * MS + 1);
        assert_eq!(s.counters().late_steps, 1);
        // A step that ran into the next start: that target is skipped.
        set(&clock, 60 * MS - 100_000);
        let w = s.wait(|| None);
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
            let w = s.wait(|| None);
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
            let w = s.wait(|| None);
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
            (polls > 1 && c.now_ns() >= opens + MS / 2).then(|| c.now_ns())
        });
        assert_eq!(w.target_ns, 20 * MS);
        let t = clock.now_ns();
        assert!(t >= opens + MS / 2 && t < opens + MS / 2 + POLL_NS, "{t}");
        assert_eq!(s.counters().triggered, 1);
        // None arrives: the step starts at the deadline.
        let w = s.wait(|| None);
        assert_eq!(clock.now_ns(), w.deadline_ns);
        assert_eq!(w.deadline_ns, 40 * MS - 300_000);
        assert_eq!(s.counters().untriggered, 1);
    }

    /// A 500 Hz IMU on its own clock (−100 ppm), first sample at `phase`: sample k arrives at
    /// `phase + k·period`.
    fn imu_arrival(phase: u64, k: u64) -> u64 {
        phase + k * (2 * MS + 200)
    }

    #[test]
    fn the_locked_schedule_follows_every_tenth_sample_of_a_drifting_imu() {
        let clock = MockClock::new(5 * MS);
        let t = Timing::default();
        assert_eq!(t.schedule, Schedule::Locked);
        let mut s = Scheduler::new(clock.clone(), t, 20 * MS);
        let phase = 5 * MS + 1_234_567;
        let mut seen = 0;
        let mut fresh = |c: &MockClock| {
            let now = c.now_ns();
            let newest = (0..).take_while(|&k| imu_arrival(phase, k) <= now).last();
            match newest {
                Some(k) if k + 1 > seen => {
                    seen = k + 1;
                    Some(imu_arrival(phase, k))
                }
                _ => None,
            }
        };
        for step in 0..200u64 {
            let c = clock.clone();
            let w = s.wait(|| fresh(&c));
            // Started on the arrival of sample 10·step (to the poll's interval), the first
            // one on the first sample after the start.
            let k = 10 * step;
            let at = imu_arrival(phase, k);
            assert!(
                w.deadline_ns >= at && w.deadline_ns <= at + POLL_NS,
                "step {step}: started {} against the sample at {at}",
                w.deadline_ns
            );
            s.finished(&w, w.deadline_ns, w.deadline_ns + 30_000);
            clock.advance(30_000);
        }
        // 200 steps, 400 ms: the −100 ppm IMU drifted 40 µs, and every step still started on
        // its sample.
        assert_eq!(s.counters().triggered, 200);
        assert_eq!(s.counters().untriggered, 0);
        assert_eq!(s.counters().late_steps, 0);
    }

    #[test]
    fn a_locked_step_without_its_sample_runs_at_the_window_end_and_keeps_the_period() {
        let clock = MockClock::new(0);
        let mut s = Scheduler::new(clock.clone(), Timing::default(), 20 * MS);
        // The first sample arrives at 3 ms.
        let c = clock.clone();
        let w = s.wait(|| (c.now_ns() >= 3 * MS).then_some(3 * MS));
        assert!(w.deadline_ns >= 3 * MS && w.deadline_ns < 3 * MS + POLL_NS);
        let started = w.deadline_ns;
        // The IMU goes quiet: the step starts a window and a half after it was due, and the
        // next window stays on the period.
        let w = s.wait(|| None);
        assert_eq!(w.deadline_ns, started + 21 * MS + MS / 2);
        let w = s.wait(|| None);
        assert_eq!(w.deadline_ns, started + 41 * MS + MS / 2);
        assert_eq!(s.counters().untriggered, 2);
        // A step that ran past the next window: that one is skipped.
        clock.set(started + 62 * MS);
        let w = s.wait(|| None);
        assert_eq!(w.deadline_ns, started + 81 * MS + MS / 2);
        assert_eq!(s.counters().skipped_targets, 1);
        // Three in a row without a sample: the next step takes the first sample there is,
        // whatever its phase.
        let c = clock.clone();
        let back = started + 87 * MS;
        let w = s.wait(|| (c.now_ns() >= back).then_some(back));
        assert!(w.deadline_ns >= back && w.deadline_ns < back + POLL_NS);
        assert_eq!(s.counters().triggered, 2);
    }

    /// Runs `steps` locked steps on samples at `arrival(step)`; returns the starts.
    fn run_locked(steps: u64, arrival: impl Fn(u64) -> u64) -> (Vec<u64>, Counters) {
        let clock = MockClock::new(0);
        let mut s = Scheduler::new(clock.clone(), Timing::default(), 20 * MS);
        let mut starts = Vec::new();
        for step in 0..steps {
            let c = clock.clone();
            let at = arrival(step);
            let mut seen = false;
            let w = s.wait(|| {
                let new = !seen && c.now_ns() >= at;
                seen |= new;
                new.then_some(at)
            });
            starts.push(w.deadline_ns);
            s.finished(&w, w.deadline_ns, w.deadline_ns + 30_000);
            clock.advance(30_000);
        }
        (starts, s.counters())
    }

    #[test]
    fn a_late_sample_starts_its_step_and_does_not_move_the_next_window() {
        // Every sample on time at 5 ms + k·20 ms, but the fifth 1.3 ms late.
        let on_time = |k: u64| 5 * MS + k * 20 * MS;
        let arrival = |k: u64| on_time(k) + if k == 5 { 1_300_000 } else { 0 };
        let (starts, counts) = run_locked(10, arrival);
        for (k, &start) in starts.iter().enumerate() {
            let at = arrival(k as u64);
            assert!(
                start >= at && start <= at + POLL_NS,
                "step {k} started at {start}, its sample at {at}"
            );
        }
        assert_eq!(counts.triggered, 10);
        assert_eq!(counts.untriggered, 0);
    }

    #[test]
    fn a_loop_that_wakes_after_its_sample_arrived_in_the_window_starts_on_it() {
        let clock = MockClock::new(0);
        let mut s = Scheduler::new(clock.clone(), Timing::default(), 20 * MS);
        let c = clock.clone();
        let w = s.wait(|| (c.now_ns() >= 5 * MS).then_some(5 * MS));
        let first = w.deadline_ns;
        // The loop is held up past the next sample's arrival (at first + 20 ms, inside the
        // window): the sample is the trigger, not old news.
        let at = first + 20 * MS;
        clock.set(at + 300_000);
        let w = s.wait(|| Some(at));
        assert_eq!(w.deadline_ns, at + 300_000);
        assert_eq!(s.counters().triggered, 2);
        assert_eq!(s.counters().untriggered, 0);
        // And the next window is still on the sample's own time, not on the late start.
        let next = at + 20 * MS;
        let c = clock.clone();
        let w = s.wait(|| (c.now_ns() >= next).then_some(next));
        assert!(w.deadline_ns >= next && w.deadline_ns <= next + POLL_NS);
    }

    #[test]
    fn a_lasting_jump_of_the_imus_phase_is_followed() {
        // From step 5 on every sample comes 0.4 ms later (the IMU's phase moved): the first
        // ones are outliers, then the due time follows, and every step starts on its sample.
        let arrival = |k: u64| 5 * MS + k * 20 * MS + if k >= 5 { 400_000 } else { 0 };
        let (starts, counts) = run_locked(30, arrival);
        for (k, &start) in starts.iter().enumerate() {
            let at = arrival(k as u64);
            assert!(start >= at && start <= at + POLL_NS, "step {k}");
        }
        assert_eq!(counts.untriggered, 0);
    }
}
