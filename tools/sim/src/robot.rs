//! The gantry robot: two legs (left, right) of three joints each, every joint a
//! [`joint::Joint`](crate::joint::Joint) whose load is its leg's rigid-body coupling.
//!
//! Per substep `h = 1 / physics.rate_hz`, for each leg, with `q̄ = q + ½·h·q̇` (mid-point,
//! which makes the conservative terms energy-consistent):
//!
//! ```text
//! load_i.inertia = M_ii(q̄)
//! load_i.torque  = −c_i(q̄, q̇) − g_i(q̄) − Σ_{j≠i} M_ij(q̄)·q̈_j + τ_stop,i(q̄, q̇)
//! τ_stop         = −k·(q − q_max) − b·q̇  when q > q_max (never pulling), mirrored below q_min
//! ```
//!
//! The off-diagonal accelerations `q̈_j` are unknown inside the step: each step is solved by a
//! fixed-point (Jacobi) iteration, `physics.coupling_iterations` trial steps of the three
//! joints from the same start, each using the accelerations of the previous trial (the first
//! uses the previous step's). With the armature dominating the diagonal (0.07 kg·m² against
//! ~0.01 kg·m² of coupling) it contracts by ~10× per iteration.
//!
//! The base is fixed (hung on a gantry), so the legs do not interact. Joint axes have the same
//! sign in both legs (the leg model mirrors only the hip offset).

use serde::{Deserialize, Serialize};

use crate::joint::{ActuatorCommand, Joint, JointLoad, JointOverride, JointParams, JointState};
use crate::leg::{Leg, LegParams, Side};

/// Joints on the robot, in the project's order (the robot profile's, `robots::agile_pf_joint_names`).
pub const JOINT_COUNT: usize = 6;
/// Joints per leg: ab/ad, hip pitch, knee.
pub const JOINTS_PER_LEG: usize = 3;

/// Integration settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhysicsParams {
    /// Substep rate, Hz (≥ 1000).
    pub rate_hz: f64,
    /// Trial steps per substep to resolve the inertial coupling between joints (≥ 1).
    pub coupling_iterations: u32,
}

impl Default for PhysicsParams {
    fn default() -> Self {
        PhysicsParams {
            rate_hz: 10_000.0,
            coupling_iterations: 2,
        }
    }
}

/// Joint ranges and the end stops that enforce them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitParams {
    /// Hip ab/ad range `[min, max]`, rad (paper: ±30°).
    pub abad_rad: [f64; 2],
    /// Hip pitch range, rad (paper: ±122°).
    pub pitch_rad: [f64; 2],
    /// Knee range, rad (paper: 0°..146°).
    pub knee_rad: [f64; 2],
    /// End-stop stiffness, N·m/rad.
    pub stop_stiffness_nm_per_rad: f64,
    /// End-stop damping while pressing into the stop, N·m·s/rad.
    pub stop_damping_nms_per_rad: f64,
}

impl Default for LimitParams {
    fn default() -> Self {
        LimitParams {
            abad_rad: [-30f64.to_radians(), 30f64.to_radians()],
            pitch_rad: [-122f64.to_radians(), 122f64.to_radians()],
            knee_rad: [0.0, 146f64.to_radians()],
            stop_stiffness_nm_per_rad: 2000.0,
            stop_damping_nms_per_rad: 20.0,
        }
    }
}

impl LimitParams {
    /// `[min, max]` of joint `i` within a leg (0 ab/ad, 1 pitch, 2 knee).
    pub fn range(&self, i: usize) -> [f64; 2] {
        match i % JOINTS_PER_LEG {
            0 => self.abad_rad,
            1 => self.pitch_rad,
            _ => self.knee_rad,
        }
    }

    /// The end-stop torque at `q`, `dq` for leg joint `i`: zero inside the range, a
    /// spring-damper pushing back outside it (never pulling towards the stop).
    pub fn stop_torque_nm(&self, i: usize, q: f64, dq: f64) -> f64 {
        let [lo, hi] = self.range(i);
        let (k, b) = (
            self.stop_stiffness_nm_per_rad,
            self.stop_damping_nms_per_rad,
        );
        if q > hi {
            (-k * (q - hi) - b * dq).min(0.0)
        } else if q < lo {
            (-k * (q - lo) - b * dq).max(0.0)
        } else {
            0.0
        }
    }
}

