//! Fitting one joint: the blocks, the simulation of a block from its first recorded sample,
//! the alignment of the ranged parameters, the greedy effect search with its held-out check,
//! and the sharing of one value across joints.

use std::sync::atomic::{AtomicUsize, Ordering};

use super::{Block, Change, DiagnoseOptions, HeldoutSource, Screen, Step};
use crate::analysis;
use crate::data::Recording;
use crate::effects::{Effect, Scales};
use crate::optim::{Boxed, grid_golden_unless, levenberg_marquardt};
use crate::plant::{InitialState, JointModel, JointSpec, ParamKey, Setpoints, simulate};
use crate::tolerance::Tolerances;

/// One joint's samples in one recording, with what the block simulation starts from and the
/// PD that ran it.
pub(super) struct RecView<'a> {
    /// The PD rate of this recording, Hz.
    rate_hz: f64,
    /// This recording's `kp`, `kd` when its plant file differs from the main one.
    gains: Option<(f64, f64)>,
    t: &'a [f64],
    /// The command (the desired angle, and an MIT-mode drive's desired velocity and
    /// feed-forward).
    pub(super) setpoints: Setpoints<'a>,
    pub(super) q: &'a [f64],
    pub(super) dq: Vec<f64>,
    /// Sign of the last clear motion at each sample.
    dir: Vec<i8>,
    pub(super) tau: Option<&'a [f64]>,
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

pub(super) fn rec_view<'a>(
    r: &'a Recording,
    s: &'a crate::data::JointSeries,
    rate_hz: f64,
    gains: Option<(f64, f64)>,
    input: crate::plant::Input,
) -> RecView<'a> {
    let dq = s.velocity(&r.t_s);
    RecView {
        rate_hz,
        gains,
        t: &r.t_s,
        setpoints: Setpoints::of(s, input),
        q: &s.q_rad,
        dir: motion_direction(&dq),
        dq,
        tau: s.tau_nm.as_deref(),
    }
}

/// What the fit of one joint reads: its samples in every recording (fit recordings first,
/// then held-out ones; [`Block::rec`] indexes them).
pub(super) struct JointCtx<'a> {
    pub(super) max_step_s: f64,
    pub(super) recs: Vec<RecView<'a>>,
    /// Simulated samples so far (for the debug log of where time goes).
    pub(super) work: AtomicUsize,
}

impl JointCtx<'_> {
    pub(super) fn sim(&self, m: &JointModel, b: &Block, out: &mut [f64], tau: Option<&mut [f64]>) {
        self.work.fetch_add(b.len(), Ordering::Relaxed);
        let r = &self.recs[b.rec];
        // A recording made with other PD gains runs the same joint with its own.
        let with_gains;
        let m = match r.gains {
            Some((kp, kd)) => {
                with_gains = m.with(ParamKey::Kp, kp).with(ParamKey::Kd, kd);
                &with_gains
            }
            None => m,
        };
        let init = InitialState {
            recorded_q_rad: r.q[b.start],
            dq_rad_s: r.dq[b.start],
            direction: f64::from(r.dir[b.start]),
        };
        simulate(
            m,
            r.rate_hz,
            self.max_step_s,
            r.t,
            r.setpoints,
            b.start..b.end,
            init,
            out,
            tau,
        );
    }

    pub(super) fn sse(&self, m: &JointModel, blocks: &[Block]) -> f64 {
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

    /// Squared error over the samples of `blocks` of one simulation per recording from its
    /// first recorded sample (a free run, as a training simulator runs), with the count of
    /// those samples.
    pub(super) fn free_run_sse(&self, m: &JointModel, blocks: &[Block]) -> f64 {
        let mut s = 0.0;
        let mut buf = Vec::new();
        for (ri, r) in self.recs.iter().enumerate() {
            if !blocks.iter().any(|b| b.rec == ri) {
                continue;
            }
            self.free_run(m, ri, &mut buf);
            for b in blocks.iter().filter(|b| b.rec == ri) {
                s += buf[b.start..b.end]
                    .iter()
                    .zip(&r.q[b.start..b.end])
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum::<f64>();
            }
        }
        s
    }

    /// One simulation of recording `rec` from its first sample to its last, into `out`.
    pub(super) fn free_run(&self, m: &JointModel, rec: usize, out: &mut Vec<f64>) {
        let n = self.recs[rec].q.len();
        out.clear();
        out.resize(n, 0.0);
        self.sim(
            m,
            &Block {
                rec,
                start: 0,
                end: n,
            },
            out,
            None,
        );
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

    pub(super) fn torque_scales(&self, m: &JointModel, blocks: &[Block]) -> Scales {
        let mut speeds: Vec<f64> = blocks
            .iter()
            .flat_map(|b| self.recs[b.rec].dq[b.start..b.end].iter().map(|v| v.abs()))
            .collect();
        speeds.sort_by(f64::total_cmp);
        let peak_speed = speeds
            .get(((speeds.len() as f64 * 0.99) as usize).min(speeds.len().saturating_sub(1)))
            .copied()
            .unwrap_or(0.0);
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
            peak_speed_rad_s: peak_speed,
        }
    }
}

