//! Stages: a service's loop written as its steps.
//!
//! A [`Stage`] is what one thread of a service does, cut into [`Stage::start`] (once, on its
//! thread, before the first tick), [`Stage::process`] (one step per [`Tick`]) and
//! [`Stage::stop`] (once, after the last). A [`Driver`] calls them: on absolute deadlines
//! ([`Driver::periodic`], a [`PeriodicLoop`] counting missed deadlines by cause) or back to
//! back ([`Driver::free_running`], for a stage that blocks on its input, as a serial read
//! does). Both take a [`Clock`], so a stage runs under a [`crate::clock::MockClock`] in a
//! test, tick by tick, with no thread and no real time passing.
//!
//! A periodic stage may move its grid: after each tick the driver asks
//! [`Stage::deadline_shift_ns`] how far to move the deadlines from the next one on (control
//! locks its tick to the IMU's clock that way).
//!
//! A stop request (the service's stop flag) does not end the loop by itself: the tick says so
//! ([`Tick::stop_requested`]) and the stage answers [`Flow::Stop`] when it is done (control
//! damps for a while first). [`crate::node::spawn_stage`] runs a stage on a thread of its own
//! under the service's [`crate::thread::RtSetup`].
//!
//! ```
//! use rt::clock::{Clock, MockClock};
//! use rt::periodic::PeriodicLoop;
//! use rt::stage::{Driver, Flow, Stage, Tick};
//! use std::sync::atomic::AtomicBool;
//!
//! /// Counts its ticks and ends after three.
//! struct Three(Vec<u64>);
//! impl<C: Clock> Stage<C> for Three {
//!     fn process(&mut self, tick: &Tick<'_, C>) -> Flow {
//!         self.0.push(tick.deadline_ns);
//!         if self.0.len() == 3 { Flow::Stop } else { Flow::Continue }
//!     }
//! }
//!
//! let mut driver = Driver::periodic(PeriodicLoop::starting_at(MockClock::new(0), 2_000_000, 0));
//! let mut stage = Three(Vec::new());
//! let report = driver.run(&mut stage, &AtomicBool::new(false))?;
//! assert_eq!(stage.0, [2_000_000, 4_000_000, 6_000_000]);
//! assert_eq!((report.ticks, report.missed), (3, 0));
//! # Ok::<(), anyhow::Error>(())
//! ```

use crate::clock::Clock;
use crate::periodic::{MissCause, PeriodicLoop, WorkCost};
use crate::thread::WorkMeter;
use std::sync::atomic::{AtomicBool, Ordering};

/// What a stage's step asks of the driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// Call again at the next tick.
    Continue,
    /// This was the last tick: the driver calls [`Stage::stop`] and returns.
    Stop,
}

/// One call of [`Stage::process`]: when it is, how late, and the clock to read.
#[derive(Debug)]
pub struct Tick<'a, C> {
    /// Periodic: the deadline's number k (deadline = start + k·period, from 1, missed ones
    /// counted). Free-running: 1 for the first call, counting up.
    pub index: u64,
    /// The deadline this tick is for (free-running: when it started).
    pub deadline_ns: u64,
    /// When the tick started (the thread woke).
    pub woke_ns: u64,
    /// `woke_ns - deadline_ns`: the wake-up jitter (free-running: 0).
    pub lateness_ns: u64,
    /// Deadlines skipped just before this tick because the loop was too late for them.
    pub missed: u64,
    /// Whose fault the `missed` deadlines were (`None` when none was missed).
    pub cause: Option<MissCause>,
    /// What the previous tick's work cost, when the driver measures it
    /// ([`Driver::measuring_work`]).
    pub last_work: Option<WorkCost>,
    /// The service was asked to stop: finish what must be finished and answer [`Flow::Stop`].
    pub stop_requested: bool,
    /// The driver's clock.
    pub clock: &'a C,
}

