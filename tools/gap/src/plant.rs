//! The per-joint plant model and its `PLANT.toml` description.
//!
//! Per joint, between PD ticks:
//!
//! ```text
//! J·q̈ = τ_act − b·q̇ − f·tanh(q̇ / 0.05) − m_gl·sin(q)
//! f     = f_c + f_s·exp(−(q̇ / v_s)²) + μ·|τ_act|        (Coulomb, Stribeck, load-dependent)
//! τ_act = sat(g·τ_cmd, −τ_lim − k_e·q̇, τ_lim − k_e·q̇)   (k_e: a supply-bound band)
//!         then, while motoring, |τ_act| ≤ τ_lim·(1 − k_ω·|q̇|)⁺   (torque-speed falloff)
//! τ_cmd = kp·(q_des(t − d) − q) + kd·(dq_des(t − d) − q̇) + τ_ff(t − d)
//!                                              (computed at rate_hz, held between ticks)
//! recorded = play_w(q) + o                      (w: backlash dead band, o: offset)
//! ```
//!
//! `f_s`, `μ`, `k_e` and `k_ω` (`stribeck`, `load_friction`, `saturation`, `torque_speed`)
//! are effects, zero unless found or given; `v_s` (`stribeck_velocity`) is 0.1 rad/s unless
//! given.
//!
//! `dq_des` and `τ_ff` (an MIT-mode command's other fields, [`Setpoints`]) are zero unless the
//! recording has them. `q_des` and `dq_des` are linearly interpolated between their samples,
//! `τ_ff` is held from its sample on (a torque command is a step), `|q̇|` is clamped to the velocity
//! limit. The PD regulates the actuator angle `q`; what the log records passes through the
//! backlash play operator (a link that only follows once the actuator has crossed the dead
//! band) and the calibration offset. Joints are independent: a hung leg has no contact.
//!
//! The actuator part is not re-implemented here: [`simulate`] steps the simulator's
//! [`sim::joint::Joint`] and adds the delayed, interpolated desired angle, the backlash and
//! the offset around it.

use std::collections::BTreeMap;
use std::ops::Range;

use sim::joint::{ActuatorCommand, Joint, JointParams, JointState};

pub use crate::param::ParamKey;

/// The highest PD rate a plant or an excitation may ask for, Hz (10 kHz: above any control
/// rate; the integration substeps and the samples grow with it).
pub const MAX_RATE_HZ: f64 = 10_000.0;
/// Most PD ticks a simulation takes per recorded sample (on average over the segment): a
/// 500 Hz controller may span 2 s per row. More means a corrupt time column (`simulate`,
/// `Recording::check_ticks`).
pub const MAX_TICKS_PER_ROW: u64 = 1000;

/// Width of the `tanh` Coulomb-friction smoothing, rad/s (fixed by the model definition).
pub const FRICTION_SMOOTHING_RAD_S: f64 = sim::joint::FRICTION_SMOOTHING_RAD_S;

/// Largest integration step used by default, seconds. The integrator is second order: on
/// smooth sines with friction a 1 ms step differs from an eight times finer one by a few
/// µrad RMS (`integration_converges`); with steps into the torque limit and Coulomb friction
/// crossing zero speed, by about 40 µrad RMS from the simulator at 0.1 ms
/// (`is_the_simulators_joint_with_delay_friction_gravity_and_torque_limit`). That is a
/// fifth of the smallest sensor noise the self-check simulates (0.2 mrad) and below its
/// finest encoder step; 0.5 ms would cut it to about 10 µrad at twice the fitting time
/// (measured with the `diagnose` bench: 3.7 s → 8.7 s on a loaded 2-core machine).
pub const DEFAULT_MAX_STEP_S: f64 = 0.001;

/// Resolved numeric model of one joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointModel {
    /// J, kg·m².
    pub inertia_kgm2: f64,
    /// b, N·m·s/rad.
    pub damping_nms_per_rad: f64,
    /// f_c, N·m.
    pub friction_nm: f64,
    /// m_gl, N·m.
    pub gravity_nm: f64,
    /// τ_lim, N·m.
    pub torque_limit_nm: f64,
    /// rad/s.
    pub velocity_limit_rad_s: f64,
    /// N·m/rad.
    pub kp_nm_per_rad: f64,
    /// N·m·s/rad.
    pub kd_nms_per_rad: f64,
    /// d, s.
    pub delay_s: f64,
    /// g.
    pub gain: f64,
    /// o, rad.
    pub offset_rad: f64,
    /// w, rad.
    pub backlash_rad: f64,
    /// k_ω, s/rad (0: no torque-speed falloff).
    pub torque_speed_s_per_rad: f64,
    /// f_s, N·m.
    pub stribeck_nm: f64,
    /// v_s, rad/s.
    pub stribeck_velocity_rad_s: f64,
    /// k_e, N·m·s/rad (0: the torque limit is a symmetric current limit).
    pub saturation_nms_per_rad: f64,
    /// μ, dimensionless.
    pub load_friction: f64,
}

impl JointModel {
    /// Every parameter zero: a start to [`JointModel::set`] each one from (not a usable
    /// model: the actuator refuses a zero inertia).
    pub const ZERO: JointModel = JointModel {
        inertia_kgm2: 0.0,
        damping_nms_per_rad: 0.0,
        friction_nm: 0.0,
        gravity_nm: 0.0,
        torque_limit_nm: 0.0,
        velocity_limit_rad_s: 0.0,
        kp_nm_per_rad: 0.0,
        kd_nms_per_rad: 0.0,
        delay_s: 0.0,
        gain: 0.0,
        offset_rad: 0.0,
        backlash_rad: 0.0,
        torque_speed_s_per_rad: 0.0,
        stribeck_nm: 0.0,
        stribeck_velocity_rad_s: 0.0,
        saturation_nms_per_rad: 0.0,
        load_friction: 0.0,
    };

    /// Value of one parameter.
    pub fn get(&self, key: ParamKey) -> f64 {
        match key {
            ParamKey::Inertia => self.inertia_kgm2,
            ParamKey::Damping => self.damping_nms_per_rad,
            ParamKey::Friction => self.friction_nm,
            ParamKey::Gravity => self.gravity_nm,
            ParamKey::TorqueLimit => self.torque_limit_nm,
            ParamKey::VelocityLimit => self.velocity_limit_rad_s,
            ParamKey::Kp => self.kp_nm_per_rad,
            ParamKey::Kd => self.kd_nms_per_rad,
            ParamKey::Delay => self.delay_s,
            ParamKey::Gain => self.gain,
            ParamKey::Offset => self.offset_rad,
            ParamKey::Backlash => self.backlash_rad,
            ParamKey::TorqueSpeed => self.torque_speed_s_per_rad,
            ParamKey::Stribeck => self.stribeck_nm,
            ParamKey::StribeckVelocity => self.stribeck_velocity_rad_s,
            ParamKey::Saturation => self.saturation_nms_per_rad,
            ParamKey::LoadFriction => self.load_friction,
        }
    }

