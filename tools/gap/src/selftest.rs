//! Self-check on withheld effects: make "real" data from the nominal model plus one hidden,
//! randomised effect (which effect, which joints, which value; sensor noise and encoder
//! quantisation), diagnose it blind, and score the answer.

use crate::data::{JointSeries, Recording, smoothed_derivative};
use crate::diagnose::{Change, DiagnoseOptions, Diagnosis, heldout_rms_of, heldout_rms_per_joint};
use crate::effects::Effect;
use crate::excite::{ExciteConfig, JointRange, excitation};
use crate::plant::{
    InitialState, JointModel, JointSpec, ParamKey, Plant, Setpoints, Spec, simulate,
};
use crate::rng::Rng;

/// The robot's joints, in the project's order (the names the logger's CSV export uses).
pub fn robot_joints() -> [&'static str; 6] {
    robots::agile_pf_joint_names()
}

/// Size of the generated data.
#[derive(Debug, Clone, PartialEq)]
pub struct SelftestConfig {
    /// Fit recording length, s.
    pub duration_s: f64,
    /// Number of joints (first of [`robot_joints`]).
    pub joints: usize,
    /// Sample rate, Hz.
    pub rate_hz: f64,
}

impl Default for SelftestConfig {
    fn default() -> Self {
        SelftestConfig {
            duration_s: 60.0,
            joints: 6,
            rate_hz: 200.0,
        }
    }
}

/// How a case's "real" data is simulated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Integrator {
    /// The tool's own plant ([`simulate`]) at a 0.1 ms step.
    Own,
    /// An independent implementation of the nominal equations ([`euler_run`]): semi-implicit
    /// Euler at `hz`, each sample taken at the last step before it; with fixed, realistic
    /// sensor noise (0.2 mrad σ, a 16-bit encoder's 0.096 mrad steps). A correct simulator of
    /// the same plant that is not the tool's: the diagnosis must name nothing on it.
    SemiImplicitEuler {
        /// Integration rate, Hz.
        hz: f64,
    },
}

