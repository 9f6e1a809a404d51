//! A recording's desired trajectory played into a fixed-base MuJoCo model, block by block
//! from the recorded state, as `apf gap` scores its own plant: how far "the gap shrinks"
//! holds in the simulator that trains policies.
//!
//! Per block: every joint of the recording starts at its recorded angle (less the encoder
//! offset) and speed; at each PD tick (`rate_hz` from the block's first sample) the command
//! is `kp·(q_des(t − d) − q) − kd·q̇` on the model's state, `q_des` linearly interpolated and
//! `d` the joint's `delay_s` (the sim config stands for the nominal, its delay for the whole
//! logged-command-to-motor delay), held until the next tick; every MuJoCo step the motor model
//! ([`sim::joint::JointParams::motor_torque_nm`]: gain, torque limit, supply band, falloff)
//! turns it into torque, plus the Stribeck and load-dependent friction the MJCF cannot hold
//! (its `frictionloss` is the Coulomb part). The result at each sample is the model's angle,
//! linearly interpolated between steps, plus the offset. Joints the recording lacks hold the
//! angle they start at under the first replayed joint's gains.

use std::ops::Range;

use sim::joint::{ActuatorCommand, FRICTION_SMOOTHING_RAD_S, JointParams};

use crate::JOINT_COUNT;
use crate::model::MjRobot;

/// One joint of a recording.
#[derive(Debug, Clone, Copy)]
pub struct ReplayJoint<'a> {
    /// Its index in `robots::agile_pf_joint_names`.
    pub index: usize,
    /// Desired angle per sample, rad.
    pub q_des_rad: &'a [f64],
    /// Recorded angle per sample, rad (block starts).
    pub q_rad: &'a [f64],
    /// Speed per sample, rad/s (block starts).
    pub dq_rad_s: &'a [f64],
    /// PD gains the recording was made with.
    pub kp_nm_per_rad: f64,
    /// See `kp_nm_per_rad`.
    pub kd_nms_per_rad: f64,
}

/// What drives the model: each joint's actuator and encoder offset, the PD rate.
#[derive(Debug, Clone, Copy)]
pub struct ReplaySetup {
    /// Per joint (project order).
    pub params: [JointParams; JOINT_COUNT],
    /// Per joint, rad: the recorded angle is the model's plus this.
    pub offsets_rad: [f64; JOINT_COUNT],
    /// PD rate of the recording, Hz.
    pub rate_hz: f64,
}

