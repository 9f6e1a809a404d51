//! The diagnosis: align the ranged parameters, then add effects one at a time per joint while
//! the held-out error keeps falling meaningfully, then decide which values are shared.
//!
//! Each recording is cut into blocks of about [`DiagnoseOptions::block_s`]; every block is
//! simulated from its own first recorded sample (angle, and velocity from `dq` or a smoothed
//! derivative), so fit and held-out blocks can interleave without the held-out data ever
//! entering a fit. Joints are independent in the model, so each joint is diagnosed on its
//! own (in parallel), and an effect found on several joints with one value is reported once.

//!
//! The parts: `fit` (blocks, the per-joint search, shared values), `summarise` (the typed
//! results: traces, bands, regimes, the effect list) and `prose` (the report's sentences,
//! rendered from those results).

mod fit;
mod prose;
pub mod regime;
mod summarise;

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::analysis::{BandResponse, Regime};
use crate::data::Recording;
use crate::effects::Effect;
use crate::plant::{DEFAULT_MAX_STEP_S, Input, JointModel, JointSpec, ParamKey, Plant};
use fit::{
    JointCtx, Outcome, Sets, count, diagnose_joint, effect_sd, prune_unhelpful, rec_view, rms,
    share_values, split,
};

pub use prose::{at_bound_text, progression_text, remaining_text, worst_band, worst_regime};

/// Knobs of the diagnosis. The defaults are what the report contract is judged with.
#[derive(Debug, Clone, PartialEq)]
pub struct DiagnoseOptions {
    /// Block length, s.
    pub block_s: f64,
    /// Without a held-out file, every `heldout_every`-th block (starting with the third) is
    /// held out.
    pub heldout_every: usize,
    /// Integration step bound, s.
    pub max_step_s: f64,
    /// At most this many effects per joint.
    pub max_effects_per_joint: usize,
    /// An effect must cut the joint's held-out RMS by at least this fraction…
    pub min_rel_improvement: f64,
    /// …and by at least this many noise standard deviations…
    pub min_noise_improvement: f64,
    /// …and by at least this share of the held-out error above the noise floor (the part a
    /// model can remove).
    pub min_gap_share: f64,
    /// A joint whose aligned held-out RMS is within this multiple of its noise σ has no
    /// meaningful gap: no effect is searched for. Two correct simulators of one plant
    /// (another integrator, another step) differ by about that much.
    pub no_gap_noise_multiple: f64,
    /// Effects to consider.
    pub effects: Vec<Effect>,
    /// Worker threads (joints in parallel); 0: one per available core.
    pub threads: usize,
}

impl Default for DiagnoseOptions {
    fn default() -> Self {
        DiagnoseOptions {
            block_s: 4.0,
            heldout_every: 4,
            max_step_s: DEFAULT_MAX_STEP_S,
            max_effects_per_joint: 3,
            min_rel_improvement: 0.03,
            min_noise_improvement: 0.1,
            min_gap_share: 0.3,
            no_gap_noise_multiple: 3.0,
            effects: Effect::ALL.to_vec(),
            threads: 0,
        }
    }
}

/// Why a diagnosis could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DiagnoseError {
    /// A CSV joint has no plant table.
    #[error("joint `{0}` is in the data but has no [joints.{0}] table in the plant file")]
    NoPlantTable(String),
    /// The held-out file lacks a joint.
    #[error("joint `{0}` is in the fit data but not in the held-out data")]
    MissingInHeldout(String),
    /// Too little data.
    #[error("{0}")]
    TooShort(String),
    /// A later fit recording lacks a joint of the first one.
    #[error("joint `{joint}` is in the first fit recording but not in fit recording {index}")]
    MissingInRecording {
        /// The joint.
        joint: String,
        /// Which fit recording (0 is the first).
        index: usize,
    },
    /// A recording's own plant file (for its PD gains) lacks a joint.
    #[error("joint `{joint}` has no [joints.{joint}] table in the plant file of recording {index}")]
    NoGainsFor {
        /// The joint.
        joint: String,
        /// Which recording (fit recordings first, then held-out ones).
        index: usize,
    },
    /// A torque-input plant, and a joint of a recording without its commanded torque.
    #[error(
        "joint `{joint}` has no `{joint}.tau` column in recording {index}: a torque-input plant \
         drives it with the logged torque"
    )]
    NoTorque {
        /// The joint.
        joint: String,
        /// Which recording (fit recordings first, then held-out ones).
        index: usize,
    },
    /// A recording's own plant file is driven otherwise than the model's.
    #[error(
        "the plant file of recording {index} has control.input = \"{found}\", the model's \
         \"{model}\": every recording is driven one way"
    )]
    InputDiffers {
        /// Which recording.
        index: usize,
        /// Its plant's input.
        found: &'static str,
        /// The model plant's input.
        model: &'static str,
    },
    /// A joint to simulate has no columns in the data.
    #[error("joint `{0}` has models in the report but no columns in the data")]
    NotInData(String),
}