impl Integrator {
    /// The no-effect cases made by another integrator, as `selftest --effect` names them.
    pub const CLEAN: [(&'static str, Integrator); 2] = [
        (
            "clean-euler4k",
            Integrator::SemiImplicitEuler { hz: 4000.0 },
        ),
        (
            "clean-euler1k",
            Integrator::SemiImplicitEuler { hz: 1000.0 },
        ),
    ];
}

/// One generated case, with its answer.
#[derive(Debug, Clone)]
pub struct Case {
    /// The hidden effect (None: the nominal model is right).
    pub hidden: Option<Effect>,
    /// What simulated the "real" data.
    pub integrator: Integrator,
    /// Joints that carry it.
    pub hidden_joints: Vec<String>,
    /// Whether one value is shared by those joints.
    pub shared: bool,
    /// The model that made the data, per joint.
    pub truth: Vec<JointModel>,
    /// The same without the hidden effect (the truth of a no-effect case).
    pub base: Vec<JointModel>,
    /// The plant file the diagnosis is given.
    pub plant: Plant,
    /// `kp`, `kd` of `[control]`.
    pub control: (f64, f64),
    /// Fit data.
    pub fit: Recording,
    /// Held-out data, when the case uses a separate file.
    pub heldout: Option<Recording>,
    /// Noise standard deviation, rad, and quantisation step, rad.
    pub noise: (f64, f64),
}

/// How a diagnosis did on a case.
#[derive(Debug, Clone, PartialEq)]
pub struct Score {
    /// Effect(s) named right (and nothing else named; an effect the data cannot tell from the
    /// hidden one, which lists it among its alternatives, counts as right).
    pub effect_ok: bool,
    /// Joints named right: no joint without the hidden effect, and every hidden joint whose
    /// effect shows on the held-out data (taking it out of the truth there fails the keep
    /// rule, [`DiagnoseOptions::keeps`], and the aligned model without it does not fit
    /// within the no-gap bound).
    pub joints_ok: bool,
    /// Largest relative parameter error over the hidden joints.
    pub param_err: f64,
    /// Held-out gap reduction: (nominal − corrected) / (nominal − truth), RMS.
    pub gap_reduction: f64,
    /// Everything within the bars (parameter ≤ 25 %, reduction ≥ 60 %).
    pub passed: bool,
    /// What was found, in words.
    pub found: String,
}

/// What the nominal model commands of a joint over the fit excitation: peak torque command,
/// N·m, and peak (99th percentile) speed, rad/s.
#[derive(Debug, Clone, Copy)]
struct Demand {
    peak_tau: f64,
    peak_speed: f64,
}

/// The torque limit a joint's plant states in a case hiding a speed effect, as a fraction of
/// its peak command: a servo's stall torque sits near what it is asked for, so the limit binds
/// in the steps' accelerations, where a falloff with speed then shows (and braking beyond the
/// limit tells a supply band from a falloff).
const SPEED_CASE_LIMIT: f64 = 0.5;

fn hidden_value(e: Effect, base: &JointModel, demand: Demand, rng: &mut Rng) -> f64 {
    let Demand {
        peak_tau,
        peak_speed,
    } = demand;
    match e {
        Effect::Delay => rng.uniform(0.008, 0.04),
        Effect::Friction => rng.uniform(1.0, 2.5),
        Effect::Damping => rng.uniform(0.8, 2.0),
        Effect::Armature => base.inertia_kgm2 * rng.uniform(1.8, 3.0),
        Effect::TorqueLimit => peak_tau * rng.uniform(0.35, 0.6),
        Effect::Gain => {
            if rng.unit() < 0.5 {
                rng.uniform(0.45, 0.7)
            } else {
                rng.uniform(1.4, 1.9)
            }
        }
        Effect::Offset => {
            let s = if rng.unit() < 0.5 { -1.0 } else { 1.0 };
            s * rng.uniform(0.02, 0.08)
        }
        Effect::Backlash => rng.uniform(0.015, 0.05),
        // At the peak speed 30–60 % of the limit is left for motoring.
        Effect::TorqueSpeed => (1.0 - rng.uniform(0.15, 0.45)) / peak_speed,
        Effect::Saturation => base.torque_limit_nm * (1.0 - rng.uniform(0.15, 0.45)) / peak_speed,
        Effect::Stribeck => rng.uniform(1.5, 3.0),
        Effect::LoadFriction => rng.uniform(0.15, 0.35),
    }
}

/// Simulate a model continuously from rest over the desired trajectory with `integrator`.
fn run_with(
    integrator: Integrator,
    m: &JointModel,
    rate_hz: f64,
    t: &[f64],
    qd: &[f64],
) -> (Vec<f64>, Vec<f64>) {
    match integrator {
        Integrator::Own => truth_run(m, rate_hz, t, qd),
        Integrator::SemiImplicitEuler { hz } => euler_run(m, rate_hz, hz, t, qd),
    }
}

/// The nominal plant's equations, written again without any of the tool's code: semi-implicit
/// (symplectic) Euler at `step_hz` (velocity first, then the angle from the new velocity), the
/// PD at `rate_hz` on the linearly interpolated desired angle and held between ticks, the
/// torque gain and limit, viscous and `tanh` Coulomb friction, gravity, the velocity limit and
/// the recorded offset. Each sample is the state at the last step at or before its time.
/// Delay, backlash and the servo effects (torque-speed falloff, Stribeck, supply band, load
/// friction) are not modelled (the clean cases have none). Returns the recorded
/// angle and the commanded torque at each sample.
pub fn euler_run(
    m: &JointModel,
    rate_hz: f64,
    step_hz: f64,
    t: &[f64],
    qd: &[f64],
) -> (Vec<f64>, Vec<f64>) {
    debug_assert!(m.delay_s == 0.0 && m.backlash_rad == 0.0);
    debug_assert!(
        m.torque_speed_s_per_rad == 0.0
            && m.stribeck_nm == 0.0
            && m.saturation_nms_per_rad == 0.0
            && m.load_friction == 0.0
    );
    let n = t.len();
    let (mut out_q, mut out_tau) = (Vec::with_capacity(n), Vec::with_capacity(n));
    if n == 0 {
        return (out_q, out_tau);
    }
    let h = 1.0 / step_hz;
    let tick = 1.0 / rate_hz;
    let desired = |time: f64, k: &mut usize| -> f64 {
        while *k + 1 < n && t[*k + 1] <= time {
            *k += 1;
        }
        if *k + 1 >= n {
            return qd[n - 1];
        }
        let f = ((time - t[*k]) / (t[*k + 1] - t[*k])).clamp(0.0, 1.0);
        qd[*k] + f * (qd[*k + 1] - qd[*k])
    };
    let (mut q, mut v) = (qd[0], 0.0f64);
    let mut tau_cmd = 0.0;
    let mut steps = 0u64;
    let mut ticks = 0u64;
    let mut k = 0usize;
    let mut i = 0usize;
    while i < n {
        let time = t[0] + steps as f64 * h;
        while i < n && t[i] <= time + 1e-12 {
            out_q.push(q + m.offset_rad);
            out_tau.push(tau_cmd);
            i += 1;
        }
        if i >= n {
            break;
        }
        if time + 1e-12 >= t[0] + ticks as f64 * tick {
            tau_cmd = m.kp_nm_per_rad * (desired(time, &mut k) - q) - m.kd_nms_per_rad * v;
            ticks += 1;
        }
        let tau = (m.gain * tau_cmd).clamp(-m.torque_limit_nm, m.torque_limit_nm);
        let acc = (tau
            - m.damping_nms_per_rad * v
            - m.friction_nm * (v / crate::plant::FRICTION_SMOOTHING_RAD_S).tanh()
            - m.gravity_nm * q.sin())
            / m.inertia_kgm2;
        v = (v + h * acc).clamp(-m.velocity_limit_rad_s, m.velocity_limit_rad_s);
        q += h * v;
        steps += 1;
    }
    (out_q, out_tau)
}

/// Simulate a model continuously from rest over the desired trajectory, finely.
fn truth_run(m: &JointModel, rate_hz: f64, t: &[f64], qd: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let mut q = vec![0.0; t.len()];
    let mut tau = vec![0.0; t.len()];
    let init = InitialState {
        recorded_q_rad: qd[0] + m.offset_rad,
        dq_rad_s: 0.0,
        direction: 0.0,
    };
    simulate(
        m,
        rate_hz,
        1e-4,
        t,
        Setpoints::position(qd),
        0..t.len(),
        init,
        &mut q,
        Some(&mut tau),
    );
    (q, tau)
}

#[allow(clippy::too_many_arguments)] // one call site per recording, all sensor options
fn record(
    integrator: Integrator,
    names: &[String],
    truth: &[JointModel],
    rate_hz: f64,
    t: Vec<f64>,
    cols: Vec<Vec<f64>>,
    noise: (f64, f64),
    with_dq: bool,
    with_tau: bool,
    rng: &mut Rng,
) -> Recording {
    let joints = names
        .iter()
        .zip(truth)
        .zip(cols)
        .map(|((name, m), qd)| {
            let (clean, tau) = run_with(integrator, m, rate_hz, &t, &qd);
            let dq = with_dq.then(|| {
                smoothed_derivative(&t, &clean)
                    .into_iter()
                    .map(|v| v + 0.01 * rng.normal())
                    .collect()
            });
            let q = clean
                .iter()
                .map(|v| ((v + noise.0 * rng.normal()) / noise.1).round() * noise.1)
                .collect();
            JointSeries {
                name: name.clone(),
                q_des_rad: qd,
                q_rad: q,
                dq_rad_s: dq,
                tau_nm: with_tau.then_some(tau),
                dq_des_rad_s: None,
                tau_ff_nm: None,
            }
        })
        .collect();
    Recording { t_s: t, joints }
}

/// Make one case. The same `(hidden, seed, cfg)` always gives the same case.
pub fn make_case(hidden: Option<Effect>, seed: u64, cfg: &SelftestConfig) -> Case {
    make_case_with(hidden, Integrator::Own, seed, cfg)
}

/// Make one case whose data `integrator` simulates (see [`Integrator`]; only the tool's own
/// integrator hides effects: another one makes clean data, `hidden` must be `None`).
pub fn make_case_with(
    hidden: Option<Effect>,
    integrator: Integrator,
    seed: u64,
    cfg: &SelftestConfig,
) -> Case {
    assert!(
        hidden.is_none() || integrator == Integrator::Own,
        "effects are hidden with the tool's own integrator only"
    );
    let tag = hidden.map_or(99, |e| e as u64);
    let mut rng = Rng::new(seed.wrapping_mul(1_000_003).wrapping_add(tag));
    let (kp, kd, rate) = (30.0, 1.5, 500.0);
    let n = cfg.joints.clamp(1, robot_joints().len());
    let names: Vec<String> = robot_joints()[..n].iter().map(|s| s.to_string()).collect();
    let ranged = rng.unit() < 0.5;
    let (mut specs, mut base, mut ranges) = (Vec::new(), Vec::new(), Vec::new());
    for name in &names {
        let (spec, truth, range) = random_joint(name, ranged, (kp, kd), &mut rng);
        specs.push(spec);
        base.push(truth);
        ranges.push(range);
    }
    let mut plant = Plant {
        input: crate::plant::Input::Position,
        rate_hz: rate,
        joints: specs,
        ignored_keys: Vec::new(),
        tolerance: Default::default(),
    };
    let excite = ExciteConfig::short(cfg.duration_s);
    let excite = ExciteConfig {
        rate_hz: cfg.rate_hz,
        ..excite
    };
    let (t, cols) = excitation(&excite, &ranges).unwrap_or_default();
    let mut truth = base.clone();
    let (hidden_joints, shared) = match hidden {
        Some(e) => {
            let mut models = Models {
                base: &mut base,
                truth: &mut truth,
                plant: &mut plant,
            };
            hide_effect(e, &names, &mut models, (rate, &t, &cols), &mut rng)
        }
        None => (Vec::new(), false),
    };
    let noise = sensor_noise(integrator, &mut rng);
    let with_dq = rng.unit() < 0.5;
    let with_tau = rng.unit() < 0.5;
    let separate = rng.unit() < 0.5;
    let heldout = separate.then(|| {
        let (th, ch) = excitation(&heldout_excitation(cfg, &excite), &ranges).unwrap_or_default();
        record(
            integrator, &names, &truth, rate, th, ch, noise, with_dq, with_tau, &mut rng,
        )
    });
    let fit = record(
        integrator, &names, &truth, rate, t, cols, noise, with_dq, with_tau, &mut rng,
    );
    Case {
        hidden,
        integrator,
        base,
        hidden_joints,
        shared,
        truth,
        plant,
        control: (kp, kd),
        fit,
        heldout,
        noise,
    }
}

/// The sensor noise σ, rad, and quantisation step, rad: drawn from `rng` (always, so the
/// draws after it do not depend on the integrator), or fixed for another integrator.
fn sensor_noise(integrator: Integrator, rng: &mut Rng) -> (f64, f64) {
    let noise = (
        rng.uniform(0.0002, 0.0008),
        std::f64::consts::TAU / f64::from(1u32 << (14 + rng.below(4))),
    );
    match integrator {
        Integrator::Own => noise,
        Integrator::SemiImplicitEuler { .. } => (0.0002, std::f64::consts::TAU / 65536.0),
    }
}

/// The held-out recording's excitation: half as long as the fit's, at 0.8 of its amplitude.
fn heldout_excitation(cfg: &SelftestConfig, excite: &ExciteConfig) -> ExciteConfig {
    let cfg_h = ExciteConfig {
        amplitude_rad: 0.8 * excite.amplitude_rad,
        ..ExciteConfig::short(cfg.duration_s * 0.5)
    };
    ExciteConfig {
        rate_hz: cfg.rate_hz,
        ..cfg_h
    }
}

/// One joint of a case, drawn from `rng`: its plant spec (every physical key fixed, or with
/// `ranged` inertia, damping and friction as a ±15 % range the truth lies somewhere in), its
/// true model and its excitation range around a random home.
fn random_joint(
    name: &str,
    ranged: bool,
    (kp, kd): (f64, f64),
    rng: &mut Rng,
) -> (JointSpec, JointModel, JointRange) {
    let mut params = std::collections::BTreeMap::new();
    let mut truth = JointModel {
        inertia_kgm2: rng.uniform(0.04, 0.1),
        damping_nms_per_rad: rng.uniform(0.05, 0.2),
        friction_nm: rng.uniform(0.1, 0.4),
        gravity_nm: rng.uniform(0.2, 1.0),
        torque_limit_nm: 90.0,
        velocity_limit_rad_s: 15.0,
        kp_nm_per_rad: kp,
        kd_nms_per_rad: kd,
        delay_s: 0.0,
        gain: 1.0,
        offset_rad: 0.0,
        backlash_rad: 0.0,
        torque_speed_s_per_rad: 0.0,
        stribeck_nm: 0.0,
        stribeck_velocity_rad_s: sim::joint::DEFAULT_STRIBECK_VELOCITY_RAD_S,
        saturation_nms_per_rad: 0.0,
        load_friction: 0.0,
    };
    for &k in ParamKey::physical() {
        let c = truth.get(k);
        let spec = if ranged
            && matches!(
                k,
                ParamKey::Inertia | ParamKey::Damping | ParamKey::Friction
            ) {
            let (lo, hi) = (0.85 * c, 1.15 * c);
            // The truth lies somewhere in the range, not at its midpoint.
            truth.set(k, rng.uniform(lo, hi));
            Spec::Range { lo, hi }
        } else {
            Spec::Fixed(c)
        };
        params.insert(k, spec);
    }
    crate::plant::gains_without_effects(&mut params, kp, kd);
    let home = rng.uniform(-0.4, 0.4);
    let range = JointRange {
        home_rad: home,
        lo_rad: home - 0.6,
        hi_rad: home + 0.6,
        velocity_limit_rad_s: 15.0,
    };
    let spec = JointSpec {
        name: name.to_string(),
        params,
        limits_rad: Some((home - 0.6, home + 0.6)),
        home_rad: Some(home),
    };
    (spec, truth, range)
}

/// The models a hidden effect changes: the nominal per joint, the truth, the plant file.
struct Models<'a> {
    base: &'a mut Vec<JointModel>,
    truth: &'a mut Vec<JointModel>,
    plant: &'a mut Plant,
}

