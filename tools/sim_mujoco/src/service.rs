//! The `apf-sim-mujoco` process: the Agile-PF MJCF in MuJoCo in real time as a
//! [`sim::plant::Plant`], run by the gantry simulator's own device loop
//! ([`sim::plant::run`]: the same ptys, board firmware, IMU framing, faults and unplugging),
//! so the drivers cannot tell the backends apart.
//!
//! Each tick the plant runs as many MuJoCo steps as real time has advanced (two per tick at
//! the model's 0.5 ms; more after a late wake-up), each with the actuator model's torques,
//! the hoist release and the pushes that are due, and plays the walk script's stick events on
//! the joystick. Nothing on this path allocates, locks or logs. At the end it logs (and with `--summary FILE` writes) a JSON summary:
//! whether the robot fell, how far the base travelled after the release.

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Parser;
use devices::hipnuc::HI91_FRAME_LEN;
use sim::imu::ImuSensor;
use sim::joint::ActuatorCommand;
use sim::joint::JointState;
use sim::pad::PadScript;
use sim::plant::Plant;
use sim::pty::PtyDevice;

use crate::JOINT_COUNT;
use crate::actuator::Actuators;
use crate::config::{CommandScript, MujocoConfig, Push, ScriptTime};
use crate::model::MjRobot;
use devices::joystick::JoystickMapping;
use shm_types::{Bus, ControlStatus, SafetyState, StateReason};
use sim::config::{EventKind, JoystickParams, ScriptedEvent};

/// Command line of `apf-sim-mujoco`: every `apf-sim` flag, plus the MuJoCo ones.
#[derive(Debug, Parser)]
#[command(
    name = "apf-sim-mujoco",
    about = "Simulated Agile-PF on a floating base in MuJoCo, behind device ptys"
)]
pub struct MujocoArgs {
    /// The `apf-sim` flags (`--config` is the sim.toml with actuator, IMU, board, faults).
    #[command(flatten)]
    pub sim: sim::service::Args,
    /// The MuJoCo backend's file (default: tools/sim_mujoco/sim_mujoco.toml, compiled in).
    #[arg(long)]
    pub mujoco_config: Option<PathBuf>,
    /// MJCF file (overrides `model` in the file).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Release the hoist at this simulated time, s (overrides `hoist.release_s` and
    /// `hoist.release_on_policy`).
    #[arg(long, conflicts_with = "no_release")]
    pub release_at: Option<f64>,
    /// Delay every motor command by this much before it acts, ms (overrides the sim
    /// config's `actuator.delay_s`): an injected action delay.
    #[arg(long)]
    pub actuator_delay_ms: Option<f64>,
    /// Never release the hoist.
    #[arg(long)]
    pub no_release: bool,
    /// A velocity kick on the base: `T:DVX,DVY,DVZ` (s, m/s), repeatable; replaces the file's.
    #[arg(long, value_parser = parse_push)]
    pub push: Vec<Push>,
    /// Write the run summary (JSON) here at the end.
    #[arg(long)]
    pub summary: Option<PathBuf>,
    /// Write the base's trajectory (CSV, 100 Hz, at most the first 10 min) here at the end.
    #[arg(long)]
    pub trace: Option<PathBuf>,
}

/// One row of `--trace`: the base at a simulated time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceRow {
    /// Simulated time, s.
    pub t_s: f64,
    /// Base position (world), m.
    pub pos_m: [f64; 3],
    /// Base linear velocity (world), m/s.
    pub vel_mps: [f64; 3],
    /// Forward and sideways velocity in the heading frame (yaw only), m/s.
    pub v_heading_mps: [f64; 2],
    /// Yaw rate (gyro z), rad/s.
    pub yaw_rate_radps: f64,
    /// Whether the hoist holds the base.
    pub hoisted: bool,
    /// The scripted command now: forward velocity, m/s, and yaw rate, rad/s.
    pub cmd: [f64; 2],
    /// Released and not yet stopped (control's orderly stop at the end of a run puts the
    /// robot down): the rows a walk plot shows.
    pub driving: bool,
}

/// Rows kept by `--trace` (10 min at 100 Hz), allocated before the loop starts.
pub const TRACE_CAPACITY: usize = 60_000;

