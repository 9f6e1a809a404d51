//! Excitation trajectories: the paper's 1–3 Hz sine segments plus a slow sine, a multisine,
//! a chirp and steps, each faded in and out around the joint's home angle, inside its limits
//! and below a fraction of its velocity limit.

use std::f64::consts::TAU;

/// What to play.
#[derive(Debug, Clone, PartialEq)]
pub struct ExciteConfig {
    /// Sample rate of the written trajectory, Hz.
    pub rate_hz: f64,
    /// Largest excursion from home, rad (reduced to fit limits and speed).
    pub amplitude_rad: f64,
    /// Sine segment frequencies, Hz (the paper's 1–3 Hz).
    pub sine_freqs_hz: Vec<f64>,
    /// Duration of each sine segment, s.
    pub sine_s: f64,
    /// Chirp start and end frequency, Hz, and duration, s.
    pub chirp: (f64, f64, f64),
    /// Number of steps and how long each level is held, s.
    pub steps: (usize, f64),
    /// Fraction of the velocity limit that desired motion may reach.
    pub velocity_fraction: f64,
    /// Rest at home at start and end, s.
    pub rest_s: f64,
}

impl Default for ExciteConfig {
    fn default() -> Self {
        ExciteConfig {
            rate_hz: 200.0,
            amplitude_rad: 0.25,
            sine_freqs_hz: vec![1.0, 1.5, 2.0, 2.5, 3.0],
            sine_s: 5.0,
            chirp: (0.5, 6.0, 14.0),
            steps: (8, 1.0),
            velocity_fraction: 0.5,
            rest_s: 1.5,
        }
    }
}

impl ExciteConfig {
    /// A shorter schedule with every kind of segment, for quick checks.
    pub fn short(total_s: f64) -> Self {
        let d = Self::default();
        let k = (total_s / d.duration_s()).clamp(0.1, 10.0);
        ExciteConfig {
            sine_s: d.sine_s * k,
            chirp: (d.chirp.0, d.chirp.1, d.chirp.2 * k),
            steps: (((d.steps.0 as f64 * k).round() as usize).max(4), d.steps.1),
            rest_s: d.rest_s * k.min(1.0),
            ..d
        }
    }

    /// Total duration, s.
    pub fn duration_s(&self) -> f64 {
        let slow = self.sine_s;
        let multi = self.sine_s;
        2.0 * self.rest_s
            + slow
            + multi
            + self.sine_s * self.sine_freqs_hz.len() as f64
            + self.chirp.2
            + self.steps.0 as f64 * self.steps.1
    }
}

/// Where a joint may go.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointRange {
    /// Centre of the motion, rad.
    pub home_rad: f64,
    /// Lower joint limit, rad.
    pub lo_rad: f64,
    /// Upper joint limit, rad.
    pub hi_rad: f64,
    /// Velocity limit, rad/s.
    pub velocity_limit_rad_s: f64,
}

/// Why a trajectory cannot be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExciteError {
    /// The home angle is outside the limits.
    #[error("joint {index}: home {home_rad} rad is not inside [{lo_rad}, {hi_rad}]")]
    HomeOutsideLimits {
        /// Joint index.
        index: usize,
        /// Home angle.
        home_rad: f64,
        /// Lower limit.
        lo_rad: f64,
        /// Upper limit.
        hi_rad: f64,
    },
    /// Nonsense configuration.
    #[error("invalid excitation configuration: {0}")]
    Config(&'static str),
}

/// One segment's offset from home as a function of time since the segment started.
type Segment<'a> = Box<dyn Fn(f64) -> f64 + 'a>;

fn fade(t: f64, dur: f64, ramp: f64) -> f64 {
    let ramp = ramp.min(0.5 * dur).max(1e-9);
    let x = (t / ramp).min((dur - t) / ramp).clamp(0.0, 1.0);
    0.5 - 0.5 * (std::f64::consts::PI * x).cos()
}

