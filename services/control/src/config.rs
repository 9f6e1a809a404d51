//! Control configuration (TOML). Every key has a documented default; unknown keys and values
//! out of range are refused with the file and key named.

use serde::{Deserialize, Serialize};
use shm_types::JOINT_COUNT;
use std::path::Path;

/// How commands reach the actuators.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DriveMode {
    /// Targets and gains go to the actuators, which run the PD at their own rate.
    ActuatorPd,
    /// Control computes the PD torque itself and sends torques.
    Torque,
}

/// What the motors do while an e-stop (software or joystick) holds control in damping.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EstopMode {
    /// kp = 0, kd = `damping_kd`: the legs sink slowly (the default; a biped that loses all
    /// torque at once drops).
    Damping,
    /// No torque at all (the motors disabled).
    ZeroTorque,
}

/// Limits of one joint (the robot profile's type: a profile's `[[limits]]` are control's).
pub use robots::JointLimit as JointLimits;
pub use robots::PerJoint;

/// Control keys a robot profile states, with the profile's key: given a profile, control takes
/// them from it, and a control config that states one too is refused (a robot fact is written
/// once).
pub const PROFILE_KEYS: [(&str, &str); 9] = [
    ("rate_hz", "rates.control_hz"),
    ("kp", "gains.kp"),
    ("kd", "gains.kd"),
    ("stand_pose_rad", "robot.stand_pose_rad"),
    ("limits", "limits"),
    ("stale_action_ms", "stale.action_ms"),
    ("stale_joint_state_ms", "stale.joint_state_ms"),
    ("stale_imu_ms", "stale.imu_ms"),
    ("action_delay_budget_ms", "budgets.action_delay_ms"),
];

/// The control service's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// How commands reach the actuators.
    pub drive_mode: DriveMode,
    /// Position gain, N·m/rad: one, or one per joint (paper: 30).
    pub kp: PerJoint,
    /// Velocity gain, N·m·s/rad: one, or one per joint (paper: 1.5).
    pub kd: PerJoint,
    /// Velocity gain in damping, N·m·s/rad (kp is 0 there).
    pub damping_kd: f32,
    /// Stand pose q_stand, rad, in joint order.
    pub stand_pose_rad: [f32; JOINT_COUNT],
    /// Duration of the stand-up interpolation, s.
    pub stand_up_s: f64,
    /// Per-joint limits, in joint order.
    pub limits: [JointLimits; JOINT_COUNT],
    /// The newest action is stale after this long without a new one, ms (default: 2 policy
    /// periods at 50 Hz).
    pub stale_action_ms: f64,
    /// Joint state is stale after this long, ms.
    pub stale_joint_state_ms: f64,
    /// IMU is stale after this long, ms.
    pub stale_imu_ms: f64,
    /// Largest tilt of the base from upright, degrees.
    pub tilt_limit_deg: f32,
    /// A motor that has not answered for this many consecutive feedback frames is faulted.
    pub motor_silent_frames: u32,
    /// Budget on the action delay (command written − observation sample time), percentile 100
    /// (every action), ms. An action older than this at its first use is never applied.
    pub action_delay_budget_ms: f64,
    /// Time allowed from the tick's wake-up to the command write, ms: an action is judged
    /// against the action-delay budget as if it were written this much after the tick woke,
    /// so one that would cross the budget during the tick's own work is not applied either.
    /// Keep it above the `control_compute` stage's maximum.
    pub action_write_margin_ms: f64,
    /// Leave passive by itself once every input is fresh (the simulator has no operator);
    /// otherwise the joystick's enable button starts the stand-up. Off by default: a robot
    /// never moves without an operator's enable. The simulator manifests turn it on with
    /// control's `--auto-enable`; a restarted control ignores it (see `service::Args`).
    pub auto_enable: bool,
    /// Leave damping by itself when it was entered because an input went stale (action,
    /// joint state, IMU, or an action too old to apply) and every input has been fresh again
    /// for `recover_hold_s`: damping → stand-up → policy, never straight to policy. E-stop,
    /// motor faults, tilt, invalid actions and shutdown stay latched whatever this says.
    /// Default false: on the robot an operator resets damping (mode button); the simulator's
    /// config turns it on, as the supervisor restarts a crashed input there.
    pub auto_recover: bool,
    /// How long every input must be fresh before an automatic recovery, s.
    pub recover_hold_s: f64,
    /// How long every input must be fresh before `auto_enable` stands the robot up, s (0: on
    /// the first tick with every input fresh). An operator's enable acts at once.
    pub auto_enable_hold_s: f64,
    /// The safe mode of an e-stop.
    pub estop_mode: EstopMode,
    /// While the joystick is the enable source (its enable button stood the robot up), the
    /// joystick disconnecting or going silent (no joystick sample, connected, published for
    /// this long) is a fault: damping, reason `joystick_lost`, ms. Sensing republishes a
    /// quiet pad every read timeout (100 ms by default), so the default 300 ms is three
    /// missed keep-alives.
    pub joystick_timeout_ms: f64,
    /// An operator command (enable, e-stop) stamped longer ago than this when control reads it
    /// is refused (counted in `rejected_commands`), ms: a command queued for a control that
    /// was not reading is not acted on later. E-stops are never refused for age.
    pub command_max_age_ms: f64,
    /// Command writes to the actuators failing this many ticks in a row are a fault
    /// (damping, reason `actuator_link`, latched until an operator's enable): 10 ticks at
    /// 500 Hz are the lower board's own 20 ms command timeout.
    pub max_send_failures: u32,
    /// CPU to pin the control thread to.
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority of the control thread.
    pub priority: Option<u8>,
    /// Hold a PM QoS request of at most this idle-exit latency, µs, for the process's lifetime
    /// (`/dev/cpu_dma_latency`, as `cyclictest` does; system-wide: every core stays out of
    /// idle states slower to leave than this, at a cost in power). Needs root; without it
    /// control warns and runs on. Absent (the default): no request. Must be below the loop
    /// period, as a looser request cannot shorten a tick's wake-up.
    pub cpu_latency_us: Option<u32>,
    /// Wake this long before each tick's deadline and busy-wait the rest, µs (0: sleep to
    /// the deadline). The tick then starts on a running CPU instead of straight out of
    /// `clock_nanosleep`, which on a VM includes waking the virtual CPU; costs this share of
    /// the period on the control core (50 µs at 500 Hz: 2.5 %). Must be below the period.
    pub wake_spin_us: u32,
    /// Lock the tick grid to the IMU's own clock (`control::lock`): each tick comes the
    /// measured sample → action cost plus `lock_margin_us` after an IMU sample's arrival,
    /// whatever the sensor's phase and drift, so the action of a policy step started on that
    /// sample is applied at once. Off: the ticks stay on multiples of the period on
    /// `CLOCK_MONOTONIC` (the free grid). Without IMU samples the grid is free either way.
    pub lock_to_imu: bool,
    /// The locked grid's least time between an action's publication and the tick that
    /// applies it, µs (covers control's wake-up and its read of the action).
    pub lock_margin_us: u32,
    /// The largest step the lock moves the grid by in one tick while slewing to the IMU's
    /// phase, µs (one tick's interval is the period ± this; 20 µs at 500 Hz: 1 %).
    pub lock_max_step_us: u32,
    /// The tick on which a policy step's action is due and not yet there waits for it, at
    /// most this long, µs (`control::wait`; 0: never waits, the action goes out on the next
    /// tick). At most half the loop period, so the next tick keeps its time; absent: 45 % of
    /// the period (900 µs at 500 Hz: past it the next tick is nearly as soon).
    pub action_wait_us: Option<u32>,
}