pub(super) fn count(blocks: &[Block]) -> usize {
    blocks.iter().map(Block::len).sum()
}

pub(super) fn rms(sse: f64, n: usize) -> f64 {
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

/// What the search found for one joint.
pub(super) struct Outcome {
    pub(super) aligned: JointModel,
    pub(super) corrected: JointModel,
    pub(super) effects: Vec<Effect>,
    pub(super) steps: Vec<Step>,
    pub(super) screen: Vec<Screen>,
    pub(super) noise: f64,
    /// The aligned model's held-out error was within [`DiagnoseOptions::no_gap_noise_multiple`]
    /// of the noise: no effect was searched for.
    pub(super) no_gap: bool,
    /// Standard deviation and 95 % interval of each kept effect's value (see [`effect_sd`]).
    pub(super) sd: Vec<(Effect, f64, (f64, f64))>,
}

/// The blocks each part of the search reads.
pub(super) struct Sets<'a> {
    /// What the parameters are fitted on.
    pub(super) fit: &'a [Block],
    /// What the effects are screened on (the fit blocks).
    pub(super) screen: &'a [Block],
    /// What chooses: the keep rule, the no-gap decision and the pruning (neither fitted nor
    /// held out).
    pub(super) valid: &'a [Block],
    /// Scored once, after every choice: the report's figures.
    pub(super) held: &'a [Block],
}

/// An effect tried on the screening blocks: the model with it, and that model's squared error.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    effect: Effect,
    model: JointModel,
    sse: f64,
}

/// A parameter a refit may move, within `lo..=hi`, in steps of about `scale`.
#[derive(Debug, Clone, Copy)]
struct FreeParam {
    key: ParamKey,
    lo: f64,
    hi: f64,
    scale: f64,
}

/// The free parameters of a refit.
type Free = Vec<FreeParam>;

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
        for (i, f) in free.iter().enumerate() {
            m.set(f.key, x[i]);
        }
        m
    };
    let x0: Vec<f64> = free.iter().map(|f| start.get(f.key)).collect();
    let bounds = Boxed {
        lo: free.iter().map(|f| f.lo).collect(),
        hi: free.iter().map(|f| f.hi).collect(),
        scale: free.iter().map(|f| f.scale).collect(),
    };
    let (x, _) = levenberg_marquardt(&x0, &bounds, budget, |x, out| {
        ctx.residuals(&apply(x), blocks, out)
    });
    apply(&x)
}

/// Coordinate scan: each free parameter in turn at 7 points across its range (the others held
/// at the best so far), twice over. Returns the best model seen (`start` if none is better).
fn scan_ranges(
    ctx: &JointCtx<'_>,
    start: &JointModel,
    free: &Free,
    blocks: &[Block],
) -> JointModel {
    let mut best = *start;
    let mut best_sse = ctx.sse(&best, blocks);
    for _ in 0..2 {
        for f in free {
            for i in 0..7 {
                let x = f.lo + (f.hi - f.lo) * i as f64 / 6.0;
                let m = best.with(f.key, x);
                let sse = ctx.sse(&m, blocks);
                if sse < best_sse {
                    best = m;
                    best_sse = sse;
                }
            }
        }
    }
    best
}

fn range_scale(key: ParamKey, lo: f64, hi: f64) -> f64 {
    let s = (hi - lo).abs().max(1e-3 * hi.abs().max(lo.abs()));
    match key {
        ParamKey::Delay => s.max(1e-3),
        _ => s.max(1e-6),
    }
}

/// Aligns the ranged parameters, then adds effects one at a time while the validation error
/// falls meaningfully.
pub(super) fn diagnose_joint(
    ctx: &JointCtx<'_>,
    spec: &JointSpec,
    tol: &Tolerances,
    sets: &Sets<'_>,
    opts: &DiagnoseOptions,
    progress: &dyn Fn(f64, &str),
) -> Outcome {
    progress(0.0, "aligning ranged parameters");
    let nominal = spec.nominal_model();
    let align_free: Free = spec
        .ranged()
        .iter()
        .map(|&(key, lo, hi)| FreeParam {
            key,
            lo,
            hi,
            scale: range_scale(key, lo, hi),
        })
        .collect();
    // A coarse scan of each range first: the error surface is bumpy where a torque limit
    // clips or friction sticks, and the gradient fit alone can stop on a slope.
    let scanned = scan_ranges(ctx, &nominal, &align_free, sets.fit);
    let aligned = refit(ctx, &scanned, &align_free, sets.fit, 60);
    let mut search = Search::new(ctx, spec, tol, sets, opts, aligned, align_free);
    search.run(progress);
    search.finish(progress)
}

/// The noise σ that sets the keep rule's margins: estimated from the recordings that are
/// fitted or chosen on, never from a held-out file.
fn choosing_noise(ctx: &JointCtx<'_>, sets: &Sets<'_>) -> f64 {
    ctx.recs
        .iter()
        .enumerate()
        .filter(|(ri, _)| sets.fit.iter().chain(sets.valid).any(|b| b.rec == *ri))
        .map(|(_, r)| analysis::noise_sigma(r.q))
        .fold(0.0, f64::max)
}

