//! Where a gap lies: frequency response per band from sine segments or a chirp, error by
//! regime (velocity reversals, high speed, high torque, holds), lag, and the noise floor.

use std::f64::consts::TAU;

/// A complex number, for frequency responses.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct C64 {
    /// Real part.
    pub re: f64,
    /// Imaginary part.
    pub im: f64,
}

impl C64 {
    fn mul_conj(self, o: C64) -> C64 {
        C64 {
            re: self.re * o.re + self.im * o.im,
            im: self.im * o.re - self.re * o.im,
        }
    }
    /// Magnitude.
    pub fn abs(self) -> f64 {
        self.re.hypot(self.im)
    }
    /// Gain in dB.
    pub fn gain_db(self) -> f64 {
        20.0 * self.abs().max(1e-12).log10()
    }
    /// Phase in degrees.
    pub fn phase_deg(self) -> f64 {
        self.im.atan2(self.re).to_degrees()
    }
    /// Difference.
    pub fn minus(self, o: C64) -> C64 {
        C64 {
            re: self.re - o.re,
            im: self.im - o.im,
        }
    }
}

/// Band edges, Hz: centred on the paper's 1, 1.5, 2, 2.5 and 3 Hz sine segments, then wider.
pub const BAND_EDGES_HZ: [f64; 10] = [0.3, 0.75, 1.25, 1.75, 2.25, 2.75, 3.5, 5.0, 7.0, 10.0];

/// Noise standard deviation of a recorded angle, rad: robust (MAD) spread of the fourth
/// difference, which cancels smooth motion at these rates and keeps white noise
/// (√70 times larger) and quantisation.
pub fn noise_sigma(q: &[f64]) -> f64 {
    if q.len() < 10 {
        return 0.0;
    }
    let mut d: Vec<f64> = q
        .windows(5)
        .map(|w| (w[0] - 4.0 * w[1] + 6.0 * w[2] - 4.0 * w[3] + w[4]).abs())
        .collect();
    let mid = d.len() / 2;
    let (_, med, _) = d.select_nth_unstable_by(mid, f64::total_cmp);
    *med / 0.6745 / 70f64.sqrt()
}

/// Frequency response of one band for several series against the desired angle.
#[derive(Debug, Clone, PartialEq)]
pub struct BandResponse {
    /// Band lower edge, Hz.
    pub lo_hz: f64,
    /// Band upper edge, Hz.
    pub hi_hz: f64,
    /// Excitation-weighted mean frequency of the windows in the band, Hz.
    pub freq_hz: f64,
    /// Windows that fell in the band.
    pub windows: usize,
    /// One response per series (same order as given).
    pub response: Vec<C64>,
}

/// Windows `[start, end)` of about `len_s`, hopping `hop_s`, inside each span.
pub fn windows_in(
    t_s: &[f64],
    spans: &[(usize, usize)],
    len_s: f64,
    hop_s: f64,
) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    for &(a, b) in spans {
        if b <= a + 2 {
            continue;
        }
        let dt = (t_s[b - 1] - t_s[a]) / (b - a - 1) as f64;
        let len = ((len_s / dt).round() as usize).max(8);
        let hop = ((hop_s / dt).round() as usize).max(1);
        let mut s = a;
        while s + len <= b {
            out.push((s, s + len));
            s += hop;
        }
    }
    out
}

fn dominant_frequency(x: &[f64], dt: f64) -> Option<f64> {
    let n = x.len();
    let w: Vec<f64> = (0..n)
        .map(|i| 0.5 - 0.5 * (TAU * i as f64 / (n - 1) as f64).cos())
        .collect();
    let step = 0.05;
    let f_max = (0.4 / dt).min(BAND_EDGES_HZ[BAND_EDGES_HZ.len() - 1]);
    let mut best = (0.0, 0.0);
    let mut mags = Vec::new();
    let mut f = BAND_EDGES_HZ[0];
    while f <= f_max {
        let (c, s) = (TAU * f * dt).sin_cos();
        let rot = (s, c);
        let (mut pr, mut pi) = (1.0, 0.0);
        let (mut re, mut im) = (0.0, 0.0);
        for i in 0..n {
            re += w[i] * x[i] * pr;
            im -= w[i] * x[i] * pi;
            let nr = pr * rot.0 - pi * rot.1;
            pi = pr * rot.1 + pi * rot.0;
            pr = nr;
        }
        let m = re * re + im * im;
        mags.push((f, m));
        if m > best.1 {
            best = (f, m);
        }
        f += step;
    }
    if best.1 <= 0.0 {
        return None;
    }
    let i = mags.iter().position(|&(f, _)| f == best.0)?;
    if i == 0 || i + 1 >= mags.len() {
        return Some(best.0);
    }
    let (a, b, c) = (mags[i - 1].1.sqrt(), mags[i].1.sqrt(), mags[i + 1].1.sqrt());
    let den = a - 2.0 * b + c;
    let shift = if den.abs() > 1e-300 {
        0.5 * (a - c) / den
    } else {
        0.0
    };
    Some(best.0 + shift.clamp(-0.5, 0.5) * step)
}

