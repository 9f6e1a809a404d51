//! `OUT.json`: the report contract, exactly.
//!
//! ```json
//! {"joints": {"l_knee": {"rms_nominal": 0.0, "rms_corrected": 0.0, "where": "text"}},
//!  "aligned": {"l_knee": {"inertia": 0.0}},
//!  "effects": [{"name": "friction", "joints": ["l_knee"], "params": {"friction": 2.4},
//!               "fit_rms_before": 0.0, "fit_rms_after": 0.0,
//!               "heldout_rms_before": 0.0, "heldout_rms_after": 0.0}],
//!  "heldout": {"source": "file|split", "rms_nominal": 0.0, "rms_corrected": 0.0}}
//! ```
//!
//! Per-joint RMS values are on the held-out data (so they add up to `heldout`); an effect's
//! `*_before` is the corrected model with that one effect taken out again, `*_after` the
//! corrected model. Errors in rad.
//!
//! Beyond the contract: per joint `noise_rad`, `rms_aligned` and
//! `no_meaningful_gap`; per effect `interval95` (`[lo, hi]`), `tolerance` (`interval`: values in it
//! would not have been named, `rule`), `heldout_gap_share` (the share of the held-out error
//! above the noise floor it removes) and `why` (the reason in words); `alignment`, one entry
//! per ranged parameter with its range and `at_bound` (`true` within 1 % of the range's width
//! from a bound, `bound` then says which).
//!
//! Held-out figures come twice: block-wise (`rms_*`: each block simulated from its own first
//! recorded sample, as the fit is scored) and free-run (`rms_*_free_run`: each recording
//! simulated once from its first sample, as a training simulator runs), per joint and in
//! `heldout`, which also gives the blocks (`block_s`, and `every` for a split). `summary` is
//! the headline; `remaining` the joint that still fits worst after alignment and effects,
//! with its band and regime; `progression` the held-out RMS over all joints from the nominal
//! model through alignment and each effect in turn. `models` gives every parameter of the
//! nominal, aligned and corrected model of each joint: `apf gap simulate` re-simulates them.

use serde::Serialize;
use serde::ser::SerializeMap;

use crate::diagnose::{Diagnosis, HeldoutSource, ModelSet};
use crate::plant::{JointModel, ParamKey};

/// Block-wise and free-run held-out RMS of progression stage `i` (NaN when absent).
fn stage(d: &Diagnosis, i: usize) -> (f64, f64) {
    d.progression.get(i).map_or((f64::NAN, f64::NAN), |s| {
        (s.heldout_rms, s.heldout_rms_free_run)
    })
}

/// Samples in the blocks of one role.
fn samples(d: &Diagnosis, role: fn(&crate::diagnose::UsedBlock) -> bool) -> usize {
    d.blocks
        .iter()
        .filter(|u| role(u))
        .map(|u| u.block.end - u.block.start)
        .sum()
}

fn model_table(m: &JointModel) -> Ordered<f64> {
    Ordered(
        ParamKey::ALL
            .iter()
            .map(|k| (k.as_str().to_string(), m.get(*k)))
            .collect(),
    )
}

fn models_table(set: &ModelSet) -> Ordered<Ordered<f64>> {
    Ordered(
        ModelSet::NAMES
            .iter()
            .zip(set.all())
            .map(|(n, m)| (n.to_string(), model_table(&m)))
            .collect(),
    )
}

/// Why `models` of a report could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{path}`: {why}")]
pub struct ModelsError {
    /// Dotted path in the report (`models.l_knee.aligned.damping`).
    pub path: String,
    /// What is wrong.
    pub why: String,
}