/// A contiguous run of samples of one recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Block {
    /// The recording: its index among the fit recordings, then the held-out ones.
    pub rec: usize,
    /// First sample.
    pub start: usize,
    /// One past the last sample.
    pub end: usize,
}

impl Block {
    fn len(&self) -> usize {
        self.end - self.start
    }
}

/// Where the held-out data came from.
#[derive(Debug, Clone, PartialEq)]
pub enum HeldoutSource {
    /// A separate file.
    File,
    /// Interleaved blocks of the fit file.
    Split {
        /// Block length, s.
        block_s: f64,
        /// Every n-th block held out.
        every: usize,
        /// Fraction of samples held out.
        fraction: f64,
    },
}

/// Which data did what: sample and block counts of each role.
pub fn roles_text(blocks: &[UsedBlock]) -> String {
    let of = |f: &dyn Fn(&UsedBlock) -> bool| {
        let bs: Vec<&UsedBlock> = blocks.iter().filter(|u| f(u)).collect();
        (bs.iter().map(|u| u.block.len()).sum::<usize>(), bs.len())
    };
    let (nf, bf) = of(&|u| !u.heldout && !u.validation);
    let (nv, bv) = of(&|u| u.validation);
    let (nh, bh) = of(&|u| u.heldout);
    format!(
        "fit: {nf} samples in {bf} blocks (the parameters are fitted on them); validation: {nv} \
         samples in {bv} blocks of the fit recordings, never fitted (they choose: the keep \
         rule, the no-gap check, the pruning); held-out: {nh} samples in {bh} blocks, scored \
         once after every choice (the report's held-out figures)"
    )
}

impl HeldoutSource {
    /// Sentence for the report.
    pub fn describe(&self) -> String {
        match self {
            HeldoutSource::File => "held-out data: the separate --heldout file(s)".into(),
            HeldoutSource::Split {
                block_s,
                every,
                fraction,
            } => format!(
                "held-out data: no --heldout file, so each fit file is cut into blocks of \
                 {block_s:.2} s or more and every {every}th block from the third on ({:.0}% of \
                 samples) is held out",
                100.0 * fraction
            ),
        }
    }
}

/// An RMS error before and after a change (an effect added, a model corrected), rad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Change {
    /// Before.
    pub before: f64,
    /// After.
    pub after: f64,
}

impl Change {
    /// The fraction of `before` the change removed (0 when `before` is 0).
    pub fn reduction(&self) -> f64 {
        1.0 - self.after / self.before.max(1e-12)
    }
}

/// One RMS error for each model of a joint, rad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelRms {
    /// The nominal model (ranged parameters at their midpoints).
    pub nominal: f64,
    /// After alignment of the ranged parameters.
    pub aligned: f64,
    /// The corrected model (aligned, with the effects found).
    pub corrected: f64,
}

/// The error within one motion regime of a joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegimeRms {
    /// The regime.
    pub regime: Regime,
    /// Fraction of the joint's samples in it.
    pub fraction: f64,
    /// RMS of the nominal model there, rad.
    pub nominal: f64,
    /// RMS of the corrected model there, rad.
    pub corrected: f64,
}

/// A ranged parameter's value as the diagnosis left it.
#[derive(Debug, Clone, PartialEq)]
pub struct AlignedValue {
    /// Joint name.
    pub joint: String,
    /// The parameter.
    pub key: ParamKey,
    /// Its value, within the plant file's range.
    pub value: f64,
    /// The range given in the plant file.
    pub range: (f64, f64),
    /// The value ended within 1 % of the range's width from a bound: the range is too
    /// narrow, or an effect the library lacks is being imitated.
    pub at_bound: Option<Bound>,
    /// The parameter is also the key of an effect found on the joint: its value there (the
    /// effect takes it beyond what alignment within the range reached).
    pub effect_value: Option<f64>,
    /// Its value in the corrected model: refitted together with the effects, so it may differ
    /// from `value` (the alignment alone, the model `aligned` scores).
    pub corrected_value: f64,
}

/// Every block with its role, in recording and time order.
pub(crate) fn used_blocks(fit: &[Block], valid: &[Block], held: &[Block]) -> Vec<UsedBlock> {
    let role = |bs: &[Block], heldout: bool, validation: bool| -> Vec<UsedBlock> {
        bs.iter()
            .map(|&block| UsedBlock {
                block,
                heldout,
                validation,
            })
            .collect()
    };
    let mut all = role(fit, false, false);
    all.extend(role(valid, false, true));
    all.extend(role(held, true, false));
    all.sort_by_key(|u| (u.block.rec, u.block.start));
    all
}