impl TraceRow {
    /// The base of `robot` now.
    pub fn of(robot: &MjRobot, cmd: [f64; 2], driving: bool) -> TraceRow {
        let imu = robot.imu();
        let [w, x, y, z] = imu.quat_wxyz;
        let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
        let v = robot.base_velocity_mps();
        let (s, c) = yaw.sin_cos();
        TraceRow {
            t_s: robot.time_s(),
            pos_m: robot.base_position_m(),
            vel_mps: v,
            v_heading_mps: [c * v[0] + s * v[1], -s * v[0] + c * v[1]],
            yaw_rate_radps: imu.gyro_radps[2],
            hoisted: robot.hoist_engaged(),
            cmd,
            driving,
        }
    }

    /// The CSV header of [`TraceRow::csv`].
    pub const CSV_HEADER: &'static str = "t_s,x_m,y_m,z_m,vx_world_mps,vy_world_mps,vz_world_mps,v_forward_mps,v_left_mps,yaw_rate_radps,hoisted,cmd_vx_mps,cmd_yaw_rate_radps,driving";

    /// One CSV line.
    pub fn csv(&self) -> String {
        format!(
            "{:.4},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{},{:.4},{:.4},{}",
            self.t_s,
            self.pos_m[0],
            self.pos_m[1],
            self.pos_m[2],
            self.vel_mps[0],
            self.vel_mps[1],
            self.vel_mps[2],
            self.v_heading_mps[0],
            self.v_heading_mps[1],
            self.yaw_rate_radps,
            u8::from(self.hoisted),
            self.cmd[0],
            self.cmd[1],
            u8::from(self.driving),
        )
    }
}

fn parse_push(s: &str) -> Result<Push, String> {
    let (t, v) = s
        .split_once(':')
        .ok_or_else(|| format!("`{s}`: expected T:DVX,DVY,DVZ"))?;
    let num = |x: &str| {
        x.trim()
            .parse::<f64>()
            .map_err(|e| format!("`{x}` in `{s}`: {e}"))
    };
    let parts: Vec<&str> = v.split(',').collect();
    if parts.len() != 3 {
        return Err(format!("`{s}`: expected three velocity components"));
    }
    Ok(Push {
        t_s: num(t)?,
        dv_mps: [num(parts[0])?, num(parts[1])?, num(parts[2])?],
    })
}

impl MujocoArgs {
    /// The MuJoCo configuration with the command line applied and checked.
    pub fn resolve_mujoco_config(&self) -> anyhow::Result<MujocoConfig> {
        let (mut c, name) = match &self.mujoco_config {
            Some(p) => (MujocoConfig::load(p)?, p.display().to_string()),
            None => (
                MujocoConfig::shipped(),
                crate::config::SHIPPED_PATH.to_owned(),
            ),
        };
        if let Some(m) = &self.model {
            c.model = m.display().to_string();
        }
        if let Some(t) = self.release_at {
            c.hoist.release_s = Some(t);
            c.hoist.release_on_policy = false;
        }
        if self.no_release {
            c.hoist.release_s = None;
            c.hoist.release_on_policy = false;
        }
        if !self.push.is_empty() {
            c.pushes = self.push.clone();
        }
        c.validate().map_err(|(key, why)| {
            anyhow::anyhow!("sim_mujoco config {name} (with command-line overrides): `{key}` {why}")
        })?;
        Ok(c)
    }
}

/// `apf-sim-mujoco ARGS...` (`args[0]` is the program name), as `apf service sim-mujoco`
/// runs it.
pub fn main_from_args(args: Vec<String>) -> anyhow::Result<()> {
    let args = MujocoArgs::try_parse_from(args)?;
    run(&args)
}

