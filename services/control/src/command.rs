//! The command builder: the last code between a target and the motors.
//!
//! Whatever it is given (NaN targets, NaN joint state, absurd gains), what it returns is
//! finite, inside the joint limits, and — in both drive modes — its PD torque
//! `kp·(q_des − q) − kd·dq + tau_ff` evaluated at the measured state stays inside the torque
//! limit. When no safe command can be formed it returns a damping command.

use crate::config::{ControlConfig, DriveMode};
use shm_types::{CommandMode, JOINT_COUNT, JointCommand, JointState, JointTarget};

/// What the state machine asks for this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Demand {
    /// No torque.
    Passive,
    /// kp = 0, kd = damping_kd.
    Damping,
    /// Track these joint targets with the configured gains.
    Track([f32; JOINT_COUNT]),
}

/// Builds the joint command for `demand` given the latest measured state.
pub fn build(cfg: &ControlConfig, demand: Demand, state: &JointState) -> JointCommand {
    let mut cmd = JointCommand::default();
    match demand {
        Demand::Passive => {
            cmd.mode = CommandMode::Disabled as u32;
        }
        Demand::Damping => damping_into(cfg, &mut cmd),
        Demand::Track(targets) => {
            let mut ok = true;
            for j in 0..JOINT_COUNT {
                match track_joint(cfg, j, targets[j], state) {
                    Some(t) => cmd.joints[j] = t,
                    None => ok = false,
                }
            }
            cmd.mode = match cfg.drive_mode {
                DriveMode::ActuatorPd => CommandMode::PositionPd,
                DriveMode::Torque => CommandMode::Torque,
            } as u32;
            if !ok || !is_finite(&cmd) {
                cmd = JointCommand::default();
                damping_into(cfg, &mut cmd);
            }
        }
    }
    cmd
}

fn damping_into(cfg: &ControlConfig, cmd: &mut JointCommand) {
    cmd.mode = CommandMode::Damping as u32;
    for t in &mut cmd.joints {
        *t = JointTarget {
            kd_nm_s_rad: cfg.damping_kd,
            ..Default::default()
        };
    }
}

/// One joint's target, or `None` if the measured state or target make it unsafe.
fn track_joint(
    cfg: &ControlConfig,
    j: usize,
    q_target: f32,
    state: &JointState,
) -> Option<JointTarget> {
    let lim = cfg.limits[j];
    let q = state.joints[j].q_rad;
    let dq = state.joints[j].dq_rad_s;
    if !(q_target.is_finite() && q.is_finite() && dq.is_finite()) {
        return None;
    }
    let (kp, kd) = (cfg.kp.values()[j], cfg.kd.values()[j]);
    let tau_max = lim.torque_nm;
    // Torque window: kp·(q_des − q) − kd·dq inside ±tau_max.
    let mut lo = q + (-tau_max + kd * dq) / kp;
    let mut hi = q + (tau_max + kd * dq) / kp;
    // Speed limit: at or beyond it, no torque that speeds the joint up further.
    if dq >= lim.velocity_rad_s {
        hi = hi.min(q + kd * dq / kp);
    } else if dq <= -lim.velocity_rad_s {
        lo = lo.max(q + kd * dq / kp);
    }
    // Joint limits: a target outside the range is never sent.
    let lo = lo.max(lim.q_min_rad);
    let hi = hi.min(lim.q_max_rad);
    if lo.is_nan() || hi.is_nan() || lo > hi {
        // The measured position is so far outside the range that no in-range target keeps
        // the torque bounded: only a broken encoder gets here. Damping.
        return None;
    }
    let q_des = q_target.clamp(lo, hi);
    let mut target = JointTarget {
        q_des_rad: q_des,
        dq_des_rad_s: 0.0,
        kp_nm_rad: kp,
        kd_nm_s_rad: kd,
        tau_ff_nm: 0.0,
    };
    if cfg.drive_mode == DriveMode::Torque {
        let mut tau = (kp * (q_des - q) - kd * dq).clamp(-tau_max, tau_max);
        if (dq >= lim.velocity_rad_s && tau > 0.0) || (dq <= -lim.velocity_rad_s && tau < 0.0) {
            tau = 0.0;
        }
        target = JointTarget {
            q_des_rad: q_des,
            dq_des_rad_s: 0.0,
            kp_nm_rad: 0.0,
            kd_nm_s_rad: 0.0,
            tau_ff_nm: tau,
        };
    }
    Some(target)
}

/// Every number in the command is finite.
pub fn is_finite(cmd: &JointCommand) -> bool {
    cmd.joints.iter().all(|t| {
        t.q_des_rad.is_finite()
            && t.dq_des_rad_s.is_finite()
            && t.kp_nm_rad.is_finite()
            && t.kd_nm_s_rad.is_finite()
            && t.tau_ff_nm.is_finite()
    })
}

