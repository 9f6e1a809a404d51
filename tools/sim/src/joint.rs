//! One actuator driving one joint: the plant shared by the gantry simulator and the
//! sim-to-real gap tool.
//!
//! Per joint, integrated in substeps of at most [`JointParams::max_step_s`]:
//!
//! ```text
//! (J + J_load)·q̈ = τ_act − b·q̇ − f(q̇, τ_act)·tanh(q̇ / 0.05) − m_gl·sin(q) + τ_load
//! f      = f_c + f_s·exp(−(q̇ / v_s)²) + μ·|τ_act|          (Coulomb, Stribeck, load)
//! τ_act  = speed_limit(sat(g·τ_cmd, −τ_lim − k_e·q̇, τ_lim − k_e·q̇), q̇)
//! τ_cmd  = kp·(q_des − q) + kd·(dq_des − q̇) + τ_ff     (impedance mode)
//!        = −kd·q̇                                        (damping mode)
//!        = 0                                             (off)
//! ```
//!
//! `τ_cmd` is computed by the actuator's own PD loop at [`JointParams::pd_rate_hz`] from the
//! command it received [`JointParams::delay_s`] earlier (a ring buffer of commands, one slot per
//! PD tick), and held between ticks, as the motor firmware does. `speed_limit` lets the full
//! torque limit act up to [`JointParams::full_torque_speed_rad_s`] and falls linearly to zero
//! torque at [`JointParams::no_load_speed_rad_s`] while motoring (torque and speed of the same
//! sign); braking torque is never limited by speed. The velocity is finally clamped to
//! [`JointParams::velocity_limit_rad_s`].
//!
//! Three effects real servos show are off by default: static friction above Coulomb that
//! falls off with speed ([`JointParams::stribeck_nm`] over
//! [`JointParams::stribeck_velocity_rad_s`]), friction that grows with the transmitted torque
//! (a gearbox's, [`JointParams::load_friction`]), and a supply that bounds the torque by
//! voltage rather than current ([`JointParams::back_emf_nms_per_rad`]: the reachable band
//! `[−τ_lim, τ_lim]` shifts by `−k_e·q̇`, so motoring torque falls with speed while braking
//! torque grows).
//!
//! The integrator is the linearised trapezoidal rule in the velocity terms (A-stable for the
//! stiff smoothed friction near zero speed), second order, with gravity at the mid-point.
//!
//! With `no_load_speed_rad_s = inf`, `delay_s = d`, `pd_rate_hz = rate_hz` and a command whose
//! `dq_des` and `τ_ff` are zero, this is exactly the plant of the gap-diagnosis tool
//! (`tools/gap`, its README's plant table).

use serde::{Deserialize, Serialize};

/// Width of the `tanh` smoothing of Coulomb friction, rad/s (fixed by the model definition).
pub const FRICTION_SMOOTHING_RAD_S: f64 = 0.05;

/// Every parameter of one actuator and its joint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointParams {
    /// J: reflected rotor inertia (armature) plus whatever link inertia the caller does not
    /// pass as a load, kg·m².
    pub armature_kgm2: f64,
    /// b: viscous damping, N·m·s/rad.
    pub damping_nms_per_rad: f64,
    /// f_c: Coulomb friction, N·m (smoothed with `tanh(q̇ / 0.05)`).
    pub friction_nm: f64,
    /// m_gl: gravity torque amplitude of a single pendulum joint, `−m_gl·sin(q)`, N·m. Zero when
    /// the caller passes gravity as a load (the gantry robot does).
    #[serde(default)]
    pub gravity_nm: f64,
    /// τ_lim: peak torque, N·m.
    pub torque_limit_nm: f64,
    /// Speed up to which the full torque limit is available while motoring, rad/s.
    #[serde(default)]
    pub full_torque_speed_rad_s: f64,
    /// Speed at which the available motoring torque has fallen to zero, rad/s (`inf`: no
    /// falloff).
    pub no_load_speed_rad_s: f64,
    /// Hard clamp on |q̇|, rad/s.
    pub velocity_limit_rad_s: f64,
    /// g: torque actually produced per N·m commanded.
    #[serde(default = "one")]
    pub torque_gain: f64,
    /// Delay between a command reaching the actuator and its PD using it, s.
    pub delay_s: f64,
    /// Rate of the actuator's own PD loop, Hz.
    pub pd_rate_hz: f64,
    /// f_s: static friction above Coulomb at standstill, N·m (Stribeck).
    #[serde(default)]
    pub stribeck_nm: f64,
    /// v_s: speed over which the Stribeck friction falls off, rad/s.
    #[serde(default = "default_stribeck_velocity")]
    pub stribeck_velocity_rad_s: f64,
    /// μ: friction per N·m of actuator torque (load-dependent friction of a gearbox), < 1.
    #[serde(default)]
    pub load_friction: f64,
    /// k_e: with it the torque limit is the supply's stall torque and the reachable torques
    /// are `[−τ_lim − k_e·q̇, τ_lim − k_e·q̇]` (a drive whose supply voltage, not a current
    /// limit, bounds the torque), N·m·s/rad; 0: a symmetric current limit.
    #[serde(default)]
    pub back_emf_nms_per_rad: f64,
    /// Largest integration step, s.
    #[serde(default = "default_max_step")]
    pub max_step_s: f64,
}

