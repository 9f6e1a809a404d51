//! The diagnosis: align the ranged parameters, then add effects one at a time per joint while
//! the held-out error keeps falling meaningfully, then decide which values are shared.
//!
//! Each recording is cut into blocks of about [`DiagnoseOptions::block_s`]; every block is
//! simulated from its own first recorded sample (angle, and velocity from `dq` or a smoothed
//! derivative), so fit and held-out blocks can interleave without the held-out data ever
//! entering a fit. Joints are independent in the model, so each joint is diagnosed on its
//! own (in parallel), and an effect found on several joints with one value is reported once.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::analysis::{self, BandResponse, Regime};
use crate::data::{Recording, smoothed_derivative};
use crate::effects::{Effect, Scales};
use crate::optim::{Boxed, grid_golden, levenberg_marquardt};
use crate::plant::{
    DEFAULT_MAX_STEP_S, InitialState, JointModel, JointSpec, ParamKey, Plant, simulate,
};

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
    /// …and by at least this many noise standard deviations.
    pub min_noise_improvement: f64,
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
}

/// A contiguous run of samples of one recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Block {
    /// 0: fit recording, 1: held-out recording.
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

impl HeldoutSource {
    /// Sentence for the report.
    pub fn describe(&self) -> String {
        match self {
            HeldoutSource::File => "held-out data: the separate --heldout file".into(),
            HeldoutSource::Split {
                block_s,
                every,
                fraction,
            } => format!(
                "held-out data: no --heldout file, so the fit file is cut into {block_s:.2} s \
                 blocks and every {every}th block from the third on ({:.0}% of samples) is \
                 held out",
                100.0 * fraction
            ),
        }
    }
}

/// One effect addition on one joint, as the greedy search made it.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// The effect.
    pub effect: Effect,
    /// Value after the joint refit.
    pub value: f64,
    /// Fit RMS before/after, rad.
    pub fit_rms: (f64, f64),
    /// Held-out RMS before/after, rad.
    pub heldout_rms: (f64, f64),
    /// Whether the held-out check accepted it.
    pub accepted: bool,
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
    /// Effects kept, in the order they were added.
    pub effects: Vec<Effect>,
    /// The search, including the last rejected attempt.
    pub steps: Vec<Step>,
    /// First-round screening of every effect.
    pub screen: Vec<Screen>,
    /// Recorded-angle noise, rad.
    pub noise_rad: f64,
    /// Held-out RMS: nominal, aligned, corrected, rad.
    pub heldout_rms: (f64, f64, f64),
    /// Fit RMS: nominal, aligned, corrected, rad.
    pub fit_rms: (f64, f64, f64),
    /// Held-out sample count.
    pub heldout_n: usize,
    /// Per recording: nominal-model and corrected-model traces, and nominal torque command.
    pub traces: Vec<Traces>,
    /// Band responses of real, nominal, corrected (in that order) against q_des.
    pub bands: Vec<BandResponse>,
    /// Per regime: (regime, fraction of samples, nominal RMS, corrected RMS).
    pub regimes: Vec<(Regime, f64, f64, f64)>,
    /// Lag of the real recording behind the nominal model, s.
    pub lag_s: f64,
    /// The sentence for the report.
    pub where_text: String,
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
    /// Fit RMS over those joints without/with the effect (all else corrected), rad.
    pub fit_rms: (f64, f64),
    /// Held-out RMS without/with it, rad.
    pub heldout_rms: (f64, f64),
}

/// The full result.
#[derive(Debug, Clone)]
pub struct Diagnosis {
    /// Per joint, in data order.
    pub joints: Vec<JointDiagnosis>,
    /// Effects, main cause first.
    pub effects: Vec<EffectEntry>,
    /// Ranged parameters: (joint, key, value found).
    pub aligned: Vec<(String, ParamKey, f64)>,
    /// Held-out source.
    pub heldout: HeldoutSource,
    /// Held-out RMS over all joints: nominal and corrected, rad.
    pub heldout_rms: (f64, f64),
    /// The blocks used, for plots: (block, is_heldout).
    pub blocks: Vec<(Block, bool)>,
    /// The recordings' time axes and desired/real angles are the caller's; this is the
    /// sentence that names the worst joint, band and regime.
    pub summary: String,
}

/// Progress callback: fraction done in [0, 1] and what is being done.
pub type ProgressFn<'a> = &'a (dyn Fn(f64, &str) + Sync);