/// Plays samples `range` of a recording (sample times `t_s`) from the recorded state at its
/// first sample. Returns per joint of `joints` the simulated recorded angle at each sample of
/// `range`, rad.
pub fn replay_block(
    robot: &mut MjRobot,
    setup: &ReplaySetup,
    t_s: &[f64],
    joints: &[ReplayJoint<'_>],
    range: Range<usize>,
) -> Vec<Vec<f64>> {
    let mut out: Vec<Vec<f64>> = joints
        .iter()
        .map(|_| Vec::with_capacity(range.len()))
        .collect();
    if range.is_empty() || joints.is_empty() {
        return out;
    }
    let a = range.start;
    let mut q0 = robot.joint_q();
    let mut dq0 = [0.0; JOINT_COUNT];
    for j in joints {
        q0[j.index] = j.q_rad[a] - setup.offsets_rad[j.index];
        dq0[j.index] = j.dq_rad_s[a];
    }
    robot.set_joint_state(&q0, &dq0);
    let hold: [ActuatorCommand; JOINT_COUNT] = std::array::from_fn(|i| {
        ActuatorCommand::pd(q0[i], joints[0].kp_nm_per_rad, joints[0].kd_nms_per_rad)
    });
    let dt = robot.timestep_s();
    let tick = 1.0 / setup.rate_hz;
    let t0 = t_s[a];
    let mut cursors = vec![0usize; joints.len()];
    let mut pd_tau = [0.0; JOINT_COUNT];
    let mut next_tick = 0u64;
    let mut step = 0u64;
    let (mut q_prev, mut t_prev) = (robot.joint_q(), t0);
    for (k, j) in joints.iter().enumerate() {
        out[k].push(q_prev[j.index] + setup.offsets_rad[j.index]);
    }
    let mut next = a + 1;
    while next < range.end {
        let now = t0 + step as f64 * dt;
        if now + 1e-12 >= t0 + next_tick as f64 * tick {
            let (q, dq) = (robot.joint_q(), robot.joint_dq());
            let mut cmd = hold;
            for (k, j) in joints.iter().enumerate() {
                let d = setup.params[j.index].delay_s;
                let desired = interp(t_s, j.q_des_rad, now - d, &mut cursors[k]);
                cmd[j.index] = ActuatorCommand::pd(desired, j.kp_nm_per_rad, j.kd_nms_per_rad);
            }
            for i in 0..JOINT_COUNT {
                pd_tau[i] = cmd[i].pd_torque_nm(q[i], dq[i]);
            }
            next_tick += 1;
        }
        let dq = robot.joint_dq();
        let tau: [f64; JOINT_COUNT] = std::array::from_fn(|i| {
            let p = &setup.params[i];
            let motor = p.motor_torque_nm(pd_tau[i], dq[i]);
            let extra = p.friction_at(dq[i], motor) - p.friction_nm;
            motor - extra * (dq[i] / FRICTION_SMOOTHING_RAD_S).tanh()
        });
        robot.step(&tau);
        step += 1;
        let t = t0 + step as f64 * dt;
        let q = robot.joint_q();
        while next < range.end && t_s[next] <= t + 1e-12 {
            let w = ((t_s[next] - t_prev) / dt).clamp(0.0, 1.0);
            for (k, j) in joints.iter().enumerate() {
                let i = j.index;
                out[k].push(q_prev[i] + w * (q[i] - q_prev[i]) + setup.offsets_rad[i]);
            }
            next += 1;
        }
        (q_prev, t_prev) = (q, t);
    }
    out
}

/// `x` at time `t`, linear between samples, held beyond the ends; `i` is a cursor that only
/// moves forward.
fn interp(t_s: &[f64], x: &[f64], t: f64, i: &mut usize) -> f64 {
    if t <= t_s[0] {
        return x[0];
    }
    let n = t_s.len();
    if t >= t_s[n - 1] {
        return x[n - 1];
    }
    while *i + 1 < n && t_s[*i + 1] < t {
        *i += 1;
    }
    while *i > 0 && t_s[*i] > t {
        *i -= 1;
    }
    let (ta, tb) = (t_s[*i], t_s[*i + 1]);
    x[*i] + (x[*i + 1] - x[*i]) * (t - ta) / (tb - ta)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One hinge pendulum per joint on a fixed base: inertia about each axis is the armature
    /// plus m·l², gravity amplitude m·g·l.
    fn rig(armature: f64, damping: f64) -> String {
        let mut bodies = String::new();
        for (i, name) in robots::agile_pf_joint_names().iter().enumerate() {
            bodies.push_str(&format!(
                r#"<body name="b{i}" pos="{} 0 0"><joint name="{name}" type="hinge" axis="0 1 0" armature="{armature}" damping="{damping}"/>
                 <inertial pos="0 0 -0.1" mass="0.5" diaginertia="1e-9 1e-9 1e-9"/></body>"#,
                i as f64
            ));
        }
        let motors: String = robots::agile_pf_joint_names()
            .iter()
            .map(|n| format!(r#"<motor name="{n}" joint="{n}"/>"#))
            .collect();
        format!(
            r#"<mujoco><option timestep="0.0002"/><worldbody>{bodies}<site name="imu"/></worldbody>
            <actuator>{motors}</actuator><sensor><gyro name="imu_gyro" site="imu"/>
            <accelerometer name="imu_accel" site="imu"/><framequat name="imu_quat" objtype="site" objname="imu"/></sensor></mujoco>"#
        )
    }

    #[test]
    fn a_step_settles_where_the_pd_balances_gravity_after_the_delay() {
        let mut robot = MjRobot::from_xml_str(&rig(0.05, 0.1), "rig").unwrap();
        let params = JointParams {
            delay_s: 0.02,
            friction_nm: 0.0,
            ..JointParams::EC_A8112
        };
        let setup = ReplaySetup {
            params: [params; JOINT_COUNT],
            offsets_rad: [0.0, 0.0, 0.01, 0.0, 0.0, 0.0],
            rate_hz: 500.0,
        };
        let n = 400;
        let t: Vec<f64> = (0..n).map(|k| k as f64 * 0.005).collect();
        // A step at 0.5 s (sample 100).
        let q_des: Vec<f64> = (0..n).map(|k| if k < 100 { 0.0 } else { 0.3 }).collect();
        let zero = vec![0.0; n];
        let joints = [2usize, 4].map(|index| ReplayJoint {
            index,
            q_des_rad: &q_des,
            q_rad: &zero,
            dq_rad_s: &zero,
            kp_nm_per_rad: 30.0,
            kd_nms_per_rad: 1.5,
        });
        let out = replay_block(&mut robot, &setup, &t, &joints, 0..n);
        assert_eq!(out[0].len(), n);
        // Recorded = model + offset: the knee starts at the recorded 0 (the model at -0.01).
        assert!(out[0][0].abs() < 1e-12 && out[1][0].abs() < 1e-12);
        // Nothing moves before the step plus the delay (0.52 s: sample 104), then it does.
        assert!(
            out[1][..104].iter().all(|q| q.abs() < 1e-9),
            "{:?}",
            &out[1][98..106]
        );
        assert!(out[1][106] > 1e-3, "{:?}", &out[1][98..108]);
        // Where kp (0.3 − q) = m g l sin(q) (the knee's angle is the model's, q + offset).
        let g = 0.5 * 9.81 * 0.1;
        let end = out[1][n - 1];
        assert!((30.0 * (0.3 - end) - g * end.sin()).abs() < 1e-3, "{end}");
        let knee = out[0][n - 1] - 0.01;
        assert!(
            (30.0 * (0.3 - knee) - g * knee.sin()).abs() < 1e-3,
            "{knee}"
        );
    }
}