/// One joint's `[joints.<name>]` table: any [`JointParams`] key, replacing the `[actuator]`
/// value for that joint only, and the encoder's calibration offset. What `apf gap export`
/// writes for the joints a diagnosis found different.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointOverride {
    /// [`JointParams::armature_kgm2`].
    pub armature_kgm2: Option<f64>,
    /// [`JointParams::damping_nms_per_rad`].
    pub damping_nms_per_rad: Option<f64>,
    /// [`JointParams::friction_nm`].
    pub friction_nm: Option<f64>,
    /// [`JointParams::gravity_nm`].
    pub gravity_nm: Option<f64>,
    /// [`JointParams::torque_limit_nm`].
    pub torque_limit_nm: Option<f64>,
    /// [`JointParams::full_torque_speed_rad_s`].
    pub full_torque_speed_rad_s: Option<f64>,
    /// [`JointParams::no_load_speed_rad_s`].
    pub no_load_speed_rad_s: Option<f64>,
    /// [`JointParams::velocity_limit_rad_s`].
    pub velocity_limit_rad_s: Option<f64>,
    /// [`JointParams::torque_gain`].
    pub torque_gain: Option<f64>,
    /// [`JointParams::delay_s`].
    pub delay_s: Option<f64>,
    /// [`JointParams::pd_rate_hz`].
    pub pd_rate_hz: Option<f64>,
    /// [`JointParams::stribeck_nm`].
    pub stribeck_nm: Option<f64>,
    /// [`JointParams::stribeck_velocity_rad_s`].
    pub stribeck_velocity_rad_s: Option<f64>,
    /// [`JointParams::load_friction`].
    pub load_friction: Option<f64>,
    /// [`JointParams::back_emf_nms_per_rad`].
    pub back_emf_nms_per_rad: Option<f64>,
    /// [`JointParams::max_step_s`].
    pub max_step_s: Option<f64>,
    /// What the joint's encoder reads above the joint angle, rad (a calibration offset: the
    /// motor regulates the true angle, the feedback the host gets is offset). Default 0.
    pub offset_rad: Option<f64>,
}

impl JointOverride {
    /// `base` with this table's keys replaced.
    pub fn apply(&self, base: JointParams) -> JointParams {
        let pick = |o: Option<f64>, v: f64| o.unwrap_or(v);
        JointParams {
            armature_kgm2: pick(self.armature_kgm2, base.armature_kgm2),
            damping_nms_per_rad: pick(self.damping_nms_per_rad, base.damping_nms_per_rad),
            friction_nm: pick(self.friction_nm, base.friction_nm),
            gravity_nm: pick(self.gravity_nm, base.gravity_nm),
            torque_limit_nm: pick(self.torque_limit_nm, base.torque_limit_nm),
            full_torque_speed_rad_s: pick(
                self.full_torque_speed_rad_s,
                base.full_torque_speed_rad_s,
            ),
            no_load_speed_rad_s: pick(self.no_load_speed_rad_s, base.no_load_speed_rad_s),
            velocity_limit_rad_s: pick(self.velocity_limit_rad_s, base.velocity_limit_rad_s),
            torque_gain: pick(self.torque_gain, base.torque_gain),
            delay_s: pick(self.delay_s, base.delay_s),
            pd_rate_hz: pick(self.pd_rate_hz, base.pd_rate_hz),
            stribeck_nm: pick(self.stribeck_nm, base.stribeck_nm),
            stribeck_velocity_rad_s: pick(
                self.stribeck_velocity_rad_s,
                base.stribeck_velocity_rad_s,
            ),
            load_friction: pick(self.load_friction, base.load_friction),
            back_emf_nms_per_rad: pick(self.back_emf_nms_per_rad, base.back_emf_nms_per_rad),
            max_step_s: pick(self.max_step_s, base.max_step_s),
        }
    }

    /// The encoder offset, rad (0 unless given).
    pub fn offset(&self) -> f64 {
        self.offset_rad.unwrap_or(0.0)
    }
}

fn one() -> f64 {
    1.0
}

fn default_max_step() -> f64 {
    1e-4
}

/// The Stribeck velocity unless given, rad/s.
pub const DEFAULT_STRIBECK_VELOCITY_RAD_S: f64 = 0.1;

fn default_stribeck_velocity() -> f64 {
    DEFAULT_STRIBECK_VELOCITY_RAD_S
}

impl JointParams {
    /// The EC-A8112-P1-18 as aligned in the Agile-PF paper (Table 2: 90 N·m, 15 rad/s; Table
    /// 3: armature, damping and friction at the middle of their randomisation ranges), with a
    /// 1 ms command delay and a 10 kHz PD loop.
    pub const EC_A8112: JointParams = JointParams {
        armature_kgm2: 0.07,
        damping_nms_per_rad: 0.1,
        friction_nm: 0.02,
        gravity_nm: 0.0,
        torque_limit_nm: 90.0,
        full_torque_speed_rad_s: 0.0,
        no_load_speed_rad_s: 15.0,
        velocity_limit_rad_s: 15.0,
        torque_gain: 1.0,
        delay_s: 0.001,
        pd_rate_hz: 10_000.0,
        max_step_s: 1e-4,
        stribeck_nm: 0.0,
        stribeck_velocity_rad_s: DEFAULT_STRIBECK_VELOCITY_RAD_S,
        load_friction: 0.0,
        back_emf_nms_per_rad: 0.0,
    };