struct RecView<'a> {
    t: &'a [f64],
    q_des: &'a [f64],
    q: &'a [f64],
    dq: Vec<f64>,
    /// Sign of the last clear motion at each sample.
    dir: Vec<i8>,
    tau: Option<&'a [f64]>,
}

/// Sign of the most recent velocity clearly above noise, at each sample.
fn motion_direction(dq: &[f64]) -> Vec<i8> {
    let mut a: Vec<f64> = dq.iter().map(|v| v.abs()).collect();
    let mid = a.len() / 2;
    let typical = if a.is_empty() {
        0.0
    } else {
        *a.select_nth_unstable_by(mid, f64::total_cmp).1
    };
    let thr = (0.2 * typical).max(0.05);
    let mut last = 0i8;
    dq.iter()
        .map(|&v| {
            if v > thr {
                last = 1;
            } else if v < -thr {
                last = -1;
            }
            last
        })
        .collect()
}

fn rec_view<'a>(r: &'a Recording, s: &'a crate::data::JointSeries) -> RecView<'a> {
    let dq = s
        .dq_rad_s
        .clone()
        .unwrap_or_else(|| smoothed_derivative(&r.t_s, &s.q_rad));
    RecView {
        t: &r.t_s,
        q_des: &s.q_des_rad,
        q: &s.q_rad,
        dir: motion_direction(&dq),
        dq,
        tau: s.tau_nm.as_deref(),
    }
}

struct JointCtx<'a> {
    rate_hz: f64,
    max_step_s: f64,
    recs: Vec<RecView<'a>>,
    /// Simulated samples so far (for the debug log of where time goes).
    work: AtomicUsize,
}

impl JointCtx<'_> {
    fn sim(&self, m: &JointModel, b: &Block, out: &mut [f64], tau: Option<&mut [f64]>) {
        self.work.fetch_add(b.len(), Ordering::Relaxed);
        let r = &self.recs[b.rec];
        let init = InitialState {
            recorded_q_rad: r.q[b.start],
            dq_rad_s: r.dq[b.start],
            direction: f64::from(r.dir[b.start]),
        };
        simulate(
            m,
            self.rate_hz,
            self.max_step_s,
            r.t,
            r.q_des,
            b.start..b.end,
            init,
            out,
            tau,
        );
    }

    fn sse(&self, m: &JointModel, blocks: &[Block]) -> f64 {
        let mut buf = Vec::new();
        let mut s = 0.0;
        for b in blocks {
            buf.resize(b.len(), 0.0);
            self.sim(m, b, &mut buf, None);
            let q = &self.recs[b.rec].q[b.start..b.end];
            s += buf
                .iter()
                .zip(q)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>();
        }
        s
    }

    fn residuals(&self, m: &JointModel, blocks: &[Block], out: &mut Vec<f64>) {
        out.clear();
        let mut buf = Vec::new();
        for b in blocks {
            buf.resize(b.len(), 0.0);
            self.sim(m, b, &mut buf, None);
            let q = &self.recs[b.rec].q[b.start..b.end];
            out.extend(buf.iter().zip(q).map(|(a, b)| a - b));
        }
    }

    fn torque_scales(&self, m: &JointModel, blocks: &[Block]) -> Scales {
        let mut all = Vec::new();
        let mut buf = Vec::new();
        let mut tau = Vec::new();
        for b in blocks {
            buf.resize(b.len(), 0.0);
            tau.resize(b.len(), 0.0);
            self.sim(m, b, &mut buf, Some(&mut tau));
            all.extend(tau.iter().map(|t| (t * m.gain).abs()));
        }
        let peak = all.iter().cloned().fold(0.0, f64::max);
        all.sort_by(f64::total_cmp);
        let p95 = all
            .get((all.len() as f64 * 0.95) as usize)
            .copied()
            .unwrap_or(peak);
        Scales {
            peak_torque_nm: peak,
            typical_torque_nm: p95,
        }
    }
}

fn count(blocks: &[Block]) -> usize {
    blocks.iter().map(Block::len).sum()
}

fn rms(sse: f64, n: usize) -> f64 {
    if n == 0 { 0.0 } else { (sse / n as f64).sqrt() }
}

fn cut(rec: usize, t: &[f64], block_s: f64) -> Vec<Block> {
    let n = t.len();
    let dur = t[n - 1] - t[0];
    let k = ((dur / block_s).round() as usize).max(1);
    let mut out = Vec::new();
    let mut start = 0;
    for i in 1..=k {
        let edge = t[0] + dur * i as f64 / k as f64;
        let end = if i == k {
            n
        } else {
            t.partition_point(|&x| x < edge)
        };
        if end > start + 1 {
            out.push(Block { rec, start, end });
        }
        start = end;
    }
    out
}