/// Which end of its range an aligned value ended at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bound {
    /// The range's lower bound.
    Lower,
    /// The range's upper bound.
    Upper,
}

impl Bound {
    /// `"lower"` or `"upper"`.
    pub fn name(self) -> &'static str {
        match self {
            Bound::Lower => "lower",
            Bound::Upper => "upper",
        }
    }

    /// Where `value` lies in `[lo, hi]`: at a bound when within 1 % of the width from it.
    pub fn of(value: f64, lo: f64, hi: f64) -> Option<Bound> {
        let w = (hi - lo).abs();
        if w <= 0.0 {
            None
        } else if value <= lo + 0.01 * w {
            Some(Bound::Lower)
        } else if value >= hi - 0.01 * w {
            Some(Bound::Upper)
        } else {
            None
        }
    }
}

/// A block the diagnosis used, and for what.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UsedBlock {
    /// The samples.
    pub block: Block,
    /// Held out: scored once, after every choice; never fitted, never chosen on.
    pub heldout: bool,
    /// Validation: chose the effects (the keep rule), never fitted.
    pub validation: bool,
}

/// An effect that explains a joint's fit data while the held-out data never reaches the
/// regime where it acts: the held-out figures can neither confirm nor refute it.
#[derive(Debug, Clone, PartialEq)]
pub struct Unexercised {
    /// The effect.
    pub effect: Effect,
    /// Its value (in the corrected model when named, else in its last step's model).
    pub value: f64,
    /// Whether it is named (kept in the corrected model).
    pub named: bool,
    /// Where it acts, in words ([`regime::criterion`]).
    pub criterion: &'static str,
    /// Fit RMS without and with it at its last step, rad.
    pub fit_rms: Change,
    /// Validation RMS without and with it at its last step, rad.
    pub validation_rms: Change,
    /// Fraction of the fit samples in its regime.
    pub fraction_fit: f64,
    /// Fraction of the validation samples in its regime.
    pub fraction_validation: f64,
    /// Fraction of the held-out samples in its regime.
    pub fraction_heldout: f64,
}

/// One effect addition on one joint, as the greedy search made it.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// The effect.
    pub effect: Effect,
    /// Value after the joint refit.
    pub value: f64,
    /// The joint's model with it, after that refit.
    pub model: JointModel,
    /// Fit RMS without and with it, rad.
    pub fit_rms: Change,
    /// Validation RMS without and with it, rad (the blocks that choose, neither fitted nor
    /// held out).
    pub validation_rms: Change,
    /// Whether the keep rule on the validation blocks accepted it.
    pub accepted: bool,
    /// Other effects that fit the screening data about as well (the chosen one does not
    /// improve on them meaningfully by the keep rule's margins): this data cannot tell them
    /// apart.
    pub alternatives: Vec<Effect>,
}

/// What each effect alone would do on the fit data of one joint (first round of the search).
#[derive(Debug, Clone, PartialEq)]
pub struct Screen {
    /// The effect.
    pub effect: Effect,
    /// Best value found.
    pub value: f64,
    /// Screening RMS with it, rad.
    pub rms: f64,
}

/// Everything found for one joint (the JSON report is a summary of these).
#[derive(Debug, Clone)]
pub struct JointDiagnosis {
    /// Joint name.
    pub name: String,
    /// Nominal model (ranges at their midpoints).
    pub nominal: JointModel,
    /// After alignment of the ranged parameters.
    pub aligned: JointModel,
    /// Final model.
    pub corrected: JointModel,
    /// Every other model a figure of the report is scored on, by name: the corrected model
    /// with some of its effects taken out ("corrected without friction"), each effect's key
    /// back at its aligned value and everything else as corrected.
    pub variants: Vec<(String, JointModel)>,
    /// Effects kept, in the order they were added.
    pub effects: Vec<Effect>,
    /// The search, including the last rejected attempt.
    pub steps: Vec<Step>,
    /// First-round screening of every effect.
    pub screen: Vec<Screen>,
    /// Recorded-angle noise, rad.
    pub noise_rad: f64,
    /// After alignment the held-out error was within
    /// [`DiagnoseOptions::no_gap_noise_multiple`] of the noise: no effect was searched for.
    pub no_meaningful_gap: bool,
    /// Standard deviation and 95 % interval (from the fit's profile, clipped to the physical
    /// range) of each kept effect's value.
    pub effect_sd: Vec<(Effect, f64, (f64, f64))>,
    /// Held-out RMS of each model, rad (block-wise: each block simulated from its first
    /// recorded sample).
    pub heldout_rms: ModelRms,
    /// Held-out RMS of each model when each recording is simulated once from its first sample
    /// (a free run, as a training simulator runs for seconds), rad.
    pub heldout_free_run: ModelRms,
    /// Fit RMS of each model, rad.
    pub fit_rms: ModelRms,
    /// Held-out sample count.
    pub heldout_n: usize,
    /// RMS of the nominal model over every sample of every recording, rad.
    pub overall_rms: f64,
    /// Per recording: nominal-model and corrected-model traces, and nominal torque command.
    pub traces: Vec<Traces>,
    /// Band responses of real, nominal, corrected (in that order) against q_des.
    pub bands: Vec<BandResponse>,
    /// The error in each motion regime.
    pub regimes: Vec<RegimeRms>,
    /// Effects that explain the fit data but act in a regime the held-out data never reaches
    /// ([`regime`]).
    pub unexercised: Vec<Unexercised>,
    /// Lag of the real recording behind the nominal model, s.
    pub lag_s: f64,
}