/// Hides effect `e` in the truth of some joints drawn from `rng` (all of them 40 % of the
/// time), with one shared value or one per joint; a speed effect also states a torque limit
/// near each chosen joint's demand ([`SPEED_CASE_LIMIT`]). `run`: the control rate and the
/// excitation's times and per-joint targets. The joints that carry it, and whether shared.
fn hide_effect(
    e: Effect,
    names: &[String],
    m: &mut Models<'_>,
    (rate, t, cols): (f64, &[f64], &[Vec<f64>]),
    rng: &mut Rng,
) -> (Vec<String>, bool) {
    let n = names.len();
    let chosen: Vec<usize> = if rng.unit() < 0.4 {
        (0..n).collect()
    } else {
        let mut c: Vec<usize> = (0..n).filter(|_| rng.unit() < 0.5).collect();
        if c.is_empty() {
            c.push(rng.below(n));
        }
        c
    };
    // Extra inertia is a multiple of each joint's own, a speed effect depends on each
    // joint's limit and speed: never one shared value.
    let speed_effect = matches!(e, Effect::TorqueSpeed | Effect::Saturation);
    let shared = chosen.len() > 1 && rng.unit() < 0.5 && e != Effect::Armature && !speed_effect;
    let demands: Vec<Demand> = chosen
        .iter()
        .map(|&j| demand_of(&m.base[j], rate, t, &cols[j]))
        .collect();
    if speed_effect {
        // The plant states a limit near the demand (the same in the truth): see
        // SPEED_CASE_LIMIT.
        for (i, &j) in chosen.iter().enumerate() {
            let lim = SPEED_CASE_LIMIT * demands[i].peak_tau;
            m.base[j].torque_limit_nm = lim;
            m.truth[j].torque_limit_nm = lim;
            m.plant.joints[j]
                .params
                .insert(ParamKey::TorqueLimit, Spec::Fixed(lim));
        }
    }
    let weakest = Demand {
        peak_tau: demands
            .iter()
            .map(|d| d.peak_tau)
            .fold(f64::INFINITY, f64::min),
        peak_speed: demands
            .iter()
            .map(|d| d.peak_speed)
            .fold(f64::INFINITY, f64::min),
    };
    let shared_value = hidden_value(e, &m.base[chosen[0]], weakest, rng);
    let mut hidden_joints = Vec::new();
    for (i, &j) in chosen.iter().enumerate() {
        let v = if shared {
            shared_value
        } else {
            hidden_value(e, &m.base[j], demands[i], rng)
        };
        m.truth[j].set(e.key(), v);
        hidden_joints.push(names[j].clone());
    }
    (hidden_joints, shared)
}