    /// Set one parameter.
    pub fn set(&mut self, key: ParamKey, value: f64) {
        let slot = match key {
            ParamKey::Inertia => &mut self.inertia_kgm2,
            ParamKey::Damping => &mut self.damping_nms_per_rad,
            ParamKey::Friction => &mut self.friction_nm,
            ParamKey::Gravity => &mut self.gravity_nm,
            ParamKey::TorqueLimit => &mut self.torque_limit_nm,
            ParamKey::VelocityLimit => &mut self.velocity_limit_rad_s,
            ParamKey::Kp => &mut self.kp_nm_per_rad,
            ParamKey::Kd => &mut self.kd_nms_per_rad,
            ParamKey::Delay => &mut self.delay_s,
            ParamKey::Gain => &mut self.gain,
            ParamKey::Offset => &mut self.offset_rad,
            ParamKey::Backlash => &mut self.backlash_rad,
            ParamKey::TorqueSpeed => &mut self.torque_speed_s_per_rad,
            ParamKey::Stribeck => &mut self.stribeck_nm,
            ParamKey::StribeckVelocity => &mut self.stribeck_velocity_rad_s,
            ParamKey::Saturation => &mut self.saturation_nms_per_rad,
            ParamKey::LoadFriction => &mut self.load_friction,
        };
        *slot = value;
    }

    /// Copy with one parameter changed.
    pub fn with(mut self, key: ParamKey, value: f64) -> Self {
        self.set(key, value);
        self
    }

    /// Integration substeps per PD tick so that the step stays below `max_step_s` and resolves
    /// the closed-loop oscillation (`h·√(kp/J) ≤ 0.05`).
    pub fn substeps(&self, rate_hz: f64, max_step_s: f64) -> usize {
        let tick_s = 1.0 / rate_hz;
        let omega = (self.kp_nm_per_rad.max(0.0) / self.inertia_kgm2.max(1e-9)).sqrt();
        let by_step = (tick_s / max_step_s).ceil();
        let by_omega = (tick_s * omega / 0.05).ceil();
        // Keep the friction's stiffness near zero speed resolved: h·(b + f/ε)/J ≤ 1, with the
        // load-dependent part at the torque of a 0.1 rad error (the limit is far above what
        // a joint near zero speed transmits).
        let load_nm = self.torque_limit_nm.min(0.1 * self.kp_nm_per_rad).max(0.0);
        let f_zero = self.friction_nm.max(0.0)
            + self.stribeck_nm.max(0.0)
            + self.load_friction.clamp(0.0, 1.0) * load_nm;
        let stiff = (self.damping_nms_per_rad.max(0.0) + f_zero / FRICTION_SMOOTHING_RAD_S)
            / self.inertia_kgm2.max(1e-9);
        let by_stiff = (tick_s * stiff).ceil();
        by_step.max(by_omega).max(by_stiff).clamp(1.0, 10_000.0) as usize
    }
}

/// A plant value: a nominal number, or a range to align within.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Spec {
    /// Nominal value.
    Fixed(f64),
    /// `[lo, hi]`: align within; the nominal value is the midpoint.
    Range {
        /// Lower bound.
        lo: f64,
        /// Upper bound.
        hi: f64,
    },
}

/// The value of a parameter a joint table need not state: the PD gains from `[control]`,
/// every effect off, the Stribeck velocity at its default. `None` for the physical
/// parameters, which every joint states.
pub fn default_value(key: ParamKey, kp: f64, kd: f64) -> Option<f64> {
    Some(match key {
        ParamKey::Kp => kp,
        ParamKey::Kd => kd,
        ParamKey::Gain => 1.0,
        ParamKey::StribeckVelocity => sim::joint::DEFAULT_STRIBECK_VELOCITY_RAD_S,
        ParamKey::Delay
        | ParamKey::Offset
        | ParamKey::Backlash
        | ParamKey::TorqueSpeed
        | ParamKey::Stribeck
        | ParamKey::Saturation
        | ParamKey::LoadFriction => 0.0,
        ParamKey::Inertia
        | ParamKey::Damping
        | ParamKey::Friction
        | ParamKey::Gravity
        | ParamKey::TorqueLimit
        | ParamKey::VelocityLimit => return None,
    })
}

/// Sets a joint's PD gains as given and every effect off (no delay, unit gain, no offset, no
/// backlash, no falloff, no Stribeck, load or supply term): where a joint's parameters start
/// before a search moves any of them.
pub fn gains_without_effects(params: &mut BTreeMap<ParamKey, Spec>, kp: f64, kd: f64) {
    for k in ParamKey::ALL {
        if let Some(v) = default_value(k, kp, kd) {
            params.insert(k, Spec::Fixed(v));
        }
    }
}

impl Spec {
    /// The nominal value (a range's midpoint).
    pub fn nominal(self) -> f64 {
        match self {
            Spec::Fixed(v) => v,
            Spec::Range { lo, hi } => 0.5 * (lo + hi),
        }
    }
}

/// One joint's table in `PLANT.toml`.
#[derive(Debug, Clone, PartialEq)]
pub struct JointSpec {
    /// Joint name, as in the CSV column prefix.
    pub name: String,
    /// Every parameter, resolved against `[control]` and the model defaults.
    pub params: BTreeMap<ParamKey, Spec>,
    /// Joint limits for excitation (`q_min`, `q_max`, rad), when given.
    pub limits_rad: Option<(f64, f64)>,
    /// Home angle for excitation (`q_home`, rad), when given.
    pub home_rad: Option<f64>,
}

impl JointSpec {
    /// The nominal model (ranges at their midpoint).
    pub fn nominal_model(&self) -> JointModel {
        let mut m = JointModel::ZERO.with(ParamKey::Gain, 1.0);
        for (&k, s) in &self.params {
            m.set(k, s.nominal());
        }
        m
    }

    /// Parameters given as ranges, with their bounds.
    pub fn ranged(&self) -> Vec<(ParamKey, f64, f64)> {
        self.params
            .iter()
            .filter_map(|(&k, s)| match *s {
                Spec::Range { lo, hi } => Some((k, lo, hi)),
                Spec::Fixed(_) => None,
            })
            .collect()
    }

    /// The range of a key, if it was given as one.
    pub fn range_of(&self, key: ParamKey) -> Option<(f64, f64)> {
        match self.params.get(&key) {
            Some(Spec::Range { lo, hi }) => Some((*lo, *hi)),
            _ => None,
        }
    }
}

/// What drives the joints: the PD on a desired angle (`[control] input = "position"`, the
/// default), or the commanded torque of the recording itself (`input = "torque"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Input {
    /// `τ_cmd = kp·(q_des − q) + kd·(dq_des − q̇) + τ_ff`: the drive's PD.
    #[default]
    Position,
    /// `τ_cmd = tau` of the recording (`<joint>.tau`), held from its sample on: a drive
    /// commanded in torque, whose controller (if any) ran outside it. No PD: `kp = kd = 0`.
    Torque,
}

impl Input {
    /// The `[control] input` value.
    pub fn as_str(self) -> &'static str {
        match self {
            Input::Position => "position",
            Input::Torque => "torque",
        }
    }
}

/// The whole `PLANT.toml`.
#[derive(Debug, Clone, PartialEq)]
pub struct Plant {
    /// What drives the joints (`[control] input`).
    pub input: Input,
    /// PD update rate, Hz (under torque input: the rate the drive applies the torque at).
    pub rate_hz: f64,
    /// Joint tables, in file order.
    pub joints: Vec<JointSpec>,
    /// Keys that were present but are not part of the model (reported as warnings).
    pub ignored_keys: Vec<String>,
    /// How far an effect must lie from the nominal to be named (`[tolerance]`).
    pub tolerance: crate::tolerance::Tolerances,
}

