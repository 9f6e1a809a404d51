//! The report's sentences, rendered from the typed results: no number here is computed from
//! the data, only picked (the worst band, the worst regime) and worded.

use super::{AlignedValue, EffectEntry, JointDiagnosis, RegimeRms, Remaining, Stage};
use crate::analysis::BandResponse;

/// The band whose nominal response differs most from the real one.
pub fn worst_band(bands: &[BandResponse]) -> Option<&BandResponse> {
    bands
        .iter()
        .filter(|b| b.windows >= 2)
        .max_by(|a, b| gap_of(a).total_cmp(&gap_of(b)))
}

fn gap_of(b: &BandResponse) -> f64 {
    b.response[0].minus(b.response[1]).abs()
}

/// The regime with the largest nominal RMS (among regimes with at least 3 % of samples).
pub fn worst_regime(regimes: &[RegimeRms]) -> Option<RegimeRms> {
    regimes
        .iter()
        .filter(|r| r.fraction >= 0.03)
        .max_by(|a, b| a.nominal.total_cmp(&b.nominal))
        .copied()
}

/// Where the gap of one joint lies (band, regime, lag) and what explains it.
pub(super) fn where_text(j: &JointDiagnosis) -> String {
    let (heldout_nominal, noise, effects) = (j.heldout_rms.nominal, j.noise_rad, &j.effects);
    if heldout_nominal < 1.5 * noise.max(1e-9) && effects.is_empty() {
        return format!(
            "no meaningful gap: held-out rms {heldout_nominal:.5} rad against noise {noise:.5} rad"
        );
    }
    if j.no_meaningful_gap && effects.is_empty() {
        return format!(
            "no meaningful gap: held-out rms {:.5} rad after alignment, within a small multiple \
             of the noise ({noise:.5} rad), as two correct simulators of one plant differ; no \
             effect searched for",
            j.heldout_rms.aligned
        );
    }
    let mut parts = Vec::new();
    if let Some(b) = worst_band(&j.bands) {
        let (r, n) = (b.response[0], b.response[1]);
        let dphase = (r.phase_deg() - n.phase_deg() + 540.0).rem_euclid(360.0) - 180.0;
        parts.push(format!(
            "largest band gap at {:.2} Hz (band {:.2}–{:.2} Hz): real vs nominal gain {:+.2} dB, \
             phase {:+.1}°",
            b.freq_hz,
            b.lo_hz,
            b.hi_hz,
            r.gain_db() - n.gain_db(),
            dphase
        ));
    }
    if let Some(r) = worst_regime(&j.regimes) {
        parts.push(format!(
            "worst regime {} (rms {:.4} rad vs {:.4} overall, {:.0}% of samples)",
            r.regime.label(),
            r.nominal,
            j.overall_rms,
            100.0 * r.fraction
        ));
    }
    let lag_ms = (10_000.0 * j.lag_s).round() / 10.0 + 0.0;
    parts.push(if lag_ms < 0.0 {
        format!("real leads nominal by {:.1} ms", -lag_ms)
    } else {
        format!("real lags nominal by {lag_ms:.1} ms")
    });
    let untested: Vec<String> = j.unexercised.iter().map(unexercised_text).collect();
    if effects.is_empty() && !untested.is_empty() {
        parts.push(format!(
            "no effect explains the held-out gap, and none can be judged on it: {}",
            untested.join("; ")
        ));
    } else if effects.is_empty() {
        parts.push("no effect in the library explains it".into());
    } else {
        let names: Vec<String> = effects
            .iter()
            .map(|e| format!("{} = {:.4}", e.key().as_str(), j.corrected.get(e.key())))
            .collect();
        let ens: Vec<&str> = effects.iter().map(|e| e.name()).collect();
        parts.push(format!(
            "explained by {} ({})",
            ens.join(" + "),
            names.join(", ")
        ));
        parts.extend(untested);
    }
    parts.join("; ")
}

/// An effect that explains the fit data in a regime the held-out data never reaches, in words.
pub fn unexercised_text(u: &super::Unexercised) -> String {
    let (name, key) = (u.effect.name(), u.effect.key().as_str());
    let pct = |x: f64| format!("{:.1} %", 100.0 * x);
    format!(
        "{name} ({key} = {}{}) explains the fit data (fit rms {:.5} → {:.5} rad) but the \
         held-out data never reaches where it acts: {} on {} of the held-out samples against \
         {} of the fit samples ({} of validation), so the held-out figures cannot test it",
        sig4(u.value),
        if u.named { ", named" } else { ", not named" },
        u.fit_rms.before,
        u.fit_rms.after,
        u.criterion,
        pct(u.fraction_heldout),
        pct(u.fraction_fit),
        pct(u.fraction_validation),
    )
}