    /// Checks every value; the error names the offending key.
    pub fn validate(&self) -> Result<(), JointParamsError> {
        let positive = [
            ("armature_kgm2", self.armature_kgm2),
            ("torque_limit_nm", self.torque_limit_nm),
            ("no_load_speed_rad_s", self.no_load_speed_rad_s),
            ("velocity_limit_rad_s", self.velocity_limit_rad_s),
            ("torque_gain", self.torque_gain),
            ("pd_rate_hz", self.pd_rate_hz),
            ("max_step_s", self.max_step_s),
            ("stribeck_velocity_rad_s", self.stribeck_velocity_rad_s),
        ];
        for (key, v) in positive {
            if v.is_nan() || v <= 0.0 {
                return Err(JointParamsError {
                    key,
                    why: "must be > 0",
                });
            }
        }
        let non_negative = [
            ("damping_nms_per_rad", self.damping_nms_per_rad),
            ("friction_nm", self.friction_nm),
            ("gravity_nm", self.gravity_nm),
            ("full_torque_speed_rad_s", self.full_torque_speed_rad_s),
            ("delay_s", self.delay_s),
            ("stribeck_nm", self.stribeck_nm),
            ("load_friction", self.load_friction),
            ("back_emf_nms_per_rad", self.back_emf_nms_per_rad),
        ];
        for (key, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(JointParamsError {
                    key,
                    why: "must be finite and >= 0",
                });
            }
        }
        // Only the no-load speed may be infinite (no falloff).
        for (key, v) in positive {
            if key != "no_load_speed_rad_s" && !v.is_finite() {
                return Err(JointParamsError {
                    key,
                    why: "must be finite",
                });
            }
        }
        if self.load_friction >= 1.0 {
            return Err(JointParamsError {
                key: "load_friction",
                why: "must be below 1 (friction would exceed the torque that causes it)",
            });
        }
        if self.full_torque_speed_rad_s >= self.no_load_speed_rad_s {
            return Err(JointParamsError {
                key: "full_torque_speed_rad_s",
                why: "must be below no_load_speed_rad_s",
            });
        }
        if self.delay_s * self.pd_rate_hz > 1e6 {
            return Err(JointParamsError {
                key: "delay_s",
                why: "longer than a million PD ticks",
            });
        }
        Ok(())
    }

    /// Motoring torque available at speed `|dq|`, N·m.
    pub fn available_torque_nm(&self, dq_rad_s: f64) -> f64 {
        let w = dq_rad_s.abs();
        if w <= self.full_torque_speed_rad_s {
            return self.torque_limit_nm;
        }
        if self.no_load_speed_rad_s.is_infinite() {
            return self.torque_limit_nm;
        }
        let span = self.no_load_speed_rad_s - self.full_torque_speed_rad_s;
        self.torque_limit_nm * ((self.no_load_speed_rad_s - w) / span).clamp(0.0, 1.0)
    }

    /// The torque the motor produces for a PD output `tau_cmd_nm` at speed `dq_rad_s`: torque
    /// gain, peak-torque clamp (shifted by the back-EMF when the supply bounds it), and the
    /// torque-speed falloff while motoring. Friction, damping and armature are not in it (the
    /// joint, or another physics engine, adds those).
    pub fn motor_torque_nm(&self, tau_cmd_nm: f64, dq_rad_s: f64) -> f64 {
        let shift = self.back_emf_nms_per_rad * dq_rad_s;
        let mut tau = (self.torque_gain * tau_cmd_nm)
            .clamp(-self.torque_limit_nm - shift, self.torque_limit_nm - shift);
        if tau * dq_rad_s > 0.0 {
            let avail = self.available_torque_nm(dq_rad_s);
            tau = tau.clamp(-avail, avail);
        }
        tau
    }

    /// Friction magnitude at speed `dq_rad_s` with actuator torque `tau_nm`, N·m (multiplied by
    /// `tanh(q̇ / 0.05)` in the joint's equation): Coulomb, Stribeck and load-dependent.
    pub fn friction_at(&self, dq_rad_s: f64, tau_nm: f64) -> f64 {
        let mut f = self.friction_nm + self.load_friction * tau_nm.abs();
        if self.stribeck_nm > 0.0 {
            let x = dq_rad_s / self.stribeck_velocity_rad_s;
            f += self.stribeck_nm * (-x * x).exp();
        }
        f
    }

    /// Commanded delay in whole PD ticks.
    pub fn delay_ticks(&self) -> usize {
        (self.delay_s * self.pd_rate_hz).round() as usize
    }
}

impl Default for JointParams {
    fn default() -> Self {
        JointParams::EC_A8112
    }
}

/// A [`JointParams`] value out of range.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("joint parameter `{key}` {why}")]
pub struct JointParamsError {
    /// The key, as written in TOML.
    pub key: &'static str,
    /// What is wrong.
    pub why: &'static str,
}

