//! Fitting one joint: the blocks, the simulation of a block from its first recorded sample,
//! the alignment of the ranged parameters, the greedy effect search with its held-out check,
//! and the sharing of one value across joints.

use std::sync::atomic::{AtomicUsize, Ordering};

use super::{Block, Change, DiagnoseOptions, HeldoutSource, Screen, Step};
use crate::analysis;
use crate::data::{Recording, smoothed_derivative};
use crate::effects::{Effect, Scales};
use crate::optim::{Boxed, grid_golden, levenberg_marquardt};
use crate::plant::{InitialState, JointModel, JointSpec, ParamKey, simulate};

/// One joint's samples in one recording, with what the block simulation starts from.
pub(super) struct RecView<'a> {
    t: &'a [f64],
    pub(super) q_des: &'a [f64],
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

pub(super) fn rec_view<'a>(r: &'a Recording, s: &'a crate::data::JointSeries) -> RecView<'a> {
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

/// What the fit of one joint reads: its samples in every recording and the plant's rate.
pub(super) struct JointCtx<'a> {
    pub(super) rate_hz: f64,
    pub(super) max_step_s: f64,
    pub(super) recs: Vec<RecView<'a>>,
    /// Simulated samples so far (for the debug log of where time goes).
    pub(super) work: AtomicUsize,
}

impl JointCtx<'_> {
    pub(super) fn sim(&self, m: &JointModel, b: &Block, out: &mut [f64], tau: Option<&mut [f64]>) {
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
}

/// The blocks each part of the search reads.
pub(super) struct Sets<'a> {
    pub(super) fit: &'a [Block],
    pub(super) screen: &'a [Block],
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

fn range_scale(key: ParamKey, lo: f64, hi: f64) -> f64 {
    let s = (hi - lo).abs().max(1e-3 * hi.abs().max(lo.abs()));
    match key {
        ParamKey::Delay => s.max(1e-3),
        _ => s.max(1e-6),
    }
}

/// Aligns the ranged parameters, then adds effects one at a time while the held-out error
/// falls meaningfully.
pub(super) fn diagnose_joint(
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
        .map(|&(key, lo, hi)| FreeParam {
            key,
            lo,
            hi,
            scale: range_scale(key, lo, hi),
        })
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
        let mut ranked: Vec<Candidate> = Vec::new();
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
                .filter(|f| !effects.iter().any(|x| x.key() == f.key) && f.key != e.key())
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
            FreeParam {
                key: fe.key(),
                lo: sp.lo,
                hi,
                scale: fe.scale(m),
            }
        };
        // Phase 1: each effect alone, everything else held.
        let mut alone: Vec<Candidate> = Vec::new();
        for (ci, &e) in candidates.iter().enumerate() {
            progress(
                (round as f64 + 0.7 * ci as f64 / candidates.len() as f64) / rounds as f64,
                e.name(),
            );
            let key = e.key();
            let space = e.search_space(&current, scales);
            let (x, sse) = grid_golden(&space.grid, 8, |x| {
                ctx.sse(&current.with(key, x), sets.screen)
            });
            alone.push(Candidate {
                effect: e,
                model: current.with(key, x),
                sse,
            });
        }
        // Phase 2: the three most promising again, with the ranged parameters refitted too.
        let mut order: Vec<usize> = (0..alone.len()).collect();
        order.sort_by(|&a, &b| alone[a].sse.total_cmp(&alone[b].sse));
        for (rank, &i) in order.iter().enumerate() {
            let mut best = alone[i];
            let (e, key) = (best.effect, best.effect.key());
            let mut free = ranged_free(e);
            if !free.is_empty() && rank < 3 {
                progress(
                    (round as f64 + 0.7 + 0.1 * rank as f64) / rounds as f64,
                    e.name(),
                );
                free.push(effect_bounds(e, &best.model));
                let model = refit(ctx, &best.model, &free, sets.screen, 24);
                let sse = ctx.sse(&model, sets.screen);
                if sse < best.sse {
                    best = Candidate {
                        effect: e,
                        model,
                        sse,
                    };
                }
            }
            let x = best.model.get(key);
            if round == 0 {
                screen_first.push(Screen {
                    effect: e,
                    value: x,
                    rms: rms(best.sse, n_screen),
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
            ranked.push(best);
        }
        screen_first.sort_by_key(|sc| sc.effect);
        ranked.sort_by(|a, b| a.sse.total_cmp(&b.sse));
        let meaningful = |s: f64| {
            let gain = rms(base, n_screen) - rms(s, n_screen);
            gain >= 0.5 * opts.min_rel_improvement * rms(base, n_screen)
                && gain >= 0.5 * opts.min_noise_improvement * noise
        };
        let Some(Candidate {
            effect: e,
            model: start,
            ..
        }) = ranked.first().copied().filter(|c| meaningful(c.sse))
        else {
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
            fit_rms: Change {
                before: rms(fit_sse, n_fit),
                after: rms(new_fit, n_fit),
            },
            heldout_rms: Change { before, after },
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
pub(super) struct Split {
    pub(super) fit: Vec<Block>,
    pub(super) held: Vec<Block>,
    pub(super) source: HeldoutSource,
}

/// Cuts the recordings into fit and held-out blocks.
pub(super) fn split(fit: &Recording, heldout: Option<&Recording>, opts: &DiagnoseOptions) -> Split {
    match heldout {
        Some(h) => {
            let f = cut(0, &fit.t_s, opts.block_s);
            let hb = cut(1, &h.t_s, opts.block_s);
            Split {
                fit: f,
                held: hb,
                source: HeldoutSource::File,
            }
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
            Split {
                fit: f,
                held: hb,
                source: HeldoutSource::Split {
                    block_s,
                    every,
                    fraction,
                },
            }
        }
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