/// The mean square of `x` (zero-mean) that the least-squares sinusoid with the `phasors`
/// (`(sin, cos)` of its phase per sample) explains; `None` when the fit is degenerate.
fn explained_by_sinusoid(x: &[f64], phasors: &[(f64, f64)]) -> Option<f64> {
    let (mut cc, mut ss, mut cs, mut xc, mut xs) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (i, &(s, c)) in phasors.iter().enumerate() {
        cc += c * c;
        ss += s * s;
        cs += c * s;
        xc += x[i] * c;
        xs += x[i] * s;
    }
    let det = cc * ss - cs * cs;
    if det.abs() < 1e-12 {
        return None;
    }
    let ac = (xc * ss - xs * cs) / det;
    let as_ = (xs * cc - xc * cs) / det;
    Some((ac * xc + as_ * xs) / x.len() as f64)
}

/// The Hann-windowed DFT of `v` (mean removed) at the frequency of `phasors`.
fn windowed_dft(v: &[f64], phasors: &[(f64, f64)], hann: &[f64]) -> C64 {
    let n = hann.len();
    let m = v.iter().sum::<f64>() / n as f64;
    let mut z = C64::default();
    for i in 0..n {
        let (s, c) = phasors[i];
        z.re += hann[i] * (v[i] - m) * c;
        z.im -= hann[i] * (v[i] - m) * s;
    }
    z
}

/// Per-band response of each of `series` to `q_des`, from windows where the desired angle
/// is close to one sinusoid (a sine segment, or a chirp seen over a short window).
pub fn band_responses(
    t_s: &[f64],
    q_des: &[f64],
    series: &[&[f64]],
    windows: &[(usize, usize)],
) -> Vec<BandResponse> {
    let nb = BAND_EDGES_HZ.len() - 1;
    let mut acc_num = vec![vec![C64::default(); series.len()]; nb];
    let mut acc_den = vec![0.0; nb];
    let mut acc_f = vec![0.0; nb];
    let mut count = vec![0usize; nb];
    for &(a, b) in windows {
        let n = b - a;
        let ts = &t_s[a..b];
        let dt = (ts[n - 1] - ts[0]) / (n - 1) as f64;
        let mean = q_des[a..b].iter().sum::<f64>() / n as f64;
        let x: Vec<f64> = q_des[a..b].iter().map(|v| v - mean).collect();
        let var = x.iter().map(|v| v * v).sum::<f64>() / n as f64;
        if var < 1e-8 {
            continue;
        }
        let Some(f) = dominant_frequency(&x, dt) else {
            continue;
        };
        let Some(band) = (0..nb).find(|&k| f >= BAND_EDGES_HZ[k] && f < BAND_EDGES_HZ[k + 1])
        else {
            continue;
        };
        // Least-squares sinusoid at f: how much of the motion is that one frequency?
        let w = TAU * f;
        let phasors: Vec<(f64, f64)> = ts.iter().map(|&t| (w * (t - ts[0])).sin_cos()).collect();
        let Some(explained) = explained_by_sinusoid(&x, &phasors) else {
            continue;
        };
        if explained < 0.8 * var {
            continue;
        }
        let hann: Vec<f64> = (0..n)
            .map(|i| 0.5 - 0.5 * (TAU * i as f64 / (n - 1) as f64).cos())
            .collect();
        let dft = |v: &[f64]| windowed_dft(v, &phasors, &hann);
        let qd = dft(&q_des[a..b]);
        let p = qd.abs().powi(2);
        for (k, s) in series.iter().enumerate() {
            let z = dft(&s[a..b]);
            let prod = z.mul_conj(qd);
            acc_num[band][k].re += prod.re;
            acc_num[band][k].im += prod.im;
        }
        acc_den[band] += p;
        acc_f[band] += p * f;
        count[band] += 1;
    }
    (0..nb)
        .filter(|&k| count[k] > 0 && acc_den[k] > 0.0)
        .map(|k| BandResponse {
            lo_hz: BAND_EDGES_HZ[k],
            hi_hz: BAND_EDGES_HZ[k + 1],
            freq_hz: acc_f[k] / acc_den[k],
            windows: count[k],
            response: acc_num[k]
                .iter()
                .map(|z| C64 {
                    re: z.re / acc_den[k],
                    im: z.im / acc_den[k],
                })
                .collect(),
        })
        .collect()
}