/// What the nominal joint `m` is asked for over the excitation `qd`: its peak torque and its
/// 99th-percentile speed.
fn demand_of(m: &JointModel, rate: f64, t: &[f64], qd: &[f64]) -> Demand {
    let (q, tau) = truth_run(m, rate, t, qd);
    let mut speed: Vec<f64> = smoothed_derivative(t, &q)
        .into_iter()
        .map(f64::abs)
        .collect();
    speed.sort_by(f64::total_cmp);
    Demand {
        peak_tau: tau.iter().map(|x| x.abs()).fold(0.0, f64::max),
        peak_speed: speed[(speed.len() as f64 * 0.99) as usize % speed.len()],
    }
}

/// Score a diagnosis of a case.
pub fn score(case: &Case, d: &Diagnosis, opts: &DiagnoseOptions) -> Score {
    let names: Vec<&str> = d.effects.iter().map(|e| e.effect.name()).collect();
    let found = found_text(d);
    let truth_rms = heldout_rms_of(
        &case.plant,
        &case.fit,
        case.heldout.as_ref(),
        opts,
        &case.truth,
    );
    let (nom, corr) = (d.heldout_rms.before, d.heldout_rms.after);
    let gap_reduction = if nom - truth_rms > 1e-12 {
        (nom - corr) / (nom - truth_rms)
    } else {
        1.0
    };
    let Some(e) = case.hidden else {
        let ok = d.effects.is_empty();
        return Score {
            effect_ok: ok,
            joints_ok: ok,
            param_err: 0.0,
            gap_reduction,
            passed: ok,
            found,
        };
    };
    // An effect named in the hidden one's place is right when the data cannot tell them
    // apart: the diagnosis lists the hidden effect among its alternatives (it fits the data
    // about as well, by the keep rule's margins).
    let as_hidden = |x: &crate::diagnose::EffectEntry| x.effect == e || x.alternatives.contains(&e);
    let effect_ok = !names.is_empty() && d.effects.iter().all(as_hidden);
    let mut named: Vec<String> = d
        .effects
        .iter()
        .filter(|x| as_hidden(x))
        .flat_map(|x| x.joints.clone())
        .collect();
    named.sort();
    let observable = observable_joints(case, d, opts);
    let joints_ok = named.iter().all(|n| case.hidden_joints.contains(n))
        && observable.iter().all(|n| named.contains(n));
    let effect_ok = effect_ok || (observable.is_empty() && names.is_empty());
    let param_err = param_error(case, d, e, &named);
    let passed = effect_ok && joints_ok && param_err <= 0.25 && gap_reduction >= 0.6;
    Score {
        effect_ok,
        joints_ok,
        param_err,
        gap_reduction,
        passed,
        found,
    }
}