impl JointDiagnosis {
    /// The model a figure names: `nominal`, `aligned`, `corrected` or one of
    /// [`JointDiagnosis::variants`].
    pub fn model(&self, name: &str) -> Option<JointModel> {
        match name {
            "nominal" => Some(self.nominal),
            "aligned" => Some(self.aligned),
            "corrected" => Some(self.corrected),
            _ => self
                .variants
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, m)| *m),
        }
    }

    /// The corrected model with `removed` taken out (each key back at its aligned value),
    /// recorded in [`JointDiagnosis::variants`] under its name, which is returned
    /// (`corrected` when nothing is removed).
    pub(crate) fn without(&mut self, removed: &[Effect]) -> String {
        let mut removed: Vec<Effect> = removed
            .iter()
            .copied()
            .filter(|e| self.effects.contains(e))
            .collect();
        removed.sort();
        removed.dedup();
        if removed.is_empty() {
            return "corrected".into();
        }
        let names: Vec<&str> = removed.iter().map(|e| e.name()).collect();
        let name = format!("corrected without {}", names.join(", "));
        if !self.variants.iter().any(|(n, _)| *n == name) {
            let mut m = self.corrected;
            for e in &removed {
                m.set(e.key(), self.aligned.get(e.key()));
            }
            self.variants.push((name.clone(), m));
        }
        name
    }

    /// The sentence for the report: where the gap lies on this joint (band, regime, lag) and
    /// what explains it.
    pub fn where_text(&self) -> String {
        prose::where_text(self)
    }
}

/// Simulated traces over a whole recording (block-wise).
#[derive(Debug, Clone)]
pub struct Traces {
    /// Nominal model.
    pub nominal: Vec<f64>,
    /// Corrected model.
    pub corrected: Vec<f64>,
    /// Torque command of the nominal model, N·m.
    pub nominal_tau: Vec<f64>,
}

/// One line of the `effects` list.
#[derive(Debug, Clone, PartialEq)]
pub struct EffectEntry {
    /// The effect.
    pub effect: Effect,
    /// Joints it applies to.
    pub joints: Vec<String>,
    /// Corrected absolute value of the effect's plant key.
    pub value: f64,
    /// Fit RMS over those joints without and with the effect (all else corrected), rad.
    pub fit_rms: Change,
    /// Held-out RMS without and with it, rad.
    pub heldout_rms: Change,
    /// 95 % interval of `value`: the fit's profile, each side where the fit error has grown by
    /// `1.96²·σ²·τ` (the residuals' autocorrelation time `τ`), asymmetric where the fit is,
    /// clipped to the parameter's physical range (see `fit::effect_sd`).
    pub interval95: (f64, f64),
    /// Values within this interval would not have been named: the nominal (or the given
    /// range) widened by the tolerance ([`crate::tolerance`]); for a torque limit, the
    /// commanded reach less the tolerance up to infinity.
    pub tolerance_interval: (f64, f64),
    /// How the tolerance is defined ("10 % of nominal").
    pub tolerance_rule: String,
    /// Share of the held-out error above the noise floor that the effect removes.
    pub gap_share: f64,
    /// Effects that fit the data of these joints about as well when it was chosen.
    pub alternatives: Vec<Effect>,
    /// Per joint, the model `*_rms.before` is scored on (a name of
    /// [`JointDiagnosis::model`]); `*_rms.after` is the corrected model.
    pub model_before: Vec<(String, String)>,
}