/// Where the robot starts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialParams {
    /// Joint positions at start, rad, in the project's joint order.
    pub q_rad: [f64; JOINT_COUNT],
}

impl Default for InitialParams {
    fn default() -> Self {
        InitialParams {
            q_rad: [0.0; JOINT_COUNT],
        }
    }
}

/// Every parameter of the gantry robot.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RobotParams {
    /// Integration.
    pub physics: PhysicsParams,
    /// Geometry and mass of each leg (the right leg mirrors the left).
    pub leg: LegParams,
    /// The actuator at every joint.
    pub actuator: JointParams,
    /// Per joint (in the robot profile's joint order), the keys that differ from `actuator`
    /// (sim.toml's `[joints.<name>]`).
    pub joints: [JointOverride; JOINT_COUNT],
    /// Ranges and end stops.
    pub limits: LimitParams,
    /// Start pose.
    pub initial: InitialParams,
}

/// `joints.<name>`, for errors (the TOML table of each joint's override).
const JOINT_TABLES: [&str; JOINT_COUNT] = [
    "joints.l_hip_abad",
    "joints.l_hip_pitch",
    "joints.l_knee",
    "joints.r_hip_abad",
    "joints.r_hip_pitch",
    "joints.r_knee",
];

/// A [`RobotParams`] value out of range; names the TOML table and key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("`{section}.{key}` {why}")]
pub struct RobotParamsError {
    /// TOML table.
    pub section: &'static str,
    /// Key in it.
    pub key: &'static str,
    /// What is wrong.
    pub why: &'static str,
}

impl RobotParams {
    /// Joint `i`'s actuator: `actuator` with its `[joints.<name>]` keys.
    pub fn actuator_of(&self, i: usize) -> JointParams {
        self.joints[i].apply(self.actuator)
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<(), RobotParamsError> {
        let err = |section, key, why| RobotParamsError { section, key, why };
        let p = &self.physics;
        if !(p.rate_hz.is_finite() && p.rate_hz >= 1000.0) {
            return Err(err("physics", "rate_hz", "must be finite and >= 1000"));
        }
        if p.coupling_iterations == 0 || p.coupling_iterations > 16 {
            return Err(err("physics", "coupling_iterations", "must be in 1..=16"));
        }
        self.leg.validate().map_err(|e| err("leg", e.key, e.why))?;
        self.actuator
            .validate()
            .map_err(|e| err("actuator", e.key, e.why))?;
        for (i, table) in JOINT_TABLES.iter().enumerate() {
            self.actuator_of(i)
                .validate()
                .map_err(|e| err(table, e.key, e.why))?;
            if !self.joints[i].offset().is_finite() {
                return Err(err(table, "offset_rad", "must be finite"));
            }
        }
        let l = &self.limits;
        for (key, [lo, hi]) in [
            ("abad_rad", l.abad_rad),
            ("pitch_rad", l.pitch_rad),
            ("knee_rad", l.knee_rad),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(err("limits", key, "must be [min, max], finite, min < max"));
            }
        }
        for (key, v) in [
            ("stop_stiffness_nm_per_rad", l.stop_stiffness_nm_per_rad),
            ("stop_damping_nms_per_rad", l.stop_damping_nms_per_rad),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(err("limits", key, "must be finite and >= 0"));
            }
        }
        if self.initial.q_rad.iter().any(|q| !q.is_finite()) {
            return Err(err("initial", "q_rad", "must be finite"));
        }
        Ok(())
    }
}

/// The simulated robot on its gantry.
///
/// ```
/// use sim::joint::ActuatorCommand;
/// use sim::robot::{Robot, RobotParams};
///
/// let mut robot = Robot::new(RobotParams::default()).unwrap();
/// let hold = [ActuatorCommand::pd(0.0, 40.0, 1.0); 6];
/// robot.step(0.001, &hold);
/// assert!(robot.time_s() > 0.0009);
/// ```
#[derive(Debug, Clone)]
pub struct Robot {
    params: RobotParams,
    legs: [Leg; 2],
    joints: [Joint; JOINT_COUNT],
    ddq: [f64; JOINT_COUNT],
    substep_s: f64,
    /// Time owed to the next substep, s (callers' steps need not be whole substeps).
    carry_s: f64,
    time_s: f64,
}