/// Operating regimes a sample can be in (several at once).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Regime {
    /// Within a short slow stretch between opposite velocities.
    VelocityReversal,
    /// Above 60 % of the 95th-percentile speed.
    HighSpeed,
    /// Above 60 % of the 95th-percentile commanded torque.
    HighTorque,
    /// A long slow stretch (holding a step or at rest).
    Hold,
}

impl Regime {
    /// All regimes.
    pub const ALL: [Regime; 4] = [
        Regime::VelocityReversal,
        Regime::HighSpeed,
        Regime::HighTorque,
        Regime::Hold,
    ];

    /// Name in the report.
    pub fn label(self) -> &'static str {
        match self {
            Regime::VelocityReversal => "velocity reversals",
            Regime::HighSpeed => "high speed",
            Regime::HighTorque => "high torque",
            Regime::Hold => "holds",
        }
    }

    /// Short name for plot labels.
    pub fn short_label(self) -> &'static str {
        match self {
            Regime::VelocityReversal => "reversal",
            Regime::HighSpeed => "high speed",
            Regime::HighTorque => "high torque",
            Regime::Hold => "hold",
        }
    }

    fn bit(self) -> u8 {
        1 << (self as u8)
    }
}

fn percentile(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut a: Vec<f64> = v.iter().map(|x| x.abs()).collect();
    let k = ((a.len() - 1) as f64 * p).round() as usize;
    let (_, x, _) = a.select_nth_unstable_by(k, f64::total_cmp);
    *x
}

/// Regime bit set per sample from velocity (rad/s) and commanded torque (N·m).
pub fn classify(t_s: &[f64], dq: &[f64], tau: &[f64]) -> Vec<u8> {
    let n = dq.len();
    let v_ref = percentile(dq, 0.95).max(1e-6);
    let tau_ref = percentile(tau, 0.95).max(1e-6);
    let slow = 0.1 * v_ref;
    let mut out = vec![0u8; n];
    for i in 0..n {
        if dq[i].abs() > 0.6 * v_ref {
            out[i] |= Regime::HighSpeed.bit();
        }
        if tau.get(i).is_some_and(|t| t.abs() > 0.6 * tau_ref) {
            out[i] |= Regime::HighTorque.bit();
        }
    }
    let mut i = 0;
    while i < n {
        if dq[i].abs() >= slow {
            i += 1;
            continue;
        }
        let a = i;
        while i < n && dq[i].abs() < slow {
            i += 1;
        }
        let b = i;
        let before = a.checked_sub(1).map(|k| dq[k].signum());
        let after = (b < n).then(|| dq[b].signum());
        let dur = t_s[b.min(n - 1)] - t_s[a];
        let reversal = dur < 0.25 && matches!((before, after), (Some(x), Some(y)) if x != y);
        let (lo, hi, bit) = if reversal {
            // Include a margin around the slow stretch: the transition itself matters.
            let pad = 4;
            (
                a.saturating_sub(pad),
                (b + pad).min(n),
                Regime::VelocityReversal.bit(),
            )
        } else if dur >= 0.25 {
            (a, b, Regime::Hold.bit())
        } else {
            (a, a, 0)
        };
        for o in &mut out[lo..hi] {
            *o |= bit;
        }
    }
    out
}

/// RMS of `err` over the samples in `regime`, and the fraction of samples in it.
pub fn regime_rms(mask: &[u8], err: &[f64], regime: Regime) -> (f64, f64) {
    let mut s = 0.0;
    let mut k = 0usize;
    for (m, e) in mask.iter().zip(err) {
        if m & regime.bit() != 0 {
            s += e * e;
            k += 1;
        }
    }
    if k == 0 {
        (0.0, 0.0)
    } else {
        ((s / k as f64).sqrt(), k as f64 / mask.len().max(1) as f64)
    }
}