/// Why a `PLANT.toml` could not be read.
#[derive(Debug, thiserror::Error)]
pub enum PlantParseError {
    /// Not valid TOML.
    #[error("not valid TOML: {0}")]
    Toml(#[from] toml::de::Error),
    /// A required key is missing.
    #[error("missing key `{0}`")]
    Missing(String),
    /// A key has the wrong type or an invalid value.
    #[error("key `{key}`: {why}")]
    Invalid {
        /// Dotted key path.
        key: String,
        /// What is wrong.
        why: String,
    },
}

fn invalid(key: &str, why: impl Into<String>) -> PlantParseError {
    PlantParseError::Invalid {
        key: key.to_string(),
        why: why.into(),
    }
}

fn as_number(v: &toml::Value, key: &str) -> Result<f64, PlantParseError> {
    let x = match v {
        toml::Value::Float(f) => *f,
        toml::Value::Integer(i) => *i as f64,
        _ => return Err(invalid(key, "expected a number")),
    };
    if !x.is_finite() {
        return Err(invalid(key, "must be finite"));
    }
    Ok(x)
}

fn as_spec(v: &toml::Value, key: &str) -> Result<Spec, PlantParseError> {
    match v {
        toml::Value::Array(a) => {
            if a.len() != 2 {
                return Err(invalid(key, "a range must be [lo, hi]"));
            }
            let lo = as_number(&a[0], key)?;
            let hi = as_number(&a[1], key)?;
            if lo > hi {
                return Err(invalid(key, format!("range [{lo}, {hi}] has lo > hi")));
            }
            Ok(Spec::Range { lo, hi })
        }
        other => Ok(Spec::Fixed(as_number(other, key)?)),
    }
}

fn check_value(key: ParamKey, spec: Spec, path: &str) -> Result<(), PlantParseError> {
    let (lo, hi) = match spec {
        Spec::Fixed(v) => (v, v),
        Spec::Range { lo, hi } => (lo, hi),
    };
    let ok = match key {
        ParamKey::Inertia
        | ParamKey::TorqueLimit
        | ParamKey::VelocityLimit
        | ParamKey::StribeckVelocity => lo > 0.0,
        ParamKey::Offset => true,
        ParamKey::Gain => lo > 0.0,
        ParamKey::LoadFriction => lo >= 0.0 && hi < 1.0,
        _ => lo >= 0.0,
    };
    if !ok || !hi.is_finite() {
        let need = match key {
            ParamKey::Inertia
            | ParamKey::TorqueLimit
            | ParamKey::VelocityLimit
            | ParamKey::StribeckVelocity
            | ParamKey::Gain => "must be > 0",
            ParamKey::LoadFriction => "must be >= 0 and < 1",
            _ => "must be >= 0",
        };
        return Err(invalid(path, need));
    }
    Ok(())
}

/// `[control] input`: `"position"` (the default) or `"torque"`.
fn parse_input(control: &toml::Table) -> Result<Input, PlantParseError> {
    match control.get("input") {
        None => Ok(Input::Position),
        Some(toml::Value::String(s)) if s == "position" => Ok(Input::Position),
        Some(toml::Value::String(s)) if s == "torque" => Ok(Input::Torque),
        Some(_) => Err(invalid(
            "control.input",
            "expected \"position\" (the drive's PD on q_des) or \"torque\" (the logged tau)",
        )),
    }
}

/// `[control]`'s `kp` and `kd`: required, ≥ 0, under position input; under torque input
/// zero, and refused when given otherwise (there is no PD to apply them).
fn control_gains(control: &toml::Table, input: Input) -> Result<(f64, f64), PlantParseError> {
    let mut gains = [0.0; 2];
    for (slot, k) in gains.iter_mut().zip(["kp", "kd"]) {
        let path = format!("control.{k}");
        let v = control.get(k).map(|v| as_number(v, &path)).transpose()?;
        *slot = match (input, v) {
            (Input::Position, None) => return Err(PlantParseError::Missing(path)),
            (Input::Position, Some(x)) if x < 0.0 => return Err(invalid(&path, "must be >= 0")),
            (Input::Torque, Some(x)) if x != 0.0 => return Err(no_pd(&path)),
            (_, v) => v.unwrap_or(0.0),
        };
    }
    Ok((gains[0], gains[1]))
}

fn no_pd(path: &str) -> PlantParseError {
    invalid(
        path,
        "a torque-input plant (control.input = \"torque\") has no PD: leave kp and kd out or 0",
    )
}

/// A joint's `kp`/`kd` under torque input must be zero.
fn check_no_pd(input: Input, key: ParamKey, spec: Spec, path: &str) -> Result<(), PlantParseError> {
    let gain = matches!(key, ParamKey::Kp | ParamKey::Kd);
    if input == Input::Torque && gain && spec != Spec::Fixed(0.0) {
        return Err(no_pd(path));
    }
    Ok(())
}

/// One `[joints.<name>]` table: its parameters (every physical one required; the gains
/// from `[control]` unless it states its own), its limits and home; a key that is no
/// parameter goes into `ignored`.
fn parse_joint(
    name: &str,
    jt: &toml::Table,
    input: Input,
    (kp, kd): (f64, f64),
    ignored: &mut Vec<String>,
) -> Result<JointSpec, PlantParseError> {
    let mut params = BTreeMap::new();
    gains_without_effects(&mut params, kp, kd);
    let mut q_min = None;
    let mut q_max = None;
    let mut home_rad = None;
    for (k, v) in jt {
        let path = format!("joints.{name}.{k}");
        match k.as_str() {
            "q_min" => q_min = Some(as_number(v, &path)?),
            "q_max" => q_max = Some(as_number(v, &path)?),
            "q_home" => home_rad = Some(as_number(v, &path)?),
            _ => {}
        }
        if ["q_min", "q_max", "q_home"].contains(&k.as_str()) {
            continue;
        }
        match ParamKey::parse(k) {
            Some(key) => {
                let spec = as_spec(v, &path)?;
                check_value(key, spec, &path)?;
                check_no_pd(input, key, spec, &path)?;
                params.insert(key, spec);
            }
            None => ignored.push(path),
        }
    }
    for &key in ParamKey::physical() {
        if !params.contains_key(&key) {
            return Err(PlantParseError::Missing(format!(
                "joints.{name}.{}",
                key.as_str()
            )));
        }
    }
    let limits_rad = match (q_min, q_max) {
        (Some(lo), Some(hi)) if lo < hi => Some((lo, hi)),
        (None, None) => None,
        _ => {
            return Err(invalid(
                &format!("joints.{name}.q_min"),
                "q_min and q_max go together, with q_min < q_max",
            ));
        }
    };
    Ok(JointSpec {
        name: name.to_string(),
        params,
        limits_rad,
        home_rad,
    })
}

impl Plant {
    /// Parse `PLANT.toml` text.
    pub fn from_toml_str(text: &str) -> Result<Self, PlantParseError> {
        let root: toml::Table = toml::from_str(text)?;
        let mut ignored = Vec::new();
        let control = root
            .get("control")
            .ok_or_else(|| PlantParseError::Missing("control".into()))?
            .as_table()
            .ok_or_else(|| invalid("control", "expected a table"))?;
        let num = |t: &toml::Table, k: &str, path: &str| -> Result<Option<f64>, PlantParseError> {
            t.get(k).map(|v| as_number(v, path)).transpose()
        };
        let input = parse_input(control)?;
        let (kp, kd) = control_gains(control, input)?;
        let rate_hz = num(control, "rate_hz", "control.rate_hz")?
            .ok_or_else(|| PlantParseError::Missing("control.rate_hz".into()))?;
        if !(rate_hz > 0.0 && rate_hz <= MAX_RATE_HZ) {
            return Err(invalid(
                "control.rate_hz",
                "must be within (0, 10000] Hz: a PD rate above that is a unit mistake, and \
                 the simulation's substeps and memory grow with it",
            ));
        }
        for k in control.keys() {
            if !["kp", "kd", "rate_hz", "input"].contains(&k.as_str()) {
                ignored.push(format!("control.{k}"));
            }
        }
        for k in root.keys() {
            if !["control", "joints", "tolerance"].contains(&k.as_str()) {
                ignored.push(k.clone());
            }
        }
        let tolerance = match root.get("tolerance") {
            None => crate::tolerance::Tolerances::default(),
            Some(toml::Value::Table(t)) => {
                crate::tolerance::Tolerances::from_table(t).map_err(|e| invalid(&e.key, e.why))?
            }
            Some(_) => return Err(invalid("tolerance", "expected a table")),
        };
        let joints_table = root
            .get("joints")
            .ok_or_else(|| PlantParseError::Missing("joints".into()))?
            .as_table()
            .ok_or_else(|| invalid("joints", "expected a table of joint tables"))?;
        let mut joints = Vec::new();
        for (name, jt) in joints_table {
            let jt = jt
                .as_table()
                .ok_or_else(|| invalid(&format!("joints.{name}"), "expected a table"))?;
            joints.push(parse_joint(name, jt, input, (kp, kd), &mut ignored)?);
        }
        if joints.is_empty() {
            return Err(invalid("joints", "no joint tables"));
        }
        Ok(Plant {
            input,
            rate_hz,
            joints,
            ignored_keys: ignored,
            tolerance,
        })
    }