/// How a round of the search ended.
enum RoundEnd {
    /// An effect was kept: on to the next round.
    Kept,
    /// Nothing kept; the same round again from the re-centred start.
    Retry,
    /// Nothing kept: the search is over.
    Stop,
}

/// The greedy effect search of one joint: its state between rounds.
struct Search<'s, 'c> {
    ctx: &'s JointCtx<'c>,
    spec: &'s JointSpec,
    tol: &'s Tolerances,
    sets: &'s Sets<'s>,
    opts: &'s DiagnoseOptions,
    nominal: JointModel,
    aligned: JointModel,
    align_free: Free,
    noise: f64,
    n_fit: usize,
    n_valid: usize,
    n_screen: usize,
    current: JointModel,
    effects: Vec<Effect>,
    steps: Vec<Step>,
    screen_first: Vec<Screen>,
    valid_sse: f64,
    fit_sse: f64,
    /// After alignment the validation error is within a small multiple of the noise floor:
    /// two correct simulators differ by that much (integrator, step), so no effect is
    /// searched. Every choice is made on the validation blocks: the held-out ones are scored
    /// once, after.
    no_gap: bool,
    /// The re-centred screening is a fallback: tried once, when the first round found nothing
    /// from the aligned start while the alignment was cornered.
    use_centre: bool,
    centre_tried: bool,
    /// The first round's screening RMS without any effect.
    first_base: f64,
}

impl<'s, 'c> Search<'s, 'c> {
    fn new(
        ctx: &'s JointCtx<'c>,
        spec: &'s JointSpec,
        tol: &'s Tolerances,
        sets: &'s Sets<'s>,
        opts: &'s DiagnoseOptions,
        aligned: JointModel,
        align_free: Free,
    ) -> Self {
        let noise = choosing_noise(ctx, sets);
        let n_valid = count(sets.valid);
        let valid_sse = ctx.sse(&aligned, sets.valid);
        Search {
            ctx,
            spec,
            tol,
            sets,
            opts,
            nominal: spec.nominal_model(),
            aligned,
            align_free,
            noise,
            n_fit: count(sets.fit),
            n_valid,
            n_screen: count(sets.screen),
            current: aligned,
            effects: Vec::new(),
            steps: Vec::new(),
            screen_first: Vec::new(),
            valid_sse,
            fit_sse: ctx.sse(&aligned, sets.fit),
            no_gap: rms(valid_sse, n_valid) <= opts.no_gap_noise_multiple * noise,
            use_centre: false,
            centre_tried: false,
            first_base: f64::INFINITY,
        }
    }

    fn run(&mut self, progress: &dyn Fn(f64, &str)) {
        let rounds = self.opts.max_effects_per_joint.max(1);
        let mut round = 0;
        while round < rounds {
            // Nothing left above the noise floor: an effect must lower the error by
            // `min_noise_improvement` noise σ, and no model fits better than the noise.
            let floor = self.noise * (1.0 + self.opts.min_noise_improvement);
            if self.no_gap || rms(self.fit_sse, self.n_fit) <= floor {
                break;
            }
            match self.round(round, rounds, progress) {
                RoundEnd::Kept => round += 1,
                RoundEnd::Retry => {}
                RoundEnd::Stop => break,
            }
        }
    }

    /// One round: screen every candidate, refit the most promising, try the best.
    fn round(&mut self, round: usize, rounds: usize, progress: &dyn Fn(f64, &str)) -> RoundEnd {
        let (ctx, screen) = (self.ctx, self.sets.screen);
        let base = ctx.sse(&self.current, screen);
        if round == 0 {
            self.first_base = rms(base, self.n_screen);
        }
        let scales = ctx.torque_scales(&self.current, screen);
        let candidates = self.candidates(round);
        let cornered = self.cornered();
        let recentred = cornered.filter(|_| self.use_centre);
        // After a first round that found nothing: once more, from the re-centred start too
        // (once an effect is kept, the cornering it explained is refitted with it).
        let can_retry = round == 0 && cornered.is_some() && !self.centre_tried;
        let at = Progress {
            round,
            rounds,
            report: progress,
        };
        let (alone, from_centre) = self.screen_alone(&candidates, recentred, scales, &at);
        let ranked = self.rank(&alone, &from_centre, scales, &at);
        let base_rms = rms(base, self.n_screen);
        let meaningful = |s: f64| {
            let gain = base_rms - rms(s, self.n_screen);
            gain >= 0.5 * self.opts.min_rel_improvement * base_rms
                && gain >= 0.5 * self.opts.min_noise_improvement * self.noise
        };
        let Some(best) = ranked.first().copied().filter(|c| meaningful(c.sse)) else {
            return self.retry_or_stop(can_retry);
        };
        if !self.try_step(best, &ranked, scales) {
            return self.retry_or_stop(can_retry);
        }
        self.use_centre = false;
        RoundEnd::Kept
    }

    fn retry_or_stop(&mut self, can_retry: bool) -> RoundEnd {
        if can_retry {
            (self.centre_tried, self.use_centre) = (true, true);
            RoundEnd::Retry
        } else {
            RoundEnd::Stop
        }
    }