/// The full result.
#[derive(Debug, Clone)]
pub struct Diagnosis {
    /// What drove the joints (the plant's `[control] input`).
    pub input: Input,
    /// Per joint, in data order.
    pub joints: Vec<JointDiagnosis>,
    /// Effects, main cause first.
    pub effects: Vec<EffectEntry>,
    /// Multiple of the noise σ below which a joint has no meaningful gap (the option used).
    pub no_gap_noise_multiple: f64,
    /// Ranged parameters as aligned.
    pub aligned: Vec<AlignedValue>,
    /// Held-out source.
    pub heldout: HeldoutSource,
    /// Held-out RMS over all joints: nominal model before, corrected after, rad.
    pub heldout_rms: Change,
    /// The blocks used, for plots (the recordings' time axes and angles are the caller's).
    pub blocks: Vec<UsedBlock>,
    /// Block length the recordings were cut into, s.
    pub block_s: f64,
    /// Held-out RMS over all joints from the nominal model through alignment and each effect
    /// added in turn (main cause first); the last stage is the corrected model.
    pub progression: Vec<Stage>,
    /// The joint that still fits worst once aligned and corrected, and where.
    pub remaining: Option<Remaining>,
}

/// One row of [`Diagnosis::progression`].
#[derive(Debug, Clone, PartialEq)]
pub struct Stage {
    /// `nominal`, `aligned`, `aligned (refit)` (the ranged parameters as refitted with the
    /// effects, no effect), or `+ <effect>` (the effects above it stay in).
    pub label: String,
    /// Per joint, the model this stage scores (a name of [`JointDiagnosis::model`]).
    pub models: Vec<(String, String)>,
    /// The effect this stage adds (`None` for nominal and aligned).
    pub effect: Option<Effect>,
    /// Joints it adds the effect on.
    pub joints: Vec<String>,
    /// Held-out RMS over all joints, block-wise and free-run, rad.
    pub heldout_rms: f64,
    /// The same, free-run.
    pub heldout_rms_free_run: f64,
}

/// The gap that remains after alignment and effects, where it is largest.
#[derive(Debug, Clone, PartialEq)]
pub struct Remaining {
    /// The joint with the largest corrected held-out RMS.
    pub joint: String,
    /// Its corrected held-out RMS, block-wise and free-run, rad.
    pub rms: f64,
    /// Free-run.
    pub rms_free_run: f64,
    /// Its noise σ, rad.
    pub noise_rad: f64,
    /// The band where the corrected model's response differs most from the real one.
    pub band: Option<BandResponse>,
    /// The regime where the corrected model's error is largest (≥ 3 % of the samples).
    pub regime: Option<RegimeRms>,
    /// Every joint is within the no-gap bound of its noise once corrected.
    pub no_meaningful_gap: bool,
}

impl Diagnosis {
    /// The sentence that names the worst joint, where its gap lies and the main cause.
    pub fn summary(&self) -> String {
        prose::summary_text(
            &self.joints,
            &self.effects,
            &self.aligned,
            self.remaining.as_ref(),
            &self.progression,
        )
    }
}

/// Progress callback: fraction done in [0, 1] and what is being done.
pub type ProgressFn<'a> = &'a (dyn Fn(f64, &str) + Sync);

/// One recording a diagnosis reads, and the plant file of the PD that ran it when that differs
/// from the main plant's (its `rate_hz` and each joint's `kp`, `kd` are used; the model is the
/// main plant's).
#[derive(Debug, Clone, Copy)]
pub struct RecordingInput<'a> {
    /// The samples.
    pub data: &'a Recording,
    /// The recording's own plant file (its PD), if any.
    pub pd: Option<&'a Plant>,
}

/// Every recording of a diagnosis: separate runs, other gains, other days. Each is its own
/// recording for blocks and initial states.
#[derive(Debug, Clone, Default)]
pub struct Recordings<'a> {
    /// Fit recordings (without held-out ones, blocks of these are held out).
    pub fit: Vec<RecordingInput<'a>>,
    /// Held-out recordings.
    pub heldout: Vec<RecordingInput<'a>>,
}