/// What the actuator does with its command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActuatorMode {
    /// No torque.
    #[default]
    Off,
    /// `τ = −kd·q̇`.
    Damping,
    /// `τ = kp·(q_des − q) + kd·(dq_des − q̇) + τ_ff`.
    Impedance,
}

impl ActuatorMode {
    /// Numeric code (ground truth messages).
    pub fn code(self) -> u32 {
        match self {
            ActuatorMode::Off => 0,
            ActuatorMode::Damping => 1,
            ActuatorMode::Impedance => 2,
        }
    }
}

/// The command an actuator runs its PD on.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ActuatorCommand {
    /// What to do.
    pub mode: ActuatorMode,
    /// Desired position, rad.
    pub q_des_rad: f64,
    /// Desired velocity, rad/s.
    pub dq_des_rad_s: f64,
    /// Stiffness, N·m/rad.
    pub kp_nm_per_rad: f64,
    /// Damping, N·m·s/rad.
    pub kd_nms_per_rad: f64,
    /// Feed-forward torque, N·m.
    pub tau_ff_nm: f64,
}

impl ActuatorCommand {
    /// Impedance control to `q_des_rad` with gains `kp`, `kd`.
    pub fn pd(q_des_rad: f64, kp_nm_per_rad: f64, kd_nms_per_rad: f64) -> Self {
        ActuatorCommand {
            mode: ActuatorMode::Impedance,
            q_des_rad,
            kp_nm_per_rad,
            kd_nms_per_rad,
            ..Default::default()
        }
    }

    /// Pure damping.
    pub fn damping(kd_nms_per_rad: f64) -> Self {
        ActuatorCommand {
            mode: ActuatorMode::Damping,
            kd_nms_per_rad,
            ..Default::default()
        }
    }

    /// A constant torque (impedance mode with zero gains).
    pub fn torque(tau_ff_nm: f64) -> Self {
        ActuatorCommand {
            mode: ActuatorMode::Impedance,
            tau_ff_nm,
            ..Default::default()
        }
    }

    /// The PD torque for a joint at `q`, `dq`. Non-finite inputs give no torque.
    pub fn pd_torque_nm(&self, q_rad: f64, dq_rad_s: f64) -> f64 {
        let tau = match self.mode {
            ActuatorMode::Off => 0.0,
            ActuatorMode::Damping => -self.kd_nms_per_rad * dq_rad_s,
            ActuatorMode::Impedance => {
                self.kp_nm_per_rad * (self.q_des_rad - q_rad)
                    + self.kd_nms_per_rad * (self.dq_des_rad_s - dq_rad_s)
                    + self.tau_ff_nm
            }
        };
        if tau.is_finite() { tau } else { 0.0 }
    }
}

/// What the rest of the mechanism adds to a joint during one step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointLoad {
    /// Inertia added to the armature (the links the joint moves), kg·m².
    pub inertia_kgm2: f64,
    /// Torque added (gravity, coupling, end stops), N·m.
    pub torque_nm: f64,
}

/// Kinematic and torque state of a joint.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointState {
    /// Position, rad.
    pub q_rad: f64,
    /// Velocity, rad/s.
    pub dq_rad_s: f64,
    /// Acceleration over the last substep, rad/s².
    pub ddq_rad_s2: f64,
    /// Torque the actuator produced in the last substep (after limits), N·m.
    pub tau_nm: f64,
    /// The PD output held since the last PD tick (before limits), N·m.
    pub tau_cmd_nm: f64,
}

impl JointState {
    /// At rest at `q_rad`.
    pub fn at(q_rad: f64) -> Self {
        JointState {
            q_rad,
            ..Default::default()
        }
    }
}

/// Commands waiting out the actuator's delay: one slot per PD tick. Public so other physics
/// backends (tools/sim_mujoco) delay commands exactly as [`Joint`] does.
#[derive(Debug, Clone)]
pub struct DelayLine {
    slots: Vec<ActuatorCommand>,
    next: usize,
}

impl DelayLine {
    /// A line `ticks` PD ticks long, every slot holding `initial`.
    pub fn new(ticks: usize, initial: ActuatorCommand) -> Self {
        DelayLine {
            slots: vec![initial; ticks + 1],
            next: 0,
        }
    }

    /// Stores `cmd` and returns the command stored `ticks` pushes ago.
    pub fn push_pop(&mut self, cmd: ActuatorCommand) -> ActuatorCommand {
        self.slots[self.next] = cmd;
        self.next = (self.next + 1) % self.slots.len();
        self.slots[self.next]
    }

    /// Every slot set to `cmd` (as if it had been sent long ago).
    pub fn fill(&mut self, cmd: ActuatorCommand) {
        self.slots.fill(cmd);
    }
}