/// What an aligned value at the end of its range means, for the report.
pub fn at_bound_text(a: &AlignedValue) -> Option<String> {
    let b = a.at_bound?;
    let edge = match b {
        super::Bound::Lower => a.range.0,
        super::Bound::Upper => a.range.1,
    };
    let (key, joint, side, edge) = (a.key.as_str(), &a.joint, b.name(), sig4(edge));
    Some(match a.effect_value {
        Some(v) => format!(
            "{key} on {joint} ended at its {side} bound {edge} in alignment; the {key} effect \
             found takes it to {}: the range is too narrow",
            sig4(v)
        ),
        None => format!(
            "{key} on {joint} ended at its {side} bound {edge}: widen the range or an effect \
             is missing"
        ),
    })
}

/// `x` to four significant digits, without trailing zeros (0.05, 0.2272, 90).
fn sig4(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    let digits = 3 - x.abs().log10().floor() as i32;
    let scale = 10f64.powi(digits);
    format!("{}", (x * scale).round() / scale)
}

/// What remains: the joint that still fits worst after alignment and effects, where, and what
/// alignment and each effect bought over all joints; then the largest nominal gap and the
/// main cause, and any aligned value that ended at the end of its range.
pub(super) fn summary_text(
    joints: &[JointDiagnosis],
    effects: &[EffectEntry],
    aligned: &[AlignedValue],
    remaining: Option<&Remaining>,
    progression: &[Stage],
) -> String {
    let mut head = String::new();
    if let Some(r) = remaining {
        head.push_str(&remaining_text(r));
        head.push(' ');
    }
    if !progression.is_empty() {
        head.push_str(&progression_text(progression));
        head.push(' ');
    }
    head.push_str(&head_text(joints, effects));
    let cornered: Vec<String> = aligned.iter().filter_map(at_bound_text).collect();
    if cornered.is_empty() {
        head
    } else {
        format!(
            "{} {head} {}.",
            at_bound_verdict(joints, aligned).unwrap_or_default(),
            cornered.join("; ")
        )
    }
}

/// The verdict when an aligned value ended at a bound of its range: the alignment is not to be
/// trusted as it stands, and which effects could be standing in for each cornered value: the
/// effect of the same parameter, the effects found on that joint, then the two that screened
/// best there.
pub fn at_bound_verdict(joints: &[JointDiagnosis], aligned: &[AlignedValue]) -> Option<String> {
    let parts: Vec<String> = aligned
        .iter()
        .filter_map(|a| {
            let b = a.at_bound?;
            let edge = match b {
                super::Bound::Lower => a.range.0,
                super::Bound::Upper => a.range.1,
            };
            let ins = stand_ins(joints, a);
            let names: Vec<&str> = ins.iter().map(|e| e.name()).collect();
            Some(format!(
                "{} on {} at its {} bound {}{}",
                a.key.as_str(),
                a.joint,
                b.name(),
                sig4(edge),
                if names.is_empty() {
                    String::new()
                } else {
                    format!(
                        " (effects that could be standing in for it: {})",
                        names.join(", ")
                    )
                }
            ))
        })
        .collect();
    (!parts.is_empty()).then(|| {
        format!(
            "Alignment at its bound: widen the range or add the effect; the aligned figures \
             are not to be trusted until then: {}.",
            parts.join("; ")
        )
    })
}

/// Effects that could be imitated by a cornered aligned value (see [`at_bound_verdict`]).
pub fn stand_ins(joints: &[JointDiagnosis], a: &AlignedValue) -> Vec<crate::effects::Effect> {
    use crate::effects::Effect;
    let mut out: Vec<Effect> = Effect::ALL
        .iter()
        .copied()
        .filter(|e| e.key() == a.key)
        .collect();
    if let Some(j) = joints.iter().find(|j| j.name == a.joint) {
        out.extend(j.effects.iter().copied());
        let mut screened: Vec<&super::Screen> = j.screen.iter().collect();
        screened.sort_by(|x, y| x.rms.total_cmp(&y.rms));
        let mut added = 0;
        for sc in screened {
            if added == 2 {
                break;
            }
            if !out.contains(&sc.effect) {
                out.push(sc.effect);
                added += 1;
            }
        }
    }
    let mut seen = Vec::new();
    out.retain(|e| {
        let new = !seen.contains(e);
        seen.push(*e);
        new
    });
    out
}