impl<'a> Recordings<'a> {
    /// One fit recording and at most one held-out recording, both run with the plant's PD.
    pub fn single(fit: &'a Recording, heldout: Option<&'a Recording>) -> Recordings<'a> {
        let input = |data| RecordingInput { data, pd: None };
        Recordings {
            fit: vec![input(fit)],
            heldout: heldout.into_iter().map(input).collect(),
        }
    }

    /// Fit recordings, then held-out ones: the order of [`Block::rec`].
    pub fn all(&self) -> Vec<RecordingInput<'a>> {
        self.fit.iter().chain(&self.heldout).copied().collect()
    }

    /// The samples of [`Recordings::all`].
    pub fn data(&self) -> Vec<&'a Recording> {
        self.all().iter().map(|r| r.data).collect()
    }

    /// The joints the diagnosis covers: those of the first fit recording.
    fn first(&self) -> Option<&'a Recording> {
        self.fit.first().map(|r| r.data)
    }

    /// Every joint of the first fit recording must be in every recording, in the plant, and
    /// in each recording's own plant file.
    fn check(&self, plant: &Plant, joints: &[String]) -> Result<(), DiagnoseError> {
        for name in joints {
            if plant.joint(name).is_none() {
                return Err(DiagnoseError::NoPlantTable(name.clone()));
            }
            for (i, r) in self.fit.iter().enumerate() {
                if r.data.joint(name).is_none() {
                    return Err(DiagnoseError::MissingInRecording {
                        joint: name.clone(),
                        index: i,
                    });
                }
            }
            if self.heldout.iter().any(|r| r.data.joint(name).is_none()) {
                return Err(DiagnoseError::MissingInHeldout(name.clone()));
            }
            for (i, r) in self.all().iter().enumerate() {
                if let Some(p) = r.pd
                    && p.joint(name).is_none()
                {
                    return Err(DiagnoseError::NoGainsFor {
                        joint: name.clone(),
                        index: i,
                    });
                }
                let torque = r.data.joint(name).and_then(|s| s.tau_nm.as_ref());
                if plant.input == Input::Torque && torque.is_none() {
                    return Err(DiagnoseError::NoTorque {
                        joint: name.clone(),
                        index: i,
                    });
                }
            }
        }
        for (i, r) in self.all().iter().enumerate() {
            if let Some(p) = r.pd
                && p.input != plant.input
            {
                return Err(DiagnoseError::InputDiffers {
                    index: i,
                    found: p.input.as_str(),
                    model: plant.input.as_str(),
                });
            }
        }
        Ok(())
    }

    fn split(&self, opts: &DiagnoseOptions) -> fit::Split {
        split(&self.data(), self.heldout.len(), opts)
    }
}

/// The fit context of joint `name` over every recording: its samples, and the PD rate and
/// gains each recording ran with. The joint must be in every recording (checked before).
fn joint_ctx<'a>(
    plant: &Plant,
    recs: &Recordings<'a>,
    name: &str,
    opts: &DiagnoseOptions,
) -> JointCtx<'a> {
    JointCtx {
        max_step_s: opts.max_step_s,
        recs: recs
            .all()
            .iter()
            .map(|r| {
                let s = r
                    .data
                    .joint(name)
                    .expect("joint checked in every recording");
                let (rate, gains) = match r.pd {
                    Some(p) => (
                        p.rate_hz,
                        p.joint(name).map(|j| {
                            let m = j.nominal_model();
                            (m.kp_nm_per_rad, m.kd_nms_per_rad)
                        }),
                    ),
                    None => (plant.rate_hz, None),
                };
                rec_view(r.data, s, rate, gains, plant.input)
            })
            .collect(),
        work: AtomicUsize::new(0),
    }
}

/// Held-out RMS over all joints of the given per-joint models (in data order), with the same
/// blocks a diagnosis would use.
pub fn heldout_rms_of(
    plant: &Plant,
    fit: &Recording,
    heldout: Option<&Recording>,
    opts: &DiagnoseOptions,
    models: &[JointModel],
) -> f64 {
    let per = heldout_rms_per_joint(plant, fit, heldout, opts, models);
    (per.iter().map(|r| r * r).sum::<f64>() / per.len().max(1) as f64).sqrt()
}

/// Held-out RMS of each joint's model (in data order), with the same blocks a diagnosis
/// would use.
pub fn heldout_rms_per_joint(
    plant: &Plant,
    fit: &Recording,
    heldout: Option<&Recording>,
    opts: &DiagnoseOptions,
    models: &[JointModel],
) -> Vec<f64> {
    let recs = Recordings::single(fit, heldout);
    let held = recs.split(opts).held;
    fit.joints
        .iter()
        .zip(models)
        .map(|(j, m)| {
            let ctx = joint_ctx(plant, &recs, &j.name, opts);
            rms(ctx.sse(m, &held), count(&held))
        })
        .collect()
}

/// The three models of one joint, as a diagnosis leaves them and a report gives them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelSet {
    /// Ranged parameters at their midpoints, no effect.
    pub nominal: JointModel,
    /// Ranged parameters aligned, no effect.
    pub aligned: JointModel,
    /// Aligned, with the effects found.
    pub corrected: JointModel,
}