/// One actuated joint, stepped in time.
///
/// ```
/// use sim::joint::{ActuatorCommand, Joint, JointParams, JointState};
///
/// let mut j = Joint::new(JointParams::EC_A8112, JointState::at(0.0)).unwrap();
/// for _ in 0..1000 {
///     j.step(0.001, &ActuatorCommand::pd(0.3, 30.0, 1.5));
/// }
/// assert!((j.state().q_rad - 0.3).abs() < 1e-3);
/// ```
#[derive(Debug, Clone)]
pub struct Joint {
    params: JointParams,
    state: JointState,
    delay: DelayLine,
    pd_period_s: f64,
    until_pd_s: f64,
    applied: ActuatorCommand,
    time_s: f64,
}

/// Slack when comparing accumulated times, s.
const TIME_EPS_S: f64 = 1e-12;

impl Joint {
    /// A joint in `state`, its actuator off, the first PD tick due at once.
    pub fn new(params: JointParams, state: JointState) -> Result<Joint, JointParamsError> {
        params.validate()?;
        Ok(Joint {
            params,
            state,
            delay: DelayLine::new(params.delay_ticks(), ActuatorCommand::default()),
            pd_period_s: 1.0 / params.pd_rate_hz,
            until_pd_s: 0.0,
            applied: ActuatorCommand::default(),
            time_s: 0.0,
        })
    }

    /// The parameters.
    pub fn params(&self) -> &JointParams {
        &self.params
    }

    /// The current state.
    pub fn state(&self) -> JointState {
        self.state
    }

    /// The command the PD used at its last tick (the delayed one).
    pub fn applied_command(&self) -> ActuatorCommand {
        self.applied
    }

    /// Time stepped so far, s.
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// Restarts in `state` with `command` already waiting out the whole delay (as if it had
    /// been sent long ago), the next PD tick due at once.
    pub fn reset(&mut self, state: JointState, command: ActuatorCommand) {
        self.state = state;
        self.delay.fill(command);
        self.applied = command;
        self.until_pd_s = 0.0;
        self.time_s = 0.0;
    }

    /// Advances `dt_s` with `command` arriving at the actuator now, no load.
    pub fn step(&mut self, dt_s: f64, command: &ActuatorCommand) {
        self.step_with_load(dt_s, command, &JointLoad::default());
    }