/// Reads the `models` of a report: joint name → its three models, in name order. Every
/// model must give every parameter as a finite number.
pub fn models_from_json(
    report: &serde_json::Value,
) -> Result<Vec<(String, ModelSet)>, ModelsError> {
    let err = |path: String, why: &str| ModelsError {
        path,
        why: why.to_string(),
    };
    let models = report
        .get("models")
        .and_then(|m| m.as_object())
        .ok_or_else(|| {
            err(
                "models".into(),
                "missing or not an object (a report older than `apf gap simulate`? diagnose again)",
            )
        })?;
    let mut out = Vec::new();
    for (joint, sets) in models {
        let mut read = [None; 3];
        for (i, name) in ModelSet::NAMES.iter().enumerate() {
            let path = format!("models.{joint}.{name}");
            let table = sets
                .get(name)
                .and_then(|t| t.as_object())
                .ok_or_else(|| err(path.clone(), "missing or not an object"))?;
            let mut m = JointModel::ZERO;
            for k in ParamKey::ALL {
                let p = format!("{path}.{}", k.as_str());
                let v = table
                    .get(k.as_str())
                    .ok_or_else(|| err(p.clone(), "missing"))?
                    .as_f64()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| err(p.clone(), "not a finite number"))?;
                m.set(k, v);
            }
            read[i] = Some(m);
        }
        let [nominal, aligned, corrected] = read.map(|m| m.expect("every model read"));
        out.push((
            joint.clone(),
            ModelSet {
                nominal,
                aligned,
                corrected,
            },
        ));
    }
    if out.is_empty() {
        return Err(err("models".into(), "no joint"));
    }
    Ok(out)
}

/// A JSON object that keeps insertion order.
#[derive(Debug, Clone, PartialEq)]
pub struct Ordered<V>(pub Vec<(String, V)>);

impl<V: Serialize> Serialize for Ordered<V> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

/// `joints.<name>`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JointReport {
    /// Held-out RMS of the nominal model, rad.
    pub rms_nominal: f64,
    /// Held-out RMS of the corrected model, rad.
    pub rms_corrected: f64,
    /// Where the gap lies, in words.
    #[serde(rename = "where")]
    pub where_: String,
    /// Held-out RMS after alignment, before any effect, rad.
    pub rms_aligned: f64,
    /// Noise σ of the recorded angle, rad (estimated from the recording).
    pub noise_rad: f64,
    /// The aligned error is within a small multiple of the noise: no effect was searched.
    pub no_meaningful_gap: bool,
    /// Free-run held-out RMS of the nominal model, rad.
    pub rms_nominal_free_run: f64,
    /// Free-run held-out RMS of the aligned model, rad.
    pub rms_aligned_free_run: f64,
    /// Free-run held-out RMS of the corrected model, rad.
    pub rms_corrected_free_run: f64,
    /// Effects that explain the fit data in a regime the held-out data never reaches.
    pub unexercised: Vec<UnexercisedReport>,
}

/// One `joints.<name>.unexercised` entry: an effect the held-out data cannot test.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UnexercisedReport {
    /// Effect name.
    pub effect: String,
    /// Its value.
    pub value: f64,
    /// Whether it is named in `effects`.
    pub named: bool,
    /// Where it acts.
    pub regime: String,
    /// Fit RMS `[without, with]`, rad.
    pub fit_rms: [f64; 2],
    /// Validation RMS `[without, with]`, rad.
    pub validation_rms: [f64; 2],
    /// Fraction of fit, validation and held-out samples in its regime.
    pub fraction_fit: f64,
    /// See `fraction_fit`.
    pub fraction_validation: f64,
    /// See `fraction_fit`.
    pub fraction_heldout: f64,
}

impl UnexercisedReport {
    fn of(u: &crate::diagnose::Unexercised) -> Self {
        UnexercisedReport {
            effect: u.effect.name().to_string(),
            value: u.value,
            named: u.named,
            regime: u.criterion.to_string(),
            fit_rms: [u.fit_rms.before, u.fit_rms.after],
            validation_rms: [u.validation_rms.before, u.validation_rms.after],
            fraction_fit: u.fraction_fit,
            fraction_validation: u.fraction_validation,
            fraction_heldout: u.fraction_heldout,
        }
    }
}

/// `remaining`: where the corrected model still fits worst.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RemainingReport {
    /// Joint.
    pub joint: String,
    /// Corrected held-out RMS, block-wise, rad.
    pub rms_corrected: f64,
    /// Corrected held-out RMS, free-run, rad.
    pub rms_corrected_free_run: f64,
    /// Noise σ, rad.
    pub noise_rad: f64,
    /// Within a small multiple of the noise.
    pub no_meaningful_gap: bool,
    /// The band `[lo, hi]` Hz where the corrected response differs most from the real one.
    pub band_hz: Option<[f64; 2]>,
    /// The regime with the largest corrected error.
    pub regime: Option<String>,
    /// The corrected RMS in that regime, rad.
    pub regime_rms: Option<f64>,
}

