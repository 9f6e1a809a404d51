//! Control's tick grid locked to the IMU: a software phase-locked loop.
//!
//! The HI14M0 runs on its own crystal, so its samples drift against `CLOCK_MONOTONIC` (tens of
//! ppm) and start at whatever phase the sensor powered up with. The policy step starts on a
//! sample's arrival (inference's `locked` schedule); the shortest chain sample → action →
//! command is a tick placed just after that step's action: `lead` after the sample's arrival,
//! where `lead` is the measured sample → action cost (the [`LEAD_PERCENTILE`] of the last
//! [`COST_WINDOW`] actions) plus a margin; the tick waits a bounded time for an action later
//! than that (`crate::wait`).
//!
//! Every tick that sees a new IMU sample measures the phase error `e = (tick deadline − sample
//! arrival) − lead`, wrapped into one period, and moves the next deadlines by a bounded step
//! ([`rt::periodic::PeriodicLoop::shift_ns`]):
//!
//! - [`LockState::Slewing`]: the whole error, at most `max_step_ns` a tick (at 20 µs a tick a
//!   grid a whole millisecond off is in place within 50 ticks, 0.1 s), until the error stays
//!   inside [`TOLERANCE_NS`] for [`SETTLE_SAMPLES`] samples;
//! - [`LockState::Locked`]: a sixteenth of the error, at most [`LOCKED_STEP_NS`] a tick: a
//!   −100 ppm IMU moves 0.2 µs a tick, which this follows within a few µs, while one sample's
//!   arrival jitter moves the grid a sixteenth of itself. An error past [`GATE_NS`] is an
//!   outlier (a preempted sensing thread stamps late) and is not followed; [`GATE_SAMPLES`]
//!   outliers in a row (a real jump of the IMU's phase or of the lead) go back to slewing;
//! - [`LockState::Free`]: no IMU sample for [`LOST_AFTER_PERIODS`] periods (or none yet, or the
//!   lock off): the grid keeps the phase it had, no steps; a fall from slewing or locked is
//!   counted in [`TickLock::losses`]. The stale checks are the safety machine's, unchanged.
//!
//! A shift only moves the deadlines still ahead, by a few µs against a 2 ms period, so the
//! wake-up jitter (lateness against the deadline) does not change. Nothing here allocates.

/// Actions whose sample → publish cost sets the lead.
pub const COST_WINDOW: usize = 100;
/// The percentile of the recent costs the lead covers. The rest of the actions are waited
/// for by their tick (`crate::wait`), which costs them a wake-up; a higher percentile makes
/// every action wait for the slowest (measured on the simulated set: with the 99th, two
/// preempted steps in a window held the lead at its 1 ms bound for two seconds).
pub const LEAD_PERCENTILE: usize = 90;
/// The cost assumed before [`MIN_COSTS`] actions were measured, ns (the ONNX Runtime
/// backend's step with room to spare).
pub const INITIAL_COST_NS: u64 = 400_000;
/// Actions measured before their cost sets the lead.
pub const MIN_COSTS: usize = 10;
/// An error within this is on target, ns.
pub const TOLERANCE_NS: i64 = 20_000;
/// Samples in a row within [`TOLERANCE_NS`] that make a slewing lock locked.
pub const SETTLE_SAMPLES: u32 = 8;
/// The largest step of a locked grid, ns a tick.
pub const LOCKED_STEP_NS: i64 = 2_000;
/// A locked grid ignores an error past this, ns.
pub const GATE_NS: i64 = 150_000;
/// Outliers in a row after which a locked grid slews again.
pub const GATE_SAMPLES: u32 = 25;
/// Periods without a new IMU sample after which the lock is free.
pub const LOST_AFTER_PERIODS: u64 = 10;

/// The lock's settings (control config `lock_to_imu`, `lock_margin_us`, `lock_max_step_us`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LockConfig {
    /// Lock at all (`false`: always free, the grid stays where it started).
    pub enabled: bool,
    /// The least time between an action's publication and the tick that applies it, ns.
    pub margin_ns: u64,
    /// The largest step while slewing, ns a tick.
    pub max_step_ns: u64,
}

/// Where the lock is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LockState {
    /// Not following the IMU.
    Free,
    /// Moving towards the IMU's phase.
    Slewing,
    /// Following it.
    Locked,
}

impl LockState {
    /// The code in `ControlStatus::lock_state` (`shm_types::lock_states`).
    pub fn code(self) -> u32 {
        match self {
            LockState::Free => shm_types::lock_states::FREE,
            LockState::Slewing => shm_types::lock_states::SLEWING,
            LockState::Locked => shm_types::lock_states::LOCKED,
        }
    }
}