    /// The effects this round tries. After the first round, only the effects that helped
    /// alone then: one that did not lower the error at all by itself does not start to once
    /// another is kept.
    fn candidates(&self, round: usize) -> Vec<Effect> {
        let margin = 0.25 * self.opts.min_noise_improvement * self.noise;
        let helped_alone = |e: &Effect| {
            round == 0
                || self
                    .screen_first
                    .iter()
                    .any(|sc| sc.effect == *e && self.first_base - sc.rms >= margin)
        };
        self.opts
            .effects
            .iter()
            .copied()
            .filter(|e| !self.effects.contains(e) && helped_alone(e))
            .collect()
    }

    /// Ranged parameters that are not an effect's key: refitted with each candidate, since
    /// the alignment may have pushed them to their bounds to mimic the effect.
    fn ranged_free(&self, e: Effect) -> Free {
        self.align_free
            .iter()
            .filter(|f| !self.effects.iter().any(|x| x.key() == f.key) && f.key != e.key())
            .cloned()
            .collect()
    }

    /// The free parameter of effect `fe` in a refit from `m`.
    fn effect_bounds(&self, fe: Effect, m: &JointModel, scales: Scales) -> FreeParam {
        let sp = fe.search_space(m, scales);
        let hi = if fe == Effect::TorqueLimit {
            self.current.torque_limit_nm
        } else {
            sp.hi
        };
        FreeParam {
            key: fe.key(),
            lo: sp.lo,
            hi,
            scale: fe.scale(m),
        }
    }

    /// When the alignment left a ranged parameter at a bound it may be imitating a missing
    /// effect there, and the effect alone cannot show from that start: the start with those
    /// parameters back at their midpoints, if any is cornered.
    fn cornered(&self) -> Option<JointModel> {
        let mut m = self.current;
        let mut moved = false;
        for f in &self.align_free {
            if self.effects.iter().any(|x| x.key() == f.key) {
                continue;
            }
            if super::Bound::of(self.current.get(f.key), f.lo, f.hi).is_some() {
                m.set(f.key, self.nominal.get(f.key));
                moved = true;
            }
        }
        moved.then_some(m)
    }

    /// Phase 1: each effect alone, everything else held, from the current start and (when
    /// given) the re-centred one; the better kept. Also the screening SSE of each candidate
    /// from the re-centred start.
    fn screen_alone(
        &self,
        candidates: &[Effect],
        recentred: Option<JointModel>,
        scales: Scales,
        at: &Progress<'_>,
    ) -> (Vec<Candidate>, Vec<f64>) {
        let mut alone: Vec<Candidate> = Vec::new();
        let mut from_centre: Vec<f64> = Vec::new();
        for (ci, &e) in candidates.iter().enumerate() {
            at.show(0.7 * ci as f64 / candidates.len() as f64, e.name());
            let key = e.key();
            let mut best: Option<Candidate> = None;
            for start in std::iter::once(self.current).chain(recentred) {
                let space = e.search_space(&start, scales);
                // An effect whose best grid point is where the model already is (absent, for
                // most) does not help alone: no refinement.
                let (x, sse) = grid_golden_unless(&space.grid, 8, Some(start.get(key)), |x| {
                    self.ctx.sse(&start.with(key, x), self.sets.screen)
                });
                if recentred.is_some() && from_centre.len() == ci && start != self.current {
                    from_centre.push(sse);
                }
                if best.is_none_or(|b| sse < b.sse) {
                    best = Some(Candidate {
                        effect: e,
                        model: start.with(key, x),
                        sse,
                    });
                }
            }
            alone.extend(best);
        }
        (alone, from_centre)
    }

    /// Phase 2: the three most promising again, with the ranged parameters refitted too (and,
    /// after a cornered alignment, the three most promising from the re-centred start). The
    /// material candidates, best first; the first round's screening recorded.
    fn rank(
        &mut self,
        alone: &[Candidate],
        from_centre: &[f64],
        scales: Scales,
        at: &Progress<'_>,
    ) -> Vec<Candidate> {
        let mut order: Vec<usize> = (0..alone.len()).collect();
        order.sort_by(|&a, &b| alone[a].sse.total_cmp(&alone[b].sse));
        let mut centre_order: Vec<usize> = (0..from_centre.len()).collect();
        centre_order.sort_by(|&a, &b| from_centre[a].total_cmp(&from_centre[b]));
        centre_order.truncate(3);
        let mut ranked: Vec<Candidate> = Vec::new();
        for (rank, &i) in order.iter().enumerate() {
            let mut best = alone[i];
            let (e, key) = (best.effect, best.effect.key());
            let mut free = self.ranged_free(e);
            if !free.is_empty() && (rank < 3 || centre_order.contains(&i)) {
                at.show(0.7 + 0.1 * rank as f64, e.name());
                free.push(self.effect_bounds(e, &best.model, scales));
                let model = refit(self.ctx, &best.model, &free, self.sets.screen, 24);
                let sse = self.ctx.sse(&model, self.sets.screen);
                if sse < best.sse {
                    best = Candidate {
                        effect: e,
                        model,
                        sse,
                    };
                }
            }
            let x = best.model.get(key);
            if at.round == 0 && !self.use_centre {
                self.screen_first.push(Screen {
                    effect: e,
                    value: x,
                    rms: rms(best.sse, self.n_screen),
                });
            }
            // Within the tolerance of the nominal (or of the given range): not an effect.
            if material(self.spec, self.tol, &self.aligned, scales, self.noise, e, x) {
                ranked.push(best);
            }
        }
        self.screen_first.sort_by_key(|sc| sc.effect);
        ranked.sort_by(|a, b| a.sse.total_cmp(&b.sse));
        ranked
    }