/// What the diagnosis found, for the table: `effect=value on [joints]; ...` or `no effect`.
fn found_text(d: &Diagnosis) -> String {
    if d.effects.is_empty() {
        "no effect".to_string()
    } else {
        d.effects
            .iter()
            .map(|e| {
                format!(
                    "{}={:.4} on [{}]",
                    e.effect.name(),
                    e.value,
                    e.joints.join(",")
                )
            })
            .collect::<Vec<_>>()
            .join("; ")
    }
}

/// The hidden joints that must be named: those whose effect shows on the held-out data.
/// Taking the effect out of the truth would fail the keep rule there, and no model without
/// it fits within the no-gap bound (the diagnosis's aligned model is one such model: when it
/// fits within `no_gap_noise_multiple` noise σ, the held-out data does not need the effect).
/// One whose held-out data does not show it (a torque limit the smaller held-out motion
/// barely reaches, which alignment absorbs) may go unnamed.
fn observable_joints(case: &Case, d: &Diagnosis, opts: &DiagnoseOptions) -> Vec<String> {
    let with = heldout_rms_per_joint(
        &case.plant,
        &case.fit,
        case.heldout.as_ref(),
        opts,
        &case.truth,
    );
    let without = heldout_rms_per_joint(
        &case.plant,
        &case.fit,
        case.heldout.as_ref(),
        opts,
        &case.base,
    );
    let names_in_data: Vec<&String> = case.fit.joints.iter().map(|s| &s.name).collect();
    case.hidden_joints
        .iter()
        .filter(|name| {
            let j = names_in_data.iter().position(|n| n == name).unwrap_or(0);
            let noise = d.joints.get(j).map_or(case.noise.0, |x| x.noise_rad);
            let needed = d
                .joints
                .get(j)
                .is_none_or(|x| x.heldout_rms.aligned > opts.no_gap_noise_multiple * x.noise_rad);
            needed
                && opts.keeps(
                    noise,
                    Change {
                        before: without[j],
                        after: with[j],
                    },
                )
        })
        .cloned()
        .collect()
}