/// The remaining gap, in one sentence.
pub fn remaining_text(r: &Remaining) -> String {
    let mut s = if r.no_meaningful_gap {
        format!(
            "What remains after alignment and effects is within a small multiple of the noise \
             on every joint: the worst, {}, has held-out rms {:.5} rad block-wise ({:.5} \
             free-run) against noise {:.5} rad",
            r.joint, r.rms, r.rms_free_run, r.noise_rad
        )
    } else {
        format!(
            "What remains after alignment and effects is largest on {}: held-out rms {:.5} rad \
             block-wise, {:.5} free-run ({:.1}× its noise {:.5} rad)",
            r.joint,
            r.rms,
            r.rms_free_run,
            r.rms / r.noise_rad.max(1e-12),
            r.noise_rad
        )
    };
    if !r.no_meaningful_gap {
        if let Some(b) = &r.band {
            let (real, c) = (b.response[0], b.response[2]);
            let dphase = (real.phase_deg() - c.phase_deg() + 540.0).rem_euclid(360.0) - 180.0;
            s.push_str(&format!(
                ", worst in band {:.2}–{:.2} Hz (real vs corrected gain {:+.2} dB, phase {:+.1}°)",
                b.lo_hz,
                b.hi_hz,
                real.gain_db() - c.gain_db(),
                dphase
            ));
        }
        if let Some(g) = &r.regime {
            s.push_str(&format!(
                " and in regime {} (rms {:.5} rad, {:.0}% of samples)",
                g.regime.label(),
                g.corrected,
                100.0 * g.fraction
            ));
        }
    }
    s.push('.');
    s
}

/// Nominal → aligned → each effect, over all joints, in one sentence.
pub fn progression_text(stages: &[Stage]) -> String {
    let steps: Vec<String> = stages
        .iter()
        .map(|st| {
            format!(
                "{} {:.5} ({:.5})",
                st.label, st.heldout_rms, st.heldout_rms_free_run
            )
        })
        .collect();
    format!(
        "Held-out rms over all joints, block-wise (free-run) in rad: {}.",
        steps.join(" → ")
    )
}

fn head_text(joints: &[JointDiagnosis], effects: &[EffectEntry]) -> String {
    let Some(worst) = joints
        .iter()
        .max_by(|a, b| a.heldout_rms.nominal.total_cmp(&b.heldout_rms.nominal))
    else {
        return String::new();
    };
    let untested: Vec<String> = joints
        .iter()
        .flat_map(|j| {
            j.unexercised
                .iter()
                .map(move |u| format!("{} on {}", u.effect.name(), j.name))
        })
        .collect();
    let main = match effects.first() {
        Some(e) => format!("Main cause: {} on {}", e.effect.name(), e.joints.join(", ")),
        None if !untested.is_empty() => format!(
            "No effect explains the held-out gap meaningfully, but {} explains the fit data in \
             a regime the held-out data never reaches: held-out data that reaches it would test it",
            untested.join(", ")
        ),
        None => "No effect explains the gap meaningfully".into(),
    };
    let main = if effects.is_empty() || untested.is_empty() {
        main
    } else {
        format!(
            "{main}. Not exercised by the held-out data (its figures cannot test them): {}",
            untested.join(", ")
        )
    };
    format!(
        "Before alignment the largest gap was on {} (held-out rms {:.4} rad nominal, {:.4} \
         corrected): {}. {main}.",
        worst.name,
        worst.heldout_rms.nominal,
        worst.heldout_rms.corrected,
        worst.where_text()
    )
}

#[cfg(test)]
mod tests {
    use super::sig4;

    #[test]
    fn bounds_print_with_four_significant_digits() {
        assert_eq!(sig4(0.05), "0.05");
        assert_eq!(sig4(0.2271608589251562), "0.2272");
        assert_eq!(sig4(90.0), "90");
        assert_eq!(sig4(-1234.5), "-1235");
    }
}