/// Paper limits: hip ab/ad ±30°, hip flexion ±122°, knee 0–146°; EC-A8112: 90 N·m, 15 rad/s.
fn paper_limits() -> [JointLimits; JOINT_COUNT] {
    let deg = |d: f32| d.to_radians();
    let abad = JointLimits {
        q_min_rad: deg(-30.0),
        q_max_rad: deg(30.0),
        torque_nm: 90.0,
        velocity_rad_s: 15.0,
    };
    let hip = JointLimits {
        q_min_rad: deg(-122.0),
        q_max_rad: deg(122.0),
        ..abad
    };
    let knee = JointLimits {
        q_min_rad: 0.0,
        q_max_rad: deg(146.0),
        ..abad
    };
    [abad, hip, knee, abad, hip, knee]
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig {
            rate_hz: 500.0,
            drive_mode: DriveMode::ActuatorPd,
            kp: PerJoint::All(30.0),
            kd: PerJoint::All(1.5),
            damping_kd: 2.0,
            // Knee at ~92° with 0.2 m links gives the 0.28 m hip-to-foot distance of a 0.53 m
            // stance (0.65 m fully extended); the hip pitches half the knee angle so the foot
            // sits under the hip.
            stand_pose_rad: [0.0, 0.8, 1.6, 0.0, 0.8, 1.6],
            stand_up_s: 2.0,
            limits: paper_limits(),
            stale_action_ms: 40.0,
            stale_joint_state_ms: 10.0,
            stale_imu_ms: 20.0,
            tilt_limit_deg: 45.0,
            motor_silent_frames: 5,
            action_delay_budget_ms: 20.0,
            action_write_margin_ms: 1.0,
            auto_enable: false,
            auto_recover: false,
            recover_hold_s: 1.0,
            auto_enable_hold_s: 0.5,
            estop_mode: EstopMode::Damping,
            joystick_timeout_ms: 300.0,
            command_max_age_ms: 500.0,
            max_send_failures: 10,
            cpu: None,
            priority: None,
            cpu_latency_us: None,
            wake_spin_us: 0,
            lock_to_imu: true,
            lock_margin_us: 50,
            lock_max_step_us: 20,
            action_wait_us: None,
        }
    }
}