impl ModelSet {
    /// The models' names, in [`ModelSet::all`] order.
    pub const NAMES: [&'static str; 3] = ["nominal", "aligned", "corrected"];

    /// Nominal, aligned, corrected.
    pub fn all(&self) -> [JointModel; 3] {
        [self.nominal, self.aligned, self.corrected]
    }
}

/// Every model of every joint simulated over the recordings the way the diagnosis scores
/// them ([`simulate_models`]).
#[derive(Debug, Clone)]
pub struct Simulated {
    /// Fit and held-out blocks (`rec` 0: the fit recording, 1: the held-out one).
    pub blocks: Vec<UsedBlock>,
    /// Per recording, per sample: the index in `blocks` of the block holding it.
    pub block_of: Vec<Vec<Option<usize>>>,
    /// Per recording, per joint, per model ([`ModelSet::NAMES`]): the simulated recorded
    /// angle at each sample, rad (NaN outside every block when block-wise).
    pub q: Vec<Vec<[Vec<f64>; 3]>>,
    /// Per joint, per model: RMS over the held-out samples of those trajectories, rad.
    pub heldout_rms: Vec<[f64; 3]>,
}

/// Simulates `models` (joint name → its models) over `fit` and `heldout` as [`diagnose`]
/// scores them: cut into the same blocks, each block from its first recorded sample, or with
/// `free_run` each recording once from its first sample. The held-out RMS it returns is the
/// report's, computed from the trajectories it returns.
pub fn simulate_models(
    plant: &Plant,
    recordings: &Recordings<'_>,
    opts: &DiagnoseOptions,
    models: &[(String, ModelSet)],
    free_run: bool,
) -> Result<Simulated, DiagnoseError> {
    for (name, _) in models {
        if recordings.first().is_none_or(|r| r.joint(name).is_none()) {
            return Err(DiagnoseError::NotInData(name.clone()));
        }
    }
    let names: Vec<String> = models.iter().map(|(n, _)| n.clone()).collect();
    recordings.check(plant, &names)?;
    let fit::Split {
        fit: fb,
        valid,
        held,
        ..
    } = recordings.split(opts);
    if held.is_empty() {
        return Err(DiagnoseError::TooShort(
            "too little data: no held-out block".into(),
        ));
    }
    let blocks = used_blocks(&fb, &valid, &held);
    let recs = recordings.data();
    let mut block_of: Vec<Vec<Option<usize>>> =
        recs.iter().map(|r| vec![None; r.t_s.len()]).collect();
    for (i, u) in blocks.iter().enumerate() {
        block_of[u.block.rec][u.block.start..u.block.end].fill(Some(i));
    }
    let n_held = count(&held);
    let mut q: Vec<Vec<[Vec<f64>; 3]>> = recs.iter().map(|_| Vec::new()).collect();
    let mut heldout_rms = Vec::new();
    for (name, set) in models {
        let ctx = joint_ctx(plant, recordings, name, opts);
        let mut per_rec: Vec<[Vec<f64>; 3]> = recs
            .iter()
            .map(|r| std::array::from_fn(|_| vec![f64::NAN; r.t_s.len()]))
            .collect();
        let mut sse = [0.0; 3];
        for (mi, m) in set.all().iter().enumerate() {
            for (ri, out) in per_rec.iter_mut().enumerate() {
                let out = &mut out[mi];
                if free_run {
                    ctx.free_run(m, ri, out);
                } else {
                    for u in blocks.iter().filter(|u| u.block.rec == ri) {
                        let b = &u.block;
                        ctx.sim(m, b, &mut out[b.start..b.end], None);
                    }
                }
            }
            for b in &held {
                let sim = &per_rec[b.rec][mi][b.start..b.end];
                let real = &ctx.recs[b.rec].q[b.start..b.end];
                sse[mi] += sim
                    .iter()
                    .zip(real)
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum::<f64>();
            }
        }
        heldout_rms.push(sse.map(|s| rms(s, n_held)));
        for (ri, tr) in per_rec.into_iter().enumerate() {
            q[ri].push(tr);
        }
    }
    Ok(Simulated {
        blocks,
        block_of,
        q,
        heldout_rms,
    })
}

impl DiagnoseOptions {
    /// The keep rule on held-out RMS without → with an effect, for a recording with noise
    /// `noise_rad`: it must fall by [`DiagnoseOptions::min_rel_improvement`] of itself,
    /// [`DiagnoseOptions::min_noise_improvement`] noise σ and
    /// [`DiagnoseOptions::min_gap_share`] of the part above the noise floor.
    pub fn keeps(&self, noise_rad: f64, heldout_rms: Change) -> bool {
        fit::keeps(self, noise_rad, heldout_rms)
    }
}

/// Run the diagnosis. `heldout` is the separate held-out recording, when given.
pub fn diagnose(
    plant: &Plant,
    fit: &Recording,
    heldout: Option<&Recording>,
    opts: &DiagnoseOptions,
    progress: ProgressFn<'_>,
) -> Result<Diagnosis, DiagnoseError> {
    diagnose_recordings(plant, &Recordings::single(fit, heldout), opts, progress)
}

/// Refuses a split with an empty set or fewer than 50 fit samples.
fn enough_data(fit: &[Block], valid: &[Block], held: &[Block]) -> Result<(), DiagnoseError> {
    if fit.is_empty() || valid.is_empty() || held.is_empty() || count(fit) < 50 {
        return Err(DiagnoseError::TooShort(format!(
            "too little data: {} fit, {} validation and {} held-out samples",
            count(fit),
            count(valid),
            count(held)
        )));
    }
    Ok(())
}

/// Diagnoses every joint alone ([`diagnose_joint`]), on `opts.threads` threads (0: one per
/// core) taking the next joint as each finishes; the progress is 0.9 of the whole, shared
/// equally by the joints. The outcomes in joint order.
fn diagnose_joints(
    fit: &Recording,
    ctxs: &[JointCtx<'_>],
    specs: &[&JointSpec],
    tolerance: &crate::tolerance::Tolerances,
    sets: &Sets<'_>,
    opts: &DiagnoseOptions,
    progress: ProgressFn<'_>,
) -> Vec<Outcome> {
    let nj = ctxs.len();
    let fractions = Mutex::new(vec![0.0; nj]);
    let report = |j: usize, f: f64, what: &str| {
        let mut g = fractions.lock().unwrap_or_else(|e| e.into_inner());
        g[j] = f;
        let total = 0.9 * g.iter().sum::<f64>() / nj as f64;
        drop(g);
        progress(
            total,
            &format!(
                "{}: {what}",
                ctxs[j]
                    .recs
                    .first()
                    .map_or("", |_| fit.joints[j].name.as_str())
            ),
        );
    };
    let threads = if opts.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        opts.threads
    }
    .clamp(1, nj.max(1));
    let next = AtomicUsize::new(0);
    let outcomes: Mutex<Vec<Option<Outcome>>> = Mutex::new((0..nj).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                loop {
                    let j = next.fetch_add(1, Ordering::Relaxed);
                    if j >= nj {
                        break;
                    }
                    let t0 = std::time::Instant::now();
                    let o = diagnose_joint(&ctxs[j], specs[j], tolerance, sets, opts, &|f, w| {
                        report(j, f, w)
                    });
                    tracing::debug!(
                        joint = %specs[j].name,
                        seconds = t0.elapsed().as_secs_f64(),
                        simulated_minutes = ctxs[j].work.load(Ordering::Relaxed) as f64
                            / count(sets.fit).max(1) as f64,
                        rounds = o.steps.len(),
                        "joint diagnosed (work in fit-data equivalents)"
                    );
                    outcomes.lock().unwrap_or_else(|e| e.into_inner())[j] = Some(o);
                }
            });
        }
    });
    outcomes
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .map(|o| o.expect("every joint was diagnosed"))
        .collect()
}