/// What a run did, for the walk test's report.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RunSummary {
    /// Simulated time, s.
    pub sim_time_s: f64,
    /// When the control service was first seen in the policy state, s (with
    /// `hoist.release_on_policy`).
    pub policy_seen_at_s: Option<f64>,
    /// When the hoist let go, s (`None`: it never did).
    pub released_at_s: Option<f64>,
    /// When control left the policy state after the release (at the end of a run, control
    /// goes to damping and the robot sinks), s: scoring stops there.
    pub policy_ended_at_s: Option<f64>,
    /// When the command script's `end_s` came, s: distance and tracking stop there.
    pub script_ended_at_s: Option<f64>,
    /// Whether the robot fell (base too low or tilted too far) after the release.
    pub fell: bool,
    /// When it fell, s.
    pub fell_at_s: Option<f64>,
    /// How far the base went while the script asked it to move: the horizontal displacement
    /// over each segment with a linear velocity command, added up, m. Without a script: from
    /// the release to the end of scoring.
    pub distance_m: f64,
    /// What the command script asked for (speed × time over those segments), m.
    pub commanded_distance_m: Option<f64>,
    /// Horizontal displacement from the release to the end of scoring (the script's end, or
    /// the orderly stop), standing phases included, m.
    pub total_distance_m: f64,
    /// RMS of forward base velocity (heading frame) minus the commanded one, sampled at
    /// 50 Hz after the release, leaving out `command.settle_s` after each change, m/s.
    pub vx_tracking_rms: Option<f64>,
    /// Samples behind `vx_tracking_rms`.
    pub tracking_samples: u64,
    /// Base position at the end, m.
    pub final_base_m: [f64; 3],
    /// Pushes applied.
    pub pushes_applied: usize,
    /// Loop wake-ups that came a whole period late.
    pub loop_overruns: u64,
}

/// Hoist, pushes, commands, tracking and fall detection over simulated time.
#[derive(Debug)]
struct Script {
    hoist: crate::config::Hoist,
    script_time: ScriptTime,
    pushes: Vec<Push>,
    next_push: usize,
    command: Option<CommandScript>,
    fall: crate::config::Fall,
    policy_seen_at_s: Option<f64>,
    released_at: Option<(f64, [f64; 3])>,
    policy_ended: Option<(f64, [f64; 3])>,
    script_ended: Option<(f64, [f64; 3])>,
    /// The segment being scored and where the base was when it began.
    segment: Option<(usize, [f64; 3])>,
    moved_m: f64,
    fell_at_s: Option<f64>,
    next_sample_s: f64,
    err2: f64,
    samples: u64,
}

/// Tracking is sampled at the policy rate.
const TRACKING_PERIOD_S: f64 = 0.02;

impl Script {
    fn new(mj: &MujocoConfig) -> Script {
        Script {
            hoist: mj.hoist,
            script_time: mj.script_time,
            pushes: mj.pushes.clone(),
            next_push: 0,
            command: mj.command.clone(),
            fall: mj.fall,
            policy_seen_at_s: None,
            released_at: None,
            policy_ended: None,
            script_ended: None,
            segment: None,
            moved_m: 0.0,
            fell_at_s: None,
            next_sample_s: 0.0,
            err2: 0.0,
            samples: 0,
        }
    }

    /// Control's safety state at simulated time `t_s` (from the bus): the policy state
    /// starts the release; the orderly stop at the end of a run (damping, reason shutdown)
    /// after the release ends the scoring, as the robot then sinks. Any other exit from the
    /// policy is the run's own doing and stays scored (a fault in damping ends in a fall).
    fn control_state(&mut self, status: &ControlStatus, robot: &MjRobot, t_s: f64) {
        if status.state() == SafetyState::Policy {
            self.policy_seen_at_s.get_or_insert(t_s);
        } else if self.released_at.is_some()
            && self.policy_ended.is_none()
            && status.reason() == StateReason::Shutdown
        {
            self.policy_ended = Some((t_s, robot.base_position_m()));
        }
    }

    /// Whether falls and tracking are being scored.
    fn scoring(&self) -> bool {
        self.released_at.is_some() && self.policy_ended.is_none() && self.fell_at_s.is_none()
    }

    /// The script's clock at simulated time `t_s` (`None` before the release, on the
    /// release clock).
    fn script_now(&self, t_s: f64) -> Option<f64> {
        match self.script_time {
            ScriptTime::Sim => Some(t_s),
            ScriptTime::Release => self.released_at.map(|(r, _)| t_s - r),
        }
    }