/// A configuration that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read control config {path}: {source}")]
    Read {
        /// File.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// The TOML is malformed or has unknown keys.
    #[error("control config {path}: {message}")]
    Parse {
        /// File.
        path: String,
        /// The parser's message (names the key and line).
        message: String,
    },
    /// A key the robot profile states is stated in the control config too.
    #[error(
        "control config {path}: key `{key}` is a robot fact that robot profile {profile} states \
         (`{profile_key}`): state it once, in the profile, and remove it here"
    )]
    Twice {
        /// File.
        path: String,
        /// Key in the control config.
        key: String,
        /// The profile (and its bases).
        profile: String,
        /// Key in the profile.
        profile_key: String,
    },
    /// A setting that stands the robot up without an operator, on a robot's profile.
    #[error(
        "{path}: `{key}` stands the robot up without an operator, and {profile} is a \
         robot's: a robot never stands up without an operator's enable (`apf enable` or the \
         joystick). `auto_enable` and `auto_recover` are for simulated robots only (a profile \
         with `[robot] simulated = true`); remove `{key}`"
    )]
    NeedsOperator {
        /// File (or the command line) that asks for it.
        path: String,
        /// The key or flag.
        key: String,
        /// The robot profile it was refused for.
        profile: String,
    },
    /// A value is out of range.
    #[error("control config {path}: key `{key}`: {message}")]
    Range {
        /// File.
        path: String,
        /// Key.
        key: String,
        /// What is wrong.
        message: String,
    },
}

/// The operator rule: `key` (from `path`, a config file or the command line), which stands
/// the robot up without an operator, is allowed only with a simulated robot's `profile`.
/// Control without a profile is judged as a robot: the safe side.
pub fn check_operator_rule(
    profile: Option<&robots::RobotProfile>,
    path: &str,
    key: &str,
) -> Result<(), ConfigError> {
    match profile {
        Some(p) if p.simulated => Ok(()),
        _ => Err(ConfigError::NeedsOperator {
            path: path.to_string(),
            key: key.to_string(),
            profile: profile.map_or_else(
                || "control without --profile".to_string(),
                |p| format!("robot profile '{}' ({})", p.name, p.origin()),
            ),
        }),
    }
}

/// The range checks of one file: each error names the file and the key.
struct Check<'a> {
    origin: &'a str,
}

impl Check<'_> {
    fn err(&self, key: &str, message: String) -> ConfigError {
        ConfigError::Range {
            path: self.origin.to_string(),
            key: key.to_string(),
            message,
        }
    }

    fn positive(&self, key: &str, v: f64) -> Result<(), ConfigError> {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(self.err(key, format!("must be a finite number > 0, got {v}")))
        }
    }

    fn at_most(&self, key: &str, v: f64, max: f64, why: &str) -> Result<(), ConfigError> {
        if v <= max {
            Ok(())
        } else {
            Err(self.err(key, format!("{v} is above {max}: {why}")))
        }
    }
}