struct Outcome {
    aligned: JointModel,
    corrected: JointModel,
    effects: Vec<Effect>,
    steps: Vec<Step>,
    screen: Vec<Screen>,
    noise: f64,
}

struct Sets<'a> {
    fit: &'a [Block],
    screen: &'a [Block],
    held: &'a [Block],
}

/// The free parameters of a refit: (key, lo, hi, scale).
type Free = Vec<(ParamKey, f64, f64, f64)>;

fn refit(
    ctx: &JointCtx<'_>,
    start: &JointModel,
    free: &Free,
    blocks: &[Block],
    budget: usize,
) -> JointModel {
    if free.is_empty() {
        return *start;
    }
    let apply = |x: &[f64]| {
        let mut m = *start;
        for (i, (k, ..)) in free.iter().enumerate() {
            m.set(*k, x[i]);
        }
        m
    };
    let x0: Vec<f64> = free.iter().map(|(k, ..)| start.get(*k)).collect();
    let bounds = Boxed {
        lo: free.iter().map(|f| f.1).collect(),
        hi: free.iter().map(|f| f.2).collect(),
        scale: free.iter().map(|f| f.3).collect(),
    };
    let (x, _) = levenberg_marquardt(&x0, &bounds, budget, |x, out| {
        ctx.residuals(&apply(x), blocks, out)
    });
    apply(&x)
}

fn range_scale(key: ParamKey, lo: f64, hi: f64) -> f64 {
    let s = (hi - lo).abs().max(1e-3 * hi.abs().max(lo.abs()));
    match key {
        ParamKey::Delay => s.max(1e-3),
        _ => s.max(1e-6),
    }
}

