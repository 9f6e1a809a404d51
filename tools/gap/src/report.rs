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

use serde::Serialize;
use serde::ser::SerializeMap;

use crate::diagnose::{Diagnosis, HeldoutSource};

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
}

/// The whole `OUT.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// Per joint.
    pub joints: Ordered<JointReport>,
    /// Values found for ranged parameters.
    pub aligned: Ordered<Ordered<f64>>,
    /// Main cause first; empty when nothing explains the gap meaningfully.
    pub effects: Vec<EffectReport>,
    /// Held-out summary.
    pub heldout: HeldoutReport,
}

impl Report {
    /// Summarise a diagnosis.
    pub fn from_diagnosis(d: &Diagnosis) -> Self {
        let joints = Ordered(
            d.joints
                .iter()
                .map(|j| {
                    (
                        j.name.clone(),
                        JointReport {
                            rms_nominal: j.heldout_rms.nominal,
                            rms_corrected: j.heldout_rms.corrected,
                            where_: j.where_text(),
                        },
                    )
                })
                .collect(),
        );
        let mut aligned: Vec<(String, Ordered<f64>)> = Vec::new();
        for a in &d.aligned {
            let entry = (a.key.as_str().to_string(), a.value);
            match aligned.iter_mut().find(|(n, _)| *n == a.joint) {
                Some((_, o)) => o.0.push(entry),
                None => aligned.push((a.joint.clone(), Ordered(vec![entry]))),
            }
        }
        let effects = d
            .effects
            .iter()
            .map(|e| EffectReport {
                name: e.effect.name().to_string(),
                joints: e.joints.clone(),
                params: Ordered(vec![(e.effect.key().as_str().to_string(), e.value)]),
                fit_rms_before: e.fit_rms.before,
                fit_rms_after: e.fit_rms.after,
                heldout_rms_before: e.heldout_rms.before,
                heldout_rms_after: e.heldout_rms.after,
            })
            .collect();
        Report {
            joints,
            aligned: Ordered(aligned),
            effects,
            heldout: HeldoutReport {
                source: match d.heldout {
                    HeldoutSource::File => "file".into(),
                    HeldoutSource::Split { .. } => "split".into(),
                },
                rms_nominal: d.heldout_rms.before,
                rms_corrected: d.heldout_rms.after,
            },
        }
    }

    /// Pretty JSON text.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
    }
}
