//! The four stages' work, independent of the transport: each implementation moves the messages
//! and calls these, so every figure is taken at the same point in every implementation.
//!
//! Hops are measured where the message arrives, from the stamp its sender set just before
//! handing it over (`header.publish_time_ns`); the end-to-end figure is the control output's
//! hand-over time minus the sensor sample's creation stamp (`header.sample_time_ns`, carried
//! through the command).

use crate::record::Results;
use crate::timing::monotonic_ns;
use crate::{ImuSample, JointCommand, POLICY_DIVIDER, PolicyAction, SENSOR_PERIOD_NS, Window};
use inference::{Backend, MlpBackend};
use shm_types::{JOINT_COUNT, JointTarget, action_flags};
use std::path::PathBuf;

/// The reference actor network (Agile-PF, 46 observations → 6 actions).
pub fn reference_model() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../services/inference/fixtures/agile_pf_actor.onnx"
    ))
}

/// The sensor source: makes one sample per tick, stamped at creation.
pub struct SensorStage {
    window: Window,
    seq: u64,
    last_origin_ns: u64,
    /// Figures: wake-up lateness and the interval jitter.
    pub results: Results,
}

impl SensorStage {
    /// A source for `window`.
    pub fn new(window: Window) -> SensorStage {
        SensorStage {
            window,
            seq: 0,
            last_origin_ns: 0,
            results: Results::new("sensor", &["wake_lateness", "interval_jitter"]),
        }
    }

    /// The next sample, stamped now; `None` once the window's samples are all sent.
    pub fn sample(&mut self) -> Option<ImuSample> {
        if self.seq >= self.window.total_samples {
            return None;
        }
        self.seq += 1;
        let now = monotonic_ns();
        let t = self.seq as f32 * 0.002;
        let mut imu = ImuSample::default();
        imu.header.seq = self.seq;
        imu.header.sample_time_ns = now;
        imu.header.publish_time_ns = now;
        let half = 0.05 * t.sin();
        imu.quat_wxyz = [half.cos(), half.sin(), 0.0, 0.0];
        imu.gyro_rad_s = [0.1 * t.cos(), 0.05, -0.02];
        imu.accel_m_s2 = [0.0, 0.3 * half, 9.81];
        imu.device_time_us = now / 1_000;
        if self.window.measured(self.seq) && self.last_origin_ns != 0 {
            let dt = now - self.last_origin_ns;
            self.results
                .record("interval_jitter", dt.abs_diff(SENSOR_PERIOD_NS));
        }
        self.last_origin_ns = now;
        Some(imu)
    }

    /// Whether this sample also goes to the policy (every tenth).
    pub fn for_policy(imu: &ImuSample) -> bool {
        imu.header.seq.is_multiple_of(POLICY_DIVIDER)
    }

    /// Records one wake-up's lateness (ns after its deadline).
    pub fn woke(&mut self, lateness_ns: u64) {
        if self.window.measured(self.seq + 1) {
            self.results.record("wake_lateness", lateness_ns);
        }
    }
}

/// The policy: the project's `mlp` engine on the reference actor.
pub struct PolicyStage {
    window: Window,
    model: MlpBackend,
    last_raw: [f32; JOINT_COUNT],
    seq: u64,
    /// Figures: sensor → policy hop and the network's run time.
    pub results: Results,
    /// Saw the last sample the policy gets.
    pub done: bool,
}

impl PolicyStage {
    /// Loads the reference network.
    pub fn new(window: Window) -> anyhow::Result<PolicyStage> {
        let file = reference_model();
        let model = MlpBackend::load(&file)
            .map_err(|e| anyhow::anyhow!("policy: cannot load {}: {e}", file.display()))?;
        anyhow::ensure!(
            model.inputs()[0].len() >= 27 && model.outputs()[0].len() == JOINT_COUNT,
            "policy: {} is not a 6-action actor",
            file.display()
        );
        Ok(PolicyStage {
            window,
            model,
            last_raw: [0.0; JOINT_COUNT],
            seq: 0,
            results: Results::new("policy", &["sensor_to_policy", "inference"]),
            done: false,
        })
    }

    /// One policy step on `imu`, received at `recv_ns`.
    pub fn step(&mut self, imu: &ImuSample, recv_ns: u64) -> PolicyAction {
        let measured = self.window.measured(imu.header.seq);
        if measured {
            let hop = recv_ns.saturating_sub(imu.header.publish_time_ns);
            self.results.record("sensor_to_policy", hop);
        }
        self.done = imu.header.seq + POLICY_DIVIDER > self.window.total_samples;
        let obs_start = monotonic_ns();
        let obs = self.model.input_mut(0);
        obs.fill(0.0);
        for (o, g) in obs[0..3].iter_mut().zip(imu.gyro_rad_s) {
            *o = 0.25 * g;
        }
        obs[3..6].copy_from_slice(&imu.projected_gravity());
        obs[21..27].copy_from_slice(&self.last_raw);
        let start = monotonic_ns();
        let ok = self.model.run().is_ok();
        let end = monotonic_ns();
        if measured {
            self.results.record("inference", end - start);
        }
        self.seq += 1;
        let mut a = PolicyAction::default();
        for (i, raw) in self.model.output(0).iter().enumerate().take(JOINT_COUNT) {
            a.raw[i] = raw.clamp(-10.0, 10.0);
            a.q_target_rad[i] = 0.25 * a.raw[i];
        }
        self.last_raw = a.raw;
        a.header.seq = self.seq;
        a.header.sample_time_ns = imu.header.sample_time_ns;
        a.flags = if ok && a.raw.iter().all(|r| r.is_finite()) {
            action_flags::VALID
        } else {
            action_flags::NON_FINITE
        };
        a.obs_start_ns = obs_start;
        a.obs_built_ns = start;
        a.inference_start_ns = start;
        a.inference_end_ns = end;
        a.imu_seq = imu.header.seq;
        a.header.publish_time_ns = monotonic_ns();
        a
    }
}