fn diagnose_joint(
    ctx: &JointCtx<'_>,
    spec: &JointSpec,
    sets: &Sets<'_>,
    opts: &DiagnoseOptions,
    progress: &dyn Fn(f64, &str),
) -> Outcome {
    let nominal = spec.nominal_model();
    let ranged = spec.ranged();
    progress(0.0, "aligning ranged parameters");
    let align_free: Free = ranged
        .iter()
        .map(|&(k, lo, hi)| (k, lo, hi, range_scale(k, lo, hi)))
        .collect();
    let aligned = refit(ctx, &nominal, &align_free, sets.fit, 60);
    let noise = ctx
        .recs
        .iter()
        .map(|r| analysis::noise_sigma(r.q))
        .fold(0.0, f64::max);
    let n_fit = count(sets.fit);
    let n_held = count(sets.held);
    let n_screen = count(sets.screen);
    let mut current = aligned;
    let mut effects: Vec<Effect> = Vec::new();
    let mut steps = Vec::new();
    let mut screen_first = Vec::new();
    let mut held_sse = ctx.sse(&current, sets.held);
    let mut fit_sse = ctx.sse(&current, sets.fit);
    let rounds = opts.max_effects_per_joint.max(1);
    for round in 0..rounds {
        // Nothing left above the noise floor: no effect could pass the held-out test.
        if rms(fit_sse, n_fit) <= noise * (1.0 + 0.2 * opts.min_noise_improvement) {
            break;
        }
        let base = ctx.sse(&current, sets.screen);
        let scales = ctx.torque_scales(&current, sets.screen);
        let mut ranked: Vec<(Effect, JointModel, f64)> = Vec::new();
        let candidates: Vec<Effect> = opts
            .effects
            .iter()
            .copied()
            .filter(|e| !effects.contains(e))
            .collect();
        // Ranged parameters that are not an effect's key: refitted with each candidate, since
        // the alignment may have pushed them to their bounds to mimic the effect.
        let ranged_free = |e: Effect| -> Free {
            align_free
                .iter()
                .filter(|f| !effects.iter().any(|x| x.key() == f.0) && f.0 != e.key())
                .cloned()
                .collect()
        };
        let effect_bounds = |fe: Effect, m: &JointModel| {
            let sp = fe.search_space(m, scales);
            let hi = if fe == Effect::TorqueLimit {
                current.torque_limit_nm
            } else {
                sp.hi
            };
            (fe.key(), sp.lo, hi, fe.scale(m))
        };
        // Phase 1: each effect alone, everything else held.
        let mut alone: Vec<(Effect, f64, f64)> = Vec::new();
        for (ci, &e) in candidates.iter().enumerate() {
            progress(
                (round as f64 + 0.7 * ci as f64 / candidates.len() as f64) / rounds as f64,
                e.name(),
            );
            let key = e.key();
            let space = e.search_space(&current, scales);
            let (x, s) = grid_golden(&space.grid, 8, |x| {
                ctx.sse(&current.with(key, x), sets.screen)
            });
            alone.push((e, x, s));
        }
        // Phase 2: the three most promising again, with the ranged parameters refitted too.
        let mut order: Vec<usize> = (0..alone.len()).collect();
        order.sort_by(|&a, &b| alone[a].2.total_cmp(&alone[b].2));
        for (rank, &i) in order.iter().enumerate() {
            let (e, x, s) = alone[i];
            let key = e.key();
            let mut best = (current.with(key, x), s);
            let mut free = ranged_free(e);
            if !free.is_empty() && rank < 3 {
                progress(
                    (round as f64 + 0.7 + 0.1 * rank as f64) / rounds as f64,
                    e.name(),
                );
                free.push(effect_bounds(e, &best.0));
                let m = refit(ctx, &best.0, &free, sets.screen, 24);
                let sm = ctx.sse(&m, sets.screen);
                if sm < best.1 {
                    best = (m, sm);
                }
            }
            let x = best.0.get(key);
            if round == 0 {
                screen_first.push(Screen {
                    effect: e,
                    value: x,
                    rms: rms(best.1, n_screen),
                });
            }
            if inside_range(spec, key, x) {
                continue;
            }
            if e == Effect::TorqueLimit
                && x >= 0.97 * current.torque_limit_nm.min(scales.peak_torque_nm)
            {
                continue;
            }
            ranked.push((e, best.0, best.1));
        }
        screen_first.sort_by_key(|sc| sc.effect);
        ranked.sort_by(|a, b| a.2.total_cmp(&b.2));
        let meaningful = |s: f64| {
            let gain = rms(base, n_screen) - rms(s, n_screen);
            gain >= 0.5 * opts.min_rel_improvement * rms(base, n_screen)
                && gain >= 0.5 * opts.min_noise_improvement * noise
        };
        let Some((e, start, _)) = ranked.first().cloned().filter(|c| meaningful(c.2)) else {
            break;
        };
        // Refit everything free: ranged parameters within their ranges, the effects found so
        // far and the new one within their search spaces.
        let mut free = ranged_free(e);
        for &fe in effects.iter().chain(std::iter::once(&e)) {
            free.push(effect_bounds(fe, &start));
        }
        let candidate = refit(ctx, &start, &free, sets.fit, 40 + 8 * free.len());
        let new_fit = ctx.sse(&candidate, sets.fit);
        let value = candidate.get(e.key());
        let new_held = ctx.sse(&candidate, sets.held);
        let (before, after) = (rms(held_sse, n_held), rms(new_held, n_held));
        let accepted = !inside_range(spec, e.key(), value)
            && before - after >= opts.min_rel_improvement * before
            && before - after >= opts.min_noise_improvement * noise;
        steps.push(Step {
            effect: e,
            value,
            fit_rms: (rms(fit_sse, n_fit), rms(new_fit, n_fit)),
            heldout_rms: (before, after),
            accepted,
        });
        if !accepted {
            break;
        }
        effects.push(e);
        current = candidate;
        held_sse = new_held;
        fit_sse = new_fit;
    }
    // A later refit can bring an earlier effect's value back inside its given range: then
    // it was alignment, not an effect.
    effects.retain(|e| !inside_range(spec, e.key(), current.get(e.key())));
    progress(1.0, "done");
    Outcome {
        aligned,
        corrected: current,
        effects,
        steps,
        screen: screen_first,
        noise,
    }
}

fn inside_range(spec: &JointSpec, key: ParamKey, x: f64) -> bool {
    spec.range_of(key)
        .is_some_and(|(lo, hi)| x >= lo - 1e-3 * (hi - lo) && x <= hi + 1e-3 * (hi - lo))
}

