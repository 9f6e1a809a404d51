//! The six motors layered on MuJoCo's joints: the gantry simulator's actuator model
//! ([`sim::joint`]) minus the joint integration. Per MuJoCo step: the command that arrived now
//! goes into the delay line ([`sim::joint::DelayLine`]), the command leaving it runs the
//! motor's PD on the measured joint state, and [`sim::joint::JointParams::motor_torque_nm`]
//! applies torque gain, peak torque, supply band and the torque–speed falloff, with the
//! Stribeck and load-dependent friction added, each joint with its own
//! parameters (`[actuator]` and its `[joints.<name>]`). Armature, viscous damping and Coulomb
//! friction are MuJoCo's (`armature`, `damping`, `frictionloss` in the MJCF, equal to
//! `sim.toml`'s values; a test checks the shipped pair, and a run warns where they differ). The motor PD runs at the MuJoCo step
//! rate (2 kHz), not at `pd_rate_hz`; the velocity clamp is not applied.

use sim::joint::{ActuatorCommand, DelayLine, JointParams, JointParamsError};

use crate::JOINT_COUNT;

/// Six motors, each with its parameters (sim.toml's `[actuator]` and its `[joints.<name>]`).
#[derive(Debug, Clone)]
pub struct Actuators {
    params: [JointParams; JOINT_COUNT],
    lines: [DelayLine; JOINT_COUNT],
    applied: [ActuatorCommand; JOINT_COUNT],
    delay_steps: [usize; JOINT_COUNT],
}

impl Actuators {
    /// Motors stepped every `dt_s`: each `delay_s` becomes a whole number of steps. An error
    /// gives the joint's index with what is wrong.
    pub fn new(
        params: [JointParams; JOINT_COUNT],
        dt_s: f64,
    ) -> Result<Actuators, (usize, JointParamsError)> {
        for (i, p) in params.iter().enumerate() {
            p.validate().map_err(|e| (i, e))?;
        }
        let delay_steps = params.map(|p| {
            if dt_s > 0.0 {
                (p.delay_s / dt_s).round() as usize
            } else {
                0
            }
        });
        Ok(Actuators {
            params,
            lines: std::array::from_fn(|i| {
                DelayLine::new(delay_steps[i], ActuatorCommand::default())
            }),
            applied: [ActuatorCommand::default(); JOINT_COUNT],
            delay_steps,
        })
    }

    /// The same parameters at every joint.
    pub fn uniform(params: JointParams, dt_s: f64) -> Result<Actuators, JointParamsError> {
        Actuators::new([params; JOINT_COUNT], dt_s).map_err(|(_, e)| e)
    }

    /// Each joint's delay in steps.
    pub fn delay_steps(&self) -> [usize; JOINT_COUNT] {
        self.delay_steps
    }

    /// Each joint's parameters.
    pub fn params(&self) -> &[JointParams; JOINT_COUNT] {
        &self.params
    }

    /// The commands the PDs used in the last step (after the delay).
    pub fn applied(&self) -> &[ActuatorCommand; JOINT_COUNT] {
        &self.applied
    }

    /// Motor torques for this step, N·m: `commands` arrive now, the joints are at `q`, `dq`.
    pub fn torques(
        &mut self,
        commands: &[ActuatorCommand; JOINT_COUNT],
        q: &[f64; JOINT_COUNT],
        dq: &[f64; JOINT_COUNT],
    ) -> [f64; JOINT_COUNT] {
        std::array::from_fn(|i| {
            let c = self.lines[i].push_pop(commands[i]);
            self.applied[i] = c;
            let p = &self.params[i];
            let motor = p.motor_torque_nm(c.pd_torque_nm(q[i], dq[i]), dq[i]);
            // The Stribeck and load-dependent friction; MuJoCo's frictionloss is the Coulomb.
            let extra = p.friction_at(dq[i], motor) - p.friction_nm;
            motor - extra * (dq[i] / sim::joint::FRICTION_SMOOTHING_RAD_S).tanh()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> JointParams {
        sim::config::SimConfig::shipped().actuator
    }

    #[test]
    fn commands_take_effect_after_the_delay() {
        let mut p = params();
        p.delay_s = 0.002;
        let mut a = Actuators::uniform(p, 0.0005).unwrap();
        assert_eq!(a.delay_steps(), [4; JOINT_COUNT]);
        let cmd = [ActuatorCommand::torque(5.0); JOINT_COUNT];
        let z = [0.0; JOINT_COUNT];
        for _ in 0..4 {
            assert_eq!(a.torques(&cmd, &z, &z), [0.0; JOINT_COUNT]);
        }
        assert_eq!(a.torques(&cmd, &z, &z), [5.0; JOINT_COUNT]);
    }

    #[test]
    fn torque_is_clamped_and_falls_with_speed_while_motoring() {
        let p = params();
        let mut a = Actuators::uniform(JointParams { delay_s: 0.0, ..p }, 0.0005).unwrap();
        let cmd = [ActuatorCommand::torque(500.0); JOINT_COUNT];
        let z = [0.0; JOINT_COUNT];
        assert_eq!(a.torques(&cmd, &z, &z)[0], p.torque_limit_nm);
        // Half the no-load speed, motoring: half the torque (falloff from 0 rad/s).
        let half = [0.5 * p.no_load_speed_rad_s; JOINT_COUNT];
        let t = a.torques(&cmd, &z, &half)[0];
        assert!((t - 0.5 * p.torque_limit_nm).abs() < 1e-9, "{t}");
        // Braking (torque against the motion): full torque.
        let back = half.map(|v| -v);
        assert_eq!(a.torques(&cmd, &z, &back)[0], p.torque_limit_nm);
        // The PD uses the measured state.
        let pd = [ActuatorCommand::pd(0.5, 30.0, 1.5); JOINT_COUNT];
        let t = a.torques(&pd, &[0.4; JOINT_COUNT], &[0.2; JOINT_COUNT])[0];
        assert!((t - (30.0 * 0.1 - 1.5 * 0.2)).abs() < 1e-9, "{t}");
    }
}