/// One `progression` row.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageReport {
    /// `nominal`, `aligned`, `+ <effect>`.
    pub model: String,
    /// Joints the effect is added on (empty for nominal and aligned).
    pub joints: Vec<String>,
    /// Held-out RMS over all joints, block-wise, rad.
    pub heldout_rms: f64,
    /// The same, free-run.
    pub heldout_rms_free_run: f64,
    /// Per joint, the model scored (a key of `models.<joint>`).
    pub models: Ordered<String>,
}

/// An effect's tolerance: values inside `interval` would not have been named.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ToleranceReport {
    /// `[lo, hi]` in the parameter's unit.
    pub interval: [f64; 2],
    /// How it is defined.
    pub rule: String,
}

/// One `alignment` entry.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AlignmentReport {
    /// Joint name.
    pub joint: String,
    /// Parameter.
    pub param: String,
    /// Aligned value (the model `aligned`).
    pub value: f64,
    /// Its value in the corrected model (refitted with the effects).
    pub value_corrected: f64,
    /// The range the plant file gave, `[lo, hi]`.
    pub range: [f64; 2],
    /// Within 1 % of the range's width from a bound.
    pub at_bound: bool,
    /// `"lower"` or `"upper"` when at a bound.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bound: Option<String>,
    /// What to do about it, when at a bound.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// One `effects` entry.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EffectReport {
    /// Effect name.
    pub name: String,
    /// Joints it applies to.
    pub joints: Vec<String>,
    /// Plant key → corrected absolute value.
    pub params: Ordered<f64>,
    /// Fit RMS without the effect, rad.
    pub fit_rms_before: f64,
    /// Fit RMS with it, rad.
    pub fit_rms_after: f64,
    /// Held-out RMS without it, rad.
    pub heldout_rms_before: f64,
    /// Held-out RMS with it, rad.
    pub heldout_rms_after: f64,
    /// 95 % interval of the value from the fit's profile, clipped to the physical range, `[lo, hi]`.
    pub interval95: [f64; 2],
    /// The tolerance it lies outside.
    pub tolerance: ToleranceReport,
    /// Share of the held-out error above the noise floor it removes.
    pub heldout_gap_share: f64,
    /// Why it is named, in words.
    pub why: String,
    /// Effects that fit this data about as well: it cannot tell them apart.
    pub alternatives: Vec<String>,
    /// Per joint, the model `*_rms_before` is scored on (a key of `models.<joint>`).
    pub model_before: Ordered<String>,
    /// Per joint, the model `*_rms_after` is scored on (`corrected`).
    pub model_after: Ordered<String>,
}

/// `heldout`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HeldoutReport {
    /// `"file"` or `"split"`.
    pub source: String,
    /// Nominal model over all joints, rad.
    pub rms_nominal: f64,
    /// Corrected model over all joints, rad.
    pub rms_corrected: f64,
    /// Aligned model over all joints, rad.
    pub rms_aligned: f64,
    /// Free-run nominal, rad.
    pub rms_nominal_free_run: f64,
    /// Free-run aligned, rad.
    pub rms_aligned_free_run: f64,
    /// Free-run corrected, rad.
    pub rms_corrected_free_run: f64,
    /// Block length, s.
    pub block_s: f64,
    /// Without a held-out file: every `every`-th block from the third on is held out.
    pub every: Option<usize>,
    /// Samples the parameters were fitted on.
    pub fit_samples: usize,
    /// Samples that chose the effects (of the fit recordings, never fitted).
    pub validation_samples: usize,
    /// Samples scored once, after every choice.
    pub heldout_samples: usize,
    /// Which data did what, in words.
    pub roles: String,
}

/// The whole `OUT.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// What drove the joints: `position` (the PD on `q_des`) or `torque` (the logged `tau`).
    pub input: String,
    /// Per joint.
    pub joints: Ordered<JointReport>,
    /// Values found for ranged parameters.
    pub aligned: Ordered<Ordered<f64>>,
    /// Main cause first; empty when nothing explains the gap meaningfully.
    pub effects: Vec<EffectReport>,
    /// Every ranged parameter with its range and whether it ended at a bound.
    pub alignment: Vec<AlignmentReport>,
    /// Held-out summary.
    pub heldout: HeldoutReport,
    /// The headline.
    pub summary: String,
    /// Where the gap that remains is largest.
    pub remaining: Option<RemainingReport>,
    /// Nominal → aligned → each effect.
    pub progression: Vec<StageReport>,
    /// Per joint, per model (`nominal`, `aligned`, `corrected`, and every other model a
    /// figure is scored on, as `corrected without <effects>`): every parameter.
    pub models: Ordered<Ordered<Ordered<f64>>>,
}