/// Fit and held-out blocks, and how the held-out data was chosen.
fn split(
    fit: &Recording,
    heldout: Option<&Recording>,
    opts: &DiagnoseOptions,
) -> (Vec<Block>, Vec<Block>, HeldoutSource) {
    match heldout {
        Some(h) => {
            let f = cut(0, &fit.t_s, opts.block_s);
            let hb = cut(1, &h.t_s, opts.block_s);
            (f, hb, HeldoutSource::File)
        }
        None => {
            let every = opts.heldout_every.max(2);
            let dur = fit.duration_s();
            // At least two held-out blocks.
            let block_s = opts.block_s.min(dur / (2 * every) as f64).max(1e-3);
            let all = cut(0, &fit.t_s, block_s);
            let (mut f, mut hb) = (Vec::new(), Vec::new());
            for (i, b) in all.into_iter().enumerate() {
                if i % every == 2 % every {
                    hb.push(b);
                } else {
                    f.push(b);
                }
            }
            let fraction = count(&hb) as f64 / fit.t_s.len() as f64;
            (
                f,
                hb,
                HeldoutSource::Split {
                    block_s,
                    every,
                    fraction,
                },
            )
        }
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
    let (_, held, _) = split(fit, heldout, opts);
    let recs: Vec<&Recording> = std::iter::once(fit).chain(heldout).collect();
    let mut sse = 0.0;
    let mut n = 0;
    for (j, m) in fit.joints.iter().zip(models) {
        let ctx = JointCtx {
            rate_hz: plant.rate_hz,
            max_step_s: opts.max_step_s,
            recs: recs
                .iter()
                .map(|r| {
                    let s = r.joint(&j.name).unwrap_or(j);
                    rec_view(r, s)
                })
                .collect(),
            work: AtomicUsize::new(0),
        };
        sse += ctx.sse(m, &held);
        n += count(&held);
    }
    rms(sse, n)
}

/// Run the diagnosis. `heldout` is the separate held-out recording, when given.
pub fn diagnose(
    plant: &Plant,
    fit: &Recording,
    heldout: Option<&Recording>,
    opts: &DiagnoseOptions,
    progress: ProgressFn<'_>,
) -> Result<Diagnosis, DiagnoseError> {
    for j in &fit.joints {
        if plant.joint(&j.name).is_none() {
            return Err(DiagnoseError::NoPlantTable(j.name.clone()));
        }
        if let Some(h) = heldout
            && h.joint(&j.name).is_none()
        {
            return Err(DiagnoseError::MissingInHeldout(j.name.clone()));
        }
    }
    let (fit_blocks, held_blocks, source) = split(fit, heldout, opts);
    if fit_blocks.is_empty() || held_blocks.is_empty() || count(&fit_blocks) < 50 {
        return Err(DiagnoseError::TooShort(format!(
            "too little data: {} fit and {} held-out samples",
            count(&fit_blocks),
            count(&held_blocks)
        )));
    }
    // Screening sees all fit data: effects such as a torque limit only show in a few blocks.
    let screen_blocks: Vec<Block> = fit_blocks.clone();
    let recs: Vec<&Recording> = std::iter::once(fit).chain(heldout).collect();
    let ctxs: Vec<JointCtx<'_>> = fit
        .joints
        .iter()
        .map(|j| JointCtx {
            rate_hz: plant.rate_hz,
            max_step_s: opts.max_step_s,
            recs: recs
                .iter()
                .map(|r| {
                    let s = r.joint(&j.name).unwrap_or(j);
                    rec_view(r, s)
                })
                .collect(),
            work: AtomicUsize::new(0),
        })
        .collect();
    let specs: Vec<&JointSpec> = fit
        .joints
        .iter()
        .filter_map(|j| plant.joint(&j.name))
        .collect();
    let sets = Sets {
        fit: &fit_blocks,
        screen: &screen_blocks,
        held: &held_blocks,
    };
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
                    let o =
                        diagnose_joint(&ctxs[j], specs[j], &sets, opts, &|f, w| report(j, f, w));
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
    let mut outcomes: Vec<Outcome> = outcomes
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .map(|o| o.expect("every joint was diagnosed"))
        .collect();
    progress(0.9, "sharing values across joints");
    share_values(&ctxs, &mut outcomes, &sets);
    progress(0.95, "analysing bands and regimes");
    Ok(summarise(
        fit, heldout, &ctxs, specs, outcomes, sets, source,
    ))
}

/// An effect found on several joints with values within 5 % of each other is refitted with one
/// shared value; it is kept shared when that loses at most 2 % of what the per-joint values
/// explained.
fn share_values(ctxs: &[JointCtx<'_>], outcomes: &mut [Outcome], sets: &Sets<'_>) {
    for e in Effect::ALL {
        let js: Vec<usize> = (0..outcomes.len())
            .filter(|&j| outcomes[j].effects.contains(&e))
            .collect();
        if js.len() < 2 {
            continue;
        }
        let key = e.key();
        let vals: Vec<f64> = js.iter().map(|&j| outcomes[j].corrected.get(key)).collect();
        let mean = vals.iter().sum::<f64>() / vals.len() as f64;
        let spread = vals.iter().map(|v| (v - mean).abs()).fold(0.0, f64::max);
        if spread > 0.05 * mean.abs() {
            continue;
        }
        let total = |x: Option<f64>| -> f64 {
            js.iter()
                .map(|&j| {
                    let m = match x {
                        Some(x) => outcomes[j].corrected.with(key, x),
                        None => outcomes[j].corrected,
                    };
                    ctxs[j].sse(&m, sets.fit)
                })
                .sum()
        };
        let per_joint = total(None);
        let without: f64 = js
            .iter()
            .map(|&j| {
                let m = outcomes[j]
                    .corrected
                    .with(key, outcomes[j].aligned.get(key));
                ctxs[j].sse(&m, sets.fit)
            })
            .sum();
        let lo = vals.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = vals.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let (x, shared) = crate::optim::golden(lo, hi, 12, &mut |x| total(Some(x)));
        if shared - per_joint <= 0.02 * (without - per_joint).max(0.0) {
            for &j in &js {
                outcomes[j].corrected.set(key, x);
            }
        }
    }
}

fn mean_sq_rms(items: &[(f64, usize)]) -> f64 {
    let s: f64 = items.iter().map(|x| x.0).sum();
    let n: usize = items.iter().map(|x| x.1).sum();
    rms(s, n)
}

#[allow(clippy::too_many_arguments)]
fn summarise(
    fit: &Recording,
    heldout: Option<&Recording>,
    ctxs: &[JointCtx<'_>],
    specs: Vec<&JointSpec>,
    outcomes: Vec<Outcome>,
    sets: Sets<'_>,
    source: HeldoutSource,
) -> Diagnosis {
    let recs: Vec<&Recording> = std::iter::once(fit).chain(heldout).collect();
    let mut all_blocks: Vec<(Block, bool)> = sets
        .fit
        .iter()
        .map(|b| (*b, false))
        .chain(sets.held.iter().map(|b| (*b, true)))
        .collect();
    all_blocks.sort_by_key(|(b, _)| (b.rec, b.start));
    let n_fit = count(sets.fit);
    let n_held = count(sets.held);
    let mut joints = Vec::new();
    for (j, o) in outcomes.iter().enumerate() {
        let ctx = &ctxs[j];
        let spec = specs[j];
        let nominal = spec.nominal_model();
        let mut traces = Vec::new();
        for (ri, r) in recs.iter().enumerate() {
            let n = r.t_s.len();
            let mut tr = Traces {
                nominal: vec![0.0; n],
                corrected: vec![0.0; n],
                nominal_tau: vec![0.0; n],
            };
            for (b, _) in all_blocks.iter().filter(|(b, _)| b.rec == ri) {
                let (a, e) = (b.start, b.end);
                ctx.sim(
                    &nominal,
                    b,
                    &mut tr.nominal[a..e],
                    Some(&mut tr.nominal_tau[a..e]),
                );
                ctx.sim(&o.corrected, b, &mut tr.corrected[a..e], None);
            }
            traces.push(tr);
        }
        let held_rms = |m: &JointModel| rms(ctx.sse(m, sets.held), n_held);
        let fit_rms = |m: &JointModel| rms(ctx.sse(m, sets.fit), n_fit);
        // Bands, regimes and lag over every block of every recording.
        let mut bands_all: Vec<BandResponse> = Vec::new();
        let mut masks_err: Vec<(u8, f64, f64)> = Vec::new();
        let mut lag_acc = (0.0, 0.0);
        for (ri, r) in recs.iter().enumerate() {
            let v = &ctx.recs[ri];
            let spans: Vec<(usize, usize)> = all_blocks
                .iter()
                .filter(|(b, _)| b.rec == ri)
                .map(|(b, _)| (b.start, b.end))
                .collect();
            let win = analysis::windows_in(&r.t_s, &spans, 1.5, 0.5);
            let tr = &traces[ri];
            let b =
                analysis::band_responses(&r.t_s, v.q_des, &[v.q, &tr.nominal, &tr.corrected], &win);
            merge_bands(&mut bands_all, b);
            let tau = v.tau.unwrap_or(&tr.nominal_tau);
            let mask = analysis::classify(&r.t_s, &v.dq, tau);
            for i in 0..r.t_s.len() {
                masks_err.push((mask[i], v.q[i] - tr.nominal[i], v.q[i] - tr.corrected[i]));
            }
            let l = analysis::lag_s(&r.t_s, v.q, &tr.nominal, &spans, 0.1);
            let w = r.t_s.len() as f64;
            lag_acc = (lag_acc.0 + l * w, lag_acc.1 + w);
        }
        let mask: Vec<u8> = masks_err.iter().map(|x| x.0).collect();
        let en: Vec<f64> = masks_err.iter().map(|x| x.1).collect();
        let ec: Vec<f64> = masks_err.iter().map(|x| x.2).collect();
        let regimes: Vec<(Regime, f64, f64, f64)> = Regime::ALL
            .iter()
            .map(|&g| {
                let (rn, frac) = analysis::regime_rms(&mask, &en, g);
                let (rc, _) = analysis::regime_rms(&mask, &ec, g);
                (g, frac, rn, rc)
            })
            .collect();
        let overall = (en.iter().map(|e| e * e).sum::<f64>() / en.len().max(1) as f64).sqrt();
        let lag = if lag_acc.1 > 0.0 {
            lag_acc.0 / lag_acc.1
        } else {
            0.0
        };
        let heldout_rms = (
            held_rms(&nominal),
            held_rms(&o.aligned),
            held_rms(&o.corrected),
        );
        let where_text = where_text(
            &bands_all,
            &regimes,
            overall,
            lag,
            heldout_rms.0,
            o.noise,
            &o.effects,
            &o.corrected,
        );
        joints.push(JointDiagnosis {
            name: spec.name.clone(),
            nominal,
            aligned: o.aligned,
            corrected: o.corrected,
            effects: o.effects.clone(),
            steps: o.steps.clone(),
            screen: o.screen.clone(),
            noise_rad: o.noise,
            heldout_rms,
            fit_rms: (
                fit_rms(&nominal),
                fit_rms(&o.aligned),
                fit_rms(&o.corrected),
            ),
            heldout_n: n_held,
            traces,
            bands: bands_all,
            regimes,
            lag_s: lag,
            where_text,
        });
    }
    // Effect entries: one per shared value, else one per joint.
    let mut entries: Vec<(EffectEntry, f64)> = Vec::new();
    for e in Effect::ALL {
        let key = e.key();
        let js: Vec<usize> = (0..joints.len())
            .filter(|&j| joints[j].effects.contains(&e))
            .collect();
        let mut groups: Vec<(f64, Vec<usize>)> = Vec::new();
        for &j in &js {
            let v = joints[j].corrected.get(key);
            match groups.iter_mut().find(|g| g.0 == v) {
                Some(g) => g.1.push(j),
                None => groups.push((v, vec![j])),
            }
        }
        for (value, members) in groups {
            let mut fit_b = Vec::new();
            let mut fit_a = Vec::new();
            let mut held_b = Vec::new();
            let mut held_a = Vec::new();
            for &j in &members {
                let jd = &joints[j];
                let without = jd.corrected.with(key, jd.aligned.get(key));
                fit_b.push((ctxs[j].sse(&without, sets.fit), n_fit));
                fit_a.push((ctxs[j].sse(&jd.corrected, sets.fit), n_fit));
                held_b.push((ctxs[j].sse(&without, sets.held), n_held));
                held_a.push((ctxs[j].sse(&jd.corrected, sets.held), n_held));
            }
            let explained: f64 = fit_b.iter().zip(&fit_a).map(|(b, a)| b.0 - a.0).sum();
            entries.push((
                EffectEntry {
                    effect: e,
                    joints: members.iter().map(|&j| joints[j].name.clone()).collect(),
                    value,
                    fit_rms: (mean_sq_rms(&fit_b), mean_sq_rms(&fit_a)),
                    heldout_rms: (mean_sq_rms(&held_b), mean_sq_rms(&held_a)),
                },
                explained,
            ));
        }
    }
    entries.sort_by(|a, b| b.1.total_cmp(&a.1));
    let effects: Vec<EffectEntry> = entries.into_iter().map(|e| e.0).collect();
    let mut aligned = Vec::new();
    for (j, spec) in specs.iter().enumerate() {
        for (k, _, _) in spec.ranged() {
            let jd = &joints[j];
            let is_effect = jd.effects.iter().any(|e| e.key() == k);
            let v = if is_effect {
                jd.aligned.get(k)
            } else {
                jd.corrected.get(k)
            };
            aligned.push((spec.name.clone(), k, v));
        }
    }
    let hn: Vec<(f64, usize)> = joints
        .iter()
        .map(|j| (j.heldout_rms.0.powi(2) * n_held as f64, n_held))
        .collect();
    let hc: Vec<(f64, usize)> = joints
        .iter()
        .map(|j| (j.heldout_rms.2.powi(2) * n_held as f64, n_held))
        .collect();
    let summary = summary_text(&joints, &effects);
    Diagnosis {
        joints,
        effects,
        aligned,
        heldout: source,
        heldout_rms: (mean_sq_rms(&hn), mean_sq_rms(&hc)),
        blocks: all_blocks,
        summary,
    }
}

fn merge_bands(acc: &mut Vec<BandResponse>, new: Vec<BandResponse>) {
    for b in new {
        match acc.iter_mut().find(|a| a.lo_hz == b.lo_hz) {
            Some(a) => {
                let (wa, wb) = (a.windows as f64, b.windows as f64);
                let w = wa + wb;
                a.freq_hz = (a.freq_hz * wa + b.freq_hz * wb) / w;
                for (x, y) in a.response.iter_mut().zip(&b.response) {
                    x.re = (x.re * wa + y.re * wb) / w;
                    x.im = (x.im * wa + y.im * wb) / w;
                }
                a.windows += b.windows;
            }
            None => acc.push(b),
        }
    }
    acc.sort_by(|a, b| a.lo_hz.total_cmp(&b.lo_hz));
}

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
pub fn worst_regime(regimes: &[(Regime, f64, f64, f64)]) -> Option<(Regime, f64, f64, f64)> {
    regimes
        .iter()
        .filter(|r| r.1 >= 0.03)
        .max_by(|a, b| a.2.total_cmp(&b.2))
        .copied()
}

#[allow(clippy::too_many_arguments)]
fn where_text(
    bands: &[BandResponse],
    regimes: &[(Regime, f64, f64, f64)],
    overall: f64,
    lag_s: f64,
    heldout_nominal: f64,
    noise: f64,
    effects: &[Effect],
    corrected: &JointModel,
) -> String {
    if heldout_nominal < 1.5 * noise.max(1e-9) && effects.is_empty() {
        return format!(
            "no meaningful gap: held-out rms {heldout_nominal:.5} rad against noise {noise:.5} rad"
        );
    }
    let mut parts = Vec::new();
    if let Some(b) = worst_band(bands) {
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
    if let Some((g, frac, rn, _)) = worst_regime(regimes) {
        parts.push(format!(
            "worst regime {} (rms {rn:.4} rad vs {overall:.4} overall, {:.0}% of samples)",
            g.label(),
            100.0 * frac
        ));
    }
    let lag_ms = (10_000.0 * lag_s).round() / 10.0 + 0.0;
    parts.push(if lag_ms < 0.0 {
        format!("real leads nominal by {:.1} ms", -lag_ms)
    } else {
        format!("real lags nominal by {lag_ms:.1} ms")
    });
    if effects.is_empty() {
        parts.push("no effect in the library explains it".into());
    } else {
        let names: Vec<String> = effects
            .iter()
            .map(|e| format!("{} = {:.4}", e.key().as_str(), corrected.get(e.key())))
            .collect();
        let ens: Vec<&str> = effects.iter().map(|e| e.name()).collect();
        parts.push(format!(
            "explained by {} ({})",
            ens.join(" + "),
            names.join(", ")
        ));
    }
    parts.join("; ")
}

fn summary_text(joints: &[JointDiagnosis], effects: &[EffectEntry]) -> String {
    let Some(worst) = joints
        .iter()
        .max_by(|a, b| a.heldout_rms.0.total_cmp(&b.heldout_rms.0))
    else {
        return String::new();
    };
    let main = effects
        .first()
        .map(|e| format!("main cause: {} on {}", e.effect.name(), e.joints.join(", ")))
        .unwrap_or_else(|| "no effect explains the gap meaningfully".into());
    format!(
        "largest gap on {} (held-out rms {:.4} rad nominal, {:.4} corrected): {}. {main}.",
        worst.name, worst.heldout_rms.0, worst.heldout_rms.2, worst.where_text
    )
}
