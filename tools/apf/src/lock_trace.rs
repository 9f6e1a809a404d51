//! The tick lock over a run: control's lock state, phase error and lead from every status it
//! published, second by second, for the report (does the lock track a drifting IMU for the
//! whole run, or only at its end?).

use serde::{Deserialize, Serialize};
use shm_types::{ControlStatus, lock_states};

/// Rows the report prints at most (the JSON keeps them all, one per window).
pub const MAX_ROWS: usize = 10;

/// One second of statuses.
#[derive(Debug, Clone, Copy, Default)]
struct Second {
    statuses: u64,
    locked: u64,
    err_min_ns: i64,
    err_max_ns: i64,
    err_sum_ns: i64,
    lead_min_ns: u64,
    lead_max_ns: u64,
}

impl Second {
    fn add(&mut self, s: &ControlStatus) {
        if s.lock_state == lock_states::LOCKED {
            let e = i64::from(s.lock_phase_error_ns);
            if self.locked == 0 {
                (self.err_min_ns, self.err_max_ns) = (e, e);
                (self.lead_min_ns, self.lead_max_ns) = (s.lock_lead_ns, s.lock_lead_ns);
            }
            self.locked += 1;
            self.err_min_ns = self.err_min_ns.min(e);
            self.err_max_ns = self.err_max_ns.max(e);
            self.err_sum_ns += e;
            self.lead_min_ns = self.lead_min_ns.min(s.lock_lead_ns);
            self.lead_max_ns = self.lead_max_ns.max(s.lock_lead_ns);
        }
        self.statuses += 1;
    }

    fn merge(&mut self, o: &Second) {
        if o.locked > 0 {
            if self.locked == 0 {
                (self.err_min_ns, self.err_max_ns) = (o.err_min_ns, o.err_max_ns);
                (self.lead_min_ns, self.lead_max_ns) = (o.lead_min_ns, o.lead_max_ns);
            }
            self.err_min_ns = self.err_min_ns.min(o.err_min_ns);
            self.err_max_ns = self.err_max_ns.max(o.err_max_ns);
            self.lead_min_ns = self.lead_min_ns.min(o.lead_min_ns);
            self.lead_max_ns = self.lead_max_ns.max(o.lead_max_ns);
        }
        self.locked += o.locked;
        self.err_sum_ns += o.err_sum_ns;
        self.statuses += o.statuses;
    }
}

/// Collects control's statuses by second since the run's start.
#[derive(Debug, Clone, Default)]
pub struct LockTrace {
    seconds: Vec<Second>,
    losses: u64,
    last_state: Option<u32>,
}

/// A stretch of the run, as the report gives it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LockWindow {
    /// From, s since the start.
    pub from_s: f64,
    /// To, s.
    pub to_s: f64,
    /// The share of control's statuses in it that said locked.
    pub locked_share: f64,
    /// The filtered phase error while locked (`ControlStatus::lock_phase_error_ns`): least,
    /// mean and largest, µs (0 when never locked).
    pub error_min_us: f64,
    /// Mean.
    pub error_mean_us: f64,
    /// Largest.
    pub error_max_us: f64,
    /// The lead while locked: least and largest, µs.
    pub lead_min_us: f64,
    /// Largest.
    pub lead_max_us: f64,
}

/// The lock over the run: its windows, the falls to free and the state at the end.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LockSummary {
    /// The run in windows of equal length (at most [`MAX_ROWS`]).
    pub windows: Vec<LockWindow>,
    /// Falls from slewing or locked to free (`ControlStatus::lock_losses` at the end).
    pub losses: u64,
    /// The state at the end (`free`, `slewing`, `locked`).
    pub final_state: String,
}

impl LockTrace {
    /// A status published `since_start_ns` after the run's start.
    pub fn observe(&mut self, s: &ControlStatus, since_start_ns: u64) {
        let k = (since_start_ns / 1_000_000_000) as usize;
        if k >= self.seconds.len() {
            // A stamp far past any run (a foreign clock) is not given a row of its own.
            if k > 7 * 24 * 3600 {
                return;
            }
            self.seconds.resize(k + 1, Second::default());
        }
        self.seconds[k].add(s);
        self.losses = s.lock_losses;
        self.last_state = Some(s.lock_state);
    }