    /// Refits everything free with the best candidate (ranged parameters within their
    /// ranges, the effects found so far and the new one within their search spaces), records
    /// the step and keeps it when the keep rule on the validation blocks accepts it.
    fn try_step(&mut self, best: Candidate, ranked: &[Candidate], scales: Scales) -> bool {
        let (ctx, sets, opts, noise) = (self.ctx, self.sets, self.opts, self.noise);
        let e = best.effect;
        let mut free = self.ranged_free(e);
        for &fe in self.effects.iter().chain(std::iter::once(&e)) {
            free.push(self.effect_bounds(fe, &best.model, scales));
        }
        let candidate = refit(ctx, &best.model, &free, sets.fit, 40 + 8 * free.len());
        let new_fit = ctx.sse(&candidate, sets.fit);
        let value = candidate.get(e.key());
        let new_valid = ctx.sse(&candidate, sets.valid);
        let (before, after) = (
            rms(self.valid_sse, self.n_valid),
            rms(new_valid, self.n_valid),
        );
        let accepted = material(self.spec, self.tol, &self.aligned, scales, noise, e, value)
            && keeps(opts, noise, Change { before, after });
        // Effects that fit as well: the chosen one does not improve on them meaningfully.
        let best_rms = rms(ranked[0].sse, self.n_screen);
        let alternatives: Vec<Effect> = ranked[1..]
            .iter()
            .filter(|c| {
                let alt = rms(c.sse, self.n_screen);
                alt - best_rms
                    < (opts.min_rel_improvement * alt).max(opts.min_noise_improvement * noise)
            })
            .map(|c| c.effect)
            .collect();
        self.steps.push(Step {
            alternatives,
            effect: e,
            value,
            model: candidate,
            fit_rms: Change {
                before: rms(self.fit_sse, self.n_fit),
                after: rms(new_fit, self.n_fit),
            },
            validation_rms: Change { before, after },
            accepted,
        });
        if accepted {
            self.effects.push(e);
            self.current = candidate;
            self.valid_sse = new_valid;
            self.fit_sse = new_fit;
        }
        accepted
    }

    /// The outcome. A later refit can bring an earlier effect's value back inside its
    /// tolerance (or its given range): then it was alignment, or nothing, not an effect.
    fn finish(mut self, progress: &dyn Fn(f64, &str)) -> Outcome {
        let scales = self.ctx.torque_scales(&self.current, self.sets.screen);
        let mut dropped = Vec::new();
        let current = self.current;
        self.effects.retain(|&e| {
            let v = current.get(e.key());
            let keep = material(self.spec, self.tol, &self.aligned, scales, self.noise, e, v);
            if !keep {
                dropped.push(e);
            }
            keep
        });
        for e in dropped {
            self.current.set(e.key(), self.aligned.get(e.key()));
        }
        progress(1.0, "done");
        Outcome {
            aligned: self.aligned,
            corrected: self.current,
            effects: self.effects,
            steps: self.steps,
            screen: self.screen_first,
            noise: self.noise,
            no_gap: self.no_gap,
            sd: Vec::new(),
        }
    }
}

/// Where a round stands, for the progress bar.
struct Progress<'a> {
    round: usize,
    rounds: usize,
    report: &'a dyn Fn(f64, &str),
}

impl Progress<'_> {
    /// `within` of the way through this round.
    fn show(&self, within: f64, what: &str) {
        (self.report)((self.round as f64 + within) / self.rounds as f64, what);
    }
}

/// The keep rule, on held-out RMS `c` without → with an effect: it must fall by at least
/// [`DiagnoseOptions::min_rel_improvement`] of itself, by
/// [`DiagnoseOptions::min_noise_improvement`] noise σ, and by
/// [`DiagnoseOptions::min_gap_share`] of the part of the error above the noise floor.
pub(super) fn keeps(opts: &DiagnoseOptions, noise: f64, c: Change) -> bool {
    let gain = c.before - c.after;
    let above_noise = (c.before - noise).max(0.0);
    gain > 0.0
        && gain >= opts.min_rel_improvement * c.before
        && gain >= opts.min_noise_improvement * noise
        && gain >= opts.min_gap_share * above_noise
}

/// Whether value `x` of effect `e` lies outside the tolerance around the joint's nominal
/// value (or its given range), so that naming it is worth a user's attention
/// ([`crate::tolerance`], [`effect_tolerance`]).
pub(super) fn material(
    spec: &JointSpec,
    tol: &Tolerances,
    aligned: &JointModel,
    scales: Scales,
    noise: f64,
    e: Effect,
    x: f64,
) -> bool {
    let (lo, hi) = effect_tolerance(spec, tol, aligned, scales, noise, e);
    x < lo || x > hi
}

