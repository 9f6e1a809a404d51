//! Latency budgets and the gate that judges them.
//!
//! A [`Budget`] says "stage S at percentile P must stay ≤ L ns" (percentile 100 = the maximum:
//! every single sample). [`gate`] judges histograms against budgets and returns one
//! [`Verdict`] per budget; a stage with no samples fails its budget, since nothing was shown.

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use shm_types::LatencySnapshot;

/// One latency budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    /// Budget name as reported (usually the stage name).
    pub name: String,
    /// Stage whose histogram is judged.
    pub stage: String,
    /// Percentile in (0, 100]; 100 means the maximum.
    pub percentile: f64,
    /// Limit, ns.
    pub limit_ns: u64,
}

impl Budget {
    /// A budget on `stage` named after it.
    pub fn new(stage: &str, percentile: f64, limit_ns: u64) -> Budget {
        Budget {
            name: stage.to_string(),
            stage: stage.to_string(),
            percentile,
            limit_ns,
        }
    }

    /// Checks the percentile is in range.
    pub fn validate(&self) -> Result<(), BudgetError> {
        if !(self.percentile > 0.0 && self.percentile <= 100.0) {
            return Err(BudgetError::Percentile {
                name: self.name.clone(),
                percentile: self.percentile,
            });
        }
        Ok(())
    }
}

/// A budget that cannot be judged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BudgetError {
    /// Snapshots do not carry this percentile.
    #[error(
        "budget '{name}': percentile {percentile} is not published in snapshots (use 50, 90, 99, 99.9 or 100)"
    )]
    NotPublished {
        /// Budget name.
        name: String,
        /// The percentile.
        percentile: f64,
    },
    /// Percentile outside (0, 100].
    #[error("budget '{name}': percentile {percentile} is outside (0, 100]")]
    Percentile {
        /// Budget name.
        name: String,
        /// The bad percentile.
        percentile: f64,
    },
}

/// The judgement of one budget, shaped as the run report's `budgets` entries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    /// Budget name.
    pub name: String,
    /// Percentile judged.
    pub percentile: f64,
    /// Limit, ns.
    pub limit_ns: u64,
    /// Observed value at that percentile, ns (0 when the stage had no samples).
    pub observed_ns: u64,
    /// Samples behind the observation.
    pub samples: u64,
    /// Passed: samples exist and the observation is within the limit.
    pub ok: bool,
}

/// The latency budgets `apf up` judges for a robot: inference p99, action delay max, control
/// jitter p99, from its profile.
pub fn of_profile(p: &robots::RobotProfile) -> Vec<Budget> {
    let ns = |ms: f64| (ms * 1e6).round() as u64;
    vec![
        Budget {
            name: "inference".into(),
            stage: "inference".into(),
            percentile: 99.0,
            limit_ns: ns(p.inference_budget_ms),
        },
        Budget {
            name: "action_delay".into(),
            stage: "action_delay".into(),
            percentile: 100.0,
            limit_ns: ns(p.action_delay_budget_ms),
        },
        Budget {
            name: "control_jitter".into(),
            stage: "control_jitter".into(),
            percentile: 99.0,
            limit_ns: ns(p.control_jitter_budget_ms),
        },
    ]
}

/// The value of `h` at `percentile` (100 → max), or `None` when empty.
pub fn observed(h: &Histogram<u64>, percentile: f64) -> Option<u64> {
    if h.is_empty() {
        return None;
    }
    Some(if percentile >= 100.0 {
        h.max()
    } else {
        h.value_at_percentile(percentile)
    })
}

/// Judges each budget against the histogram `lookup` gives for its stage.
pub fn gate<'h, F>(budgets: &[Budget], mut lookup: F) -> Result<Vec<Verdict>, BudgetError>
where
    F: FnMut(&str) -> Option<&'h Histogram<u64>>,
{
    budgets
        .iter()
        .map(|b| {
            b.validate()?;
            let h = lookup(&b.stage);
            let obs = h.and_then(|h| observed(h, b.percentile));
            Ok(Verdict {
                name: b.name.clone(),
                percentile: b.percentile,
                limit_ns: b.limit_ns,
                observed_ns: obs.unwrap_or(0),
                samples: h.map_or(0, |h| h.len()),
                ok: obs.is_some_and(|o| o <= b.limit_ns),
            })
        })
        .collect()
}

/// The value a published [`LatencySnapshot`] holds for `percentile`, if it holds one
/// (snapshots carry p50, p90, p99, p99.9 and the max).
pub fn snapshot_value(s: &LatencySnapshot, percentile: f64) -> Option<u64> {
    const EPS: f64 = 1e-9;
    let p = percentile;
    if (p - 50.0).abs() < EPS {
        Some(s.p50_ns)
    } else if (p - 90.0).abs() < EPS {
        Some(s.p90_ns)
    } else if (p - 99.0).abs() < EPS {
        Some(s.p99_ns)
    } else if (p - 99.9).abs() < EPS {
        Some(s.p999_ns)
    } else if (p - 100.0).abs() < EPS {
        Some(s.max_ns)
    } else {
        None
    }
}