/// One joint's desired angle at each sample time. `phase` staggers joints so that they do
/// not all reverse at once.
fn profile(cfg: &ExciteConfig, r: &JointRange, phase: f64, t_s: &[f64]) -> Vec<f64> {
    let margin = 0.9;
    let room = ((r.hi_rad - r.home_rad).min(r.home_rad - r.lo_rad) * margin).max(0.0);
    let a = cfg.amplitude_rad.min(room);
    let vmax = cfg.velocity_fraction * r.velocity_limit_rad_s;
    let amp_at = |f: f64| a.min(vmax / (TAU * f));
    let ramp = 0.3;
    let mut segments: Vec<(f64, Segment<'_>)> = Vec::new();
    segments.push((cfg.rest_s, Box::new(|_| 0.0)));
    let slow = 0.4;
    segments.push((
        cfg.sine_s,
        Box::new(move |t| amp_at(slow) * (TAU * slow * t + phase).sin() * fade(t, cfg.sine_s, 0.8)),
    ));
    for &f in &cfg.sine_freqs_hz {
        segments.push((
            cfg.sine_s,
            Box::new(move |t| amp_at(f) * (TAU * f * t + phase).sin() * fade(t, cfg.sine_s, ramp)),
        ));
    }
    let (f0, f1, dur) = cfg.chirp;
    segments.push((
        dur,
        Box::new(move |t| {
            // Exponential sweep: equal time per octave.
            let k = (f1 / f0).ln() / dur;
            let f = f0 * (k * t).exp();
            let ph = TAU * f0 * ((k * t).exp() - 1.0) / k;
            amp_at(f) * (ph + phase).sin() * fade(t, dur, ramp)
        }),
    ));
    let multi = [(0.7, 0.45), (1.7, 0.35), (3.3, 0.2)];
    segments.push((
        cfg.sine_s,
        Box::new(move |t| {
            multi
                .iter()
                .map(|&(f, w)| w * amp_at(f) * (TAU * f * t + phase * f).sin())
                .sum::<f64>()
                * fade(t, cfg.sine_s, ramp)
        }),
    ));
    let (n_steps, hold) = cfg.steps;
    let levels = [0.5, -0.5, 1.0, -1.0, 0.25, -0.75, 0.75, 0.0];
    segments.push((
        n_steps as f64 * hold,
        Box::new(move |t| {
            let i = ((t / hold) as usize).min(n_steps.saturating_sub(1));
            if i + 1 == n_steps {
                0.0
            } else {
                a * levels[i % levels.len()]
            }
        }),
    ));
    segments.push((cfg.rest_s, Box::new(|_| 0.0)));
    t_s.iter()
        .map(|&t| {
            let mut start = 0.0;
            for (dur, f) in &segments {
                if t < start + dur {
                    return r.home_rad + f(t - start);
                }
                start += dur;
            }
            r.home_rad
        })
        .collect()
}

/// The excitation for every joint: sample times and one desired-angle column per joint.
pub fn excitation(
    cfg: &ExciteConfig,
    joints: &[JointRange],
) -> Result<(Vec<f64>, Vec<Vec<f64>>), ExciteError> {
    if !(cfg.rate_hz > 0.0 && cfg.amplitude_rad >= 0.0 && cfg.sine_s > 0.0) {
        return Err(ExciteError::Config(
            "rate, amplitude and durations must be positive",
        ));
    }
    if cfg.rate_hz > crate::plant::MAX_RATE_HZ {
        return Err(ExciteError::Config(
            "the rate must be at most 10000 Hz (--rate-hz is in Hz)",
        ));
    }
    let samples = cfg.duration_s() * cfg.rate_hz;
    if samples.is_nan() || samples > 1e8 {
        return Err(ExciteError::Config(
            "duration × rate is above 10^8 samples: shorten --duration",
        ));
    }
    if !(cfg.chirp.0 > 0.0 && cfg.chirp.1 > cfg.chirp.0 && cfg.chirp.2 > 0.0) {
        return Err(ExciteError::Config(
            "chirp needs 0 < f0 < f1 and a duration",
        ));
    }
    for (index, r) in joints.iter().enumerate() {
        if !(r.lo_rad < r.home_rad && r.home_rad < r.hi_rad) {
            return Err(ExciteError::HomeOutsideLimits {
                index,
                home_rad: r.home_rad,
                lo_rad: r.lo_rad,
                hi_rad: r.hi_rad,
            });
        }
    }
    let n = (cfg.duration_s() * cfg.rate_hz).round() as usize + 1;
    let t: Vec<f64> = (0..n).map(|i| i as f64 / cfg.rate_hz).collect();
    let cols = joints
        .iter()
        .enumerate()
        .map(|(i, r)| profile(cfg, r, i as f64 * 0.7, &t))
        .collect();
    Ok((t, cols))
}

/// The trajectory as CSV: `t` then `<joint>.q_des`.
pub fn to_csv(names: &[String], t_s: &[f64], cols: &[Vec<f64>]) -> String {
    let mut s = String::from("t");
    for n in names {
        s.push_str(&format!(",{n}.q_des"));
    }
    s.push('\n');
    for (i, t) in t_s.iter().enumerate() {
        s.push_str(&format!("{t:.6}"));
        for c in cols {
            s.push_str(&format!(",{:.7}", c[i]));
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rate_past_10_khz_or_a_run_past_10e8_samples_is_refused_not_allocated() {
        for rate_hz in [20_000.0, 1e12, f64::NAN, f64::INFINITY] {
            let cfg = ExciteConfig {
                rate_hz,
                ..Default::default()
            };
            assert!(excitation(&cfg, &[range()]).is_err(), "{rate_hz}");
        }
        let ok = ExciteConfig {
            rate_hz: 10_000.0,
            ..Default::default()
        };
        assert!(ok.duration_s() * ok.rate_hz <= 1e8);
    }

    fn range() -> JointRange {
        JointRange {
            home_rad: 0.2,
            lo_rad: 0.0,
            hi_rad: 1.0,
            velocity_limit_rad_s: 4.0,
        }
    }

    #[test]
    fn stays_inside_limits_and_below_speed() {
        let cfg = ExciteConfig::default();
        let (t, cols) = excitation(&cfg, &[range()]).unwrap();
        assert!((t.last().unwrap() - cfg.duration_s()).abs() < 1e-9);
        assert!((cfg.duration_s() - 60.0).abs() < 1e-9);
        let q = &cols[0];
        let lo = q.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = q.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        // Home is 0.2 above the lower limit: the amplitude shrinks to 0.9·0.2.
        assert!(lo >= 0.0 + 0.02 - 1e-9 && hi <= 1.0, "{lo} {hi}");
        assert!(hi - 0.2 > 0.15, "uses its room: {hi}");
        // Continuous motion stays below half the speed limit (steps excepted: they jump).
        let steps_from = cfg.duration_s() - cfg.rest_s - cfg.steps.0 as f64 * cfg.steps.1;
        for i in 1..t.len() {
            if t[i] < steps_from {
                let v = (q[i] - q[i - 1]) * cfg.rate_hz;
                assert!(v.abs() <= 0.5 * 4.0 * 1.1, "t={} v={v}", t[i]);
            }
        }
        // Starts and ends at home.
        assert!((q[0] - 0.2).abs() < 1e-12 && (q[q.len() - 1] - 0.2).abs() < 1e-12);
    }

    #[test]
    fn contains_the_paper_sine_frequencies() {
        let cfg = ExciteConfig::default();
        let (t, cols) = excitation(&cfg, &[range()]).unwrap();
        // The 2 Hz segment: rest, 5 s slow sine, then the 1 Hz and 1.5 Hz segments before it.
        let start = ((cfg.rest_s + 3.0 * cfg.sine_s + 1.0) * cfg.rate_hz) as usize;
        let seg = &cols[0][start..start + 400];
        let ts = &t[start..start + 400];
        let power = |f: f64| {
            let (mut c, mut s) = (0.0, 0.0);
            for (x, t) in seg.iter().zip(ts) {
                c += (x - 0.2) * (TAU * f * t).cos();
                s += (x - 0.2) * (TAU * f * t).sin();
            }
            c * c + s * s
        };
        assert!(power(2.0) > 50.0 * power(1.0).max(power(3.0)));
    }

    #[test]
    fn rejects_home_outside_limits() {
        let mut r = range();
        r.home_rad = 2.0;
        assert!(matches!(
            excitation(&ExciteConfig::default(), &[r]),
            Err(ExciteError::HomeOutsideLimits { index: 0, .. })
        ));
    }
}