    /// The joint table with this name.
    pub fn joint(&self, name: &str) -> Option<&JointSpec> {
        self.joints.iter().find(|j| j.name == name)
    }

    /// Write back as `PLANT.toml` (kp/kd per joint; the model defaults are omitted).
    pub fn to_toml_string(&self, control_kp: f64, control_kd: f64) -> String {
        let mut s = format!(
            "[control]\nkp = {control_kp:?}\nkd = {control_kd:?}\nrate_hz = {:?}\n",
            self.rate_hz
        );
        if self.input != Input::Position {
            s.push_str(&format!("input = \"{}\"\n", self.input.as_str()));
        }
        for j in &self.joints {
            s.push_str(&format!("\n[joints.{}]\n", j.name));
            for (&k, spec) in &j.params {
                let default = default_value(k, control_kp, control_kd);
                match *spec {
                    Spec::Fixed(v) if Some(v) == default => {}
                    Spec::Fixed(v) => s.push_str(&format!("{} = {v:?}\n", k.as_str())),
                    Spec::Range { lo, hi } => {
                        s.push_str(&format!("{} = [{lo:?}, {hi:?}]\n", k.as_str()))
                    }
                }
            }
            if let Some((lo, hi)) = j.limits_rad {
                s.push_str(&format!("q_min = {lo:?}\nq_max = {hi:?}\n"));
            }
            if let Some(h) = j.home_rad {
                s.push_str(&format!("q_home = {h:?}\n"));
            }
        }
        if !self.tolerance.overrides.is_empty() {
            s.push_str("\n[tolerance]\n");
            for (k, v) in &self.tolerance.overrides {
                s.push_str(&format!("{} = {v:?}\n", k.as_str()));
            }
        }
        s
    }
}

/// Where a simulated segment starts: the recorded angle and the velocity at its first sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InitialState {
    /// Recorded angle at the first sample (offset included), rad.
    pub recorded_q_rad: f64,
    /// Velocity at the first sample, rad/s.
    pub dq_rad_s: f64,
    /// Sign of the most recent clear motion (−1, 0 or +1): where inside the backlash dead
    /// band the recorded angle sits (it trails the actuator by half the band).
    pub direction: f64,
}

/// A cursor over samples `x` on a monotone time axis `t`, for the slowly advancing times of a
/// simulation: [`Cursor::lerp`] interpolates linearly (the first and last sample beyond the
/// ends), [`Cursor::hold`] gives the last sample at or before the time (zero-order hold).
struct Cursor<'a> {
    t: &'a [f64],
    x: &'a [f64],
    i: usize,
}

impl<'a> Cursor<'a> {
    fn new(t: &'a [f64], x: &'a [f64]) -> Self {
        Cursor { t, x, i: 0 }
    }

    /// Moves to the last sample at or before `time` (the first, before it).
    #[inline]
    fn seek(&mut self, time: f64) {
        while self.i + 1 < self.t.len() && self.t[self.i + 1] <= time {
            self.i += 1;
        }
        while self.i > 0 && self.t[self.i] > time {
            self.i -= 1;
        }
    }

    #[inline]
    fn lerp(&mut self, time: f64) -> f64 {
        let n = self.t.len();
        if time <= self.t[0] {
            return self.x[0];
        }
        if time >= self.t[n - 1] {
            return self.x[n - 1];
        }
        self.seek(time);
        let (t0, t1) = (self.t[self.i], self.t[self.i + 1]);
        let a = (time - t0) / (t1 - t0);
        self.x[self.i] + a * (self.x[self.i + 1] - self.x[self.i])
    }

    #[inline]
    fn hold(&mut self, time: f64) -> f64 {
        self.seek(time);
        self.x[self.i]
    }
}

/// What a recording commanded one joint, sample by sample on its time axis: the desired
/// angle, and for a drive in MIT (impedance) mode the desired velocity and the feed-forward
/// torque (`None`: zero), so `τ_cmd = kp·(q_des − q) + kd·(dq_des − q̇) + τ_ff`.
#[derive(Debug, Clone, Copy)]
pub struct Setpoints<'a> {
    /// Desired angle, rad.
    pub q_des_rad: &'a [f64],
    /// Desired velocity, rad/s.
    pub dq_des_rad_s: Option<&'a [f64]>,
    /// Feed-forward torque, N·m.
    pub tau_ff_nm: Option<&'a [f64]>,
}

impl<'a> Setpoints<'a> {
    /// A position command alone (`dq_des = τ_ff = 0`: the PD of a position-controlled joint).
    pub fn position(q_des_rad: &'a [f64]) -> Self {
        Setpoints {
            q_des_rad,
            dq_des_rad_s: None,
            tau_ff_nm: None,
        }
    }

    /// A joint's setpoints as its recording has them, for a plant driven by `input`: under
    /// position input the desired angle, velocity and feed-forward torque; under torque
    /// input the logged torque `tau` as the whole command (none logged: zero).
    pub fn of(series: &'a crate::data::JointSeries, input: Input) -> Self {
        match input {
            Input::Position => Setpoints {
                q_des_rad: &series.q_des_rad,
                dq_des_rad_s: series.dq_des_rad_s.as_deref(),
                tau_ff_nm: series.tau_ff_nm.as_deref(),
            },
            Input::Torque => Setpoints {
                q_des_rad: &series.q_des_rad,
                dq_des_rad_s: None,
                tau_ff_nm: series.tau_nm.as_deref(),
            },
        }
    }

    fn len_ok(&self, n: usize) -> bool {
        self.q_des_rad.len() == n
            && self.dq_des_rad_s.is_none_or(|v| v.len() == n)
            && self.tau_ff_nm.is_none_or(|v| v.len() == n)
    }
}