/// The phase-locked loop of control's tick grid.
#[derive(Debug, Clone)]
pub struct TickLock {
    cfg: LockConfig,
    period_ns: u64,
    state: LockState,
    /// The newest IMU sample seen: sequence number and arrival stamp.
    last_sample: Option<(u64, u64)>,
    costs: [u64; COST_WINDOW],
    n_costs: usize,
    lead_ns: u64,
    error_ns: i64,
    settled: u32,
    outliers: u32,
    losses: u64,
    /// The last tick followed a new sample while locked.
    tracked: bool,
}

impl TickLock {
    /// A free lock for a grid of `period_ns`.
    pub fn new(cfg: LockConfig, period_ns: u64) -> TickLock {
        let mut lock = TickLock {
            cfg,
            period_ns: period_ns.max(1),
            state: LockState::Free,
            last_sample: None,
            costs: [0; COST_WINDOW],
            n_costs: 0,
            lead_ns: 0,
            error_ns: 0,
            settled: 0,
            outliers: 0,
            losses: 0,
            tracked: false,
        };
        lock.lead_ns = lock.lead_for(INITIAL_COST_NS);
        lock
    }

    /// The state now.
    pub fn state(&self) -> LockState {
        self.state
    }

    /// The filtered phase error, ns (positive: the tick comes later than the lead asks); 0
    /// while free.
    pub fn phase_error_ns(&self) -> i64 {
        if self.state == LockState::Free {
            0
        } else {
            self.error_ns
        }
    }

    /// How long after a sample's arrival the lock places the tick, ns.
    pub fn lead_ns(&self) -> u64 {
        self.lead_ns
    }

    /// Whether the last [`TickLock::on_tick`] followed a new sample while locked (its
    /// [`TickLock::phase_error_ns`] is then a measurement of the locked grid).
    pub fn tracked(&self) -> bool {
        self.tracked
    }

    /// Times the lock fell back to free.
    pub fn losses(&self) -> u64 {
        self.losses
    }

    fn lead_for(&self, cost_ns: u64) -> u64 {
        (cost_ns + self.cfg.margin_ns).min(self.period_ns / 2)
    }

    /// A new action was published `cost_ns` after its observation's sample arrived: the
    /// lead becomes the margin plus the [`LEAD_PERCENTILE`] of the last [`COST_WINDOW`] costs.
    pub fn action_cost(&mut self, cost_ns: u64) {
        self.costs[self.n_costs % COST_WINDOW] = cost_ns;
        self.n_costs += 1;
        if self.n_costs < MIN_COSTS {
            return;
        }
        let n = self.n_costs.min(COST_WINDOW);
        let mut recent = self.costs;
        let rank = (n * LEAD_PERCENTILE).div_ceil(100).saturating_sub(1);
        let (_, cost, _) = recent[..n].select_nth_unstable(rank);
        self.lead_ns = self.lead_for(*cost);
    }

    /// The tick due at `deadline_ns` runs, with the newest IMU sample (sequence number,
    /// arrival stamp) if any: returns how far to move the next deadlines, ns (negative:
    /// earlier), for `PeriodicLoop::shift_ns`.
    pub fn on_tick(&mut self, deadline_ns: u64, imu: Option<(u64, u64)>) -> i64 {
        self.tracked = false;
        if !self.cfg.enabled {
            return 0;
        }
        let fresh = match (imu, self.last_sample) {
            (Some((seq, at)), Some((last_seq, _))) if seq != last_seq => Some(at),
            (Some((_, at)), None) => Some(at),
            _ => None,
        };
        let Some(arrival_ns) = fresh else {
            let quiet_since = self.last_sample.map_or(0, |(_, at)| at);
            let lost =
                deadline_ns.saturating_sub(quiet_since) > LOST_AFTER_PERIODS * self.period_ns;
            if lost && self.state != LockState::Free {
                self.state = LockState::Free;
                self.losses += 1;
            }
            return 0;
        };
        self.last_sample = imu;
        let error = self.wrap(deadline_ns as i128 - arrival_ns as i128 - self.lead_ns as i128);
        if self.state == LockState::Free {
            self.state = LockState::Slewing;
            self.settled = 0;
        }
        match self.state {
            LockState::Locked => self.track(error),
            _ => self.slew(error),
        }
    }

    /// `e` wrapped into (−period/2, period/2].
    fn wrap(&self, e: i128) -> i64 {
        let p = self.period_ns as i128;
        let mut w = e.rem_euclid(p);
        if w > p / 2 {
            w -= p;
        }
        w as i64
    }