/// Time shift, s, by which `real` lags `sim` (positive: real later), searched ±`max_s` over
/// the spans, with parabolic refinement.
pub fn lag_s(t_s: &[f64], real: &[f64], sim: &[f64], spans: &[(usize, usize)], max_s: f64) -> f64 {
    let dt = if t_s.len() > 1 {
        (t_s[t_s.len() - 1] - t_s[0]) / (t_s.len() - 1) as f64
    } else {
        return 0.0;
    };
    let kmax = (max_s / dt).round() as i64;
    let cost = |k: i64| {
        let mut s = 0.0;
        let mut n = 0usize;
        for &(a, b) in spans {
            for i in a..b {
                let j = i as i64 - k;
                if j >= a as i64 && j < b as i64 {
                    s += (real[i] - sim[j as usize]).powi(2);
                    n += 1;
                }
            }
        }
        if n == 0 { f64::INFINITY } else { s / n as f64 }
    };
    let costs: Vec<f64> = (-kmax..=kmax).map(cost).collect();
    let mut best = 0;
    for (i, c) in costs.iter().enumerate() {
        if *c < costs[best] {
            best = i;
        }
    }
    let mut k = best as f64 - kmax as f64;
    if best > 0 && best + 1 < costs.len() {
        let (a, b, c) = (costs[best - 1], costs[best], costs[best + 1]);
        let den = a - 2.0 * b + c;
        if den > 0.0 {
            k += (0.5 * (a - c) / den).clamp(-0.5, 0.5);
        }
    }
    k * dt
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn noise_sigma_sees_noise_not_motion() {
        let mut rng = Rng::new(1);
        let t: Vec<f64> = (0..4000).map(|i| i as f64 / 200.0).collect();
        let clean: Vec<f64> = t.iter().map(|t| 0.3 * (TAU * 3.0 * t).sin()).collect();
        assert!(noise_sigma(&clean) < 2e-5);
        let noisy: Vec<f64> = clean.iter().map(|q| q + 5e-4 * rng.normal()).collect();
        let s = noise_sigma(&noisy);
        assert!((s - 5e-4).abs() < 0.6e-4, "{s}");
    }

    #[test]
    fn band_response_of_a_known_lag() {
        // y is x delayed by 20 ms and scaled by 0.5: phase −7.2° per Hz... at 2 Hz −14.4°.
        let t: Vec<f64> = (0..2000).map(|i| i as f64 / 200.0).collect();
        let x: Vec<f64> = t.iter().map(|t| (TAU * 2.0 * t).sin()).collect();
        let y: Vec<f64> = t
            .iter()
            .map(|t| 0.5 * (TAU * 2.0 * (t - 0.02)).sin())
            .collect();
        let w = windows_in(&t, &[(0, 2000)], 1.5, 0.5);
        let b = band_responses(&t, &x, &[&y], &w);
        assert_eq!(b.len(), 1);
        assert!((b[0].freq_hz - 2.0).abs() < 0.02, "{}", b[0].freq_hz);
        let h = b[0].response[0];
        assert!((h.abs() - 0.5).abs() < 0.01, "{}", h.abs());
        assert!((h.phase_deg() + 14.4).abs() < 0.5, "{}", h.phase_deg());
    }

    #[test]
    fn steps_are_not_taken_for_sines() {
        let t: Vec<f64> = (0..800).map(|i| i as f64 / 200.0).collect();
        let x: Vec<f64> = t
            .iter()
            .map(|t| if (t * 2.0) as i64 % 2 == 0 { 0.0 } else { 1.0 })
            .collect();
        let w = windows_in(&t, &[(0, 800)], 1.5, 0.5);
        assert!(band_responses(&t, &x, &[&x], &w).is_empty());
    }

    #[test]
    fn regimes_find_reversals_holds_and_speed() {
        let t: Vec<f64> = (0..1000).map(|i| i as f64 / 200.0).collect();
        // A sine for 3 s, then a hold.
        let dq: Vec<f64> = t
            .iter()
            .map(|&t| if t < 3.0 { (TAU * t).cos() } else { 0.0 })
            .collect();
        let tau = dq.clone();
        let m = classify(&t, &dq, &tau);
        let at = |s: f64| m[(s * 200.0) as usize];
        assert!(at(0.25) & Regime::VelocityReversal.bit() != 0);
        assert!(at(0.5) & Regime::HighSpeed.bit() != 0);
        assert!(at(0.5) & Regime::VelocityReversal.bit() == 0);
        assert!(at(4.0) & Regime::Hold.bit() != 0);
        let err: Vec<f64> = m
            .iter()
            .map(|b| {
                if b & Regime::Hold.bit() != 0 {
                    1.0
                } else {
                    0.0
                }
            })
            .collect();
        let (rms, frac) = regime_rms(&m, &err, Regime::Hold);
        assert!(
            (rms - 1.0).abs() < 1e-12 && frac > 0.35 && frac < 0.45,
            "{frac}"
        );
    }

    #[test]
    fn lag_of_a_shifted_sine() {
        let t: Vec<f64> = (0..1000).map(|i| i as f64 / 200.0).collect();
        let sim: Vec<f64> = t.iter().map(|t| (TAU * 1.5 * t).sin()).collect();
        let real: Vec<f64> = t.iter().map(|t| (TAU * 1.5 * (t - 0.0237)).sin()).collect();
        let l = lag_s(&t, &real, &sim, &[(0, 1000)], 0.1);
        assert!((l - 0.0237).abs() < 0.0015, "{l}");
    }
}