/// Per joint: its held-out figures and where its gap lies.
fn joints_of(d: &Diagnosis) -> Ordered<JointReport> {
    Ordered(
        d.joints
            .iter()
            .map(|j| {
                (
                    j.name.clone(),
                    JointReport {
                        rms_nominal: j.heldout_rms.nominal,
                        rms_corrected: j.heldout_rms.corrected,
                        where_: j.where_text(),
                        rms_aligned: j.heldout_rms.aligned,
                        noise_rad: j.noise_rad,
                        no_meaningful_gap: j.no_meaningful_gap,
                        rms_nominal_free_run: j.heldout_free_run.nominal,
                        rms_aligned_free_run: j.heldout_free_run.aligned,
                        rms_corrected_free_run: j.heldout_free_run.corrected,
                        unexercised: j.unexercised.iter().map(UnexercisedReport::of).collect(),
                    },
                )
            })
            .collect(),
    )
}

/// Per joint, the aligned values of its ranged parameters.
fn aligned_of(d: &Diagnosis) -> Ordered<Ordered<f64>> {
    let mut aligned: Vec<(String, Ordered<f64>)> = Vec::new();
    for a in &d.aligned {
        let entry = (a.key.as_str().to_string(), a.value);
        match aligned.iter_mut().find(|(n, _)| *n == a.joint) {
            Some((_, o)) => o.0.push(entry),
            None => aligned.push((a.joint.clone(), Ordered(vec![entry]))),
        }
    }
    Ordered(aligned)
}

/// Per joint, every model a figure is scored on, with every parameter.
fn models_of(d: &Diagnosis) -> Ordered<Ordered<Ordered<f64>>> {
    Ordered(
        d.joints
            .iter()
            .map(|j| {
                let set = ModelSet {
                    nominal: j.nominal,
                    aligned: j.aligned,
                    corrected: j.corrected,
                };
                let mut table = models_table(&set);
                for (name, m) in &j.variants {
                    table.0.push((name.clone(), model_table(m)));
                }
                (j.name.clone(), table)
            })
            .collect(),
    )
}

impl EffectReport {
    fn of(e: &crate::diagnose::EffectEntry) -> Self {
        EffectReport {
            name: e.effect.name().to_string(),
            joints: e.joints.clone(),
            params: Ordered(vec![(e.effect.key().as_str().to_string(), e.value)]),
            fit_rms_before: e.fit_rms.before,
            fit_rms_after: e.fit_rms.after,
            heldout_rms_before: e.heldout_rms.before,
            heldout_rms_after: e.heldout_rms.after,
            interval95: [e.interval95.0, e.interval95.1],
            tolerance: ToleranceReport {
                interval: [e.tolerance_interval.0, e.tolerance_interval.1],
                rule: e.tolerance_rule.clone(),
            },
            heldout_gap_share: e.gap_share,
            why: why_text(e),
            alternatives: e
                .alternatives
                .iter()
                .map(|a| a.name().to_string())
                .collect(),
            model_before: Ordered(e.model_before.clone()),
            model_after: Ordered(
                e.joints
                    .iter()
                    .map(|j| (j.clone(), "corrected".to_string()))
                    .collect(),
            ),
        }
    }
}

impl AlignmentReport {
    fn of(a: &crate::diagnose::AlignedValue) -> Self {
        AlignmentReport {
            joint: a.joint.clone(),
            param: a.key.as_str().to_string(),
            value: a.value,
            value_corrected: a.corrected_value,
            range: [a.range.0, a.range.1],
            at_bound: a.at_bound.is_some(),
            bound: a.at_bound.map(|b| b.name().to_string()),
            note: crate::diagnose::at_bound_text(a),
        }
    }
}