    /// The summary (`None`: no status seen).
    pub fn summary(&self) -> Option<LockSummary> {
        let last = self.last_state?;
        let n = self.seconds.len();
        let per_row = n.div_ceil(MAX_ROWS).max(1);
        let windows = self
            .seconds
            .chunks(per_row)
            .enumerate()
            .map(|(i, chunk)| {
                let mut w = Second::default();
                for s in chunk {
                    w.merge(s);
                }
                let us = |ns: f64| ns / 1e3;
                LockWindow {
                    from_s: (i * per_row) as f64,
                    to_s: (i * per_row + chunk.len()) as f64,
                    locked_share: w.locked as f64 / w.statuses.max(1) as f64,
                    error_min_us: us(w.err_min_ns as f64),
                    error_mean_us: us(w.err_sum_ns as f64 / w.locked.max(1) as f64),
                    error_max_us: us(w.err_max_ns as f64),
                    lead_min_us: us(w.lead_min_ns as f64),
                    lead_max_us: us(w.lead_max_ns as f64),
                }
            })
            .collect();
        Some(LockSummary {
            windows,
            losses: self.losses,
            final_state: lock_states::name(last).to_string(),
        })
    }
}

impl LockSummary {
    /// The report's lines: one per window.
    pub fn lines(&self) -> String {
        let mut out = format!(
            "tick lock over the run ({} at the end, {} losses of the IMU): phase error while locked, µs\n",
            self.final_state, self.losses
        );
        for w in &self.windows {
            out.push_str(&format!(
                "  {:>5.0}–{:<5.0} s  locked {:>5.1} %  error {:>+7.1} .. {:>+7.1} (mean {:>+6.1})  lead {:.0}–{:.0}\n",
                w.from_s,
                w.to_s,
                100.0 * w.locked_share,
                w.error_min_us,
                w.error_max_us,
                w.error_mean_us,
                w.lead_min_us,
                w.lead_max_us
            ));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(state: u32, err_ns: i32, lead_ns: u64, losses: u64) -> ControlStatus {
        ControlStatus {
            lock_state: state,
            lock_phase_error_ns: err_ns,
            lock_lead_ns: lead_ns,
            lock_losses: losses,
            ..Default::default()
        }
    }

    #[test]
    fn a_run_is_summed_by_window_with_its_error_range_and_locked_share() {
        let mut t = LockTrace::default();
        assert!(t.summary().is_none());
        // 20 s at 500 statuses a second: slewing for the first half second, then locked
        // with an error that grows from −5 to +14 µs (a drift the lock follows late).
        for k in 0..10_000u64 {
            let at = k * 2_000_000;
            let s = if k < 250 {
                status(lock_states::SLEWING, 300_000, 200_000, 0)
            } else {
                let e = -5_000 + (k as i32 / 500) * 1_000;
                status(lock_states::LOCKED, e, 180_000 + k % 3, 0)
            };
            t.observe(&s, at);
        }
        let s = t.summary().unwrap();
        assert_eq!(s.windows.len(), 10);
        assert_eq!(s.final_state, "locked");
        let first = &s.windows[0];
        assert_eq!((first.from_s, first.to_s), (0.0, 2.0));
        assert!((first.locked_share - 0.75).abs() < 1e-9, "{first:?}");
        // Slewing statuses do not count in the error.
        assert_eq!((first.error_min_us, first.error_max_us), (-5.0, -4.0));
        let last = &s.windows[9];
        assert_eq!((last.error_min_us, last.error_max_us), (13.0, 14.0));
        assert_eq!(last.error_mean_us, 13.5);
        assert_eq!((last.lead_min_us, last.lead_max_us), (180.0, 180.002));
        assert!(s.lines().contains("locked  75.0 %"), "{}", s.lines());
    }

    #[test]
    fn a_lost_imu_shows_as_a_window_never_locked_and_the_losses_count() {
        let mut t = LockTrace::default();
        for k in 0..1_500u64 {
            let locked = !(500..1_000).contains(&k);
            let s = if locked {
                status(lock_states::LOCKED, 2_000, 150_000, u64::from(k >= 1_000))
            } else {
                status(lock_states::FREE, 0, 150_000, 1)
            };
            t.observe(&s, k * 2_000_000);
        }
        let s = t.summary().unwrap();
        assert_eq!(s.windows.len(), 3);
        assert_eq!(s.windows[1].locked_share, 0.0);
        assert_eq!(s.windows[1].error_max_us, 0.0);
        assert_eq!(s.losses, 1);
    }
}
