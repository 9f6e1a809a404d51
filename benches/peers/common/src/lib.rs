//! What the four implementations of the peer loop share, so that only the runtime differs.
//!
//! The loop: a sensor source at 500 Hz makes an IMU-sized sample ([`ImuSample`], 88 bytes)
//! stamped with `CLOCK_MONOTONIC` at creation; every tenth sample also goes to the policy stage
//! (50 Hz), which runs the project's `mlp` engine on the reference actor network
//! ([`stages::PolicyStage`]); the control stage wakes on every sample, applies the newest action
//! and emits a joint command ([`JointCommand`], 176 bytes); a sink records what arrives.
//!
//! Every implementation calls the same stage code ([`stages`]) with the same settings
//! ([`StageKind::settings`]: core, `SCHED_FIFO` priority) and writes the same result file
//! ([`record::Results`]); the harness (`peers` binary) turns those files into the table.

pub mod pod;
pub mod record;
pub mod rtprio;
pub mod stages;
pub mod timing;

pub use shm_types::{ImuSample, JointCommand, PolicyAction};

/// Sensor rate.
pub const SENSOR_HZ: u64 = 500;
/// Sensor period, ns.
pub const SENSOR_PERIOD_NS: u64 = 1_000_000_000 / SENSOR_HZ;
/// The policy runs on every this many sensor samples (500 Hz / 10 = 50 Hz).
pub const POLICY_DIVIDER: u64 = 10;
/// Samples sent before the measured window (1 s): start-up transients are not in the figures.
pub const WARMUP_SAMPLES: u64 = SENSOR_HZ;

/// Where a stage writes its result file (`<dir>/<stage>.json`).
pub const OUT_ENV: &str = "PEERS_OUT";
/// Measured seconds (after the warm-up second).
pub const SECONDS_ENV: &str = "PEERS_SECONDS";
/// `CLOCK_MONOTONIC` time at which the harness launched the implementation (start-up time).
pub const LAUNCH_ENV: &str = "PEERS_LAUNCH_NS";

/// One stage of the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageKind {
    /// 500 Hz source.
    Sensor,
    /// 50 Hz policy.
    Policy,
    /// 500 Hz control.
    Control,
    /// Recorder.
    Sink,
}

/// Where and how a stage's thread runs: the settings `apf up` gives the matching services on
/// this 2-core machine (tools/apf/manifests/sim.toml, rt/robots/agile_pf_sim.toml): control
/// alone on core 1 at the top priority, the rest on core 0 below it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StageSettings {
    /// Core to pin to.
    pub cpu: usize,
    /// `SCHED_FIFO` priority.
    pub fifo_priority: u8,
}

impl StageKind {
    /// Every stage, in loop order.
    pub const ALL: [StageKind; 4] = [
        StageKind::Sensor,
        StageKind::Policy,
        StageKind::Control,
        StageKind::Sink,
    ];

    /// Name on the command line and in file names.
    pub fn name(self) -> &'static str {
        match self {
            StageKind::Sensor => "sensor",
            StageKind::Policy => "policy",
            StageKind::Control => "control",
            StageKind::Sink => "sink",
        }
    }

    /// Core and priority (same for every implementation).
    pub fn settings(self) -> StageSettings {
        let (cpu, fifo_priority) = match self {
            StageKind::Sensor => (0, 60),
            StageKind::Policy => (0, 50),
            StageKind::Control => (1, 80),
            StageKind::Sink => (0, 40),
        };
        StageSettings { cpu, fifo_priority }
    }
}

impl std::str::FromStr for StageKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        StageKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| format!("unknown stage '{s}': use sensor, policy, control or sink"))
    }
}

/// The run's length as the stages see it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    /// Samples the sensor sends in all (warm-up included).
    pub total_samples: u64,
}

impl Window {
    /// A window of `seconds` measured seconds after the warm-up.
    pub fn of_seconds(seconds: u64) -> Window {
        Window {
            total_samples: WARMUP_SAMPLES + seconds * SENSOR_HZ,
        }
    }

    /// The window from `$PEERS_SECONDS` (default 10).
    pub fn from_env() -> anyhow::Result<Window> {
        let seconds = match std::env::var(SECONDS_ENV) {
            Ok(s) => s
                .parse()
                .map_err(|_| anyhow::anyhow!("{SECONDS_ENV}='{s}' is not a whole number"))?,
            Err(_) => 10,
        };
        Ok(Window::of_seconds(seconds))
    }

    /// Whether sample `seq` (1-based) is inside the measured window.
    pub fn measured(&self, seq: u64) -> bool {
        seq > WARMUP_SAMPLES && seq <= self.total_samples
    }

    /// Whether `seq` is the sensor's last sample.
    pub fn is_last(&self, seq: u64) -> bool {
        seq >= self.total_samples
    }
}