    /// The command in force at simulated time `t_s`: forward velocity and yaw rate.
    fn command_now(&self, t_s: f64) -> [f64; 2] {
        match (&self.command, self.script_now(t_s)) {
            (Some(c), Some(st)) => {
                let seg = c.at(st);
                [seg.vx_mps, seg.yaw_rate_radps]
            }
            _ => [0.0; 2],
        }
    }

    /// Before a step at time `t_s`.
    fn before_step(&mut self, robot: &mut MjRobot, t_s: f64) {
        let due = match (self.hoist.release_s, self.policy_seen_at_s) {
            (Some(r), _) => t_s >= r,
            (None, Some(p)) => t_s >= p + self.hoist.release_delay_s,
            (None, None) => false,
        };
        if due && self.released_at.is_none() {
            robot.set_hoist(false);
            self.released_at = Some((t_s, robot.base_position_m()));
            self.next_sample_s = t_s;
        }
        let Some(st) = self.script_now(t_s) else {
            return;
        };
        while let Some(p) = self.pushes.get(self.next_push)
            && p.t_s <= st
        {
            robot.kick(p.dv_mps);
            self.next_push += 1;
        }
    }

    /// After a step.
    fn after_step(&mut self, robot: &MjRobot) {
        if !self.scoring() {
            return;
        }
        let p = robot.base_position_m();
        let [_, x, y, _] = robot.imu().quat_wxyz;
        let cos_tilt = 1.0 - 2.0 * (x * x + y * y);
        let t_s = robot.time_s();
        if p[2] < self.fall.min_base_height_m || cos_tilt < self.fall.max_tilt_rad.cos() {
            self.fell_at_s = Some(t_s);
            return;
        }
        if self.script_ended.is_some() || t_s < self.next_sample_s {
            return;
        }
        self.next_sample_s += TRACKING_PERIOD_S;
        if let (Some(c), Some(st)) = (&self.command, self.script_now(t_s)) {
            let ended = c.end_s.is_some_and(|e| st >= e);
            let index = c.index_at(st);
            if ended || index != self.segment.map(|(i, _)| i) {
                // A segment is over: add what it moved if it asked for motion.
                if let Some((i, from)) = self.segment {
                    let seg = c.segments[i];
                    if seg.vx_mps != 0.0 || seg.vy_mps != 0.0 {
                        self.moved_m += (p[0] - from[0]).hypot(p[1] - from[1]);
                    }
                }
                self.segment = index.map(|i| (i, p));
            }
            if ended {
                self.script_ended = Some((t_s, p));
                return;
            }
            let seg = c.at(st);
            if st - seg.t_s >= c.settle_s {
                let v = TraceRow::of(robot, [0.0; 2], true).v_heading_mps[0];
                self.err2 += (v - seg.vx_mps).powi(2);
                self.samples += 1;
            }
        }
    }

    fn summary(&self, robot: &MjRobot, loop_overruns: u64) -> RunSummary {
        let end = robot.base_position_m();
        // Scored up to the script's end or the orderly stop, whichever came first.
        let (scored_until_s, scored_end) = match (self.script_ended, self.policy_ended) {
            (Some(a), Some(b)) => {
                if a.0 <= b.0 {
                    a
                } else {
                    b
                }
            }
            (Some(a), None) | (None, Some(a)) => a,
            (None, None) => (robot.time_s(), end),
        };
        let total_distance_m = self.released_at.map_or(0.0, |(_, p)| {
            ((scored_end[0] - p[0]).powi(2) + (scored_end[1] - p[1]).powi(2)).sqrt()
        });
        // A segment still running when scoring stopped counts up to there.
        let mut moved_m = self.moved_m;
        if let (Some(c), None, Some((i, from))) = (&self.command, self.script_ended, self.segment) {
            let seg = c.segments[i];
            if seg.vx_mps != 0.0 || seg.vy_mps != 0.0 {
                moved_m += (scored_end[0] - from[0]).hypot(scored_end[1] - from[1]);
            }
        }
        let distance_m = if self.command.is_some() {
            moved_m
        } else {
            total_distance_m
        };
        let t_s = scored_until_s;
        let commanded_distance_m = self
            .command
            .as_ref()
            .map(|c| self.script_now(t_s).map_or(0.0, |st| c.distance_m(st)));
        RunSummary {
            sim_time_s: robot.time_s(),
            policy_seen_at_s: self.policy_seen_at_s,
            released_at_s: self.released_at.map(|(t, _)| t),
            policy_ended_at_s: self.policy_ended.map(|(t, _)| t),
            script_ended_at_s: self.script_ended.map(|(t, _)| t),
            fell: self.fell_at_s.is_some(),
            fell_at_s: self.fell_at_s,
            distance_m,
            commanded_distance_m,
            total_distance_m,
            vx_tracking_rms: (self.samples > 0).then(|| (self.err2 / self.samples as f64).sqrt()),
            tracking_samples: self.samples,
            final_base_m: end,
            pushes_applied: self.next_push,
            loop_overruns,
        }
    }
}