/// The interval of effect `e`'s value within which it would not be named. Most effects: the
/// nominal (or the given range) widened by the tolerance. The torque effects are judged
/// against what the data commands, the reach (the smaller of the aligned model's limit and
/// the peak commanded torque): a torque limit must cut more than the tolerance off the
/// reach; a torque-speed falloff or a supply band must, at the recording's peak speed (99th
/// percentile), leave less than the reach less the tolerance. Stribeck friction must exceed
/// the tolerance of the joint's Coulomb friction.
pub(super) fn effect_tolerance(
    spec: &JointSpec,
    tol: &Tolerances,
    aligned: &JointModel,
    scales: Scales,
    noise: f64,
    e: Effect,
) -> (f64, f64) {
    let key = e.key();
    let reach = scales.reach_nm(aligned);
    let lim = aligned.torque_limit_nm.max(1e-6);
    let v = scales.peak_speed_rad_s.max(0.05);
    // The fraction of the reach the tolerance allows the effect to take.
    let fraction = || tol.band(key, 1.0, noise).unwrap_or(0.0);
    match e {
        Effect::TorqueLimit => {
            let band = tol.band(key, reach, noise).unwrap_or(0.0);
            (reach - band, aligned.torque_limit_nm)
        }
        Effect::TorqueSpeed => (0.0, (1.0 - (1.0 - fraction()) * reach / lim) / v),
        Effect::Saturation => (0.0, (lim - (1.0 - fraction()) * reach) / v),
        Effect::Stribeck => {
            let (_, f_hi) = spec
                .range_of(ParamKey::Friction)
                .unwrap_or((aligned.friction_nm, aligned.friction_nm));
            (0.0, tol.band(key, f_hi, noise).unwrap_or(0.0))
        }
        _ => tolerance_interval(spec, tol, key, noise),
    }
}

/// The interval of `key` within which a value is not material: the given range or the
/// nominal, widened by the tolerance.
pub(super) fn tolerance_interval(
    spec: &JointSpec,
    tol: &Tolerances,
    key: ParamKey,
    noise: f64,
) -> (f64, f64) {
    let nominal = spec.nominal_model().get(key);
    let (lo, hi) = spec.range_of(key).unwrap_or((nominal, nominal));
    tol.interval(key, lo, hi, noise).unwrap_or((lo, hi))
}