/// Run the diagnosis on several recordings: the joints are those of the first fit recording.
pub fn diagnose_recordings(
    plant: &Plant,
    recordings: &Recordings<'_>,
    opts: &DiagnoseOptions,
    progress: ProgressFn<'_>,
) -> Result<Diagnosis, DiagnoseError> {
    let fit = recordings
        .first()
        .ok_or_else(|| DiagnoseError::TooShort("no fit recording".into()))?;
    let names: Vec<String> = fit.joints.iter().map(|j| j.name.clone()).collect();
    recordings.check(plant, &names)?;
    let fit::Split {
        fit: fit_blocks,
        valid: valid_blocks,
        held: held_blocks,
        source,
    } = recordings.split(opts);
    enough_data(&fit_blocks, &valid_blocks, &held_blocks)?;
    // Screening sees all fit data: effects such as a torque limit only show in a few blocks.
    let screen_blocks: Vec<Block> = fit_blocks.clone();
    let ctxs: Vec<JointCtx<'_>> = names
        .iter()
        .map(|n| joint_ctx(plant, recordings, n, opts))
        .collect();
    let specs: Vec<&JointSpec> = fit
        .joints
        .iter()
        .filter_map(|j| plant.joint(&j.name))
        .collect();
    let sets = Sets {
        fit: &fit_blocks,
        screen: &screen_blocks,
        valid: &valid_blocks,
        held: &held_blocks,
    };
    let tolerance = &plant.tolerance;
    let mut outcomes = diagnose_joints(fit, &ctxs, &specs, tolerance, &sets, opts, progress);
    progress(0.9, "sharing values across joints");
    share_values(&ctxs, &mut outcomes, &sets);
    // The keep rule once more on the final models: sharing or a later refit may have taken
    // away what an effect bought when it was added.
    prune_unhelpful(&ctxs, &mut outcomes, &sets, opts);
    progress(0.93, "confidence intervals");
    for (j, o) in outcomes.iter_mut().enumerate() {
        o.sd = effect_sd(&ctxs[j], specs[j], o, &sets);
    }
    progress(0.95, "analysing bands and regimes");
    let mut d = summarise::summarise(
        &recordings.data(),
        &ctxs,
        specs,
        &plant.tolerance,
        opts,
        outcomes,
        sets,
        source,
    );
    d.input = plant.input;
    Ok(d)
}