/// The joystick events that put the sticks where `cmd` asks (at each segment's start, on
/// the script's clock), for sensing's `mapping`; an error names the segment that asks for
/// more than full deflection.
pub fn command_events(
    cmd: &CommandScript,
    mapping: &JoystickMapping,
) -> anyhow::Result<Vec<ScriptedEvent>> {
    let mut events = Vec::with_capacity(3 * cmd.segments.len());
    for (i, seg) in cmd.segments.iter().enumerate() {
        for (axis, v, key) in [
            (mapping.vx, seg.vx_mps, "vx_mps"),
            (mapping.vy, seg.vy_mps, "vy_mps"),
            (mapping.yaw_rate, seg.yaw_rate_radps, "yaw_rate_radps"),
        ] {
            let full = f64::from(axis.scale.abs());
            if v.abs() > full * (1.0 + 1e-6) {
                bail!(
                    "command.segments[{i}].{key}: {v} is beyond full stick ({full} in sensing's mapping)"
                );
            }
            events.push(ScriptedEvent {
                t_s: seg.t_s,
                kind: EventKind::Axis,
                number: axis.axis,
                value: axis.raw_for(v as f32),
            });
        }
    }
    Ok(events)
}

/// The Agile-PF in MuJoCo as the device loop's [`Plant`]: the model, the actuator model
/// between the board's commands and MuJoCo's joint torques, its IMU, the run's script (hoist,
/// pushes, commands, scoring, fed control's state from the bus) and the trace.
struct MjPlant {
    robot: MjRobot,
    actuators: Actuators,
    dt_s: f64,
    tau: [f64; JOINT_COUNT],
    imu: ImuSensor,
    script: Script,
    status: Option<shm_types::Subscriber<ControlStatus>>,
    command_pad: Option<JoystickParams>,
    command_script: PadScript,
    ticks: u64,
    trace: Option<Vec<TraceRow>>,
}

impl Plant for MjPlant {
    fn time_s(&self) -> f64 {
        self.robot.time_s()
    }

    fn before_tick(&mut self, t_s: f64) {
        if let Some(sub) = &self.status
            && let Ok(Some(st)) = sub.latest()
        {
            self.script.control_state(&st, &self.robot, t_s);
        }
    }

    fn advance(&mut self, until_s: f64, commands: &[ActuatorCommand; JOINT_COUNT]) {
        while self.robot.time_s() + 0.5 * self.dt_s < until_s {
            let now_s = self.robot.time_s();
            self.script.before_step(&mut self.robot, now_s);
            self.tau =
                self.actuators
                    .torques(commands, &self.robot.joint_q(), &self.robot.joint_dq());
            self.robot.step(&self.tau);
            self.script.after_step(&self.robot);
        }
    }

    fn joint_state(&self) -> [JointState; JOINT_COUNT] {
        let (q, dq) = (self.robot.joint_q(), self.robot.joint_dq());
        std::array::from_fn(|i| JointState {
            q_rad: q[i],
            dq_rad_s: dq[i],
            tau_nm: self.tau[i],
            ..JointState::default()
        })
    }

    fn imu_frame(&mut self, device_ms: u32) -> [u8; HI91_FRAME_LEN] {
        let r = self.robot.imu();
        self.imu
            .frame(r.quat_wxyz, r.gyro_radps, r.accel_mps2, device_ms)
    }

