//! Explained but not exercised: an effect that explains the fit data while the held-out data
//! never reaches the regime where it acts (a torque limit the held-out motion never drives
//! into) cannot be judged on that held-out data, and the report says so rather than "no
//! effect explains it".
//!
//! Each effect that acts only in a regime has a measurable criterion, sample by sample, for
//! the model with the effect: the commanded torque (`<joint>.tau` when logged, else the
//! model's own PD command) against the limit the effect fits, or the recorded speed against
//! the Stribeck velocity. The effects not listed act on every sample.

use super::fit::{JointCtx, Sets, keeps};
use super::{Block, DiagnoseOptions, JointDiagnosis, Unexercised};
use crate::effects::Effect;
use crate::plant::JointModel;

/// Below this share of the fit data's fraction in the regime, held-out data does not reach it.
pub const NOT_EXERCISED_SHARE: f64 = 0.1;

/// The regime an effect acts in, in words; `None` for the effects that act on every sample.
pub fn criterion(e: Effect) -> Option<&'static str> {
    Some(match e {
        Effect::TorqueLimit => "commanded torque beyond the torque limit (|g·τ_cmd| > τ_lim)",
        Effect::TorqueSpeed => {
            "motoring torque beyond the falloff bound (|g·τ_cmd| > τ_lim·(1 − k_ω·|q̇|))"
        }
        Effect::Saturation => {
            "commanded torque outside the supply band (g·τ_cmd beyond ±τ_lim − k_e·q̇)"
        }
        Effect::Stribeck => "speed below twice the Stribeck velocity (|q̇| < 2·v_s)",
        _ => return None,
    })
}

/// Whether effect `e` of model `m` acts at a sample with commanded torque `tau` and speed `dq`.
fn acts(e: Effect, m: &JointModel, tau: f64, dq: f64) -> bool {
    let t = m.gain * tau;
    let lim = m.torque_limit_nm;
    match e {
        Effect::TorqueLimit => t.abs() > lim,
        Effect::TorqueSpeed => {
            let bound = lim * (1.0 - m.torque_speed_s_per_rad * dq.abs()).max(0.0);
            t * dq > 0.0 && t.abs() > bound
        }
        Effect::Saturation => {
            let k = m.saturation_nms_per_rad * dq;
            t > lim - k || t < -lim - k
        }
        Effect::Stribeck => dq.abs() < 2.0 * m.stribeck_velocity_rad_s,
        _ => true,
    }
}

/// The fraction of the samples of `blocks` where effect `e` of model `m` acts (0 without
/// samples).
pub(super) fn fraction(ctx: &JointCtx<'_>, e: Effect, m: &JointModel, blocks: &[Block]) -> f64 {
    let (mut inside, mut n) = (0usize, 0usize);
    for b in blocks {
        let r = &ctx.recs[b.rec];
        let len = b.end - b.start;
        let simulated: Vec<f64> = match r.tau {
            Some(_) => Vec::new(),
            None => {
                let (mut q, mut tau) = (vec![0.0; len], vec![0.0; len]);
                ctx.sim(m, b, &mut q, Some(&mut tau));
                tau
            }
        };
        for i in 0..len {
            let tau = r.tau.map_or_else(|| simulated[i], |t| t[b.start + i]);
            inside += usize::from(acts(e, m, tau, r.dq[b.start + i]));
        }
        n += len;
    }
    if n == 0 {
        0.0
    } else {
        inside as f64 / n as f64
    }
}

/// The effects of one joint that explain its fit data (their step passes the keep rule on
/// the fit figures) while its held-out data stays out of their regime: in the held-out data
/// the regime holds less than [`NOT_EXERCISED_SHARE`] of its fraction in the fit data. Judged
/// after every choice, on the model of the effect's last step (the corrected model for a
/// named effect): nothing here chooses.
pub(super) fn unexercised(
    ctx: &JointCtx<'_>,
    j: &JointDiagnosis,
    sets: &Sets<'_>,
    opts: &DiagnoseOptions,
) -> Vec<Unexercised> {
    let mut out: Vec<Unexercised> = Vec::new();
    for st in j.steps.iter().rev() {
        let e = st.effect;
        let Some(what) = criterion(e) else { continue };
        if out.iter().any(|u| u.effect == e) || !keeps(opts, j.noise_rad, st.fit_rms) {
            continue;
        }
        let named = j.effects.contains(&e);
        let m = if named { j.corrected } else { st.model };
        let fit = fraction(ctx, e, &m, sets.fit);
        let held = fraction(ctx, e, &m, sets.held);
        if fit <= 0.0 || held >= NOT_EXERCISED_SHARE * fit {
            continue;
        }
        out.push(Unexercised {
            effect: e,
            value: m.get(e.key()),
            named,
            criterion: what,
            fit_rms: st.fit_rms,
            validation_rms: st.validation_rms,
            fraction_fit: fit,
            fraction_validation: fraction(ctx, e, &m, sets.valid),
            fraction_heldout: held,
        });
    }
    out.sort_by_key(|u| u.effect);
    out
}