impl<'a, C: Clock> Tick<'a, C> {
    /// Tick `index` starting now on `clock`, on time, nothing missed and no work measured:
    /// what the free-running driver hands a stage, and what a test drives one with.
    pub fn on_time(index: u64, clock: &'a C, stop_requested: bool) -> Self {
        let now = clock.now_ns();
        Tick {
            index,
            deadline_ns: now,
            woke_ns: now,
            lateness_ns: 0,
            missed: 0,
            cause: None,
            last_work: None,
            stop_requested,
            clock,
        }
    }
}

/// One thread's work as its steps. Only [`Stage::process`] runs on the real-time path; it
/// must not allocate, lock or log there. `start` and `stop` may.
pub trait Stage<C: Clock> {
    /// Once, on the stage's thread, after its real-time set-up and before the first tick
    /// (connect to peers, take the first reading). An error ends the stage before any tick.
    fn start(&mut self, clock: &C) -> anyhow::Result<()> {
        let _ = clock;
        Ok(())
    }

    /// One step.
    fn process(&mut self, tick: &Tick<'_, C>) -> Flow;

    /// After each tick of a periodic driver ([`Driver::periodic`]): how far to move every
    /// deadline from the next one on ([`PeriodicLoop::shift_ns`]: negative is earlier, the
    /// period is kept), a phase-locked loop's correction; control's tick follows the IMU's
    /// clock this way. 0, the default, keeps the grid. The driver asks after
    /// [`Stage::process`] and before it measures the tick's end; a free-running driver never
    /// asks. The step must stay below half the period (`shift_ns` panics otherwise).
    fn deadline_shift_ns(&mut self) -> i64 {
        0
    }

    /// Once, after the tick that answered [`Flow::Stop`], still at the stage's priority;
    /// teardown belongs in `Drop`, which [`crate::node::spawn_stage`] runs at normal priority.
    fn stop(&mut self, report: &StageReport) {
        let _ = report;
    }
}

/// What a driver counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StageReport {
    /// Ticks run.
    pub ticks: u64,
    /// Deadlines missed, whatever the cause (free-running: 0, there are none).
    pub missed: u64,
    /// Of them, after a tick whose own work passed the loop's work budget.
    pub overrun_misses: u64,
    /// Of them, after a tick inside its budget (woken or run late).
    pub late_wakeup_misses: u64,
}

#[derive(Debug)]
enum Pace<C: Clock> {
    Periodic(PeriodicLoop<C>),
    Free { clock: C, ticks: u64 },
}

/// Calls a [`Stage`] tick after tick.
#[derive(Debug)]
pub struct Driver<C: Clock> {
    pace: Pace<C>,
    meter: Option<WorkMeter>,
    last_work: Option<WorkCost>,
}

impl<C: Clock> Driver<C> {
    /// Ticks on `lp`'s deadlines (its period, start, spin and work budget as built).
    pub fn periodic(lp: PeriodicLoop<C>) -> Driver<C> {
        Driver {
            pace: Pace::Periodic(lp),
            meter: None,
            last_work: None,
        }
    }

    /// Ticks back to back: the stage paces itself by blocking on its input.
    pub fn free_running(clock: C) -> Driver<C> {
        Driver {
            pace: Pace::Free { clock, ticks: 0 },
            meter: None,
            last_work: None,
        }
    }

    /// Measures each tick's work ([`WorkMeter`]: four system calls a tick), hands it to the
    /// next tick ([`Tick::last_work`]) and, periodic, to the loop, which then tells an
    /// overrun from a late wake-up by the tick's own CPU time rather than its wall time.
    pub fn measuring_work(mut self) -> Driver<C> {
        self.meter = Some(WorkMeter::default());
        self
    }

    /// The driver's clock.
    pub fn clock(&self) -> &C {
        match &self.pace {
            Pace::Periodic(lp) => lp.clock(),
            Pace::Free { clock, .. } => clock,
        }
    }