    fn after_tick(&mut self, t_s: f64, pad: Option<&mut PtyDevice>) {
        self.ticks += 1;
        if let Some(trace) = &mut self.trace
            && self.ticks.is_multiple_of(10)
            && trace.len() < TRACE_CAPACITY
        {
            let driving = self.script.released_at.is_some() && self.script.policy_ended.is_none();
            trace.push(TraceRow::of(
                &self.robot,
                self.script.command_now(self.robot.time_s()),
                driving,
            ));
        }
        if let (Some(p), Some(cmd), Some(st)) =
            (pad, &self.command_pad, self.script.script_now(t_s))
        {
            self.command_script.pump(p, cmd, st);
        }
    }
}

/// MuJoCo applies armature, damping and friction loss from the MJCF; the sim config states
/// them too (for the gantry simulator). Where they differ the MJCF is what runs: say so.
fn warn_where_the_model_differs(robot: &MjRobot, params: &[sim::joint::JointParams; JOINT_COUNT]) {
    let gears = robot.gears();
    for (i, [armature, damping, friction]) in robot.joint_dynamics().into_iter().enumerate() {
        let p = params[i];
        if (gears[i] - 1.0).abs() > 1e-9 && (gears[i] - p.torque_gain).abs() > 1e-9 {
            tracing::warn!(
                "joint {}: the model's motor has gear {}, the sim config's torque_gain is {}: \
                 the sim config's runs (the torques go in as torque / gear)",
                robots::agile_pf_joint_names()[i],
                gears[i],
                p.torque_gain
            );
        }
        if p.gravity_nm != 0.0 {
            tracing::warn!(
                "joint {}: gravity_nm {} in the sim config is the gantry's; MuJoCo takes gravity \
                 from the bodies and does not apply it",
                robots::agile_pf_joint_names()[i],
                p.gravity_nm
            );
        }
        for (key, model, config) in [
            ("armature", armature, p.armature_kgm2),
            ("damping", damping, p.damping_nms_per_rad),
            ("frictionloss", friction, p.friction_nm),
        ] {
            if (model - config).abs() > 1e-9 * config.abs().max(1.0) {
                tracing::warn!(
                    "joint {}: the model's {key} is {model}, the sim config says {config}: \
                     MuJoCo applies the model's",
                    robots::agile_pf_joint_names()[i]
                );
            }
        }
    }
}

/// The process: the sim config and the MuJoCo config read, the model loaded and placed, the
/// hoist's bus watch, the actuators, then the device loop; its summary and trace written.
fn run(args: &MujocoArgs) -> anyhow::Result<()> {
    let config = sim_config(args)?;
    let mj = args.resolve_mujoco_config()?;
    let command_pad = command_pad(&mj, &config)?;
    let robot = load_robot(&mj)?;
    let dt_s = robot.timestep_s();
    let (status, watch) = hoist_status(&mj)?;
    let actuators = Actuators::new(std::array::from_fn(|i| config.actuator_of(i)), dt_s).map_err(
        |(i, e)| {
            anyhow::anyhow!(
                "sim config: `joints.{}.{}` (or `actuator.{}`) {}",
                robots::agile_pf_joint_names()[i],
                e.key,
                e.key,
                e.why
            )
        },
    )?;
    warn_where_the_model_differs(&robot, actuators.params());
    let describe = format!(
        "; MuJoCo step {} ms, actuator delay {:?} steps, hoist release {:?} s, {} pushes",
        dt_s * 1e3,
        actuators.delay_steps(),
        mj.hoist.release_s,
        mj.pushes.len()
    );
    let mut plant = MjPlant {
        robot,
        actuators,
        dt_s,
        tau: [0.0; JOINT_COUNT],
        imu: ImuSensor::new(config.imu),
        script: Script::new(&mj),
        status,
        command_pad,
        command_script: PadScript::default(),
        ticks: 0,
        trace: args
            .trace
            .is_some()
            .then(|| Vec::with_capacity(TRACE_CAPACITY)),
    };
    let stats = sim::plant::run(
        "apf-sim-mujoco",
        &config,
        &args.sim.common,
        args.sim.dev_dir.as_deref(),
        &mut plant,
        &describe,
    )?;
    // Kept to the end: the registry watch behind the status subscriber.
    drop(watch);
    write_outputs(args, &plant, stats.overruns)
}

