//! From the fitted models to the typed results: traces, band responses, regimes, lag and the
//! effect list, all numbers; `prose` turns them into sentences.

use super::fit::{JointCtx, Outcome, Sets, count, effect_tolerance, rms};
use super::{
    AlignedValue, Bound, Change, DiagnoseOptions, Diagnosis, EffectEntry, HeldoutSource,
    JointDiagnosis, ModelRms, RegimeRms, Remaining, Stage, Traces, UsedBlock,
};
use crate::analysis::{self, BandResponse, Regime};
use crate::data::Recording;
use crate::effects::Effect;
use crate::plant::{JointModel, JointSpec};
use crate::tolerance::Tolerances;

fn mean_sq_rms(items: &[(f64, usize)]) -> f64 {
    let s: f64 = items.iter().map(|x| x.0).sum();
    let n: usize = items.iter().map(|x| x.1).sum();
    rms(s, n)
}

/// The typed results of a finished search.
#[allow(clippy::too_many_arguments)]
pub(super) fn summarise(
    recs: &[&Recording],
    ctxs: &[JointCtx<'_>],
    specs: Vec<&JointSpec>,
    tol: &Tolerances,
    opts: &DiagnoseOptions,
    outcomes: Vec<Outcome>,
    sets: Sets<'_>,
    source: HeldoutSource,
) -> Diagnosis {
    let all_blocks: Vec<UsedBlock> = super::used_blocks(sets.fit, sets.valid, sets.held);
    let n_held = count(sets.held);
    let mut joints: Vec<JointDiagnosis> = outcomes
        .iter()
        .enumerate()
        .map(|(j, o)| {
            let mut jd = joint_diagnosis(recs, &ctxs[j], specs[j], o, &sets, &all_blocks);
            jd.unexercised = super::regime::unexercised(&ctxs[j], &jd, &sets, opts);
            jd
        })
        .collect();
    let effects = effect_entries(ctxs, &specs, tol, &sets, &mut joints);
    let aligned = aligned_values(&specs, &joints);
    let over_joints = |per: &[f64]| -> f64 {
        let items: Vec<(f64, usize)> = per
            .iter()
            .map(|r| (r * r * n_held as f64, n_held))
            .collect();
        mean_sq_rms(&items)
    };
    let hn: Vec<f64> = joints.iter().map(|j| j.heldout_rms.nominal).collect();
    let hc: Vec<f64> = joints.iter().map(|j| j.heldout_rms.corrected).collect();
    let progression = progression(ctxs, &mut joints, &effects, &sets, n_held, &over_joints);
    let remaining = remaining(&joints, opts);
    let block_s = match source {
        HeldoutSource::Split { block_s, .. } => block_s,
        HeldoutSource::File => opts.block_s,
    };
    Diagnosis {
        input: crate::plant::Input::Position,
        joints,
        effects,
        no_gap_noise_multiple: opts.no_gap_noise_multiple,
        aligned,
        heldout: source,
        heldout_rms: Change {
            before: over_joints(&hn),
            after: over_joints(&hc),
        },
        blocks: all_blocks,
        block_s,
        progression,
        remaining,
    }
}

/// The nominal and corrected trajectories of one joint over every used block of every
/// recording (zero outside them), with the nominal model's torque command.
fn joint_traces(
    recs: &[&Recording],
    ctx: &JointCtx<'_>,
    nominal: &JointModel,
    corrected: &JointModel,
    all_blocks: &[UsedBlock],
) -> Vec<Traces> {
    let mut traces = Vec::new();
    for (ri, r) in recs.iter().enumerate() {
        let n = r.t_s.len();
        let mut tr = Traces {
            nominal: vec![0.0; n],
            corrected: vec![0.0; n],
            nominal_tau: vec![0.0; n],
        };
        for b in all_blocks.iter().map(|u| &u.block).filter(|b| b.rec == ri) {
            let (a, e) = (b.start, b.end);
            ctx.sim(
                nominal,
                b,
                &mut tr.nominal[a..e],
                Some(&mut tr.nominal_tau[a..e]),
            );
            ctx.sim(corrected, b, &mut tr.corrected[a..e], None);
        }
        traces.push(tr);
    }
    traces
}

/// Where a joint's gap lies, over every block of every recording: its band responses, its
/// error per regime, its overall nominal RMS and its lag.
struct Where {
    bands: Vec<BandResponse>,
    regimes: Vec<RegimeRms>,
    overall_rms: f64,
    lag_s: f64,
}

fn where_of(
    recs: &[&Recording],
    ctx: &JointCtx<'_>,
    traces: &[Traces],
    all_blocks: &[UsedBlock],
) -> Where {
    let mut bands: Vec<BandResponse> = Vec::new();
    let mut masks_err: Vec<(u8, f64, f64)> = Vec::new();
    let mut lag_acc = (0.0, 0.0);
    for (ri, r) in recs.iter().enumerate() {
        let v = &ctx.recs[ri];
        let spans: Vec<(usize, usize)> = all_blocks
            .iter()
            .map(|u| u.block)
            .filter(|b| b.rec == ri)
            .map(|b| (b.start, b.end))
            .collect();
        let win = analysis::windows_in(&r.t_s, &spans, 1.5, 0.5);
        let tr = &traces[ri];
        let b = analysis::band_responses(
            &r.t_s,
            v.setpoints.q_des_rad,
            &[v.q, &tr.nominal, &tr.corrected],
            &win,
        );
        merge_bands(&mut bands, b);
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
    let regimes: Vec<RegimeRms> = Regime::ALL
        .iter()
        .map(|&regime| {
            let (nominal, fraction) = analysis::regime_rms(&mask, &en, regime);
            let (corrected, _) = analysis::regime_rms(&mask, &ec, regime);
            RegimeRms {
                regime,
                fraction,
                nominal,
                corrected,
            }
        })
        .collect();
    Where {
        bands,
        regimes,
        overall_rms: (en.iter().map(|e| e * e).sum::<f64>() / en.len().max(1) as f64).sqrt(),
        lag_s: if lag_acc.1 > 0.0 {
            lag_acc.0 / lag_acc.1
        } else {
            0.0
        },
    }
}

/// One joint's typed results: its models, their figures, where its gap lies.
fn joint_diagnosis(
    recs: &[&Recording],
    ctx: &JointCtx<'_>,
    spec: &JointSpec,
    o: &Outcome,
    sets: &Sets<'_>,
    all_blocks: &[UsedBlock],
) -> JointDiagnosis {
    let (n_fit, n_held) = (count(sets.fit), count(sets.held));
    let nominal = spec.nominal_model();
    let traces = joint_traces(recs, ctx, &nominal, &o.corrected, all_blocks);
    let w = where_of(recs, ctx, &traces, all_blocks);
    let scored = |f: &dyn Fn(&JointModel) -> f64| ModelRms {
        nominal: f(&nominal),
        aligned: f(&o.aligned),
        corrected: f(&o.corrected),
    };
    JointDiagnosis {
        name: spec.name.clone(),
        nominal,
        aligned: o.aligned,
        corrected: o.corrected,
        variants: Vec::new(),
        effects: o.effects.clone(),
        steps: o.steps.clone(),
        screen: o.screen.clone(),
        noise_rad: o.noise,
        no_meaningful_gap: o.no_gap,
        effect_sd: o.sd.clone(),
        heldout_rms: scored(&|m| rms(ctx.sse(m, sets.held), n_held)),
        heldout_free_run: scored(&|m| rms(ctx.free_run_sse(m, sets.held), n_held)),
        fit_rms: scored(&|m| rms(ctx.sse(m, sets.fit), n_fit)),
        heldout_n: n_held,
        overall_rms: w.overall_rms,
        traces,
        bands: w.bands,
        regimes: w.regimes,
        unexercised: Vec::new(),
        lag_s: w.lag_s,
    }
}

/// Effect entries, main cause (most fit error explained) first: one per shared value, else
/// one per joint.
fn effect_entries(
    ctxs: &[JointCtx<'_>],
    specs: &[&JointSpec],
    tol: &Tolerances,
    sets: &Sets<'_>,
    joints: &mut [JointDiagnosis],
) -> Vec<EffectEntry> {
    let mut entries: Vec<(EffectEntry, f64)> = Vec::new();
    for e in Effect::ALL {
        let key = e.key();
        let mut groups: Vec<(f64, Vec<usize>)> = Vec::new();
        for j in (0..joints.len()).filter(|&j| joints[j].effects.contains(&e)) {
            let v = joints[j].corrected.get(key);
            match groups.iter_mut().find(|g| g.0 == v) {
                Some(g) => g.1.push(j),
                None => groups.push((v, vec![j])),
            }
        }
        for (value, members) in groups {
            let group = Group {
                effect: e,
                value,
                members: &members,
            };
            entries.push(effect_entry(ctxs, specs, tol, sets, joints, &group));
        }
    }
    entries.sort_by(|a, b| b.1.total_cmp(&a.1));
    entries.into_iter().map(|e| e.0).collect()
}

/// Joints that share one value of one effect.
struct Group<'a> {
    effect: Effect,
    value: f64,
    members: &'a [usize],
}

/// The entry of one effect over the joints sharing its value, and the fit error it explains.
fn effect_entry(
    ctxs: &[JointCtx<'_>],
    specs: &[&JointSpec],
    tol: &Tolerances,
    sets: &Sets<'_>,
    joints: &mut [JointDiagnosis],
    g: &Group<'_>,
) -> (EffectEntry, f64) {
    let (e, members) = (g.effect, g.members);
    let (n_fit, n_held) = (count(sets.fit), count(sets.held));
    let (mut fit_b, mut fit_a, mut held_b, mut held_a) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    // Before: the corrected model with this effect taken out, a model the report lists
    // (`models.<joint>."corrected without <effect>"`).
    let model_before: Vec<(String, String)> = members
        .iter()
        .map(|&j| (joints[j].name.clone(), joints[j].without(&[e])))
        .collect();
    for (&j, (_, before)) in members.iter().zip(&model_before) {
        let jd = &joints[j];
        let without = jd.model(before).expect("variant just recorded");
        fit_b.push((ctxs[j].sse(&without, sets.fit), n_fit));
        fit_a.push((ctxs[j].sse(&jd.corrected, sets.fit), n_fit));
        held_b.push((ctxs[j].sse(&without, sets.held), n_held));
        held_a.push((ctxs[j].sse(&jd.corrected, sets.held), n_held));
    }
    let explained: f64 = fit_b.iter().zip(&fit_a).map(|(b, a)| b.0 - a.0).sum();
    let first = members[0];
    let noise = members.iter().map(|&j| joints[j].noise_rad).sum::<f64>() / members.len() as f64;
    let tolerance_interval = effect_tolerance(
        specs[first],
        tol,
        &joints[first].aligned,
        ctxs[first].torque_scales(&joints[first].corrected, sets.screen),
        noise,
        e,
    );
    let held = Change {
        before: mean_sq_rms(&held_b),
        after: mean_sq_rms(&held_a),
    };
    let entry = EffectEntry {
        effect: e,
        joints: members.iter().map(|&j| joints[j].name.clone()).collect(),
        value: g.value,
        fit_rms: Change {
            before: mean_sq_rms(&fit_b),
            after: mean_sq_rms(&fit_a),
        },
        heldout_rms: held,
        interval95: combined_interval(joints, g),
        tolerance_interval,
        tolerance_rule: tol.describe(e.key()),
        gap_share: (held.before - held.after) / (held.before - noise).max(1e-12),
        alternatives: alternatives_of(joints, e, members),
        model_before,
    };
    (entry, explained)
}

/// The 95 % interval of a value. One joint: its profile interval. One value over several
/// joints: their information adds, side by side (each half-width read as 1.96 sd of that
/// side: 1/w² = Σ 1/w_j²), so the interval stays asymmetric where each joint's is.
fn combined_interval(joints: &[JointDiagnosis], g: &Group<'_>) -> (f64, f64) {
    let (e, key) = (g.effect, g.effect.key());
    let sides: Vec<(f64, f64)> = g
        .members
        .iter()
        .filter_map(|&j| {
            let (_, _, (lo, hi)) = joints[j].effect_sd.iter().find(|x| x.0 == e)?;
            let v = joints[j].corrected.get(key);
            Some(((v - lo).max(0.0), (hi - v).max(0.0)))
        })
        .collect();
    if sides.len() != g.members.len() {
        return (f64::NAN, f64::NAN);
    }
    let combine = |w: &mut dyn Iterator<Item = f64>| -> f64 {
        let info: f64 = w.map(|w| 1.0 / (w * w).max(1e-300)).sum();
        if info > 0.0 {
            info.recip().sqrt()
        } else {
            f64::NAN
        }
    };
    let below = combine(&mut sides.iter().map(|s| s.0));
    let above = combine(&mut sides.iter().map(|s| s.1));
    let (lo, hi) = super::fit::physical_range(key);
    ((g.value - below).max(lo), (g.value + above).min(hi))
}

/// The effects that fitted the members' data about as well as `e` when it was chosen (and
/// were not kept themselves).
fn alternatives_of(joints: &[JointDiagnosis], e: Effect, members: &[usize]) -> Vec<Effect> {
    let mut alternatives: Vec<Effect> = Vec::new();
    for &j in members {
        let jd = &joints[j];
        for st in jd.steps.iter().filter(|st| st.accepted && st.effect == e) {
            for &a in &st.alternatives {
                if !alternatives.contains(&a) && !jd.effects.contains(&a) {
                    alternatives.push(a);
                }
            }
        }
    }
    alternatives.sort();
    alternatives
}

/// Every ranged parameter as aligned, with its bound flag.
fn aligned_values(specs: &[&JointSpec], joints: &[JointDiagnosis]) -> Vec<AlignedValue> {
    let mut aligned = Vec::new();
    for (j, spec) in specs.iter().enumerate() {
        for (k, lo, hi) in spec.ranged() {
            let jd = &joints[j];
            let is_effect = jd.effects.iter().any(|e| e.key() == k);
            // The value of the model `aligned` scores (`rms_aligned`, `models.aligned`); the
            // refit with the effects is `corrected_value`.
            let v = jd.aligned.get(k);
            aligned.push(AlignedValue {
                joint: spec.name.clone(),
                key: k,
                value: v,
                range: (lo, hi),
                at_bound: Bound::of(v, lo, hi),
                effect_value: is_effect.then(|| jd.corrected.get(k)),
                corrected_value: jd.corrected.get(k),
            });
        }
    }
    aligned
}

/// Nominal → aligned → the ranged parameters as refitted with the effects (when that differs
/// from the alignment) → each effect added in turn, main cause first. A stage with effects
/// is the corrected model with the effects not yet added set back to their aligned values,
/// so the last stage is the corrected model. Each stage names, per joint, the model it
/// scores (recorded in the joint's variants).
fn progression(
    ctxs: &[JointCtx<'_>],
    joints: &mut [JointDiagnosis],
    effects: &[EffectEntry],
    sets: &Sets<'_>,
    n_held: usize,
    over_joints: &dyn Fn(&[f64]) -> f64,
) -> Vec<Stage> {
    let scorer = StageScorer {
        ctxs,
        sets,
        n_held,
        over_joints,
    };
    let mut out = vec![
        scorer.stage(
            joints,
            "nominal",
            None,
            Vec::new(),
            every(joints, "nominal"),
        ),
        scorer.stage(
            joints,
            "aligned",
            None,
            Vec::new(),
            every(joints, "aligned"),
        ),
    ];
    // The ranged parameters as the effects' refit left them, every effect out: what the
    // alignment would have been worth had it landed there; the effect rows below then show
    // what the effects alone buy.
    let refit = refit_models(joints);
    let differs = joints
        .iter()
        .zip(&refit)
        .any(|(j, (_, n))| j.model(n) != Some(j.aligned));
    if differs {
        out.push(scorer.stage(joints, "aligned (refit)", None, Vec::new(), refit));
    }
    for k in 0..effects.len() {
        let models: Vec<(String, String)> = joints
            .iter_mut()
            .map(|j| {
                let later: Vec<Effect> = effects[k + 1..]
                    .iter()
                    .filter(|l| l.joints.contains(&j.name))
                    .map(|l| l.effect)
                    .collect();
                (j.name.clone(), j.without(&later))
            })
            .collect();
        let e = &effects[k];
        let label = format!("+ {}", e.effect.name());
        out.push(scorer.stage(joints, &label, Some(e.effect), e.joints.clone(), models));
    }
    out
}

/// Every joint with the model named `name`.
fn every(joints: &[JointDiagnosis], name: &str) -> Vec<(String, String)> {
    joints
        .iter()
        .map(|j| (j.name.clone(), name.to_string()))
        .collect()
}

/// Per joint, the model with every effect taken out after the refit (recorded among its
/// variants), or the aligned one for a joint without effects.
fn refit_models(joints: &mut [JointDiagnosis]) -> Vec<(String, String)> {
    joints
        .iter_mut()
        .map(|j| {
            let all = j.effects.clone();
            let name = if all.is_empty() {
                "aligned".to_string()
            } else {
                j.without(&all)
            };
            (j.name.clone(), name)
        })
        .collect()
}

/// Scores the stages of the progression on the held-out blocks.
struct StageScorer<'s, 'c> {
    ctxs: &'s [JointCtx<'c>],
    sets: &'s Sets<'s>,
    n_held: usize,
    over_joints: &'s dyn Fn(&[f64]) -> f64,
}

impl StageScorer<'_, '_> {
    /// One stage: each joint's named model (`models`), scored block-wise and free-run.
    fn stage(
        &self,
        joints: &[JointDiagnosis],
        label: &str,
        effect: Option<Effect>,
        on: Vec<String>,
        models: Vec<(String, String)>,
    ) -> Stage {
        let (mut block, mut free) = (Vec::new(), Vec::new());
        for ((j, c), (_, name)) in joints.iter().zip(self.ctxs).zip(&models) {
            let m = j.model(name).expect("stage models are recorded");
            let (b, f) = match name.as_str() {
                // Already computed for the joint's own figures.
                "nominal" => (j.heldout_rms.nominal, j.heldout_free_run.nominal),
                "aligned" => (j.heldout_rms.aligned, j.heldout_free_run.aligned),
                "corrected" => (j.heldout_rms.corrected, j.heldout_free_run.corrected),
                _ => (
                    rms(c.sse(&m, self.sets.held), self.n_held),
                    rms(c.free_run_sse(&m, self.sets.held), self.n_held),
                ),
            };
            block.push(b);
            free.push(f);
        }
        Stage {
            label: label.to_string(),
            effect,
            joints: on,
            models,
            heldout_rms: (self.over_joints)(&block),
            heldout_rms_free_run: (self.over_joints)(&free),
        }
    }
}

/// The joint whose corrected model still fits worst on held-out data, and where.
fn remaining(joints: &[JointDiagnosis], opts: &DiagnoseOptions) -> Option<Remaining> {
    let worst = joints
        .iter()
        .max_by(|a, b| a.heldout_rms.corrected.total_cmp(&b.heldout_rms.corrected))?;
    let band = worst
        .bands
        .iter()
        .filter(|b| b.windows >= 2)
        .max_by(|a, b| {
            let gap = |x: &BandResponse| x.response[0].minus(x.response[2]).abs();
            gap(a).total_cmp(&gap(b))
        })
        .cloned();
    let regime = worst
        .regimes
        .iter()
        .filter(|r| r.fraction >= 0.03)
        .max_by(|a, b| a.corrected.total_cmp(&b.corrected))
        .copied();
    Some(Remaining {
        joint: worst.name.clone(),
        rms: worst.heldout_rms.corrected,
        rms_free_run: worst.heldout_free_run.corrected,
        noise_rad: worst.noise_rad,
        band,
        regime,
        no_meaningful_gap: worst.heldout_rms.corrected
            <= opts.no_gap_noise_multiple * worst.noise_rad,
    })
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