/// The simulator's actuator parameters for `model`: the torque-speed falloff from `k_ω` (a
/// no-load speed of 1/k_ω, full torque only at standstill), no command delay
/// (the gap plant's delay acts on the continuous desired angle, see [`simulate`]), the PD at
/// `rate_hz`, steps of at most `step_s`.
pub fn actuator_params(model: &JointModel, rate_hz: f64, step_s: f64) -> JointParams {
    JointParams {
        armature_kgm2: model.inertia_kgm2,
        damping_nms_per_rad: model.damping_nms_per_rad,
        friction_nm: model.friction_nm,
        gravity_nm: model.gravity_nm,
        torque_limit_nm: model.torque_limit_nm,
        full_torque_speed_rad_s: 0.0,
        no_load_speed_rad_s: if model.torque_speed_s_per_rad > 0.0 {
            1.0 / model.torque_speed_s_per_rad
        } else {
            f64::INFINITY
        },
        velocity_limit_rad_s: model.velocity_limit_rad_s,
        torque_gain: model.gain,
        delay_s: 0.0,
        pd_rate_hz: rate_hz,
        max_step_s: step_s,
        stribeck_nm: model.stribeck_nm,
        stribeck_velocity_rad_s: model.stribeck_velocity_rad_s,
        load_friction: model.load_friction,
        back_emf_nms_per_rad: model.saturation_nms_per_rad,
    }
}

/// Simulate one joint over the samples `range` of a recording's time axis.
///
/// The actuator is the simulator's own ([`sim::joint::Joint`], the model the gantry simulator
/// runs); this function adds what is particular to the gap plant around it: the desired angle
/// linearly interpolated and delayed by `d` (any value, not only whole PD ticks), the
/// backlash play between the regulated and the recorded angle, and the calibration offset.
///
/// `t_s`/`setpoints` are the whole recording (the delayed command may reach back before
/// the segment); the desired velocity and the feed-forward torque, when there, are delayed
/// by `d` as the angle is. `out_q_rad` receives the recorded angle at each sample of `range`;
/// `out_tau_nm`, when given, the PD torque command held at each sample. The PD ticks start at
/// the segment's first sample. Never panics on short input: an empty range writes nothing. A
/// model the actuator refuses (a non-positive inertia, say) writes infinities, so a fit never
/// prefers it.
///
/// Bounded by the data's length: at most [`MAX_TICKS_PER_ROW`] PD ticks per output sample
/// (a time column that jumps would otherwise keep it stepping for ever); the samples it does
/// not reach within them are written as infinities too. The CLI refuses such a recording
/// before (`Recording::check_ticks`).
#[allow(clippy::too_many_arguments)] // one flat call on the fitting hot path
pub fn simulate(
    model: &JointModel,
    rate_hz: f64,
    max_step_s: f64,
    t_s: &[f64],
    setpoints: Setpoints<'_>,
    range: Range<usize>,
    init: InitialState,
    out_q_rad: &mut [f64],
    mut out_tau_nm: Option<&mut [f64]>,
) {
    if range.is_empty() || range.end > t_s.len() || !setpoints.len_ok(t_s.len()) {
        return;
    }
    let n_out = range.len().min(out_q_rad.len());
    let m = model;
    let n_sub = m.substeps(rate_hz, max_step_s);
    let h = 1.0 / (rate_hz * n_sub as f64);
    let Some(mut run) = SegmentRun::start(m, rate_hz, h, &t_s[range], init) else {
        out_q_rad[..n_out].fill(f64::INFINITY);
        return;
    };
    let mut commands = Commands::new(t_s, setpoints);
    out_q_rad[0] = run.y + m.offset_rad;
    let max_steps = (n_out as u64)
        .saturating_mul(MAX_TICKS_PER_ROW)
        .saturating_mul(n_sub as u64);
    while run.next < n_out {
        if run.step >= max_steps {
            out_q_rad[run.next..n_out].fill(f64::INFINITY);
            return;
        }
        // The command reaching the actuator at this PD tick; the joint's PD samples it at the
        // first substep and holds its torque over the tick.
        let command = commands.at(run.time - m.delay_s, m);
        run.pd_tick(
            n_sub,
            &command,
            &mut out_q_rad[..n_out],
            out_tau_nm.as_deref_mut(),
        );
    }
}

/// A recording's setpoints read at the (delayed) times a simulation asks for them.
struct Commands<'a> {
    desired: Cursor<'a>,
    desired_velocity: Option<Cursor<'a>>,
    feed_forward: Option<Cursor<'a>>,
}

impl<'a> Commands<'a> {
    /// Cursors over `setpoints` on the recording's time axis `t_s`.
    fn new(t_s: &'a [f64], setpoints: Setpoints<'a>) -> Self {
        Commands {
            desired: Cursor::new(t_s, setpoints.q_des_rad),
            desired_velocity: setpoints.dq_des_rad_s.map(|x| Cursor::new(t_s, x)),
            feed_forward: setpoints.tau_ff_nm.map(|x| Cursor::new(t_s, x)),
        }
    }

    /// The command at time `at`: the desired angle and velocity interpolated, the
    /// feed-forward torque held, with the PD gains of `m`.
    #[inline]
    fn at(&mut self, at: f64, m: &JointModel) -> ActuatorCommand {
        ActuatorCommand {
            dq_des_rad_s: self.desired_velocity.as_mut().map_or(0.0, |d| d.lerp(at)),
            tau_ff_nm: self.feed_forward.as_mut().map_or(0.0, |f| f.hold(at)),
            ..ActuatorCommand::pd(self.desired.lerp(at), m.kp_nm_per_rad, m.kd_nms_per_rad)
        }
    }
}

/// One segment of [`simulate`] under way: the actuator, the recorded angle trailing it through
/// the backlash, the substep clock and the next output sample.
struct SegmentRun<'a> {
    joint: Joint,
    /// The recorded angle without the offset, rad.
    y: f64,
    /// Half the backlash dead band, rad.
    half_w: f64,
    /// The calibration offset added to every output sample, rad.
    offset_rad: f64,
    /// The segment's sample times, s.
    t: &'a [f64],
    /// The segment's first sample time, s.
    t0: f64,
    /// The substep, s.
    h: f64,
    /// Substeps taken.
    step: u64,
    /// The time after `step` substeps, s.
    time: f64,
    /// The next output sample to write.
    next: usize,
}

impl<'a> SegmentRun<'a> {
    /// The actuator of `m` at the segment's first sample `t[0]` from `init`; `None` when the
    /// actuator refuses the model.
    fn start(
        m: &JointModel,
        rate_hz: f64,
        h: f64,
        t: &'a [f64],
        init: InitialState,
    ) -> Option<Self> {
        let half_w = 0.5 * m.backlash_rad.max(0.0);
        let vlim = m.velocity_limit_rad_s;
        let t0 = t[0];
        let y = init.recorded_q_rad - m.offset_rad;
        let start = JointState {
            q_rad: y + half_w * init.direction.clamp(-1.0, 1.0),
            dq_rad_s: init.dq_rad_s.clamp(-vlim, vlim),
            ..JointState::default()
        };
        let joint = Joint::new(actuator_params(m, rate_hz, h), start).ok()?;
        Some(SegmentRun {
            joint,
            y,
            half_w,
            offset_rad: m.offset_rad,
            t,
            t0,
            h,
            step: 0,
            time: t0,
            next: 1,
        })
    }

    /// One PD tick of `n_sub` substeps under `command`, writing the output samples it passes
    /// (all of `out_q_rad` written: it stops early).
    #[inline]
    fn pd_tick(
        &mut self,
        n_sub: usize,
        command: &ActuatorCommand,
        out_q_rad: &mut [f64],
        mut out_tau_nm: Option<&mut [f64]>,
    ) {
        for _ in 0..n_sub {
            let (y_prev, t_prev) = (self.y, self.time);
            self.joint.step(self.h, command);
            self.follow(self.joint.state().q_rad);
            if self.step == 0
                && let Some(tau) = out_tau_nm.as_deref_mut()
                && !tau.is_empty()
            {
                tau[0] = self.joint.state().tau_cmd_nm;
            }
            self.step += 1;
            self.time = self.t0 + self.step as f64 * self.h;
            self.write_samples(y_prev, t_prev, out_q_rad, out_tau_nm.as_deref_mut());
            if self.next >= out_q_rad.len() {
                break;
            }
        }
    }