    /// What the last tick's work cost, when the driver measures it
    /// ([`Driver::measuring_work`]): the cost no later tick was handed, for a caller that
    /// accounts every tick once the driver returned.
    pub fn last_work(&self) -> Option<WorkCost> {
        self.last_work
    }

    /// What was counted so far.
    pub fn report(&self) -> StageReport {
        match &self.pace {
            Pace::Periodic(lp) => StageReport {
                ticks: lp.ticks(),
                missed: lp.missed(),
                overrun_misses: lp.overrun_misses(),
                late_wakeup_misses: lp.late_wakeup_misses(),
            },
            Pace::Free { ticks, .. } => StageReport {
                ticks: *ticks,
                ..StageReport::default()
            },
        }
    }

    /// [`Stage::start`], then [`Driver::run_started`].
    pub fn run<S: Stage<C>>(
        &mut self,
        stage: &mut S,
        stop: &AtomicBool,
    ) -> anyhow::Result<StageReport> {
        stage.start(self.clock())?;
        Ok(self.run_started(stage, stop))
    }

    /// Ticks `stage` until it answers [`Flow::Stop`] (each tick saying whether `stop` was set
    /// when it woke), then calls [`Stage::stop`] with the counts. For a stage already started.
    pub fn run_started<S: Stage<C>>(&mut self, stage: &mut S, stop: &AtomicBool) -> StageReport {
        loop {
            let flow = self.tick(stage, stop);
            if flow == Flow::Stop {
                break;
            }
        }
        let report = self.report();
        stage.stop(&report);
        report
    }