/// The largest relative error of the hidden effect's value over the named joints whose
/// value is the hidden effect's own (one named through an alternative is not comparable).
fn param_error(case: &Case, d: &Diagnosis, e: Effect, named: &[String]) -> f64 {
    let mut param_err: f64 = 0.0;
    for (j, name) in case.fit.joints.iter().map(|s| &s.name).enumerate() {
        if !named.contains(name) {
            continue;
        }
        let truth = case.truth[j].get(e.key());
        let est = d
            .effects
            .iter()
            .find(|x| x.effect == e && x.joints.contains(name))
            .map(|x| x.value);
        // Named through an alternative: the value is another effect's, not comparable.
        let Some(v) = est else {
            continue;
        };
        param_err = param_err.max((v - truth).abs() / truth.abs().max(1e-12));
    }
    param_err
}

/// Describe the case's answer, for the table.
pub fn describe(case: &Case) -> String {
    match case.hidden {
        None => match case.integrator {
            Integrator::Own => "none".into(),
            Integrator::SemiImplicitEuler { hz } => format!(
                "none (semi-implicit Euler at {:.0} kHz, noise 0.2 mrad, 16-bit encoder)",
                hz / 1000.0
            ),
        },
        Some(e) => {
            let vals: Vec<String> = case
                .fit
                .joints
                .iter()
                .enumerate()
                .filter(|(_, s)| case.hidden_joints.contains(&s.name))
                .map(|(j, s)| format!("{}={:.4}", s.name, case.truth[j].get(e.key())))
                .collect();
            format!(
                "{}{} {}",
                e.name(),
                if case.shared { " (shared)" } else { "" },
                vals.join(",")
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cases_are_reproducible_and_hide_what_they_say() {
        let cfg = SelftestConfig {
            duration_s: 10.0,
            joints: 3,
            rate_hz: 200.0,
        };
        let a = make_case(Some(Effect::Offset), 5, &cfg);
        let b = make_case(Some(Effect::Offset), 5, &cfg);
        assert_eq!(a.fit, b.fit);
        assert!(!a.hidden_joints.is_empty());
        for (j, s) in a.fit.joints.iter().enumerate() {
            let o = a.truth[j].offset_rad;
            assert_eq!(a.hidden_joints.contains(&s.name), o != 0.0);
            // The recording starts at the desired angle plus the hidden offset, give or take noise.
            assert!((s.q_rad[0] - s.q_des_rad[0] - o).abs() < 5e-3);
        }
        let none = make_case(None, 5, &cfg);
        assert!(none.hidden_joints.is_empty());
    }

    #[test]
    fn the_independent_integrator_agrees_with_the_tools_plant_closely_but_not_exactly() {
        let cfg = SelftestConfig {
            duration_s: 10.0,
            joints: 2,
            rate_hz: 200.0,
        };
        let own = make_case(None, 3, &cfg);
        let euler = make_case_with(None, Integrator::SemiImplicitEuler { hz: 4000.0 }, 3, &cfg);
        // Same plant and trajectory: only the integrator (and the noise) differ.
        assert_eq!(own.truth, euler.truth);
        for (j, s) in own.fit.joints.iter().enumerate() {
            let m = &own.truth[j];
            let (a, _) = truth_run(m, 500.0, &own.fit.t_s, &s.q_des_rad);
            let (b, _) = euler_run(m, 500.0, 4000.0, &own.fit.t_s, &s.q_des_rad);
            let rms = (a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum::<f64>()
                / a.len() as f64)
                .sqrt();
            // A first-order method at 0.25 ms against a second-order one at 0.1 ms: close
            // (well under a milliradian) and not identical.
            assert!(rms < 1e-3 && rms > 1e-7, "{}: rms {rms}", s.name);
        }
    }
}