    fn slew(&mut self, error: i64) -> i64 {
        self.error_ns = error;
        if error.abs() <= TOLERANCE_NS {
            self.settled += 1;
            if self.settled >= SETTLE_SAMPLES {
                self.state = LockState::Locked;
                self.outliers = 0;
            }
        } else {
            self.settled = 0;
        }
        let max = self.cfg.max_step_ns as i64;
        -error.clamp(-max, max)
    }

    fn track(&mut self, error: i64) -> i64 {
        if error.abs() > GATE_NS {
            self.outliers += 1;
            if self.outliers >= GATE_SAMPLES {
                self.state = LockState::Slewing;
                self.settled = 0;
            }
            return 0;
        }
        self.outliers = 0;
        self.tracked = true;
        self.error_ns += (error - self.error_ns) / 16;
        -(error / 16).clamp(-LOCKED_STEP_NS, LOCKED_STEP_NS)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rt::clock::MockClock;
    use rt::periodic::PeriodicLoop;

    const P: u64 = 2_000_000;

    fn cfg() -> LockConfig {
        LockConfig {
            enabled: true,
            margin_ns: 50_000,
            max_step_ns: 20_000,
        }
    }

    /// A simulated IMU on its own crystal: sample k arrives at `phase + k·period·(1 − ppm)`
    /// plus a transfer jitter of a few µs, from a seeded generator.
    struct DriftingImu {
        phase_ns: f64,
        period_ns: f64,
        next: u64,
        jitter: rand_xoshiro::SplitMix64,
    }

    impl DriftingImu {
        fn new(phase_ns: u64, ppm: f64, seed: u64) -> DriftingImu {
            use rand::SeedableRng as _;
            DriftingImu {
                phase_ns: phase_ns as f64,
                period_ns: P as f64 * (1.0 - ppm * 1e-6),
                next: 0,
                jitter: rand_xoshiro::SplitMix64::seed_from_u64(seed),
            }
        }

        fn at(&self, k: u64) -> f64 {
            self.phase_ns + k as f64 * self.period_ns
        }

        /// The newest sample that arrived by `now` (sequence, arrival stamp).
        fn newest(&mut self, now: u64) -> Option<(u64, u64)> {
            use rand::RngExt as _;
            while self.at(self.next + 1) <= now as f64 {
                self.next += 1;
            }
            let at = self.at(self.next) + self.jitter.random_range(0.0..5_000.0);
            (at <= now as f64).then_some((self.next, at as u64))
        }
    }

    /// Runs `ticks` ticks of a loop locked to `imu` on a mock clock; returns, per tick, the
    /// state and the offset of the tick after the newest sample's ideal arrival, and checks
    /// every interval is a period within the lock's step.
    fn run(
        lock: &mut TickLock,
        lp: &mut PeriodicLoop<MockClock>,
        imu: &mut DriftingImu,
        ticks: usize,
        quiet: impl Fn(usize) -> bool,
    ) -> Vec<(LockState, f64)> {
        let mut out = Vec::with_capacity(ticks);
        let mut last = None;
        for k in 0..ticks {
            let t = lp.wait_next();
            assert_eq!(t.lateness_ns, 0);
            if let Some(prev) = last {
                let interval = t.deadline_ns as i64 - prev as i64;
                assert!((interval - P as i64).abs() <= 20_000, "interval {interval}");
            }
            last = Some(t.deadline_ns);
            let sample = if quiet(k) {
                None
            } else {
                imu.newest(t.woke_ns)
            };
            let ideal = sample.map_or(f64::NAN, |(seq, _)| imu.at(seq));
            let shift = lock.on_tick(t.deadline_ns, sample.or(lock.last_sample));
            lp.shift_ns(shift);
            out.push((lock.state(), t.deadline_ns as f64 - ideal));
        }
        out
    }

    #[test]
    fn the_lock_converges_and_tracks_a_drifting_imu() {
        for (ppm, phase) in [(0.0, 1_700_000), (40.0, 300_000), (-100.0, 1_000_000)] {
            let clock = MockClock::new(5 * P);
            let mut lp = PeriodicLoop::starting_at(clock.clone(), P, 5 * P);
            let mut lock = TickLock::new(cfg(), P);
            for _ in 0..MIN_COSTS {
                lock.action_cost(80_000);
            }
            let lead = lock.lead_ns() as f64;
            assert_eq!(lead, 130_000.0);
            let mut imu = DriftingImu::new(5 * P + phase, ppm, 7);
            // 100 s of ticks: a −100 ppm IMU drifts 10 ms, five periods, in that time.
            let trace = run(&mut lock, &mut lp, &mut imu, 50_000, |_| false);
            let locked_at = trace
                .iter()
                .position(|(s, _)| *s == LockState::Locked)
                .expect("the lock converges");
            // A millisecond off at 20 µs a tick, and the settling samples.
            assert!(locked_at < 150, "{ppm} ppm: locked at tick {locked_at}");
            for (k, (state, offset)) in trace.iter().enumerate().skip(locked_at) {
                assert_eq!(*state, LockState::Locked, "{ppm} ppm, tick {k}");
                // The tick lands the lead after the sample: its mean jitter (2.5 µs) and the
                // drift's lag besides.
                assert!(
                    (offset - lead).abs() < 8_000.0,
                    "{ppm} ppm, tick {k}: {offset}"
                );
            }
            assert!(
                lock.phase_error_ns().abs() < 6_000,
                "{}",
                lock.phase_error_ns()
            );
            assert_eq!(lp.missed(), 0);
            assert_eq!(lock.losses(), 0);
        }
    }

    #[test]
    fn losing_the_imu_frees_the_grid_counted_and_its_return_locks_again() {
        let clock = MockClock::new(100 * P);
        let mut lp = PeriodicLoop::starting_at(clock.clone(), P, 100 * P);
        let mut lock = TickLock::new(cfg(), P);
        let mut imu = DriftingImu::new(100 * P + 900_000, -100.0, 3);
        let quiet = |k: usize| (2_000..3_000).contains(&k);
        let trace = run(&mut lock, &mut lp, &mut imu, 4_000, quiet);
        assert_eq!(trace[1_999].0, LockState::Locked);
        // Ten quiet periods, then free: the grid keeps its phase, no step.
        assert_eq!(
            trace[2_000 + LOST_AFTER_PERIODS as usize - 2].0,
            LockState::Locked
        );
        assert_eq!(
            trace[2_000 + LOST_AFTER_PERIODS as usize + 1].0,
            LockState::Free
        );
        assert_eq!(lock.losses(), 1);
        // Back: slewing (the IMU drifted 0.2 µs a tick meanwhile), then locked again.
        assert_eq!(trace[3_000].0, LockState::Slewing);
        assert_eq!(trace[3_999].0, LockState::Locked);
        assert!((trace[3_999].1 - lock.lead_ns() as f64).abs() < 8_000.0);
        assert_eq!(lock.losses(), 1);
    }

    #[test]
    fn a_free_lock_never_moves_the_grid() {
        let mut lock = TickLock::new(
            LockConfig {
                enabled: false,
                ..cfg()
            },
            P,
        );
        for k in 0..100u64 {
            assert_eq!(lock.on_tick(k * P, Some((k, k * P + 500_000))), 0);
        }
        assert_eq!(lock.state(), LockState::Free);
        assert_eq!(lock.phase_error_ns(), 0);
    }

    #[test]
    fn the_lead_is_the_margin_plus_the_costs_90th_percentile() {
        let mut lock = TickLock::new(cfg(), P);
        assert_eq!(lock.lead_ns(), INITIAL_COST_NS + 50_000);
        for k in 0..COST_WINDOW {
            // Five preempted steps (900 µs) and five slow ones in the window do not set the
            // lead: the 90th percentile does.
            lock.action_cost(match k % 20 {
                3 => 900_000,
                7 => 120_000,
                11 => 100_000,
                _ => 70_000,
            });
        }
        assert_eq!(lock.lead_ns(), 150_000);
        for _ in 0..COST_WINDOW {
            lock.action_cost(60_000);
        }
        assert_eq!(lock.lead_ns(), 110_000);
        // Never more than half a period.
        for _ in 0..COST_WINDOW {
            lock.action_cost(5_000_000);
        }
        assert_eq!(lock.lead_ns(), P / 2);
    }

    #[test]
    fn a_locked_grid_ignores_a_late_stamp_and_slews_after_a_real_jump() {
        let mut lock = TickLock::new(cfg(), P);
        let lead = lock.lead_ns();
        let mut seq = 0;
        let mut tick = |lock: &mut TickLock, offset: u64| {
            seq += 1;
            let deadline = seq * P;
            lock.on_tick(deadline, Some((seq, deadline - offset)))
        };
        for _ in 0..SETTLE_SAMPLES {
            tick(&mut lock, lead);
        }
        assert_eq!(lock.state(), LockState::Locked);
        // One sample stamped 600 µs early (a stamp from a preempted sensing thread): not followed.
        assert_eq!(tick(&mut lock, lead + 600_000), 0);
        assert_eq!(lock.state(), LockState::Locked);
        assert_eq!(tick(&mut lock, lead), 0);
        // The IMU's phase jumps 500 µs for good: slewing after the gate's count.
        for _ in 0..GATE_SAMPLES {
            assert_eq!(tick(&mut lock, lead + 500_000), 0);
        }
        assert_eq!(lock.state(), LockState::Slewing);
        assert_eq!(tick(&mut lock, lead + 500_000), -20_000);
    }
}