    /// The backlash play: the recorded angle moves only once the actuator angle `q` is more
    /// than half the dead band away from it.
    #[inline]
    fn follow(&mut self, q: f64) {
        if q - self.y > self.half_w {
            self.y = q - self.half_w;
        } else if self.y - q > self.half_w {
            self.y = q + self.half_w;
        }
    }

    /// Writes the output samples up to the current time, the recorded angle interpolated
    /// linearly over the last substep (from `y_prev` at `t_prev`), the torque command held.
    #[inline]
    fn write_samples(
        &mut self,
        y_prev: f64,
        t_prev: f64,
        out_q_rad: &mut [f64],
        mut out_tau_nm: Option<&mut [f64]>,
    ) {
        let n_out = out_q_rad.len();
        while self.next < n_out && self.t[self.next] <= self.time {
            let a = (self.t[self.next] - t_prev) / self.h;
            out_q_rad[self.next] = y_prev + a * (self.y - y_prev) + self.offset_rad;
            if let Some(tau) = out_tau_nm.as_deref_mut()
                && self.next < tau.len()
            {
                tau[self.next] = self.joint.state().tau_cmd_nm;
            }
            self.next += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PLANT: &str = r#"
[control]
kp = 30.0
kd = 1.5
rate_hz = 500.0
[joints.l_knee]
inertia = [0.065, 0.075]
damping = 0.1
friction = 0.3
gravity = 0.6
torque_limit = 90
velocity_limit = 15.0
kp = 40.0
q_min = -1.0
q_max = 0.5
"#;

    fn knee() -> JointModel {
        Plant::from_toml_str(PLANT).unwrap().joints[0].nominal_model()
    }

    #[test]
    fn parses_numbers_ranges_and_overrides() {
        let p = Plant::from_toml_str(PLANT).unwrap();
        assert_eq!(p.rate_hz, 500.0);
        let j = &p.joints[0];
        assert_eq!(j.name, "l_knee");
        assert_eq!(
            j.params[&ParamKey::Inertia],
            Spec::Range {
                lo: 0.065,
                hi: 0.075
            }
        );
        let m = j.nominal_model();
        assert!((m.inertia_kgm2 - 0.07).abs() < 1e-12);
        assert_eq!(m.kp_nm_per_rad, 40.0);
        assert_eq!(m.kd_nms_per_rad, 1.5);
        assert_eq!(m.torque_limit_nm, 90.0);
        assert_eq!(m.gain, 1.0);
        assert_eq!(j.ranged(), vec![(ParamKey::Inertia, 0.065, 0.075)]);
        assert_eq!(j.limits_rad, Some((-1.0, 0.5)));
        assert_eq!(j.home_rad, None);
    }

    #[test]
    fn rejects_missing_and_bad_keys_by_name() {
        let no_inertia = PLANT.replace("inertia = [0.065, 0.075]\n", "");
        let e = Plant::from_toml_str(&no_inertia).unwrap_err().to_string();
        assert!(e.contains("joints.l_knee.inertia"), "{e}");
        let bad_range = PLANT.replace("[0.065, 0.075]", "[0.075, 0.065]");
        let e = Plant::from_toml_str(&bad_range).unwrap_err().to_string();
        assert!(e.contains("lo > hi"), "{e}");
        let neg = PLANT.replace("friction = 0.3", "friction = -1.0");
        let e = Plant::from_toml_str(&neg).unwrap_err().to_string();
        assert!(e.contains("joints.l_knee.friction"), "{e}");
        let text = PLANT.replace("damping = 0.1", "damping = \"high\"");
        assert!(Plant::from_toml_str(&text).is_err());
        let no_rate = PLANT.replace("rate_hz = 500.0", "");
        let e = Plant::from_toml_str(&no_rate).unwrap_err().to_string();
        assert!(e.contains("control.rate_hz"), "{e}");
    }

    #[test]
    fn a_tolerance_table_is_read_written_back_and_a_bad_one_named() {
        let text = format!("{PLANT}[tolerance]\ndamping = 0.2\ndelay = 0.005\n");
        let p = Plant::from_toml_str(&text).unwrap();
        assert!(p.ignored_keys.is_empty(), "{:?}", p.ignored_keys);
        assert_eq!(p.tolerance.overrides[&ParamKey::Damping], 0.2);
        let back = Plant::from_toml_str(&p.to_toml_string(30.0, 1.5)).unwrap();
        assert_eq!(back.tolerance, p.tolerance);
        for (bad, key) in [
            ("[tolerance]\nkd = 0.1\n", "tolerance.kd"),
            ("[tolerance]\ndamping = 0\n", "tolerance.damping"),
            ("tolerance = 3\n", "tolerance"),
        ] {
            let text = if bad.starts_with('[') {
                format!("{PLANT}{bad}")
            } else {
                format!("{bad}{PLANT}")
            };
            let e = Plant::from_toml_str(&text).unwrap_err().to_string();
            assert!(e.contains(key), "{bad}: {e}");
        }
    }

    #[test]
    fn servo_effects_default_off_and_are_checked() {
        let m = knee();
        assert_eq!(m.torque_speed_s_per_rad, 0.0);
        assert_eq!(m.stribeck_nm, 0.0);
        assert_eq!(m.saturation_nms_per_rad, 0.0);
        assert_eq!(m.load_friction, 0.0);
        assert_eq!(
            m.stribeck_velocity_rad_s,
            sim::joint::DEFAULT_STRIBECK_VELOCITY_RAD_S
        );
        let text = PLANT.replace(
            "kp = 40.0",
            "kp = 40.0\nstribeck = 0.5\nstribeck_velocity = 0.2\nload_friction = [0.0, 0.1]",
        );
        let p = Plant::from_toml_str(&text).unwrap();
        let m = p.joints[0].nominal_model();
        assert_eq!((m.stribeck_nm, m.stribeck_velocity_rad_s), (0.5, 0.2));
        assert!((m.load_friction - 0.05).abs() < 1e-12);
        let back = Plant::from_toml_str(&p.to_toml_string(30.0, 1.5)).unwrap();
        assert_eq!(back.joints, p.joints);
        for (bad, key) in [
            ("load_friction = 1.0", "joints.l_knee.load_friction"),
            ("stribeck_velocity = 0.0", "joints.l_knee.stribeck_velocity"),
            ("torque_speed = -0.1", "joints.l_knee.torque_speed"),
        ] {
            let text = PLANT.replace("kp = 40.0", &format!("kp = 40.0\n{bad}"));
            let e = Plant::from_toml_str(&text).unwrap_err().to_string();
            assert!(e.contains(key), "{bad}: {e}");
        }
        // The falloff reaches the simulator's joint as a no-load speed.
        let p = actuator_params(&knee().with(ParamKey::TorqueSpeed, 0.1), 500.0, 1e-3);
        assert_eq!(p.no_load_speed_rad_s, 10.0);
        assert!(
            actuator_params(&knee(), 500.0, 1e-3)
                .no_load_speed_rad_s
                .is_infinite()
        );
    }

    #[test]
    fn unknown_keys_are_reported_not_fatal() {
        let p = Plant::from_toml_str(&PLANT.replace("kp = 40.0", "kp = 40.0\ncolour = 3")).unwrap();
        assert_eq!(p.ignored_keys, vec!["joints.l_knee.colour".to_string()]);
    }

    #[test]
    fn toml_round_trip() {
        let p = Plant::from_toml_str(PLANT).unwrap();
        let back = Plant::from_toml_str(&p.to_toml_string(30.0, 1.5)).unwrap();
        assert_eq!(p.joints, back.joints);
    }

    fn sine_input(duration_s: f64, freq_hz: f64) -> (Vec<f64>, Vec<f64>) {
        let n = (duration_s * 200.0) as usize;
        let t: Vec<f64> = (0..n).map(|i| i as f64 / 200.0).collect();
        let q = t
            .iter()
            .map(|&t| 0.3 * (std::f64::consts::TAU * freq_hz * t).sin() * (t / 0.5).min(1.0))
            .collect();
        (t, q)
    }

    fn run(m: &JointModel, step: f64, t: &[f64], qd: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; t.len()];
        let init = InitialState {
            recorded_q_rad: m.offset_rad,
            dq_rad_s: 0.0,
            direction: 0.0,
        };
        simulate(
            m,
            500.0,
            step,
            t,
            Setpoints::position(qd),
            0..t.len(),
            init,
            &mut out,
            None,
        );
        out
    }

    fn rms_diff(a: &[f64], b: &[f64]) -> f64 {
        (a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
    }

    #[test]
    fn integration_converges() {
        let (t, qd) = sine_input(10.0, 2.0);
        let mut m = knee();
        m.friction_nm = 1.5;
        m.backlash_rad = 0.02;
        let coarse = run(&m, DEFAULT_MAX_STEP_S, &t, &qd);
        let fine = run(&m, DEFAULT_MAX_STEP_S / 8.0, &t, &qd);
        let d = rms_diff(&coarse, &fine);
        assert!(d < 2e-5, "step dependence {d} rad");
    }

    #[test]
    fn tracks_a_slow_sine_with_gravity_droop() {
        let (t, qd) = sine_input(6.0, 0.5);
        let m = knee().with(ParamKey::Friction, 0.0);
        let q = run(&m, DEFAULT_MAX_STEP_S, &t, &qd);
        let d = rms_diff(&q[400..], &qd[400..]);
        // Slow tracking: error of the order of gravity/kp, far below the 0.3 rad amplitude.
        assert!(d < 0.03, "{d}");
        assert!(d > 1e-4, "{d}");
    }

    #[test]
    fn offset_shifts_and_delay_lags_the_recording() {
        let (t, qd) = sine_input(6.0, 1.0);
        let base = run(&knee(), DEFAULT_MAX_STEP_S, &t, &qd);
        let shifted = run(
            &knee().with(ParamKey::Offset, 0.05),
            DEFAULT_MAX_STEP_S,
            &t,
            &qd,
        );
        for (a, b) in base.iter().zip(&shifted) {
            assert!((b - a - 0.05).abs() < 1e-9);
        }
        let delayed = run(
            &knee().with(ParamKey::Delay, 0.1),
            DEFAULT_MAX_STEP_S,
            &t,
            &qd,
        );
        // 20 samples = 0.1 s later, the delayed response repeats the undelayed one.
        let d = rms_diff(&delayed[620..1100], &base[600..1080]);
        assert!(d < 2e-3, "{d}");
    }

    #[test]
    fn a_time_jump_ends_the_simulation_within_the_ticks_its_rows_allow() {
        // Without the bound this would step 500 Hz ticks over 1e9 s.
        let t = [0.0, 0.002, 0.004, 1e9];
        let qd = [0.0, 0.1, 0.1, 0.1];
        let mut q = [0.0; 4];
        let init = InitialState {
            recorded_q_rad: 0.0,
            dq_rad_s: 0.0,
            direction: 0.0,
        };
        simulate(
            &knee(),
            500.0,
            5e-4,
            &t,
            Setpoints::position(&qd),
            0..4,
            init,
            &mut q,
            None,
        );
        assert!(q[..3].iter().all(|x| x.is_finite()), "{q:?}");
        assert_eq!(q[3], f64::INFINITY);
    }

    #[test]
    fn torque_and_velocity_limits_bind() {
        let n = 400;
        let t: Vec<f64> = (0..n).map(|i| i as f64 / 200.0).collect();
        let qd: Vec<f64> = t.iter().map(|&t| if t < 0.1 { 0.0 } else { 1.0 }).collect();
        let m = knee().with(ParamKey::TorqueLimit, 2.0);
        let mut q = vec![0.0; n];
        let mut tau = vec![0.0; n];
        let init = InitialState {
            recorded_q_rad: 0.0,
            dq_rad_s: 0.0,
            direction: 0.0,
        };
        simulate(
            &m,
            500.0,
            5e-4,
            &t,
            Setpoints::position(&qd),
            0..n,
            init,
            &mut q,
            Some(&mut tau),
        );
        // kp·1 rad = 40 N·m commanded, 2 N·m applied: the joint accelerates at most 2/J.
        assert!(tau[21] > 35.0);
        let a_max = 2.0 / m.inertia_kgm2;
        let dt: f64 = 0.1;
        assert!(q[40] <= 0.5 * a_max * dt * dt + 1e-3, "{}", q[40]);
        let fast = knee().with(ParamKey::VelocityLimit, 1.0);
        simulate(
            &fast,
            500.0,
            5e-4,
            &t,
            Setpoints::position(&qd),
            0..n,
            init,
            &mut q,
            None,
        );
        for w in q.windows(2) {
            assert!((w[1] - w[0]) * 200.0 <= 1.0 + 1e-9);
        }
    }

    #[test]
    fn backlash_holds_the_recording_at_reversals() {
        let (t, qd) = sine_input(4.0, 1.0);
        let w = 0.04;
        let base = run(&knee(), DEFAULT_MAX_STEP_S, &t, &qd);
        let bl = run(
            &knee().with(ParamKey::Backlash, w),
            DEFAULT_MAX_STEP_S,
            &t,
            &qd,
        );
        let max_dev = base
            .iter()
            .zip(&bl)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(max_dev <= 0.5 * w + 1e-9 && max_dev > 0.4 * w, "{max_dev}");
    }

    /// Drives the simulator's joint the way the gantry simulator does: the command changes
    /// at each PD tick and waits out the actuator's own delay line (`delay_s` = whole ticks),
    /// and the joint is read at the sample times, slicing time however the events fall.
    /// Steps `joint` over the sample times `t`, sliced at PD ticks (every 1/`rate_hz` from
    /// `t[0]`) and samples, with `command(tick_time)` over each tick: the recorded angle at
    /// every sample, the first the joint's start.
    fn drive_ticks(
        joint: &mut Joint,
        rate_hz: f64,
        t: &[f64],
        mut command: impl FnMut(f64) -> ActuatorCommand,
    ) -> Vec<f64> {
        let tick = 1.0 / rate_hz;
        let mut out = vec![joint.state().q_rad];
        let (mut now, mut k) = (t[0], 0u64);
        for &ts in &t[1..] {
            while now < ts - 1e-12 {
                let next_tick = t[0] + (k + 1) as f64 * tick;
                let until = next_tick.min(ts);
                // The command current since the last tick (sent at that tick's time).
                let tick_time = t[0] + k as f64 * tick;
                joint.step(until - now, &command(tick_time));
                now = until;
                if until >= next_tick - 1e-12 {
                    k += 1;
                }
            }
            out.push(joint.state().q_rad);
        }
        out
    }

    fn run_simulator(m: &JointModel, rate_hz: f64, step_s: f64, t: &[f64], qd: &[f64]) -> Vec<f64> {
        let params = JointParams {
            delay_s: m.delay_s,
            ..actuator_params(m, rate_hz, step_s)
        };
        let mut joint = Joint::new(params, JointState::at(qd[0])).unwrap();
        let pd = |x: f64| ActuatorCommand::pd(x, m.kp_nm_per_rad, m.kd_nms_per_rad);
        // Before the recording the desired angle was its first sample (as `simulate` assumes).
        joint.reset(JointState::at(qd[0]), pd(qd[0]));
        let mut interp = Cursor::new(t, qd);
        drive_ticks(&mut joint, rate_hz, t, |tick_time| {
            pd(interp.lerp(tick_time))
        })
    }

    #[test]
    fn is_the_simulators_joint_with_delay_friction_gravity_and_torque_limit() {
        // Sine segments and steps: the steps drive the 6 N·m torque limit, the sines cross
        // zero speed (friction), gravity pulls throughout.
        let (t, mut qd) = sine_input(6.0, 1.5);
        for (i, x) in qd.iter_mut().enumerate() {
            if (400..800).contains(&i) {
                *x = if (i / 100) % 2 == 0 { 0.4 } else { -0.2 };
            }
        }
        let m = knee()
            .with(ParamKey::Friction, 0.8)
            .with(ParamKey::TorqueLimit, 6.0)
            .with(ParamKey::Delay, 0.012); // six PD ticks at 500 Hz
        let rate = 500.0;
        let ours = run(&m, DEFAULT_MAX_STEP_S, &t, &qd);
        // The same step: the same trajectory up to rounding. With two 1 ms substeps per 2 ms
        // tick every 5 ms sample falls on a substep boundary, so the simulator, sliced at
        // ticks and samples, takes exactly the steps `simulate` takes.
        let n_sub = m.substeps(rate, DEFAULT_MAX_STEP_S);
        assert_eq!(n_sub, 2);
        let same = run_simulator(&m, rate, 1.0 / (rate * n_sub as f64), &t, &qd);
        let worst = ours
            .iter()
            .zip(&same)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-9, "same step: {worst} rad apart");
        // The simulator's own fine step (0.1 ms): within integration tolerance (measured
        // 40 µrad RMS; see DEFAULT_MAX_STEP_S), below the finest encoder step the self-check
        // simulates (48 µrad). A finer gap step converges on the simulator.
        let fine = run_simulator(&m, rate, 1e-4, &t, &qd);
        let d = rms_diff(&ours, &fine);
        assert!(d < 6e-5, "simulator at 0.1 ms: {d} rad RMS apart");
        let d = rms_diff(&run(&m, DEFAULT_MAX_STEP_S / 4.0, &t, &qd), &fine);
        assert!(
            d < 6e-6,
            "gap at 0.25 ms vs simulator at 0.1 ms: {d} rad RMS apart"
        );
        // And the comparison has teeth: the torque limit and the delay both matter here.
        let unlimited = run(
            &m.with(ParamKey::TorqueLimit, 90.0),
            DEFAULT_MAX_STEP_S,
            &t,
            &qd,
        );
        let undelayed = run(&m.with(ParamKey::Delay, 0.0), DEFAULT_MAX_STEP_S, &t, &qd);
        assert!(rms_diff(&ours, &unlimited) > 1e-3);
        assert!(rms_diff(&ours, &undelayed) > 1e-3);
    }

    /// The simulator's joint driven tick by tick with a full MIT command: `q_des` and `dq_des`
    /// interpolated, `τ_ff` held from its sample, all at the tick's time less `d` (found here
    /// with a search of its own, not `simulate`'s cursors).
    fn run_simulator_mit(
        m: &JointModel,
        rate_hz: f64,
        step_s: f64,
        t: &[f64],
        sp: Setpoints<'_>,
    ) -> Vec<f64> {
        let mut joint = Joint::new(
            actuator_params(m, rate_hz, step_s),
            JointState::at(sp.q_des_rad[0]),
        )
        .unwrap();
        let lerp = |x: &[f64], at: f64| {
            let i = t.partition_point(|&ts| ts <= at).clamp(1, t.len() - 1);
            let a = ((at - t[i - 1]) / (t[i] - t[i - 1])).clamp(0.0, 1.0);
            x[i - 1] + a * (x[i] - x[i - 1])
        };
        let hold = |x: &[f64], at: f64| x[t.partition_point(|&ts| ts <= at).saturating_sub(1)];
        let command = |at: f64| ActuatorCommand {
            dq_des_rad_s: sp.dq_des_rad_s.map_or(0.0, |x| lerp(x, at)),
            tau_ff_nm: sp.tau_ff_nm.map_or(0.0, |x| hold(x, at)),
            ..ActuatorCommand::pd(lerp(sp.q_des_rad, at), m.kp_nm_per_rad, m.kd_nms_per_rad)
        };
        drive_ticks(&mut joint, rate_hz, t, |tick_time| {
            command(tick_time - m.delay_s)
        })
    }

    #[test]
    fn an_mit_command_is_the_simulators_impedance_law_with_velocity_and_feed_forward() {
        // A tracked sine with its velocity and a feed-forward torque that steps every 50 ms,
        // delayed by 3.3 ms (never on a sample boundary at these rates), through friction,
        // gravity and the torque limit.
        let (t, qd) = sine_input(4.0, 1.0);
        let dqd = crate::data::smoothed_derivative(&t, &qd);
        let ff: Vec<f64> = (0..t.len())
            .map(|i| if (i / 10) % 3 == 0 { 2.5 } else { -1.0 })
            .collect();
        let m = knee()
            .with(ParamKey::Friction, 0.5)
            .with(ParamKey::TorqueLimit, 8.0)
            .with(ParamKey::Delay, 0.0033);
        let sp = Setpoints {
            q_des_rad: &qd,
            dq_des_rad_s: Some(&dqd),
            tau_ff_nm: Some(&ff),
        };
        let sim = |m: &JointModel, sp: Setpoints<'_>| {
            let mut out = vec![0.0; t.len()];
            let init = InitialState {
                recorded_q_rad: qd[0],
                dq_rad_s: 0.0,
                direction: 0.0,
            };
            simulate(
                m,
                500.0,
                DEFAULT_MAX_STEP_S,
                &t,
                sp,
                0..t.len(),
                init,
                &mut out,
                None,
            );
            out
        };
        let ours = sim(&m, sp);
        assert_eq!(m.substeps(500.0, DEFAULT_MAX_STEP_S), 2);
        let reference = run_simulator_mit(&m, 500.0, 1e-3, &t, sp);
        let worst = ours
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-9, "same step: {worst} rad apart");
        // Each field matters here, and a drive on torque alone (kp = kd = 0) follows it.
        let position_only = sim(&m, Setpoints::position(&qd));
        let no_ff = sim(
            &m,
            Setpoints {
                tau_ff_nm: None,
                ..sp
            },
        );
        let no_dq = sim(
            &m,
            Setpoints {
                dq_des_rad_s: None,
                ..sp
            },
        );
        for (what, other) in [
            ("position only", &position_only),
            ("no feed-forward", &no_ff),
            ("no dq_des", &no_dq),
        ] {
            assert!(
                rms_diff(&ours, other) > 1e-3,
                "{what}: {} rad",
                rms_diff(&ours, other)
            );
        }
        let torque_only = m.with(ParamKey::Kp, 0.0).with(ParamKey::Kd, 0.0);
        let driven = sim(&torque_only, sp);
        let reference = run_simulator_mit(&torque_only, 500.0, 1e-3, &t, sp);
        let worst = driven
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-9, "torque only: {worst} rad apart");
        assert!(rms_diff(&driven, &sim(&torque_only, Setpoints::position(&qd))) > 1e-2);
    }
}