/// The torque the actuator will produce for this command at the measured state (what the
/// property tests bound).
pub fn expected_torque(t: &JointTarget, q: f32, dq: f32) -> f32 {
    t.kp_nm_rad * (t.q_des_rad - q) + t.kd_nm_s_rad * (t.dq_des_rad_s - dq) + t.tau_ff_nm
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn state(q: [f32; 6], dq: [f32; 6]) -> JointState {
        let mut s = JointState::default();
        for j in 0..6 {
            s.joints[j].q_rad = q[j];
            s.joints[j].dq_rad_s = dq[j];
        }
        s
    }

    fn any_f32() -> impl Strategy<Value = f32> {
        prop_oneof![
            8 => -10.0f32..10.0,
            1 => Just(f32::NAN),
            1 => Just(f32::INFINITY),
            1 => Just(f32::NEG_INFINITY),
            1 => -1e6f32..1e6,
        ]
    }

    fn modes() -> impl Strategy<Value = DriveMode> {
        prop_oneof![Just(DriveMode::ActuatorPd), Just(DriveMode::Torque)]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]
        #[test]
        fn no_input_yields_a_nan_an_out_of_limit_target_or_an_unbounded_torque(
            targets in proptest::array::uniform6(any_f32()),
            q in proptest::array::uniform6(any_f32()),
            dq in proptest::array::uniform6(any_f32()),
            mode in modes(),
        ) {
            let cfg = ControlConfig { drive_mode: mode, ..Default::default() };
            let s = state(q, dq);
            let cmd = build(&cfg, Demand::Track(targets), &s);
            prop_assert!(is_finite(&cmd));
            let m = cmd.mode();
            prop_assert!(matches!(m, CommandMode::PositionPd | CommandMode::Torque | CommandMode::Damping));
            let all_finite = q.iter().chain(dq.iter()).chain(targets.iter()).all(|v| v.is_finite());
            if !all_finite {
                prop_assert_eq!(m, CommandMode::Damping, "non-finite input must give damping");
            }
            for j in 0..6 {
                let t = &cmd.joints[j];
                let lim = cfg.limits[j];
                if m == CommandMode::Damping {
                    prop_assert_eq!(t.kp_nm_rad, 0.0);
                    prop_assert!(t.kd_nm_s_rad > 0.0);
                    prop_assert_eq!(t.tau_ff_nm, 0.0);
                    continue;
                }
                prop_assert!(t.q_des_rad >= lim.q_min_rad && t.q_des_rad <= lim.q_max_rad);
                let tau = expected_torque(t, q[j], dq[j]);
                prop_assert!(tau.abs() <= lim.torque_nm * (1.0 + 1e-4) + 1e-3,
                    "joint {} torque {} (q {} dq {} q_des {})", j, tau, q[j], dq[j], t.q_des_rad);
                if dq[j] >= lim.velocity_rad_s {
                    prop_assert!(tau <= 1e-3, "accelerating past the speed limit: {}", tau);
                }
                if dq[j] <= -lim.velocity_rad_s {
                    prop_assert!(tau >= -1e-3, "accelerating past the speed limit: {}", tau);
                }
            }
        }
    }

    #[test]
    fn small_errors_pass_through_unchanged() {
        let cfg = ControlConfig::default();
        let s = state([0.0, 0.8, 1.6, 0.0, 0.8, 1.6], [0.0; 6]);
        let targets = [0.05, 0.85, 1.5, -0.05, 0.75, 1.7];
        let cmd = build(&cfg, Demand::Track(targets), &s);
        assert_eq!(cmd.mode(), CommandMode::PositionPd);
        for j in 0..6 {
            assert_eq!(cmd.joints[j].q_des_rad, targets[j]);
            assert_eq!(cmd.joints[j].kp_nm_rad, 30.0);
            assert_eq!(cmd.joints[j].kd_nm_s_rad, 1.5);
        }
    }

    #[test]
    fn a_far_target_is_pulled_in_to_the_torque_limit() {
        let cfg = ControlConfig::default();
        let s = state([0.0, 0.0, 0.5, 0.0, 0.0, 0.5], [0.0; 6]);
        // Hip pitch asked to go 2 rad away: 60 N·m at kp 30 is fine; 4 rad would be 120 N·m.
        let cmd = build(&cfg, Demand::Track([0.0, 2.0, 0.5, 0.0, -2.1, 0.5]), &s);
        assert_eq!(cmd.joints[1].q_des_rad, 2.0);
        assert!((cmd.joints[4].q_des_rad - -2.1).abs() < 1e-6);
        let cmd = build(&cfg, Demand::Track([0.0, 0.5, 2.5, 0.0, 0.0, 0.5]), &s);
        // Knee asked 2.0 rad away = 60 N·m: ok; clamp to 146° first.
        assert!(cmd.joints[2].q_des_rad <= 146f32.to_radians());
        let s = state([0.0, -2.0, 0.5, 0.0, 0.0, 0.5], [0.0; 6]);
        let cmd = build(&cfg, Demand::Track([0.0, 2.0, 0.5, 0.0, 0.0, 0.5]), &s);
        let tau = expected_torque(&cmd.joints[1], -2.0, 0.0);
        assert!((tau - 90.0).abs() < 1e-3, "{tau}");
    }

    #[test]
    fn torque_mode_sends_the_clamped_pd_torque() {
        let cfg = ControlConfig {
            drive_mode: DriveMode::Torque,
            ..Default::default()
        };
        let s = state(
            [0.0, 0.8, 1.6, 0.0, 0.8, 1.6],
            [0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        );
        let cmd = build(&cfg, Demand::Track([0.0, 0.9, 1.6, 0.0, 0.8, 1.6]), &s);
        assert_eq!(cmd.mode(), CommandMode::Torque);
        let t = cmd.joints[1];
        assert_eq!((t.kp_nm_rad, t.kd_nm_s_rad), (0.0, 0.0));
        assert!((t.tau_ff_nm - (30.0 * 0.1 - 1.5 * 1.0)).abs() < 1e-4);
    }

    #[test]
    fn passive_and_damping_are_what_they_say() {
        let cfg = ControlConfig::default();
        let s = JointState::default();
        let p = build(&cfg, Demand::Passive, &s);
        assert_eq!(p.mode(), CommandMode::Disabled);
        assert!(p.joints.iter().all(|t| *t == JointTarget::default()));
        let d = build(&cfg, Demand::Damping, &s);
        assert_eq!(d.mode(), CommandMode::Damping);
        assert!(
            d.joints
                .iter()
                .all(|t| t.kp_nm_rad == 0.0 && t.kd_nm_s_rad == 2.0)
        );
    }
}