/// The control stage: on every sample, the newest action applied, one command out.
pub struct ControlStage {
    window: Window,
    action: Option<PolicyAction>,
    last_imu_seq: u64,
    last_emit_ns: u64,
    tick: u64,
    /// Figures: hops in, end-to-end, the output interval's jitter; missed samples.
    pub results: Results,
    /// Saw the sensor's last sample.
    pub done: bool,
}

impl ControlStage {
    /// A control stage for `window`.
    pub fn new(window: Window) -> ControlStage {
        ControlStage {
            window,
            action: None,
            last_imu_seq: 0,
            last_emit_ns: 0,
            tick: 0,
            results: Results::new(
                "control",
                &[
                    "sensor_to_control",
                    "policy_to_control",
                    "end_to_end",
                    "output_jitter",
                ],
            ),
            done: false,
        }
    }

    /// A new action, received at `recv_ns`.
    pub fn on_action(&mut self, a: PolicyAction, recv_ns: u64) {
        if self.window.measured(a.imu_seq) {
            let hop = recv_ns.saturating_sub(a.header.publish_time_ns);
            self.results.record("policy_to_control", hop);
        }
        if a.is_valid() {
            self.action = Some(a);
        }
    }

    /// The command for `imu`, received at `recv_ns`. Hand it over, then call
    /// [`ControlStage::emitted`].
    pub fn on_imu(&mut self, imu: &ImuSample, recv_ns: u64) -> JointCommand {
        let seq = imu.header.seq;
        if self.window.measured(seq) {
            let hop = recv_ns.saturating_sub(imu.header.publish_time_ns);
            self.results.record("sensor_to_control", hop);
            if self.last_imu_seq != 0 && seq > self.last_imu_seq + 1 {
                self.results
                    .count("missed_samples", seq - self.last_imu_seq - 1);
            }
        }
        self.last_imu_seq = seq;
        self.done = self.window.is_last(seq);
        self.tick += 1;
        let mut cmd = JointCommand::default();
        cmd.header.seq = self.tick;
        cmd.header.sample_time_ns = imu.header.sample_time_ns;
        cmd.mode = 1;
        cmd.tick = seq;
        if let Some(a) = &self.action {
            cmd.policy_id = a.policy_id;
            cmd.action_seq = a.header.seq;
            for (j, q) in cmd.joints.iter_mut().zip(a.q_target_rad) {
                *j = JointTarget {
                    q_des_rad: q,
                    dq_des_rad_s: 0.0,
                    kp_nm_rad: 30.0,
                    kd_nm_s_rad: 0.8,
                    tau_ff_nm: 0.0,
                };
            }
        }
        cmd.header.publish_time_ns = monotonic_ns();
        cmd
    }

    /// `cmd` was handed to the transport: end-to-end and output-interval figures.
    pub fn emitted(&mut self, cmd: &JointCommand) {
        let now = monotonic_ns();
        if self.window.measured(cmd.tick) {
            self.results
                .record("end_to_end", now.saturating_sub(cmd.header.sample_time_ns));
            if self.last_emit_ns != 0 {
                let dt = now - self.last_emit_ns;
                self.results
                    .record("output_jitter", dt.abs_diff(SENSOR_PERIOD_NS));
            }
        }
        self.last_emit_ns = now;
    }

    /// Counts a sample the transport reported lost or refused.
    pub fn lost(&mut self) {
        self.results.count("transport_errors", 1);
    }
}

/// The sink: records what arrives.
pub struct SinkStage {
    window: Window,
    launch_ns: u64,
    first_ns: u64,
    last_tick: u64,
    /// Figures: control → sink hop, end to end at the sink, commands missed, start-up time.
    pub results: Results,
    /// Saw the command for the sensor's last sample.
    pub done: bool,
}

impl SinkStage {
    /// A sink for `window`; start-up is measured from `$PEERS_LAUNCH_NS` when set.
    pub fn new(window: Window) -> SinkStage {
        let launch_ns = std::env::var(crate::LAUNCH_ENV)
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(0);
        SinkStage {
            window,
            launch_ns,
            first_ns: 0,
            last_tick: 0,
            results: Results::new("sink", &["control_to_sink", "end_to_end_at_sink"]),
            done: false,
        }
    }

    /// `cmd` arrived at `recv_ns`.
    pub fn on_command(&mut self, cmd: &JointCommand, recv_ns: u64) {
        if self.first_ns == 0 {
            self.first_ns = recv_ns;
            if self.launch_ns != 0 {
                self.results
                    .set("startup_ns", recv_ns.saturating_sub(self.launch_ns));
            }
        }
        if self.window.measured(cmd.tick) {
            let hop = recv_ns.saturating_sub(cmd.header.publish_time_ns);
            self.results.record("control_to_sink", hop);
            let e2e = recv_ns.saturating_sub(cmd.header.sample_time_ns);
            self.results.record("end_to_end_at_sink", e2e);
            if self.last_tick != 0 && cmd.tick > self.last_tick + 1 {
                self.results
                    .count("missed_commands", cmd.tick - self.last_tick - 1);
            }
            self.results.count("commands", 1);
        }
        self.last_tick = cmd.tick;
        self.done = self.window.is_last(cmd.tick);
    }
}