/// Drops, per joint, a kept effect whose removal does not make the validation error worse by
/// the keep rule ([`keeps`]): a later refit or a shared value can take away what an effect
/// bought when it was added. The weakest goes first, then the rest are judged again. Each
/// drop is recorded as a rejected step.
pub(super) fn prune_unhelpful(
    ctxs: &[JointCtx<'_>],
    outcomes: &mut [Outcome],
    sets: &Sets<'_>,
    opts: &DiagnoseOptions,
) {
    let n_valid = count(sets.valid);
    let n_fit = count(sets.fit);
    for (ctx, o) in ctxs.iter().zip(outcomes.iter_mut()) {
        loop {
            let with = rms(ctx.sse(&o.corrected, sets.valid), n_valid);
            let weakest = o
                .effects
                .iter()
                .map(|&e| {
                    let without = o.corrected.with(e.key(), o.aligned.get(e.key()));
                    let before = rms(ctx.sse(&without, sets.valid), n_valid);
                    (
                        e,
                        without,
                        Change {
                            before,
                            after: with,
                        },
                    )
                })
                .filter(|(_, _, c)| !keeps(opts, o.noise, *c))
                .min_by(|a, b| (a.2.before - a.2.after).total_cmp(&(b.2.before - b.2.after)));
            let Some((e, without, valid)) = weakest else {
                break;
            };
            o.steps.push(Step {
                alternatives: Vec::new(),
                effect: e,
                value: o.corrected.get(e.key()),
                model: o.corrected,
                fit_rms: Change {
                    before: rms(ctx.sse(&without, sets.fit), n_fit),
                    after: rms(ctx.sse(&o.corrected, sets.fit), n_fit),
                },
                validation_rms: valid,
                accepted: false,
            });
            o.effects.retain(|x| *x != e);
            o.corrected = without;
        }
    }
}

/// Where a parameter can physically lie: `[lo, hi]` (an interval is clipped to it).
pub(super) fn physical_range(key: ParamKey) -> (f64, f64) {
    match key {
        ParamKey::Offset => (f64::NEG_INFINITY, f64::INFINITY),
        ParamKey::LoadFriction => (0.0, 1.0),
        _ => (0.0, f64::INFINITY),
    }
}

/// Standard deviation and 95 % interval of each kept effect's value.
///
/// The standard deviation is the fit's Jacobian's: every kept effect and every ranged
/// parameter that is not one free, `σ²·τ·(JᵀJ)⁻¹` with `σ²` the fit residual variance and `τ`
/// the residuals' integrated autocorrelation time in samples (a trajectory's errors are far
/// from independent: without `τ` the interval would be several times too narrow).
///
/// The interval is the fit's profile, not `value ± 1.96·sd`: along the path on which the other
/// free parameters follow the effect's value as the fit would move them (`(JᵀJ)⁻¹·e_i`, the
/// profile's direction at the optimum), each side ends where the fit's squared error has grown
/// by `1.96²·σ²·τ` on the real simulation, so a side where the error rises faster is shorter.
/// Each side is clipped to the parameter's physical range ([`physical_range`]): friction does
/// not go below zero.
pub(super) fn effect_sd(
    ctx: &JointCtx<'_>,
    spec: &JointSpec,
    o: &Outcome,
    sets: &Sets<'_>,
) -> Vec<(Effect, f64, (f64, f64))> {
    if o.effects.is_empty() {
        return Vec::new();
    }
    let m = o.corrected;
    let mut keys: Vec<(ParamKey, f64)> = o.effects.iter().map(|e| (e.key(), e.scale(&m))).collect();
    for (k, lo, hi) in spec.ranged() {
        if !keys.iter().any(|(x, _)| *x == k) {
            keys.push((k, range_scale(k, lo, hi)));
        }
    }
    let mut r0 = Vec::new();
    ctx.residuals(&m, sets.fit, &mut r0);
    let n = r0.len();
    let p = keys.len();
    if n <= p + 1 {
        return Vec::new();
    }
    let jtj = normal_matrix(&jacobian(ctx, &m, &keys, sets.fit));
    let sse: f64 = r0.iter().map(|v| v * v).sum();
    let sigma2 = sse / (n - p) as f64;
    let tau = integrated_autocorrelation(&r0, sets.fit);
    let rise = 1.96 * 1.96 * sigma2 * tau;
    let mut out = Vec::new();
    for (i, e) in o.effects.iter().enumerate() {
        let mut unit = vec![0.0; p];
        unit[i] = 1.0;
        let Some(col) = crate::optim::solve(jtj.clone(), unit) else {
            continue;
        };
        let var = sigma2 * tau * col[i];
        if !(var.is_finite() && var > 0.0) {
            continue;
        }
        let sd = var.sqrt();
        // The model at `t` along the profile direction (the effect's value moved by `t`), the
        // others clipped to their physical ranges.
        let at = |t: f64| {
            let mut x = m;
            for (k, &(key, _)) in keys.iter().enumerate() {
                let (lo, hi) = physical_range(key);
                x.set(key, (m.get(key) + t * col[k] / col[i]).clamp(lo, hi));
            }
            x
        };
        let grown = |t: f64| ctx.sse(&at(t), sets.fit) - sse >= rise;
        let v = m.get(e.key());
        let range = physical_range(e.key());
        let interval = (
            profile_side(v, range, sd, -1.0, &grown),
            profile_side(v, range, sd, 1.0, &grown),
        );
        out.push((*e, sd, interval));
    }
    out
}

/// The residuals' derivatives by each of `keys` (a parameter and its scale) at `m`, one
/// column per key: central differences of step `1e-3 · scale`, one-sided at zero for the
/// parameters that cannot go below it.
fn jacobian(
    ctx: &JointCtx<'_>,
    m: &JointModel,
    keys: &[(ParamKey, f64)],
    fit: &[Block],
) -> Vec<Vec<f64>> {
    let mut cols: Vec<Vec<f64>> = Vec::with_capacity(keys.len());
    let (mut rp, mut rm) = (Vec::new(), Vec::new());
    for &(k, scale) in keys {
        let h = 1e-3 * scale;
        let x = m.get(k);
        let below = if k == ParamKey::Offset {
            x - h
        } else {
            (x - h).max(0.0)
        };
        ctx.residuals(&m.with(k, x + h), fit, &mut rp);
        ctx.residuals(&m.with(k, below), fit, &mut rm);
        let dx = x + h - below;
        cols.push(rp.iter().zip(&rm).map(|(a, b)| (a - b) / dx).collect());
    }
    cols
}

/// `JᵀJ` of the Jacobian's columns `cols`.
fn normal_matrix(cols: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let p = cols.len();
    let mut jtj = vec![vec![0.0; p]; p];
    for i in 0..p {
        for k in i..p {
            let s: f64 = cols[i].iter().zip(&cols[k]).map(|(a, b)| a * b).sum();
            jtj[i][k] = s;
            jtj[k][i] = s;
        }
    }
    jtj
}

/// One end of a profile interval of the value `v` (physical range `(lo, hi)`, standard
/// deviation `sd`) on the side `dir` (±1): where `grown(t)` (the fit's error has grown by the
/// threshold at `v + t`) first holds, widened from `1.96·sd` by doubling up to eight times,
/// then bisected six times; the bound when the error never grows that far before it.
fn profile_side(
    v: f64,
    (lo, hi): (f64, f64),
    sd: f64,
    dir: f64,
    grown: &dyn Fn(f64) -> bool,
) -> f64 {
    // Room to the physical bound on this side.
    let room = if dir > 0.0 { hi - v } else { v - lo };
    if room <= 0.0 {
        return v;
    }
    let (mut inside, mut t) = (0.0, (1.96 * sd).min(room));
    // Widen until the error has grown by the threshold, or the bound is reached.
    let mut reached = false;
    for _ in 0..8 {
        if grown(dir * t) {
            reached = true;
            break;
        }
        inside = t;
        if t >= room {
            break;
        }
        t = (2.0 * t).min(room);
    }
    if !reached {
        return v + dir * inside;
    }
    // Bisect between the last point inside and the first beyond.
    let mut outside = t;
    for _ in 0..6 {
        let mid = 0.5 * (inside + outside);
        if grown(dir * mid) {
            outside = mid;
        } else {
            inside = mid;
        }
    }
    v + dir * 0.5 * (inside + outside)
}

/// Integrated autocorrelation time of residuals laid out block after block, in samples:
/// `1 + 2·Σρ_k`, summed within blocks up to the first lag whose correlation drops below 0.05
/// (at most a tenth of the samples).
fn integrated_autocorrelation(r: &[f64], blocks: &[Block]) -> f64 {
    let var: f64 = r.iter().map(|v| v * v).sum::<f64>() / r.len().max(1) as f64;
    if var <= 0.0 {
        return 1.0;
    }
    let max_lag = (r.len() / 10).max(1);
    let mut tau = 1.0;
    for lag in 1..max_lag {
        let mut s = 0.0;
        let mut n = 0usize;
        let mut off = 0;
        for b in blocks {
            let len = b.len();
            let seg = &r[off..off + len];
            if len > lag {
                s += seg.iter().zip(&seg[lag..]).map(|(a, b)| a * b).sum::<f64>();
                n += len - lag;
            }
            off += len;
        }
        if n == 0 {
            break;
        }
        let rho = s / n as f64 / var;
        if rho < 0.05 {
            break;
        }
        tau += 2.0 * rho;
    }
    tau
}

/// Fit and held-out blocks, and how the held-out data was chosen.
pub(super) struct Split {
    pub(super) fit: Vec<Block>,
    /// Blocks of the fit recordings kept out of the fit to choose on ([`validation`]).
    pub(super) valid: Vec<Block>,
    pub(super) held: Vec<Block>,
    pub(super) source: HeldoutSource,
}

/// Takes the validation blocks out of the fit blocks: per recording, every third block from
/// the second on; a recording with fewer than three fit blocks gives the second half of each
/// (each half simulated from its own first sample, as every block is).
fn validation(fit: Vec<Block>) -> (Vec<Block>, Vec<Block>) {
    let (mut f, mut v) = (Vec::new(), Vec::new());
    let mut recs: Vec<usize> = fit.iter().map(|b| b.rec).collect();
    recs.dedup();
    for rec in recs {
        let mine: Vec<Block> = fit.iter().filter(|b| b.rec == rec).copied().collect();
        if mine.len() >= 3 {
            for (i, b) in mine.into_iter().enumerate() {
                if i % 3 == 1 { v.push(b) } else { f.push(b) }
            }
        } else {
            for b in mine {
                let mid = b.start + b.len() / 2;
                if mid > b.start + 1 && b.end > mid + 1 {
                    f.push(Block { end: mid, ..b });
                    v.push(Block { start: mid, ..b });
                } else {
                    f.push(b);
                }
            }
        }
    }
    (f, v)
}

/// Cuts the recordings into fit and held-out blocks: `recs` are the fit recordings, then
/// `n_heldout` held-out ones. With held-out recordings, every block of a fit recording is
/// fitted and every block of a held-out one judged; without, each fit recording is cut on its
/// own and every `heldout_every`-th of its blocks from the third on is held out (blocks short
/// enough that each recording holds at least two out).
pub(super) fn split(recs: &[&Recording], n_heldout: usize, opts: &DiagnoseOptions) -> Split {
    let n_fit = recs.len() - n_heldout.min(recs.len());
    if n_heldout > 0 {
        let mut f = Vec::new();
        let mut hb = Vec::new();
        for (ri, r) in recs.iter().enumerate() {
            let blocks = cut(ri, &r.t_s, opts.block_s);
            if ri < n_fit {
                f.extend(blocks);
            } else {
                hb.extend(blocks);
            }
        }
        let (f, v) = validation(f);
        return Split {
            fit: f,
            valid: v,
            held: hb,
            source: HeldoutSource::File,
        };
    }
    let every = opts.heldout_every.max(2);
    let (mut f, mut hb) = (Vec::new(), Vec::new());
    let mut shortest_block = opts.block_s;
    let mut samples = 0usize;
    for (ri, r) in recs.iter().enumerate() {
        // At least two held-out blocks per recording.
        let block_s = opts
            .block_s
            .min(r.duration_s() / (2 * every) as f64)
            .max(1e-3);
        shortest_block = shortest_block.min(block_s);
        samples += r.t_s.len();
        for (i, b) in cut(ri, &r.t_s, block_s).into_iter().enumerate() {
            if i % every == 2 % every {
                hb.push(b);
            } else {
                f.push(b);
            }
        }
    }
    let fraction = count(&hb) as f64 / samples.max(1) as f64;
    let (f, v) = validation(f);
    Split {
        fit: f,
        valid: v,
        held: hb,
        source: HeldoutSource::Split {
            block_s: shortest_block,
            every,
            fraction,
        },
    }
}

/// An effect found on several joints with values within 5 % of each other is refitted with one
/// shared value; it is kept shared when that loses at most 2 % of what the per-joint values
/// explained.
pub(super) fn share_values(ctxs: &[JointCtx<'_>], outcomes: &mut [Outcome], sets: &Sets<'_>) {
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