/// Judges budgets against published snapshots (what a supervisor or monitor sees). Only the
/// percentiles a snapshot carries can be judged; others are refused.
pub fn gate_snapshots<'s, F>(budgets: &[Budget], mut lookup: F) -> Result<Vec<Verdict>, BudgetError>
where
    F: FnMut(&str) -> Option<&'s LatencySnapshot>,
{
    budgets
        .iter()
        .map(|b| {
            b.validate()?;
            let probe = LatencySnapshot::default();
            if snapshot_value(&probe, b.percentile).is_none() {
                return Err(BudgetError::NotPublished {
                    name: b.name.clone(),
                    percentile: b.percentile,
                });
            }
            let snap = lookup(&b.stage).filter(|s| s.count > 0);
            let obs = snap.and_then(|s| snapshot_value(s, b.percentile));
            Ok(Verdict {
                name: b.name.clone(),
                percentile: b.percentile,
                limit_ns: b.limit_ns,
                observed_ns: obs.unwrap_or(0),
                samples: snap.map_or(0, |s| s.count),
                ok: obs.is_some_and(|o| o <= b.limit_ns),
            })
        })
        .collect()
}

/// True when every verdict passed.
pub fn all_ok(verdicts: &[Verdict]) -> bool {
    verdicts.iter().all(|v| v.ok)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::{Clock, MockClock};
    use crate::latency::{new_histogram, record_clamped};
    use crate::periodic::PeriodicLoop;

    #[test]
    fn a_percentile_budget_passes_below_and_fails_above_its_limit() {
        let mut h = new_histogram();
        for v in 1..=100u64 {
            record_clamped(&mut h, v * 100_000); // 0.1 .. 10 ms
        }
        let budgets = [
            Budget::new("inference", 99.0, 12_000_000),
            Budget::new("inference", 50.0, 1_000_000),
        ];
        let v = gate(&budgets, |_| Some(&h)).unwrap();
        assert!(v[0].ok, "{v:?}");
        assert!(!v[1].ok, "p50 is 5 ms > 1 ms: {v:?}");
        assert!((v[1].observed_ns as i64 - 5_000_000).abs() < 10_000);
        assert!(!all_ok(&v));
    }

    #[test]
    fn a_max_budget_is_broken_by_a_single_sample() {
        let mut h = new_histogram();
        for _ in 0..10_000 {
            record_clamped(&mut h, 1_000_000);
        }
        let b = [Budget::new("action_delay", 100.0, 20_000_000)];
        assert!(gate(&b, |_| Some(&h)).unwrap()[0].ok);
        record_clamped(&mut h, 21_000_000);
        let v = gate(&b, |_| Some(&h)).unwrap();
        assert!(!v[0].ok);
        assert!(v[0].observed_ns >= 21_000_000);
    }

    #[test]
    fn a_stage_without_samples_fails_and_a_bad_percentile_is_refused() {
        let b = [Budget::new("missing", 99.0, 1)];
        let v = gate(&b, |_| None).unwrap();
        assert!(!v[0].ok);
        assert_eq!(v[0].samples, 0);
        let bad = [Budget::new("x", 0.0, 1)];
        assert!(gate(&bad, |_| None).is_err());
        let bad = [Budget::new("x", 100.5, 1)];
        assert!(gate(&bad, |_| None).is_err());
    }

    #[test]
    fn snapshots_are_judged_on_the_percentiles_they_carry() {
        let mut h = new_histogram();
        for v in 1..=1000u64 {
            record_clamped(&mut h, v * 10_000);
        }
        let snap = crate::latency::snapshot_of("inference", &h);
        let b = [
            Budget::new("inference", 99.0, 12_000_000),
            Budget::new("inference", 100.0, 9_000_000),
        ];
        let v = gate_snapshots(&b, |s| (s == "inference").then_some(&snap)).unwrap();
        assert!(v[0].ok && !v[1].ok, "{v:?}");
        assert_eq!(v[0].samples, 1000);
        let odd = [Budget::new("inference", 95.0, 1)];
        assert!(matches!(
            gate_snapshots(&odd, |_| Some(&snap)),
            Err(BudgetError::NotPublished { .. })
        ));
        let none = gate_snapshots(&b, |_| None).unwrap();
        assert!(none.iter().all(|v| !v.ok && v.samples == 0));
    }

    #[test]
    fn loop_jitter_from_the_mock_clock_is_judged_by_the_gate() {
        // The control-jitter budget end to end: a periodic loop on the mock clock with a few
        // late wake-ups, its lateness recorded, and the gate judging the p99 and the max.
        let clock = MockClock::new(0);
        let mut lp = PeriodicLoop::new(clock.clone(), 2_000_000);
        let mut h = new_histogram();
        for k in 0..1000u64 {
            if k % 100 == 0 {
                clock.push_lateness(300_000); // 1 % of wake-ups 300 µs late
            } else {
                clock.push_lateness(20_000);
            }
            let t = lp.wait_next();
            record_clamped(&mut h, t.lateness_ns);
            assert!(clock.now_ns() >= t.deadline_ns);
        }
        let budgets = [
            Budget::new("control_jitter", 98.0, 100_000),
            Budget::new("control_jitter", 100.0, 100_000),
        ];
        let v = gate(&budgets, |s| (s == "control_jitter").then_some(&h)).unwrap();
        assert!(v[0].ok, "98 % of wake-ups were 20 µs late: {v:?}");
        assert!(!v[1].ok, "the 300 µs outliers break a max budget: {v:?}");
        assert_eq!(lp.missed(), 0);
    }
}