impl ControlConfig {
    /// Loads and validates a TOML file.
    pub fn load(path: &Path) -> Result<ControlConfig, ConfigError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: p.clone(),
            source,
        })?;
        ControlConfig::parse(&text, &p)
    }

    /// Parses and validates TOML text; `origin` names the source in errors.
    pub fn parse(text: &str, origin: &str) -> Result<ControlConfig, ConfigError> {
        Self::parse_with_profile(text, origin, None)
    }

    /// Loads a TOML file (or the defaults, without one) and takes the robot keys
    /// ([`PROFILE_KEYS`]) from `profile`; a key stated in both is refused, naming both files.
    pub fn load_with_profile(
        path: Option<&Path>,
        profile: Option<&robots::RobotProfile>,
    ) -> Result<ControlConfig, ConfigError> {
        match path {
            Some(path) => {
                let p = path.display().to_string();
                let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
                    path: p.clone(),
                    source,
                })?;
                Self::parse_with_profile(&text, &p, profile)
            }
            None => Self::parse_with_profile("", "(defaults)", profile),
        }
    }

    /// [`ControlConfig::parse`] with the robot keys from `profile`.
    pub fn parse_with_profile(
        text: &str,
        origin: &str,
        profile: Option<&robots::RobotProfile>,
    ) -> Result<ControlConfig, ConfigError> {
        let parse_error = |e: toml::de::Error| ConfigError::Parse {
            path: origin.to_string(),
            message: e.to_string(),
        };
        if let Some(p) = profile {
            // Before the values are read: a robot key here is refused whatever its value.
            let table: toml::Table = toml::from_str(text).map_err(parse_error)?;
            if let Some((key, profile_key)) =
                PROFILE_KEYS.iter().find(|(k, _)| table.contains_key(*k))
            {
                return Err(ConfigError::Twice {
                    path: origin.to_string(),
                    key: (*key).to_string(),
                    profile: p.origin(),
                    profile_key: (*profile_key).to_string(),
                });
            }
        }
        let mut cfg: ControlConfig = toml::from_str(text).map_err(parse_error)?;
        if let Some(p) = profile {
            cfg.apply_profile(p);
            let with = format!("{origin} with robot profile {}", p.origin());
            cfg.validate(&with)?;
        } else {
            cfg.validate(origin)?;
        }
        for (key, on) in [
            ("auto_enable", cfg.auto_enable),
            ("auto_recover", cfg.auto_recover),
        ] {
            if on {
                check_operator_rule(profile, &format!("control config {origin}"), key)?;
            }
        }
        Ok(cfg)
    }

    /// Takes every key of [`PROFILE_KEYS`] from the profile.
    pub fn apply_profile(&mut self, p: &robots::RobotProfile) {
        self.rate_hz = p.control_rate_hz;
        self.kp = PerJoint::Each(p.kp);
        self.kd = PerJoint::Each(p.kd);
        self.stand_pose_rad = p.stand_pose_rad;
        self.limits = p.limits;
        self.stale_action_ms = p.stale_action_ms;
        self.stale_joint_state_ms = p.stale_joint_state_ms;
        self.stale_imu_ms = p.stale_imu_ms;
        self.action_delay_budget_ms = p.action_delay_budget_ms;
    }

    /// Checks every value's range; the first value out of range is the error, naming the
    /// file (`origin`) and the key.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let c = Check { origin };
        self.validate_positive(&c)?;
        self.validate_upper_bounds(&c)?;
        self.validate_scheduling(&c)?;
        self.validate_lock(origin)?;
        self.validate_limits(&c)
    }

    /// Rates, gains, times and counts that must be above 0 (the rate also at most 10 kHz, the
    /// write margin below the delay budget).
    fn validate_positive(&self, c: &Check<'_>) -> Result<(), ConfigError> {
        c.positive("rate_hz", self.rate_hz)?;
        if self.rate_hz > 10_000.0 {
            return Err(c.err("rate_hz", format!("{} Hz is above 10 kHz", self.rate_hz)));
        }
        for (key, gains) in [("kp", self.kp.values()), ("kd", self.kd.values())] {
            for g in gains {
                c.positive(key, f64::from(g))?;
            }
        }
        c.positive("damping_kd", self.damping_kd as f64)?;
        c.positive("stand_up_s", self.stand_up_s)?;
        c.positive("stale_action_ms", self.stale_action_ms)?;
        c.positive("stale_joint_state_ms", self.stale_joint_state_ms)?;
        c.positive("stale_imu_ms", self.stale_imu_ms)?;
        c.positive("tilt_limit_deg", self.tilt_limit_deg as f64)?;
        c.positive("action_delay_budget_ms", self.action_delay_budget_ms)?;
        c.positive("action_write_margin_ms", self.action_write_margin_ms)?;
        if self.action_write_margin_ms >= self.action_delay_budget_ms {
            return Err(c.err(
                "action_write_margin_ms",
                format!(
                    "must be below action_delay_budget_ms ({})",
                    self.action_delay_budget_ms
                ),
            ));
        }
        c.positive("recover_hold_s", self.recover_hold_s)?;
        c.positive("joystick_timeout_ms", self.joystick_timeout_ms)?;
        c.positive("command_max_age_ms", self.command_max_age_ms)?;
        if self.motor_silent_frames == 0 {
            return Err(c.err("motor_silent_frames", "must be at least 1".into()));
        }
        if !(1..=1_000).contains(&self.max_send_failures) {
            return Err(c.err("max_send_failures", "must be within 1..=1000".into()));
        }
        Ok(())
    }

    /// Upper bounds: a value past them is a typo or a unit mistake that would disarm a
    /// watchdog or make a command violent, never a tuning choice.
    fn validate_upper_bounds(&self, c: &Check<'_>) -> Result<(), ConfigError> {
        let budget = self.action_delay_budget_ms;
        c.at_most(
            "action_delay_budget_ms",
            budget,
            1_000.0,
            "a policy acting on data a second old is not controlling the robot",
        )?;
        // Not above 2.5 action-delay budgets (50 ms with the paper's 20 ms): an input older
        // than that is no use to any action. (The simulator's TRON1 config uses 50 ms for the
        // sensors, for the stalls of a shared 2-core VM; the robot's control.toml 10/20 ms.)
        let stale_max = 2.5 * budget;
        for (key, v) in [
            ("stale_joint_state_ms", self.stale_joint_state_ms),
            ("stale_imu_ms", self.stale_imu_ms),
            ("stale_action_ms", self.stale_action_ms),
        ] {
            c.at_most(
                key,
                v,
                stale_max,
                "a stale limit is at most 2.5 action-delay budgets (action_delay_budget_ms)",
            )?;
        }
        c.at_most(
            "tilt_limit_deg",
            self.tilt_limit_deg as f64,
            90.0,
            "a base tilted past 90° is lying down",
        )?;
        for g in self.kp.values() {
            c.at_most("kp", f64::from(g), 500.0, "N·m/rad; the paper uses 30")?;
        }
        for g in self.kd.values() {
            c.at_most("kd", f64::from(g), 50.0, "N·m·s/rad; the paper uses 1.5")?;
        }
        c.at_most(
            "damping_kd",
            self.damping_kd as f64,
            50.0,
            "N·m·s/rad; damping needs a few",
        )?;
        c.at_most(
            "stand_up_s",
            self.stand_up_s,
            30.0,
            "s; a stand-up takes a few seconds",
        )?;
        c.at_most("recover_hold_s", self.recover_hold_s, 60.0, "s")?;
        if !(self.auto_enable_hold_s.is_finite() && self.auto_enable_hold_s >= 0.0) {
            return Err(c.err(
                "auto_enable_hold_s",
                format!("must be 0 or more, got {}", self.auto_enable_hold_s),
            ));
        }
        c.at_most("auto_enable_hold_s", self.auto_enable_hold_s, 60.0, "s")?;
        c.at_most(
            "joystick_timeout_ms",
            self.joystick_timeout_ms,
            5_000.0,
            "a robot that keeps walking five seconds after its operator's joystick died",
        )?;
        c.at_most(
            "command_max_age_ms",
            self.command_max_age_ms,
            10_000.0,
            "an enable ten seconds old is not the operator's intent now",
        )?;
        Ok(())
    }

    /// The FIFO priority, and the idle-exit latency and the wake spin below the period.
    fn validate_scheduling(&self, c: &Check<'_>) -> Result<(), ConfigError> {
        if let Some(p) = self.priority
            && !(1..=99).contains(&p)
        {
            return Err(c.err("priority", format!("SCHED_FIFO priority {p} not in 1..=99")));
        }
        if let Some(us) = self.cpu_latency_us
            && u64::from(us) * 1_000 >= self.period_ns()
        {
            return Err(c.err(
                "cpu_latency_us",
                format!(
                    "{us} µs is not below the loop period ({} µs at {} Hz)",
                    self.period_ns() / 1_000,
                    self.rate_hz
                ),
            ));
        }
        if u64::from(self.wake_spin_us) * 1_000 >= self.period_ns() {
            return Err(c.err(
                "wake_spin_us",
                format!(
                    "{} µs is not below the loop period ({} µs at {} Hz)",
                    self.wake_spin_us,
                    self.period_ns() / 1_000,
                    self.rate_hz
                ),
            ));
        }
        Ok(())
    }

    /// Each joint's limits (in radians, in order, with a positive torque and velocity within
    /// the motor's reach) and the stand pose inside them.
    fn validate_limits(&self, c: &Check<'_>) -> Result<(), ConfigError> {
        for (j, l) in self.limits.iter().enumerate() {
            let key = format!("limits[{j}] ({})", robots::agile_pf_joint_names()[j]);
            if !(l.q_min_rad.is_finite() && l.q_max_rad.is_finite() && l.q_min_rad < l.q_max_rad) {
                return Err(c.err(&key, "q_min_rad must be < q_max_rad".into()));
            }
            for (name, v) in [("q_min_rad", l.q_min_rad), ("q_max_rad", l.q_max_rad)] {
                if v.abs() > std::f32::consts::TAU {
                    return Err(c.err(
                        &format!("{key}.{name}"),
                        format!("{v} looks like degrees: joint angles are in radians"),
                    ));
                }
            }
            c.positive(&format!("{key}.torque_nm"), l.torque_nm as f64)?;
            c.positive(&format!("{key}.velocity_rad_s"), l.velocity_rad_s as f64)?;
            c.at_most(
                &format!("{key}.torque_nm"),
                l.torque_nm as f64,
                500.0,
                "N·m; the EC-A8112 gives 90",
            )?;
            c.at_most(
                &format!("{key}.velocity_rad_s"),
                l.velocity_rad_s as f64,
                100.0,
                "rad/s; the EC-A8112 gives 15",
            )?;
            let q = self.stand_pose_rad[j];
            if !(q.is_finite() && q >= l.q_min_rad && q <= l.q_max_rad) {
                let hint = if q.abs() > std::f32::consts::TAU {
                    " (it looks like degrees: the pose is in radians)"
                } else {
                    ""
                };
                return Err(c.err(
                    &format!("stand_pose_rad[{j}]"),
                    format!(
                        "{q} rad is outside the joint's limits [{}, {}]{hint}",
                        l.q_min_rad, l.q_max_rad
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The lock's keys: a margin below half the period, a step within 1 µs..period/20; the
    /// action wait at most half the period.
    fn validate_lock(&self, origin: &str) -> Result<(), ConfigError> {
        let period_us = self.period_ns() / 1_000;
        let bad = |key: &str, what: String| ConfigError::Range {
            path: origin.to_string(),
            key: key.to_string(),
            message: format!("{what} ({period_us} µs at {} Hz)", self.rate_hz),
        };
        if u64::from(self.lock_margin_us) * 2 >= period_us {
            return Err(bad(
                "lock_margin_us",
                format!(
                    "{} µs is not below half the loop period",
                    self.lock_margin_us
                ),
            ));
        }
        if let Some(wait) = self.action_wait_us
            && u64::from(wait) * 2 > period_us
        {
            return Err(bad(
                "action_wait_us",
                format!("{wait} µs is more than half the loop period"),
            ));
        }
        let step = u64::from(self.lock_max_step_us);
        if step == 0 || step * 20 > period_us {
            return Err(bad(
                "lock_max_step_us",
                format!("{step} µs is not within 1 µs and a twentieth of the loop period"),
            ));
        }
        Ok(())
    }

    /// The tick lock's settings (see `control::lock`).
    pub fn lock(&self) -> crate::lock::LockConfig {
        crate::lock::LockConfig {
            enabled: self.lock_to_imu,
            margin_ns: u64::from(self.lock_margin_us) * 1_000,
            max_step_ns: u64::from(self.lock_max_step_us) * 1_000,
        }
    }

    /// How long the tick waits for a due action, ns (see `action_wait_us`).
    pub fn action_wait_ns(&self) -> u64 {
        match self.action_wait_us {
            Some(us) => u64::from(us) * 1_000,
            None => self.period_ns() * 45 / 100,
        }
    }

    /// Loop period, ns.
    pub fn period_ns(&self) -> u64 {
        (1e9 / self.rate_hz).round() as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_follow_the_paper() {
        let c = ControlConfig::default();
        c.validate("default").unwrap();
        assert_eq!((c.kp, c.kd), (PerJoint::All(30.0), PerJoint::All(1.5)));
        assert_eq!(c.period_ns(), 2_000_000);
        assert!((c.limits[2].q_max_rad.to_degrees() - 146.0).abs() < 1e-3);
    }

    #[test]
    fn an_unknown_key_names_the_file_and_key() {
        let e = ControlConfig::parse("rate_hz = 500\nkpp = 3\n", "cfg/control.toml").unwrap_err();
        let m = e.to_string();
        assert!(m.contains("cfg/control.toml") && m.contains("kpp"), "{m}");
    }

    #[test]
    fn an_out_of_range_value_names_the_key() {
        let e = ControlConfig::parse("rate_hz = -5\n", "c.toml").unwrap_err();
        assert!(e.to_string().contains("`rate_hz`"), "{e}");
        let e =
            ControlConfig::parse("stand_pose_rad = [0, 0, -1, 0, 0, 0]\n", "c.toml").unwrap_err();
        assert!(e.to_string().contains("stand_pose_rad[2]"), "{e}");
        let e = ControlConfig::parse("priority = 0\n", "c.toml").unwrap_err();
        assert!(e.to_string().contains("`priority`"), "{e}");
    }

    #[test]
    fn the_shipped_configs_pass_their_own_bounds() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
        for name in ["control.toml", "control_tron1.toml"] {
            ControlConfig::load(&dir.join(name)).unwrap_or_else(|e| panic!("{e}"));
        }
    }

    #[test]
    fn values_that_would_disarm_a_watchdog_or_are_in_the_wrong_unit_are_refused() {
        let refused = |text: &str, key: &str, says: &str| {
            let e = ControlConfig::parse(text, "robot.toml")
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("robot.toml") && e.contains(&format!("`{key}`")) && e.contains(says),
                "{text:?}: {e}"
            );
        };
        refused(
            "stale_joint_state_ms = 40000\n",
            "stale_joint_state_ms",
            "40000",
        );
        refused("stale_imu_ms = 1000\n", "stale_imu_ms", "above 50");
        refused("stale_action_ms = 51\n", "stale_action_ms", "above 50");
        refused("tilt_limit_deg = 400\n", "tilt_limit_deg", "above 90");
        refused("kp = 3000\n", "kp", "above 500");
        refused(
            "action_delay_budget_ms = 5000\n",
            "action_delay_budget_ms",
            "above",
        );
        refused(
            "joystick_timeout_ms = 60000\n",
            "joystick_timeout_ms",
            "above",
        );
        refused(
            "stand_pose_rad = [0, 45, 90, 0, 45, 90]\n",
            "stand_pose_rad[1]",
            "looks like degrees",
        );
        // Six joints' limits, the first written in degrees.
        let mut limits = String::new();
        for j in 0..JOINT_COUNT {
            let (lo, hi) = if j == 0 { (-30.0, 30.0) } else { (-0.5, 2.5) };
            limits.push_str(&format!(
                "[[limits]]\nq_min_rad = {lo}\nq_max_rad = {hi}\ntorque_nm = 90\n\
                 velocity_rad_s = 15\n"
            ));
        }
        refused(
            &format!("stand_pose_rad = [0, 0.8, 1.6, 0, 0.8, 1.6]\n{limits}"),
            "limits[0] (l_hip_abad).q_min_rad",
            "looks like degrees",
        );
        // At the bounds: fine.
        ControlConfig::parse(
            "stale_joint_state_ms = 50\nstale_action_ms = 50\ntilt_limit_deg = 90\n",
            "robot.toml",
        )
        .unwrap();
    }

    #[test]
    fn the_tick_lock_is_on_by_default_and_its_keys_are_checked() {
        let d = ControlConfig::default();
        assert!(d.lock_to_imu);
        assert_eq!(d.lock().margin_ns, 50_000);
        let c = ControlConfig::parse(
            "lock_to_imu = false
lock_margin_us = 80
",
            "c.toml",
        )
        .unwrap();
        assert!(!c.lock().enabled);
        assert_eq!(c.lock().margin_ns, 80_000);
        assert_eq!(d.action_wait_ns(), 900_000);
        let off = ControlConfig::parse("action_wait_us = 0\n", "c.toml").unwrap();
        assert_eq!(off.action_wait_ns(), 0);
        let fast = ControlConfig::parse("rate_hz = 1000\n", "c.toml").unwrap();
        assert_eq!(fast.action_wait_ns(), 450_000, "45 % of a 1 ms period");
        for (bad, key) in [
            (
                "lock_margin_us = 1000
",
                "lock_margin_us",
            ),
            (
                "lock_max_step_us = 0
",
                "lock_max_step_us",
            ),
            (
                "lock_max_step_us = 150
",
                "lock_max_step_us",
            ),
            (
                "action_wait_us = 1001
",
                "action_wait_us",
            ),
        ] {
            let m = ControlConfig::parse(bad, "cfg/control.toml")
                .unwrap_err()
                .to_string();
            assert!(m.contains("cfg/control.toml") && m.contains(key), "{m}");
        }
    }

    #[test]
    fn the_cpu_latency_request_is_off_by_default_and_checked() {
        assert_eq!(ControlConfig::default().wake_spin_us, 0);
        let c = ControlConfig::parse("wake_spin_us = 50\n", "c.toml").unwrap();
        assert_eq!(c.wake_spin_us, 50);
        let m = ControlConfig::parse("wake_spin_us = 2000\n", "cfg/control.toml")
            .unwrap_err()
            .to_string();
        assert!(
            m.contains("cfg/control.toml") && m.contains("wake_spin_us"),
            "{m}"
        );
        assert_eq!(ControlConfig::default().cpu_latency_us, None);
        let c = ControlConfig::parse("cpu_latency_us = 0\n", "c.toml").unwrap();
        assert_eq!(c.cpu_latency_us, Some(0));
        let c = ControlConfig::parse("cpu_latency_us = 20\n", "c.toml").unwrap();
        assert_eq!(c.cpu_latency_us, Some(20));
        // Not a number of µs: a parse error naming the file and the key.
        for bad in ["cpu_latency_us = -1\n", "cpu_latency_us = \"off\"\n"] {
            let m = ControlConfig::parse(bad, "cfg/control.toml")
                .unwrap_err()
                .to_string();
            assert!(
                m.contains("cfg/control.toml") && m.contains("cpu_latency_us"),
                "{bad}: {m}"
            );
        }
        // As long as the 2 ms period at 500 Hz: a range error naming the file and the key.
        let m = ControlConfig::parse("cpu_latency_us = 2000\n", "cfg/control.toml")
            .unwrap_err()
            .to_string();
        assert!(
            m.contains("cfg/control.toml") && m.contains("`cpu_latency_us`"),
            "{m}"
        );
    }

    #[test]
    fn partial_files_keep_the_other_defaults() {
        let c = ControlConfig::parse("kp = 42.0\ndrive_mode = \"torque\"\n", "c.toml").unwrap();
        assert_eq!(c.kp, PerJoint::All(42.0));
        assert_eq!(c.drive_mode, DriveMode::Torque);
        assert_eq!(c.kd, PerJoint::All(1.5));
        let c = ControlConfig::parse(
            "kp = [1, 2, 3, 4, 5, 6]
",
            "c.toml",
        )
        .unwrap();
        assert_eq!(c.kp.values()[5], 6.0);
    }

    fn profile(name: &str) -> robots::RobotProfile {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt/robots");
        robots::RobotProfile::load(&dir.join(name)).unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn a_profile_gives_the_robot_keys_and_a_key_in_both_is_refused_naming_both_files() {
        let p = profile("tron1.toml");
        let c = ControlConfig::parse_with_profile(
            "damping_kd = 3.0
",
            "cfg/c.toml",
            Some(&p),
        )
        .unwrap();
        assert_eq!(c.kp.values(), [42.0; 6]);
        assert_eq!(c.stand_pose_rad, [0.0; 6]);
        assert_eq!(c.stale_joint_state_ms, 50.0);
        assert_eq!(c.limits[0].q_min_rad, -0.38397);
        assert_eq!(c.damping_kd, 3.0);
        for (key, profile_key) in PROFILE_KEYS {
            let text = match key {
                "stand_pose_rad" => "stand_pose_rad = [0, 0, 0, 0, 0, 0]\n".to_string(),
                "limits" => {
                    "[[limits]]\nq_min_rad = -1\nq_max_rad = 1\ntorque_nm = 1\nvelocity_rad_s = 1\n"
                        .to_string()
                }
                _ => format!("{key} = 30\n"),
            };
            let e = ControlConfig::parse_with_profile(&text, "cfg/c.toml", Some(&p))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("cfg/c.toml")
                    && e.contains(&format!("`{key}`"))
                    && e.contains("robots/tron1.toml")
                    && e.contains(&format!("`{profile_key}`")),
                "{key}: {e}"
            );
        }
    }

    #[test]
    fn the_shipped_configs_load_with_their_profiles() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
        for (config, robot) in [
            ("control.toml", "agile_pf_sim.toml"),
            ("control.toml", "agile_pf.toml"),
            ("control_tron1.toml", "tron1.toml"),
        ] {
            let p = profile(robot);
            let c = ControlConfig::load_with_profile(Some(&dir.join(config)), Some(&p))
                .unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(c.stale_imu_ms, p.stale_imu_ms);
            // As shipped, nothing stands any robot up without an operator.
            assert!(!c.auto_enable && !c.auto_recover, "{config}");
        }
    }

    #[test]
    fn standing_up_without_an_operator_is_refused_on_a_robot_naming_the_file_and_key() {
        let robot = profile("agile_pf.toml");
        assert!(!robot.simulated, "the robot's profile is a robot's");
        let sim = profile("agile_pf_sim.toml");
        assert!(sim.simulated && profile("tron1.toml").simulated);
        for key in ["auto_enable", "auto_recover"] {
            let text = format!("{key} = true\n");
            for p in [Some(&robot), None] {
                let e = ControlConfig::parse_with_profile(&text, "cfg/robot.toml", p).unwrap_err();
                assert!(matches!(e, ConfigError::NeedsOperator { .. }), "{e}");
                let m = e.to_string();
                assert!(
                    m.contains("cfg/robot.toml") && m.contains(&format!("`{key}`")),
                    "{m}"
                );
                assert!(
                    p.is_none() || m.contains("robots/agile_pf.toml"),
                    "names the profile: {m}"
                );
            }
            // A simulated robot may, and off is fine anywhere.
            let c = ControlConfig::parse_with_profile(&text, "cfg/sim.toml", Some(&sim)).unwrap();
            assert!(c.auto_enable || c.auto_recover);
            ControlConfig::parse_with_profile(&format!("{key} = false\n"), "c", Some(&robot))
                .unwrap();
        }
        // A profile over a simulated base is simulated; one over the robot's is not.
        let dir = tempfile::tempdir().unwrap();
        let robots = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt/robots");
        for (base, simulated) in [("agile_pf_sim.toml", true), ("agile_pf.toml", false)] {
            let over = dir.path().join(format!("over_{base}"));
            let text = format!("base = \"{}\"\n", robots.join(base).display());
            std::fs::write(&over, text).unwrap();
            let p = robots::RobotProfile::load(&over).unwrap();
            assert_eq!(p.simulated, simulated, "{base}");
        }
    }
}