/// The sim config of the command line, `--actuator-delay-ms` (when given) replacing every
/// joint's delay.
fn sim_config(args: &MujocoArgs) -> anyhow::Result<sim::config::SimConfig> {
    let mut config = args.sim.resolve_config()?;
    if let Some(ms) = args.actuator_delay_ms {
        if !(ms.is_finite() && ms >= 0.0) {
            bail!("--actuator-delay-ms {ms}: must be >= 0");
        }
        config.actuator.delay_s = ms * 1e-3;
        for o in config.joints.values_mut() {
            o.delay_s = None;
        }
    }
    Ok(config)
}

/// The walk script's stick events, on the script's clock (no initial-state events: the
/// sim.toml's joystick sends those); `None` without a `command` script.
fn command_pad(
    mj: &MujocoConfig,
    config: &sim::config::SimConfig,
) -> anyhow::Result<Option<JoystickParams>> {
    let Some(cmd) = &mj.command else {
        return Ok(None);
    };
    if !config.joystick.enabled {
        bail!(
            "sim_mujoco config `command` plays on the joystick pty: set [joystick] enabled = true in the sim config"
        );
    }
    let mapping = if cmd.mapping.is_empty() {
        JoystickMapping::default()
    } else {
        let text = std::fs::read_to_string(&cmd.mapping)
            .with_context(|| format!("cannot read command.mapping {}", cmd.mapping))?;
        JoystickMapping::from_toml(&text)
            .with_context(|| format!("command.mapping {}", cmd.mapping))?
    };
    Ok(Some(JoystickParams {
        enabled: true,
        buttons: 0,
        axes: 0,
        events: command_events(cmd, &mapping)?,
    }))
}

/// The config's model (the shipped Agile-PF without one), refused without a floating base,
/// placed at the initial pose and hung on the hoist.
fn load_robot(mj: &MujocoConfig) -> anyhow::Result<MjRobot> {
    let mut robot = match mj.model_path() {
        Some(p) => MjRobot::from_xml_file(&p, &mj.names)?,
        None => MjRobot::agile_pf()?,
    };
    if !robot.is_floating() {
        bail!("the MJCF has no free joint on the base: apf-sim is the fixed-base simulator");
    }
    robot.place(mj.initial.base_m, &mj.initial.q_rad);
    robot.set_hoist(true);
    Ok(robot)
}

/// With `release_on_policy`, the hoist waits for control's status on the bus: its subscriber
/// (trusting only the set's control, `shm_types::trust`) and the registry watch behind it.
type HoistStatus = (
    Option<shm_types::Subscriber<ControlStatus>>,
    Option<shm_types::PeerWatch>,
);

/// The bus subscription [`HoistStatus`] says, none without `release_on_policy`.
fn hoist_status(mj: &MujocoConfig) -> anyhow::Result<HoistStatus> {
    if !mj.hoist.release_on_policy {
        return Ok((None, None));
    }
    let bus = Bus::from_env("sim-mujoco").context("apf-sim-mujoco cannot open the bus")?;
    // Only the set's control may release the hoist (shm_types::trust).
    let watch = shm_types::PeerWatch::from_env().context("reading the run folder's registry")?;
    let peers = watch.as_ref().map(shm_types::PeerWatch::peers);
    let sub = bus
        .control_status()
        .context("control_status")?
        .subscriber(1)
        .context("control_status subscriber")?
        .trusting(peers);
    Ok((Some(sub), watch))
}