impl Robot {
    /// A robot at rest in its initial pose, actuators off.
    pub fn new(params: RobotParams) -> Result<Robot, RobotParamsError> {
        params.validate()?;
        let make = |i: usize| {
            Joint::new(
                params.actuator_of(i),
                JointState::at(params.initial.q_rad[i]),
            )
            .map_err(|e| RobotParamsError {
                section: JOINT_TABLES[i],
                key: e.key,
                why: e.why,
            })
        };
        let joints = [make(0)?, make(1)?, make(2)?, make(3)?, make(4)?, make(5)?];
        Ok(Robot {
            params,
            legs: [
                Leg::new(params.leg, Side::Left),
                Leg::new(params.leg, Side::Right),
            ],
            joints,
            ddq: [0.0; JOINT_COUNT],
            substep_s: 1.0 / params.physics.rate_hz,
            carry_s: 0.0,
            time_s: 0.0,
        })
    }

    /// The parameters.
    pub fn params(&self) -> &RobotParams {
        &self.params
    }

    /// Simulated time, s.
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// State of every joint.
    pub fn state(&self) -> [JointState; JOINT_COUNT] {
        std::array::from_fn(|i| self.joints[i].state())
    }

    /// The commands each actuator's PD used at its last tick (after the command delay).
    pub fn applied_commands(&self) -> [ActuatorCommand; JOINT_COUNT] {
        std::array::from_fn(|i| self.joints[i].applied_command())
    }