    /// Advances `dt_s` with `command` arriving now and `load` constant over the step.
    pub fn step_with_load(&mut self, dt_s: f64, command: &ActuatorCommand, load: &JointLoad) {
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return;
        }
        let mut remaining = dt_s;
        while remaining > TIME_EPS_S {
            if self.until_pd_s <= TIME_EPS_S {
                self.pd_tick(command);
                self.until_pd_s += self.pd_period_s;
            }
            let h = remaining.min(self.until_pd_s).min(self.params.max_step_s);
            self.integrate(h, load);
            remaining -= h;
            self.until_pd_s -= h;
            self.time_s += h;
        }
    }

    fn pd_tick(&mut self, command: &ActuatorCommand) {
        self.applied = self.delay.push_pop(*command);
        self.state.tau_cmd_nm = self
            .applied
            .pd_torque_nm(self.state.q_rad, self.state.dq_rad_s);
    }

    fn integrate(&mut self, h: f64, load: &JointLoad) {
        let p = &self.params;
        let s = &mut self.state;
        let inertia = p.armature_kgm2 + load.inertia_kgm2.max(0.0);
        let v = s.dq_rad_s;
        let tau = p.motor_torque_nm(s.tau_cmd_nm, v);
        let load_torque = if load.torque_nm.is_finite() {
            load.torque_nm
        } else {
            0.0
        };
        let eps = FRICTION_SMOOTHING_RAD_S;
        let th = (v / eps).tanh();
        let friction = p.friction_at(v, tau);
        let force = tau - p.damping_nms_per_rad * v - friction * th + load_torque
            - p.gravity_nm * (s.q_rad + 0.5 * h * v).sin();
        // The Stribeck term's own slope is left out: it is negative and would weaken the
        // implicit denominator; the smoothing's slope dominates near zero speed.
        let dfdv = p.damping_nms_per_rad + friction * (1.0 - th * th) / eps;
        let v_new = (v + h * force / (inertia + 0.5 * h * dfdv))
            .clamp(-p.velocity_limit_rad_s, p.velocity_limit_rad_s);
        s.q_rad += 0.5 * h * (v + v_new);
        s.ddq_rad_s2 = (v_new - v) / h;
        s.dq_rad_s = v_new;
        s.tau_nm = tau;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn ideal() -> JointParams {
        JointParams {
            armature_kgm2: 0.08,
            damping_nms_per_rad: 0.0,
            friction_nm: 0.0,
            gravity_nm: 0.0,
            torque_limit_nm: 1e6,
            full_torque_speed_rad_s: 0.0,
            no_load_speed_rad_s: f64::INFINITY,
            velocity_limit_rad_s: 1e6,
            torque_gain: 1.0,
            delay_s: 0.0,
            pd_rate_hz: 100_000.0,
            max_step_s: 1e-5,
            ..JointParams::EC_A8112
        }
    }

    fn run(j: &mut Joint, seconds: f64, dt: f64, cmd: &ActuatorCommand) {
        let n = (seconds / dt).round() as usize;
        for _ in 0..n {
            j.step(dt, cmd);
        }
    }

    #[test]
    fn a_pd_step_on_a_pure_inertia_follows_the_second_order_solution() {
        // J q'' = kp (1 - q) - kd q': ω_n = √(kp/J), ζ = kd / (2 √(kp J)).
        let p = ideal();
        let (kp, kd) = (20.0, 0.4);
        let mut j = Joint::new(p, JointState::at(0.0)).unwrap();
        let wn = (kp / p.armature_kgm2).sqrt();
        let zeta = kd / (2.0 * (kp * p.armature_kgm2).sqrt());
        let wd = wn * (1.0 - zeta * zeta).sqrt();
        let mut worst: f64 = 0.0;
        for k in 1..=500 {
            j.step(0.001, &ActuatorCommand::pd(1.0, kp, kd));
            let t = k as f64 * 0.001;
            let exact =
                1.0 - (-zeta * wn * t).exp() * ((wd * t).cos() + zeta * wn / wd * (wd * t).sin());
            worst = worst.max((j.state().q_rad - exact).abs());
        }
        // The 100 kHz held PD is a 5 µs effective lag: well below a milliradian.
        assert!(worst < 1e-3, "worst error {worst}");
    }

    #[test]
    fn a_held_pd_at_its_own_rate_keeps_its_torque_between_ticks() {
        let p = JointParams {
            pd_rate_hz: 500.0,
            ..ideal()
        };
        let mut j = Joint::new(p, JointState::at(0.0)).unwrap();
        let cmd = ActuatorCommand::pd(1.0, 20.0, 0.5);
        let mut taus = Vec::new();
        for _ in 0..40 {
            j.step(0.0001, &cmd);
            taus.push(j.state().tau_cmd_nm);
        }
        // 20 substeps per 2 ms PD period: the torque changes only at ticks.
        for (k, w) in taus.windows(2).enumerate() {
            if (k + 1) % 20 != 0 {
                assert_eq!(w[0], w[1], "torque changed between ticks at substep {k}");
            }
        }
        assert_ne!(taus[19], taus[20], "a new PD tick must update the torque");
        assert_eq!(taus[0], 20.0);
    }

    #[test]
    fn the_command_delay_holds_the_old_command_for_exactly_the_delay() {
        let p = JointParams {
            delay_s: 0.005,
            pd_rate_hz: 10_000.0,
            ..ideal()
        };
        let mut j = Joint::new(p, JointState::at(0.0)).unwrap();
        let cmd = ActuatorCommand::pd(1.0, 20.0, 0.5);
        run(&mut j, 0.0049, 0.0001, &cmd);
        assert_eq!(j.state().q_rad, 0.0, "moved before the delay elapsed");
        assert_eq!(j.applied_command().mode, ActuatorMode::Off);
        run(&mut j, 0.0003, 0.0001, &cmd);
        assert!(j.state().q_rad > 0.0, "did not move after the delay");
        assert_eq!(j.applied_command(), cmd);
    }

    #[test]
    fn torque_saturates_at_the_limit() {
        let p = JointParams {
            torque_limit_nm: 90.0,
            ..ideal()
        };
        let mut j = Joint::new(p, JointState::at(0.0)).unwrap();
        // One PD period (10 µs at 100 kHz): exactly one PD tick, taken at q = 0.
        j.step(1e-5, &ActuatorCommand::pd(10.0, 500.0, 0.0));
        let s = j.state();
        assert_eq!(s.tau_cmd_nm, 5000.0);
        assert_eq!(s.tau_nm, 90.0);
        assert!(
            (s.ddq_rad_s2 - 90.0 / 0.08).abs() < 1e-6,
            "{}",
            s.ddq_rad_s2
        );
    }

    #[test]
    fn motoring_torque_falls_linearly_to_zero_at_the_no_load_speed() {
        let p = JointParams {
            torque_limit_nm: 90.0,
            full_torque_speed_rad_s: 5.0,
            no_load_speed_rad_s: 15.0,
            ..ideal()
        };
        assert_eq!(p.available_torque_nm(3.0), 90.0);
        assert!((p.available_torque_nm(10.0) - 45.0).abs() < 1e-12);
        assert!((p.available_torque_nm(-12.5) - 22.5).abs() < 1e-12);
        assert_eq!(p.available_torque_nm(16.0), 0.0);
        // Braking at speed is not limited by the curve.
        let mut j = Joint::new(p, JointState::at(0.0)).unwrap();
        j.reset(
            JointState {
                dq_rad_s: 12.0,
                ..Default::default()
            },
            ActuatorCommand::torque(-90.0),
        );
        j.step(0.0001, &ActuatorCommand::torque(-90.0));
        assert_eq!(j.state().tau_nm, -90.0);
    }

    #[test]
    fn full_torque_reaches_the_speed_where_the_curve_meets_the_damping() {
        // τ_avail(v) = b v  ⇒  90 (15 − v) / 15 = 0.5 v  ⇒  v = 1350 / 97.5.
        let p = JointParams {
            damping_nms_per_rad: 0.5,
            torque_limit_nm: 90.0,
            no_load_speed_rad_s: 15.0,
            velocity_limit_rad_s: 15.0,
            pd_rate_hz: 10_000.0,
            max_step_s: 1e-4,
            ..ideal()
        };
        let mut j = Joint::new(p, JointState::at(0.0)).unwrap();
        run(&mut j, 1.0, 0.001, &ActuatorCommand::torque(500.0));
        let v = j.state().dq_rad_s;
        let expected = 1350.0 / 97.5;
        assert!(
            (v - expected).abs() < 0.01,
            "terminal speed {v}, expected {expected}"
        );
        assert!(v < 15.0);
    }

    #[test]
    fn the_velocity_clamp_holds_against_any_torque() {
        let p = JointParams {
            velocity_limit_rad_s: 15.0,
            ..ideal()
        };
        let mut j = Joint::new(p, JointState::at(0.0)).unwrap();
        run(&mut j, 0.2, 0.001, &ActuatorCommand::torque(1000.0));
        assert_eq!(j.state().dq_rad_s, 15.0);
    }

    #[test]
    fn smoothed_coulomb_friction_gives_the_tanh_creep_speed() {
        // τ = f_c tanh(v / ε)  ⇒  v = ε atanh(τ / f_c).
        let p = JointParams {
            friction_nm: 0.4,
            armature_kgm2: 0.07,
            pd_rate_hz: 10_000.0,
            max_step_s: 1e-4,
            ..ideal()
        };
        let mut j = Joint::new(p, JointState::at(0.0)).unwrap();
        run(&mut j, 0.5, 0.001, &ActuatorCommand::torque(0.2));
        let expected = FRICTION_SMOOTHING_RAD_S * (0.5f64).atanh();
        let v = j.state().dq_rad_s;
        assert!(
            (v - expected).abs() < 1e-6,
            "creep {v}, expected {expected}"
        );
    }

    #[test]
    fn stribeck_friction_holds_below_breakaway_and_fades_with_speed() {
        // Creep where f(v)·tanh(v/ε) = τ: with f_s the joint creeps far slower than with
        // Coulomb friction alone; well above v_s the friction is Coulomb again.
        let base = JointParams {
            friction_nm: 0.4,
            armature_kgm2: 0.07,
            pd_rate_hz: 10_000.0,
            max_step_s: 1e-4,
            ..ideal()
        };
        let p = JointParams {
            stribeck_nm: 0.6,
            stribeck_velocity_rad_s: 0.1,
            ..base
        };
        assert!((p.friction_at(0.0, 0.0) - 1.0).abs() < 1e-12);
        assert!((p.friction_at(1.0, 0.0) - 0.4).abs() < 1e-12);
        let creep = |p: JointParams| {
            let mut j = Joint::new(p, JointState::at(0.0)).unwrap();
            run(&mut j, 0.5, 0.001, &ActuatorCommand::torque(0.3));
            j.state().dq_rad_s
        };
        let (with, without) = (creep(p), creep(base));
        // Solve f(v)·tanh(v/ε) = 0.3 for the expected creep speed by bisection.
        let (mut lo, mut hi) = (0.0, 0.1);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if p.friction_at(mid, 0.0) * (mid / FRICTION_SMOOTHING_RAD_S).tanh() < 0.3 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        assert!((with - lo).abs() < 1e-6, "creep {with}, expected {lo}");
        assert!(with < 0.5 * without, "{with} vs {without}");
    }

    #[test]
    fn load_friction_grows_with_the_transmitted_torque() {
        let p = JointParams {
            friction_nm: 0.1,
            load_friction: 0.2,
            ..ideal()
        };
        assert!((p.friction_at(1.0, 10.0) - 2.1).abs() < 1e-12);
        assert!((p.friction_at(-1.0, -10.0) - 2.1).abs() < 1e-12);
        // At speed, 10 N·m applied accelerates as 10 − 2.1 N·m would.
        let mut j = Joint::new(p, JointState::at(0.0)).unwrap();
        j.reset(
            JointState {
                dq_rad_s: 2.0,
                ..Default::default()
            },
            ActuatorCommand::torque(10.0),
        );
        j.step(1e-5, &ActuatorCommand::torque(10.0));
        let a = j.state().ddq_rad_s2;
        assert!((a - 7.9 / 0.08).abs() < 0.05, "{a}");
        let bad = JointParams {
            load_friction: 1.0,
            ..ideal()
        };
        assert_eq!(bad.validate().unwrap_err().key, "load_friction");
        let bad = JointParams {
            stribeck_velocity_rad_s: 0.0,
            ..ideal()
        };
        assert_eq!(bad.validate().unwrap_err().key, "stribeck_velocity_rad_s");
    }

    #[test]
    fn a_supply_bound_shifts_the_torque_band_with_speed() {
        let p = JointParams {
            torque_limit_nm: 10.0,
            back_emf_nms_per_rad: 1.0,
            ..ideal()
        };
        // Motoring at 4 rad/s: 10 − 4; braking: −10 − 4; below the band edge: untouched.
        assert_eq!(p.motor_torque_nm(50.0, 4.0), 6.0);
        assert_eq!(p.motor_torque_nm(-50.0, 4.0), -14.0);
        assert_eq!(p.motor_torque_nm(5.0, 4.0), 5.0);
        assert_eq!(p.motor_torque_nm(-50.0, -4.0), -6.0);
        // A current limit (no back-EMF) is symmetric at any speed.
        let current = JointParams {
            back_emf_nms_per_rad: 0.0,
            ..p
        };
        assert_eq!(current.motor_torque_nm(-50.0, 4.0), -10.0);
        // Full command from rest: the speed settles where the band edge reaches zero.
        let mut j = Joint::new(p, JointState::at(0.0)).unwrap();
        run(&mut j, 2.0, 0.001, &ActuatorCommand::torque(100.0));
        let v = j.state().dq_rad_s;
        assert!((v - 10.0).abs() < 1e-3, "no-load speed {v}");
    }

    #[test]
    fn pd_against_pendulum_gravity_settles_where_the_torques_balance() {
        let p = JointParams {
            gravity_nm: 3.0,
            damping_nms_per_rad: 0.2,
            pd_rate_hz: 10_000.0,
            max_step_s: 1e-4,
            ..ideal()
        };
        let kp = 30.0;
        let mut j = Joint::new(p, JointState::at(0.0)).unwrap();
        run(&mut j, 4.0, 0.001, &ActuatorCommand::pd(1.0, kp, 1.0));
        let q = j.state().q_rad;
        let residual = kp * (1.0 - q) - 3.0 * q.sin();
        assert!(residual.abs() < 1e-6, "q {q}, residual torque {residual}");
    }

    #[test]
    fn results_do_not_depend_on_how_the_caller_slices_time() {
        let p = JointParams::EC_A8112;
        let cmd = ActuatorCommand::pd(0.5, 40.0, 1.0);
        let mut a = Joint::new(p, JointState::at(0.0)).unwrap();
        let mut b = a.clone();
        run(&mut a, 0.3, 0.001, &cmd);
        run(&mut b, 0.3, 0.0001, &cmd);
        let (sa, sb) = (a.state(), b.state());
        assert!((sa.q_rad - sb.q_rad).abs() < 1e-9, "{sa:?} vs {sb:?}");
        assert!((sa.dq_rad_s - sb.dq_rad_s).abs() < 1e-7);
    }

    #[test]
    fn a_passive_damped_joint_only_loses_energy() {
        let p = JointParams {
            gravity_nm: 2.0,
            damping_nms_per_rad: 0.05,
            friction_nm: 0.02,
            ..JointParams::EC_A8112
        };
        let mut j = Joint::new(p, JointState::at(1.0)).unwrap();
        let energy = |s: JointState| {
            0.5 * p.armature_kgm2 * s.dq_rad_s * s.dq_rad_s + p.gravity_nm * (1.0 - s.q_rad.cos())
        };
        let mut last = energy(j.state());
        for _ in 0..2000 {
            j.step(0.001, &ActuatorCommand::default());
            let e = energy(j.state());
            assert!(e <= last + 1e-9, "energy rose from {last} to {e}");
            last = e;
        }
        assert!(last < 0.5 * energy(JointState::at(1.0)));
    }

    #[test]
    fn invalid_parameters_name_their_key() {
        let bad = JointParams {
            armature_kgm2: 0.0,
            ..JointParams::EC_A8112
        };
        assert_eq!(
            Joint::new(bad, JointState::default()).unwrap_err().key,
            "armature_kgm2"
        );
        let bad = JointParams {
            damping_nms_per_rad: f64::NAN,
            ..JointParams::EC_A8112
        };
        assert_eq!(bad.validate().unwrap_err().key, "damping_nms_per_rad");
        let bad = JointParams {
            full_torque_speed_rad_s: 20.0,
            ..JointParams::EC_A8112
        };
        assert_eq!(bad.validate().unwrap_err().key, "full_torque_speed_rad_s");
        let ok = JointParams {
            no_load_speed_rad_s: f64::INFINITY,
            ..JointParams::EC_A8112
        };
        assert!(ok.validate().is_ok());
    }

    proptest! {
        #[test]
        fn any_command_keeps_the_state_finite_and_within_limits(
            q_des in -1e4f64..1e4, kp in 0.0f64..1e4, kd in 0.0f64..100.0,
            tau_ff in -1e4f64..1e4, q0 in -3.0f64..3.0, mode in 0u8..3,
            load in -500.0f64..500.0,
        ) {
            let p = JointParams { gravity_nm: 1.0, ..JointParams::EC_A8112 };
            let mut j = Joint::new(p, JointState::at(q0)).unwrap();
            let cmd = ActuatorCommand {
                mode: [ActuatorMode::Off, ActuatorMode::Damping, ActuatorMode::Impedance][mode as usize],
                q_des_rad: q_des, dq_des_rad_s: 0.0, kp_nm_per_rad: kp, kd_nms_per_rad: kd,
                tau_ff_nm: tau_ff,
            };
            let l = JointLoad { inertia_kgm2: 0.01, torque_nm: load };
            for _ in 0..50 {
                j.step_with_load(0.001, &cmd, &l);
                let s = j.state();
                prop_assert!(s.q_rad.is_finite() && s.dq_rad_s.is_finite());
                prop_assert!(s.dq_rad_s.abs() <= p.velocity_limit_rad_s);
                prop_assert!(s.tau_nm.abs() <= p.torque_limit_nm);
            }
        }
    }
}