impl HeldoutReport {
    fn of(d: &Diagnosis) -> Self {
        HeldoutReport {
            source: match d.heldout {
                HeldoutSource::File => "file".into(),
                HeldoutSource::Split { .. } => "split".into(),
            },
            rms_nominal: d.heldout_rms.before,
            rms_corrected: d.heldout_rms.after,
            rms_aligned: stage(d, 1).0,
            rms_nominal_free_run: stage(d, 0).1,
            rms_aligned_free_run: stage(d, 1).1,
            rms_corrected_free_run: d
                .progression
                .last()
                .map_or(f64::NAN, |s| s.heldout_rms_free_run),
            block_s: d.block_s,
            every: match d.heldout {
                HeldoutSource::File => None,
                HeldoutSource::Split { every, .. } => Some(every),
            },
            fit_samples: samples(d, |u| !u.heldout && !u.validation),
            validation_samples: samples(d, |u| u.validation),
            heldout_samples: samples(d, |u| u.heldout),
            roles: crate::diagnose::roles_text(&d.blocks),
        }
    }
}

impl RemainingReport {
    fn of(r: &crate::diagnose::Remaining) -> Self {
        RemainingReport {
            joint: r.joint.clone(),
            rms_corrected: r.rms,
            rms_corrected_free_run: r.rms_free_run,
            noise_rad: r.noise_rad,
            no_meaningful_gap: r.no_meaningful_gap,
            band_hz: r.band.as_ref().map(|b| [b.lo_hz, b.hi_hz]),
            regime: r.regime.map(|g| g.regime.label().to_string()),
            regime_rms: r.regime.map(|g| g.corrected),
        }
    }
}

impl StageReport {
    fn of(s: &crate::diagnose::Stage) -> Self {
        StageReport {
            model: s.label.clone(),
            joints: s.joints.clone(),
            heldout_rms: s.heldout_rms,
            heldout_rms_free_run: s.heldout_rms_free_run,
            models: Ordered(s.models.clone()),
        }
    }
}

impl Report {
    /// Summarise a diagnosis.
    pub fn from_diagnosis(d: &Diagnosis) -> Self {
        Report {
            input: d.input.as_str().to_string(),
            joints: joints_of(d),
            aligned: aligned_of(d),
            effects: d.effects.iter().map(EffectReport::of).collect(),
            alignment: d.aligned.iter().map(AlignmentReport::of).collect(),
            heldout: HeldoutReport::of(d),
            summary: d.summary(),
            remaining: d.remaining.as_ref().map(RemainingReport::of),
            progression: d.progression.iter().map(StageReport::of).collect(),
            models: models_of(d),
        }
    }

    /// Pretty JSON text. A number that is not finite (an interval the fit could not bound)
    /// is written as `null`.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
    }
}

/// Why an effect is named: its value against the tolerance, and what it buys on held-out data;
/// and which other effects this data cannot tell from it.
pub fn why_text(e: &crate::diagnose::EffectEntry) -> String {
    let key = e.effect.key();
    let mut s = format!(
        "{} = {:.4} {} (95 % interval {:.4}–{:.4}) lies outside {:.4}–{:.4} ({}) and removes \
         {:.0} % of the held-out error above the noise floor ({:.5} → {:.5} rad)",
        key.as_str(),
        e.value,
        key.unit(),
        e.interval95.0,
        e.interval95.1,
        e.tolerance_interval.0,
        e.tolerance_interval.1,
        e.tolerance_rule,
        100.0 * e.gap_share,
        e.heldout_rms.before,
        e.heldout_rms.after
    );
    if !e.alternatives.is_empty() {
        let names: Vec<&str> = e.alternatives.iter().map(|a| a.name()).collect();
        s.push_str(&format!(
            "; {} fit{} this data about as well, so it cannot tell {} apart{}",
            names.join(" and "),
            if names.len() == 1 { "s" } else { "" },
            if names.len() == 1 { "the two" } else { "them" },
            distinguishing_hint(e.effect, &e.alternatives)
        ));
    }
    s
}

/// What data would separate `e` from its alternatives, where the models say so.
fn distinguishing_hint(e: crate::effects::Effect, alts: &[crate::effects::Effect]) -> &'static str {
    use crate::effects::Effect::{Saturation, TorqueSpeed};
    let pair = |a, b| (e == a && alts.contains(&b)) || (e == b && alts.contains(&a));
    if pair(TorqueSpeed, Saturation) {
        " (braking harder than the torque limit at speed would: a supply band allows it, a \
         falloff does not)"
    } else {
        ""
    }
}