    /// Waits for the next tick, runs it (saying whether `stop` was set when it woke), measures
    /// it.
    fn tick<S: Stage<C>>(&mut self, stage: &mut S, stop: &AtomicBool) -> Flow {
        let last_work = self.last_work;
        let (clock, t) = match &mut self.pace {
            Pace::Periodic(lp) => {
                let t = lp.wait_next();
                (lp.clock(), t)
            }
            Pace::Free { clock, ticks } => {
                *ticks += 1;
                let now = clock.now_ns();
                let t = crate::periodic::Tick {
                    index: *ticks,
                    deadline_ns: now,
                    woke_ns: now,
                    lateness_ns: 0,
                    missed: 0,
                    spun_ns: 0,
                    cause: None,
                };
                (&*clock, t)
            }
        };
        let stop_requested = stop.load(Ordering::Relaxed);
        if let Some(m) = self.meter.as_mut() {
            m.begin(t.woke_ns);
        }
        let flow = stage.process(&Tick {
            index: t.index,
            deadline_ns: t.deadline_ns,
            woke_ns: t.woke_ns,
            lateness_ns: t.lateness_ns,
            missed: t.missed,
            cause: t.cause,
            last_work,
            stop_requested,
            clock,
        });
        if let Pace::Periodic(lp) = &mut self.pace {
            lp.shift_ns(stage.deadline_shift_ns());
        }
        let clock = self.clock();
        if let Some(m) = &self.meter {
            let cost = m.end(clock.now_ns());
            self.last_work = Some(cost);
            if let Pace::Periodic(lp) = &mut self.pace {
                lp.report_work(cost);
            }
        }
        flow
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::MockClock;

    const P: u64 = 2_000_000;

    /// Writes down what it is called with; ends `stop_after` ticks after a stop request (as
    /// control damps), or when its script of extra delays runs out.
    #[derive(Default)]
    struct Recorder {
        started_at: Option<u64>,
        ticks: Vec<(u64, u64, u64, bool)>,
        work: Vec<Option<WorkCost>>,
        stopped: Option<StageReport>,
        /// Per tick: how long the tick's work takes on the mock clock.
        busy_ns: Vec<u64>,
        /// Set the flag on this tick.
        request_stop_at: Option<(usize, std::sync::Arc<AtomicBool>)>,
        stop_after: usize,
        stop_seen: usize,
    }

    impl Stage<MockClock> for Recorder {
        fn start(&mut self, clock: &MockClock) -> anyhow::Result<()> {
            self.started_at = Some(clock.now_ns());
            Ok(())
        }

        fn process(&mut self, tick: &Tick<'_, MockClock>) -> Flow {
            let n = self.ticks.len();
            self.ticks.push((
                tick.index,
                tick.deadline_ns,
                tick.missed,
                tick.stop_requested,
            ));
            self.work.push(tick.last_work);
            if let Some((at, flag)) = &self.request_stop_at
                && *at == n
            {
                flag.store(true, Ordering::Relaxed);
            }
            tick.clock
                .advance(self.busy_ns.get(n).copied().unwrap_or(0));
            if tick.stop_requested {
                self.stop_seen += 1;
                if self.stop_seen > self.stop_after {
                    return Flow::Stop;
                }
            }
            if n + 1 == self.busy_ns.len() && self.request_stop_at.is_none() {
                return Flow::Stop;
            }
            Flow::Continue
        }

        fn stop(&mut self, report: &StageReport) {
            self.stopped = Some(*report);
        }
    }

    #[test]
    fn a_periodic_stage_sees_its_ticks_in_order_then_its_stop() {
        let clock = MockClock::new(0);
        let mut driver = Driver::periodic(PeriodicLoop::starting_at(clock.clone(), P, 0));
        // The third tick overruns by one and a half periods: one deadline is missed.
        let mut stage = Recorder {
            busy_ns: vec![0, 0, P * 5 / 2, 0, 0],
            ..Recorder::default()
        };
        let report = driver.run(&mut stage, &AtomicBool::new(false)).unwrap();
        assert_eq!(stage.started_at, Some(0));
        let seen: Vec<(u64, u64, u64)> = stage.ticks.iter().map(|t| (t.0, t.1, t.2)).collect();
        assert_eq!(
            seen,
            [
                (1, P, 0),
                (2, 2 * P, 0),
                (3, 3 * P, 0),
                (5, 5 * P, 1),
                (6, 6 * P, 0)
            ]
        );
        assert_eq!(
            report,
            StageReport {
                ticks: 5,
                missed: 1,
                overrun_misses: 1,
                late_wakeup_misses: 0
            }
        );
        assert_eq!(
            stage.stopped,
            Some(report),
            "stop comes last, with the counts"
        );
        assert!(stage.work.iter().all(Option::is_none), "not measured");
    }

    #[test]
    fn a_stop_request_reaches_the_stage_which_ends_when_it_is_done() {
        let flag = std::sync::Arc::new(AtomicBool::new(false));
        let mut driver = Driver::periodic(PeriodicLoop::starting_at(MockClock::new(0), P, 0));
        // The flag is set during tick 2 (index 3); the stage takes two more ticks to end.
        let mut stage = Recorder {
            request_stop_at: Some((2, flag.clone())),
            stop_after: 2,
            ..Recorder::default()
        };
        let report = driver.run(&mut stage, &flag).unwrap();
        let stops: Vec<bool> = stage.ticks.iter().map(|t| t.3).collect();
        assert_eq!(stops, [false, false, false, true, true, true]);
        assert_eq!(report.ticks, 6);
        assert_eq!(stage.stopped.map(|r| r.ticks), Some(6));
    }

    #[test]
    fn free_running_ticks_follow_the_clock_and_count_no_misses() {
        let clock = MockClock::new(100);
        let mut driver = Driver::free_running(clock.clone()).measuring_work();
        let mut stage = Recorder {
            busy_ns: vec![10, 5 * P, 7],
            ..Recorder::default()
        };
        let report = driver.run(&mut stage, &AtomicBool::new(false)).unwrap();
        let seen: Vec<(u64, u64, u64)> = stage.ticks.iter().map(|t| (t.0, t.1, t.2)).collect();
        assert_eq!(seen, [(1, 100, 0), (2, 110, 0), (3, 110 + 5 * P, 0)]);
        assert_eq!(report.ticks, 3);
        assert_eq!(report.missed, 0);
        // The work is measured on the driver's clock and handed to the next tick.
        assert_eq!(stage.work[0], None);
        assert_eq!(stage.work[1].map(|w| w.wall_ns), Some(10));
        assert_eq!(stage.work[2].map(|w| w.wall_ns), Some(5 * P));
        assert_eq!(clock.now_ns(), 117 + 5 * P);
    }

    /// Moves the grid by its script's step after each tick (a phase lock's corrections).
    struct Shifter {
        steps: Vec<i64>,
        deadlines: Vec<u64>,
        asked: usize,
    }

    impl Stage<MockClock> for Shifter {
        fn process(&mut self, tick: &Tick<'_, MockClock>) -> Flow {
            self.deadlines.push(tick.deadline_ns);
            if self.deadlines.len() == self.steps.len() {
                Flow::Stop
            } else {
                Flow::Continue
            }
        }

        fn deadline_shift_ns(&mut self) -> i64 {
            self.asked += 1;
            self.steps[self.deadlines.len() - 1]
        }
    }

    #[test]
    fn a_periodic_stage_moves_its_next_deadlines_and_a_free_running_one_is_not_asked() {
        let clock = MockClock::new(0);
        let mut driver = Driver::periodic(PeriodicLoop::starting_at(clock.clone(), P, 0));
        let mut stage = Shifter {
            steps: vec![0, 20_000, -5_000, 0, 0],
            deadlines: Vec::new(),
            asked: 0,
        };
        let report = driver.run(&mut stage, &AtomicBool::new(false)).unwrap();
        // Each shift moves every later deadline, the period kept; nothing is missed.
        assert_eq!(
            stage.deadlines,
            [P, 2 * P, 3 * P + 20_000, 4 * P + 15_000, 5 * P + 15_000]
        );
        assert_eq!((report.ticks, report.missed), (5, 0));
        assert_eq!(
            stage.asked, 5,
            "asked once after every tick, the last one too"
        );

        let mut free = Driver::free_running(MockClock::new(0));
        let mut stage = Shifter {
            steps: vec![20_000, 20_000],
            deadlines: Vec::new(),
            asked: 0,
        };
        free.run(&mut stage, &AtomicBool::new(false)).unwrap();
        assert_eq!(stage.asked, 0);
    }

    #[test]
    fn the_last_ticks_work_is_there_after_the_run() {
        let clock = MockClock::new(0);
        let mut driver =
            Driver::periodic(PeriodicLoop::starting_at(clock.clone(), P, 0)).measuring_work();
        assert_eq!(driver.last_work(), None);
        let mut stage = Recorder {
            busy_ns: vec![10, 300],
            ..Recorder::default()
        };
        driver.run(&mut stage, &AtomicBool::new(false)).unwrap();
        assert_eq!(stage.work[1].map(|w| w.wall_ns), Some(10));
        assert_eq!(driver.last_work().map(|w| w.wall_ns), Some(300));
    }

    #[test]
    fn a_stage_that_cannot_start_runs_no_tick() {
        struct Refuses(u64);
        impl Stage<MockClock> for Refuses {
            fn start(&mut self, _: &MockClock) -> anyhow::Result<()> {
                anyhow::bail!("no device")
            }
            fn process(&mut self, _: &Tick<'_, MockClock>) -> Flow {
                self.0 += 1;
                Flow::Stop
            }
        }
        let mut driver = Driver::free_running(MockClock::new(0));
        let mut stage = Refuses(0);
        let e = driver.run(&mut stage, &AtomicBool::new(false)).unwrap_err();
        assert_eq!(e.to_string(), "no device");
        assert_eq!(stage.0, 0);
    }
}