/// Logs the run's summary (`overruns` loop ticks late) and writes it and the trace where the
/// command line asks, their folders created.
fn write_outputs(args: &MujocoArgs, plant: &MjPlant, overruns: u64) -> anyhow::Result<()> {
    let summary = plant.script.summary(&plant.robot, overruns);
    let json = serde_json::to_string(&summary).context("summary")?;
    tracing::info!("apf-sim-mujoco summary {json}");
    for p in [&args.trace, &args.summary].into_iter().flatten() {
        if let Some(dir) = p.parent()
            && !dir.as_os_str().is_empty()
        {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
        }
    }
    if let (Some(p), Some(trace)) = (&args.trace, &plant.trace) {
        let mut text = String::with_capacity(trace.len() * 100 + 200);
        text.push_str(TraceRow::CSV_HEADER);
        text.push('\n');
        for r in trace {
            text.push_str(&r.csv());
            text.push('\n');
        }
        std::fs::write(p, text).with_context(|| format!("cannot write --trace {}", p.display()))?;
    }
    if let Some(p) = &args.summary {
        std::fs::write(p, format!("{json}\n"))
            .with_context(|| format!("cannot write --summary {}", p.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_command_line_has_apf_sims_flags_and_the_mujoco_ones() {
        let a = MujocoArgs::try_parse_from([
            "apf-sim-mujoco",
            "--imu-drop-rate",
            "0.1",
            "--release-at",
            "2.5",
            "--push",
            "4:0,0.5,0",
            "--push",
            "6:-0.3,0,0",
            "--cpu",
            "1",
        ])
        .unwrap();
        assert_eq!(
            a.sim.resolve_config().unwrap().faults.imu_link.drop_rate,
            0.1
        );
        let c = a.resolve_mujoco_config().unwrap();
        assert_eq!(c.hoist.release_s, Some(2.5));
        assert_eq!(c.pushes.len(), 2);
        assert_eq!(c.pushes[1].dv_mps, [-0.3, 0.0, 0.0]);
        let a = MujocoArgs::try_parse_from([
            "apf-sim-mujoco",
            "--push",
            "6:1,2,3",
            "--push",
            "4:0,0,0",
        ])
        .unwrap();
        let e = a.resolve_mujoco_config().unwrap_err().to_string();
        assert!(e.contains("pushes[1].t_s"), "{e}");
        assert!(MujocoArgs::try_parse_from(["apf-sim-mujoco", "--push", "1:0,1"]).is_err());
        assert!(
            MujocoArgs::try_parse_from(["apf-sim-mujoco", "--release-at", "1", "--no-release"])
                .is_err()
        );
    }

    #[test]
    fn imu_frames_carry_mujocos_sensors_and_decode_with_the_driver_codec() {
        let mut p = sim::config::SimConfig::shipped().imu;
        p.accel_noise_mps2 = 0.0;
        p.gyro_noise_radps = 0.0;
        p.gyro_bias_radps = [0.0; 3];
        let mut imu = ImuSensor::new(p);
        let mut robot = MjRobot::agile_pf().unwrap();
        robot.place([0.0, 0.0, 0.296], &[0.0, 0.8, 1.6, 0.0, 0.8, 1.6]);
        for _ in 0..20 {
            robot.step(&[0.0; JOINT_COUNT]);
        }
        // Mid-fall, so every sensor reads something other than rest.
        let r = robot.imu();
        let s = imu.measure(r.quat_wxyz, r.gyro_radps, r.accel_mps2, 7);
        assert_eq!(s.device_time_ms, 7);
        assert_eq!(s.accel_mps2, r.accel_mps2.map(|a| a as f32));
        assert_eq!(s.gyro_radps, r.gyro_radps.map(|w| w as f32));
        assert_eq!(s.quat_wxyz, r.quat_wxyz.map(|q| q as f32));
        assert!((f64::from(s.accel_mps2[2]) - 9.81).abs() < 1.0, "{s:?}");
        // Through the driver's decoder: the same values at the wire's resolution.
        let frame = imu.frame(r.quat_wxyz, r.gyro_radps, r.accel_mps2, 7);
        let mut dec = devices::hipnuc::Decoder::new();
        let mut got = Vec::new();
        dec.decode(&frame, |p| match p {
            devices::hipnuc::Packet::Hi91(h) => got.push(h.to_sample()),
        });
        assert_eq!(got.len(), 1);
        let d = got[0];
        assert_eq!(d.device_time_ms, 7);
        for i in 0..3 {
            assert!(
                (d.accel_mps2[i] - s.accel_mps2[i]).abs() < 1e-3,
                "{d:?} vs {s:?}"
            );
            assert!(
                (d.gyro_radps[i] - s.gyro_radps[i]).abs() < 1e-3,
                "{d:?} vs {s:?}"
            );
        }
    }
}