    /// Advances `dt_s` (in whole substeps; a remainder is carried to the next call) with
    /// `commands` arriving at the actuators now.
    pub fn step(&mut self, dt_s: f64, commands: &[ActuatorCommand; JOINT_COUNT]) {
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return;
        }
        self.carry_s += dt_s;
        let h = self.substep_s;
        // Slack so that 1 ms of 100 µs substeps is 10 substeps despite rounding.
        while self.carry_s >= h * (1.0 - 1e-9) {
            self.substep(h, commands);
            self.carry_s -= h;
            self.time_s += h;
        }
    }

    fn substep(&mut self, h: f64, commands: &[ActuatorCommand; JOINT_COUNT]) {
        for (l, leg) in self.legs.iter().enumerate() {
            let base = l * JOINTS_PER_LEG;
            let start: [JointState; JOINTS_PER_LEG] =
                std::array::from_fn(|i| self.joints[base + i].state());
            let q_mid: [f64; JOINTS_PER_LEG] =
                std::array::from_fn(|i| start[i].q_rad + 0.5 * h * start[i].dq_rad_s);
            let dq: [f64; JOINTS_PER_LEG] = std::array::from_fn(|i| start[i].dq_rad_s);
            let terms = leg.terms(&q_mid, &dq);
            let stop: [f64; JOINTS_PER_LEG] =
                std::array::from_fn(|i| self.params.limits.stop_torque_nm(i, q_mid[i], dq[i]));
            let mut ddq: [f64; JOINTS_PER_LEG] = std::array::from_fn(|i| self.ddq[base + i]);
            let mut trial: [Joint; JOINTS_PER_LEG] =
                std::array::from_fn(|i| self.joints[base + i].clone());
            for _ in 0..self.params.physics.coupling_iterations {
                trial = std::array::from_fn(|i| self.joints[base + i].clone());
                let mut next = [0.0; JOINTS_PER_LEG];
                for i in 0..JOINTS_PER_LEG {
                    let mut coupling = 0.0;
                    for j in 0..JOINTS_PER_LEG {
                        if j != i {
                            coupling += terms.mass[i][j] * ddq[j];
                        }
                    }
                    let load = JointLoad {
                        inertia_kgm2: terms.mass[i][i],
                        torque_nm: -terms.coriolis_nm[i] - terms.gravity_nm[i] - coupling + stop[i],
                    };
                    trial[i].step_with_load(h, &commands[base + i], &load);
                    next[i] = trial[i].state().ddq_rad_s2;
                }
                ddq = next;
            }
            for (i, j) in trial.into_iter().enumerate() {
                self.joints[base + i] = j;
                self.ddq[base + i] = ddq[i];
            }
        }
    }

    /// Mechanical energy: the legs' kinetic and potential energy plus the rotors' kinetic
    /// energy (armature), J. End-stop springs are not included.
    pub fn energy_j(&self) -> f64 {
        let mut e = 0.0;
        for (l, leg) in self.legs.iter().enumerate() {
            let s: [JointState; JOINTS_PER_LEG] =
                std::array::from_fn(|i| self.joints[l * JOINTS_PER_LEG + i].state());
            let q = s.map(|s| s.q_rad);
            let dq = s.map(|s| s.dq_rad_s);
            e += leg.kinetic_energy(&q, &dq) + leg.potential_energy(&q);
            e += dq
                .iter()
                .enumerate()
                .map(|(i, v)| {
                    0.5 * self
                        .params
                        .actuator_of(l * JOINTS_PER_LEG + i)
                        .armature_kgm2
                        * v
                        * v
                })
                .sum::<f64>();
        }
        e
    }

    /// Gravity torques at the current pose (what each joint must supply to hold still), N·m.
    pub fn gravity_torques_nm(&self) -> [f64; JOINT_COUNT] {
        let mut out = [0.0; JOINT_COUNT];
        for (l, leg) in self.legs.iter().enumerate() {
            let base = l * JOINTS_PER_LEG;
            let q: [f64; JOINTS_PER_LEG] =
                std::array::from_fn(|i| self.joints[base + i].state().q_rad);
            let g = leg.terms(&q, &[0.0; 3]).gravity_nm;
            out[base..base + JOINTS_PER_LEG].copy_from_slice(&g);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(r: &mut Robot, seconds: f64, cmds: &[ActuatorCommand; JOINT_COUNT]) {
        let n = (seconds * 1000.0).round() as usize;
        for _ in 0..n {
            r.step(0.001, cmds);
        }
    }

    #[test]
    fn a_pd_step_on_the_knee_follows_the_single_joint_pendulum_it_reduces_to() {
        // Ab/ad and pitch held stiffly at 0: the knee is a pendulum of inertia
        // J + m2·c2² + I2 and gravity amplitude m2·g·c2, i.e. one `Joint` with those numbers.
        let p = RobotParams::default();
        let mut robot = Robot::new(p).unwrap();
        let knee_cmd = ActuatorCommand::pd(0.8, 30.0, 1.5);
        let hold = ActuatorCommand::pd(0.0, 400.0, 8.0);
        let cmds = [hold, hold, knee_cmd, hold, hold, knee_cmd];
        let l = p.leg;
        let reference_params = JointParams {
            armature_kgm2: p.actuator.armature_kgm2
                + l.shank_mass_kg * l.shank_com_m.powi(2)
                + l.shank_inertia_kgm2,
            gravity_nm: l.shank_mass_kg * l.gravity_m_s2 * l.shank_com_m,
            ..p.actuator
        };
        let mut reference = Joint::new(reference_params, JointState::at(0.0)).unwrap();
        let mut worst: f64 = 0.0;
        let mut moved = false;
        for _ in 0..1500 {
            robot.step(0.001, &cmds);
            reference.step(0.001, &knee_cmd);
            let (q, r) = (robot.state()[2].q_rad, reference.state().q_rad);
            worst = worst.max((q - r).abs());
            moved |= q > 0.4;
            // Both legs behave the same (the mirror only moves the hip offset).
            assert!((robot.state()[5].q_rad - q).abs() < 1e-9);
        }
        assert!(moved, "the knee never moved");
        assert!(
            worst < 5e-3,
            "knee deviates from its 1-DoF reduction by {worst} rad"
        );
        // And it settles where the PD balances the shank's weight.
        let q = robot.state()[2].q_rad;
        let residual = 30.0 * (0.8 - q) - reference_params.gravity_nm * q.sin();
        assert!(residual.abs() < 0.02, "residual torque {residual}");
    }

    #[test]
    fn a_joint_override_changes_that_knee_only_as_its_1_dof_reduction_says() {
        let mut p = RobotParams::default();
        p.joints[2] = JointOverride {
            armature_kgm2: Some(0.12),
            delay_s: Some(0.004),
            damping_nms_per_rad: Some(0.5),
            ..JointOverride::default()
        };
        let mut robot = Robot::new(p).unwrap();
        let knee_cmd = ActuatorCommand::pd(0.8, 30.0, 1.5);
        let hold = ActuatorCommand::pd(0.0, 400.0, 8.0);
        let cmds = [hold, hold, knee_cmd, hold, hold, knee_cmd];
        let l = p.leg;
        let reduce = |a: JointParams| JointParams {
            armature_kgm2: a.armature_kgm2
                + l.shank_mass_kg * l.shank_com_m.powi(2)
                + l.shank_inertia_kgm2,
            gravity_nm: l.shank_mass_kg * l.gravity_m_s2 * l.shank_com_m,
            ..a
        };
        let mut left = Joint::new(reduce(p.actuator_of(2)), JointState::at(0.0)).unwrap();
        let mut right = Joint::new(reduce(p.actuator), JointState::at(0.0)).unwrap();
        let (mut worst, mut apart): (f64, f64) = (0.0, 0.0);
        for _ in 0..800 {
            robot.step(0.001, &cmds);
            left.step(0.001, &knee_cmd);
            right.step(0.001, &knee_cmd);
            let s = robot.state();
            worst = worst
                .max((s[2].q_rad - left.state().q_rad).abs())
                .max((s[5].q_rad - right.state().q_rad).abs());
            apart = apart.max((s[2].q_rad - s[5].q_rad).abs());
        }
        assert!(
            worst < 5e-3,
            "a knee deviates from its reduction by {worst} rad"
        );
        assert!(
            apart > 0.05,
            "the override changed nothing ({apart} rad apart)"
        );
    }

    #[test]
    fn a_soft_pd_on_the_hip_sags_under_the_legs_weight() {
        // Knee bent 90°, pitch held at 0 with a soft kp: the leg's weight pulls the pitch
        // until kp·(0 − q) = g_pitch(q).
        let p = RobotParams {
            initial: InitialParams {
                q_rad: [0.0, 0.0, 1.5, 0.0, 0.0, 1.5],
            },
            ..RobotParams::default()
        };
        let mut robot = Robot::new(p).unwrap();
        let kp = 20.0;
        let pitch = ActuatorCommand::pd(0.0, kp, 1.0);
        let knee = ActuatorCommand::pd(1.5, 300.0, 5.0);
        let abad = ActuatorCommand::pd(0.0, 300.0, 5.0);
        run(&mut robot, 3.0, &[abad, pitch, knee, abad, pitch, knee]);
        let s = robot.state();
        let g = robot.gravity_torques_nm();
        // The bent knee folds the shank forward (shank angle = pitch − knee), so the weight
        // pulls the pitch positive.
        assert!(s[1].q_rad > 0.01, "no sag: pitch {}", s[1].q_rad);
        let residual = kp * (0.0 - s[1].q_rad) - g[1];
        assert!(
            residual.abs() < 1e-3,
            "pitch {} residual {residual}",
            s[1].q_rad
        );
        assert!(s[1].dq_rad_s.abs() < 1e-4);
    }

    #[test]
    fn a_passive_frictionless_robot_keeps_its_energy_and_a_damped_one_loses_it() {
        let q0 = [0.3, 0.6, 0.9, -0.2, -0.5, 1.2];
        let lossless = RobotParams {
            actuator: JointParams {
                damping_nms_per_rad: 0.0,
                friction_nm: 0.0,
                ..JointParams::EC_A8112
            },
            limits: LimitParams {
                abad_rad: [-10.0, 10.0],
                pitch_rad: [-10.0, 10.0],
                knee_rad: [-10.0, 10.0],
                ..LimitParams::default()
            },
            initial: InitialParams { q_rad: q0 },
            ..RobotParams::default()
        };
        let off = [ActuatorCommand::default(); JOINT_COUNT];
        let mut robot = Robot::new(lossless).unwrap();
        let e0 = robot.energy_j();
        let mut swing: f64 = 0.0;
        let mut drift: f64 = 0.0;
        for _ in 0..2000 {
            robot.step(0.001, &off);
            drift = drift.max((robot.energy_j() - e0).abs());
            swing = swing.max(robot.state()[4].dq_rad_s.abs());
        }
        assert!(swing > 0.5, "the legs did not swing ({swing} rad/s)");
        // Energy scale: the legs' potential range is ~1 J.
        assert!(drift < 2e-4, "energy drifted by {drift} J from {e0} J");

        let damped = RobotParams {
            actuator: JointParams::EC_A8112,
            ..lossless
        };
        let mut robot = Robot::new(damped).unwrap();
        let mut last = robot.energy_j();
        let start = last;
        for _ in 0..2000 {
            robot.step(0.001, &off);
            let e = robot.energy_j();
            assert!(e <= last + 1e-5, "energy rose from {last} to {e}");
            last = e;
        }
        assert!(
            last < start - 0.05,
            "damping removed no energy: {start} -> {last}"
        );
    }

    #[test]
    fn end_stops_hold_the_joints_inside_their_ranges() {
        let p = RobotParams::default();
        let mut robot = Robot::new(p).unwrap();
        // Drive every joint hard past its limits: ab/ad out, pitch forward, knee backwards.
        let push = |q: f64| ActuatorCommand::pd(q, 30.0, 1.0);
        let cmds = [
            push(2.0),
            push(-4.0),
            push(-1.0),
            push(-2.0),
            push(4.0),
            push(4.0),
        ];
        run(&mut robot, 2.0, &cmds);
        let s = robot.state();
        let l = p.limits;
        let k = l.stop_stiffness_nm_per_rad;
        let checks = [
            (0, l.abad_rad[1], 1.0),
            (1, l.pitch_rad[0], -1.0),
            (2, l.knee_rad[0], -1.0),
            (3, l.abad_rad[0], -1.0),
            (4, l.pitch_rad[1], 1.0),
            (5, l.knee_rad[1], 1.0),
        ];
        for (j, limit, dir) in checks {
            let over = (s[j].q_rad - limit) * dir;
            // PD torque ≤ 30·|error| + gravity, spread over the stop's stiffness.
            assert!(
                over > 0.0 && over < 0.1,
                "joint {j}: {} vs limit {limit}",
                s[j].q_rad
            );
            let pushing = 30.0 * ((cmds[j].q_des_rad - s[j].q_rad) * dir);
            let g = robot.gravity_torques_nm()[j] * dir;
            assert!(
                (k * over - (pushing - g)).abs() < 0.5,
                "joint {j}: stop torque {} vs push {pushing} - gravity {g}",
                k * over
            );
        }
    }

    #[test]
    fn uneven_caller_steps_give_the_same_motion_as_whole_milliseconds() {
        let mut a = Robot::new(RobotParams::default()).unwrap();
        let mut b = a.clone();
        let cmds = [ActuatorCommand::pd(0.3, 40.0, 1.0); JOINT_COUNT];
        for _ in 0..200 {
            a.step(0.001, &cmds);
        }
        for _ in 0..800 {
            b.step(0.00025, &cmds);
        }
        assert!((a.time_s() - b.time_s()).abs() < 1e-9);
        assert_eq!(a.state(), b.state());
    }

    #[test]
    fn bad_parameters_name_table_and_key() {
        let bad = RobotParams {
            physics: PhysicsParams {
                rate_hz: 500.0,
                ..PhysicsParams::default()
            },
            ..RobotParams::default()
        };
        assert_eq!(
            bad.validate().unwrap_err().to_string(),
            "`physics.rate_hz` must be finite and >= 1000"
        );
        let mut bad = RobotParams::default();
        bad.limits.knee_rad = [1.0, 0.0];
        let e = bad.validate().unwrap_err();
        assert_eq!((e.section, e.key), ("limits", "knee_rad"));
        let mut bad = RobotParams::default();
        bad.actuator.armature_kgm2 = -1.0;
        let e = bad.validate().unwrap_err();
        assert_eq!((e.section, e.key), ("actuator", "armature_kgm2"));
        let mut bad = RobotParams::default();
        bad.leg.thigh_mass_kg = f64::NAN;
        assert_eq!(bad.validate().unwrap_err().section, "leg");
    }
}
