//! The simulator's configuration file (`tools/sim/sim.toml`, shipped and documented there):
//! the robot model, the devices it plays and the faults it injects. Unknown keys are refused;
//! every error names the file and the key.

use std::collections::BTreeMap;
use std::path::Path;

use devices::can_mit::MotorLimits;
use serde::Deserialize;

use crate::faults::FaultParams;
use crate::joint::{JointOverride, JointParams};
use crate::leg::LegParams;
use crate::robot::{InitialParams, LimitParams, PhysicsParams, RobotParams};

/// The shipped configuration, compiled in as the default.
pub const SHIPPED_TOML: &str = include_str!("../sim.toml");
/// Where the shipped configuration lives in the repository (for messages).
pub const SHIPPED_PATH: &str = "tools/sim/sim.toml";

/// The whole file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// Integration.
    pub physics: PhysicsParams,
    /// Leg geometry and mass.
    pub leg: LegParams,
    /// The actuator at every joint.
    pub actuator: JointParams,
    /// Per joint, by name (`[joints.l_knee]`): the `[actuator]` keys that differ there and the
    /// encoder's offset. Default: none.
    #[serde(default)]
    pub joints: BTreeMap<String, JointOverride>,
    /// Joint ranges and end stops.
    pub limits: LimitParams,
    /// Start pose.
    pub initial: InitialParams,
    /// CAN packing ranges of the motors (as configured in their firmware).
    pub motor: MotorLimits,
    /// The IMU on the base.
    pub imu: ImuParams,
    /// The lower board.
    pub board: BoardParams,
    /// The scripted joystick.
    #[serde(default)]
    pub joystick: JoystickParams,
    /// Fault injection.
    #[serde(default)]
    pub faults: FaultParams,
}

/// The IMU bolted to the base.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImuParams {
    /// Output rate, Hz (the HI14M0 runs at 500).
    pub rate_hz: f64,
    /// Base orientation on the gantry as roll, pitch, yaw (ZYX), rad.
    pub tilt_rpy_rad: [f64; 3],
    /// White noise on each accelerometer axis, standard deviation, m/s².
    pub accel_noise_mps2: f64,
    /// White noise on each gyro axis, standard deviation, rad/s.
    pub gyro_noise_radps: f64,
    /// Constant gyro bias, rad/s.
    pub gyro_bias_radps: [f64; 3],
    /// Sensor temperature, °C.
    pub temperature_c: f64,
    /// Barometric pressure, Pa.
    pub pressure_pa: f64,
    /// Magnetic field in the navigation frame (x north, z up), µT.
    pub mag_nav_ut: [f64; 3],
    /// Noise generator seed.
    pub seed: u64,
    /// Emit the frames at `k·(1/rate_hz) + phase_us` on `CLOCK_MONOTONIC`, the clock grid
    /// control ticks on: an IMU synchronised to control (as one with a sync input driven by
    /// the control computer would be). Absent: free-running from the simulator's start, at
    /// whatever phase that gives (the HI14M0 runs on its own clock).
    #[serde(default)]
    pub phase_us: Option<f64>,
    /// The sensor's crystal against the host's, ppm (positive: its samples come faster than
    /// `rate_hz` on `CLOCK_MONOTONIC`). The HI14M0 runs on its own clock; tens of ppm are
    /// usual.
    #[serde(default = "default_rate_error_ppm")]
    pub rate_error_ppm: f64,
    /// The rate error's wander, standard deviation, ppm (a random walk that forgets itself
    /// over `imu::WANDER_TAU_S`).
    #[serde(default = "default_rate_wander_ppm")]
    pub rate_wander_ppm: f64,
    /// Seed of the sensor clock's start phase and wander. Absent: the simulator's start time
    /// (a different phase every run; the log names the seed to repeat one).
    #[serde(default)]
    pub clock_seed: Option<u64>,
}

fn default_rate_error_ppm() -> f64 {
    40.0
}

fn default_rate_wander_ppm() -> f64 {
    3.0
}

/// The lower board and its motors.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoardParams {
    /// Firmware version the board reports, major.minor.patch.
    pub firmware_version: [u8; 3],
    /// Motor temperature reported in feedback, °C.
    pub motor_temperature_c: i8,
    /// CAN ids of the six motors, in joint order.
    pub motor_ids: [u8; 6],
}

/// One scripted joystick event.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScriptedEvent {
    /// When, s of simulated time.
    pub t_s: f64,
    /// `"button"` or `"axis"`.
    pub kind: EventKind,
    /// Button or axis number.
    pub number: u8,
    /// Button 0/1, axis −32767..32767.
    pub value: i16,
}

/// Joystick event kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// A button.
    Button,
    /// An axis.
    Axis,
}

/// The scripted joystick on the third pty.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JoystickParams {
    /// Create the joystick pty at all.
    #[serde(default)]
    pub enabled: bool,
    /// Buttons and axes reported (with their initial value) when the device starts, like the
    /// kernel's `JS_EVENT_INIT` events.
    #[serde(default)]
    pub buttons: u8,
    /// Axes reported at start.
    #[serde(default)]
    pub axes: u8,
    /// Events in time order.
    #[serde(default)]
    pub events: Vec<ScriptedEvent>,
}

/// A configuration that cannot be used; names the file and the key.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read sim config {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// Not valid TOML for the schema (the message names the key and line).
    #[error("sim config {path}: {source}")]
    Parse {
        /// The file.
        path: String,
        /// What toml said.
        #[source]
        source: toml::de::Error,
    },
    /// Valid TOML, impossible values.
    #[error("sim config {path}: `{key}` {why}")]
    Invalid {
        /// The file.
        path: String,
        /// `table.key`.
        key: String,
        /// What is wrong.
        why: String,
    },
}

impl SimConfig {
    /// The shipped configuration.
    pub fn shipped() -> SimConfig {
        // The shipped file is tested to parse and validate (see the tests below).
        SimConfig::from_toml(SHIPPED_TOML, SHIPPED_PATH).expect("the shipped sim.toml is valid")
    }

    /// Read and check `path`.
    pub fn load(path: &Path) -> Result<SimConfig, ConfigError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: name.clone(),
            source,
        })?;
        SimConfig::from_toml(&text, &name)
    }

    /// Parse and check `text`; `path` names it in errors.
    pub fn from_toml(text: &str, path: &str) -> Result<SimConfig, ConfigError> {
        let c: SimConfig = toml::from_str(text).map_err(|source| ConfigError::Parse {
            path: path.to_owned(),
            source,
        })?;
        c.validate().map_err(|(key, why)| ConfigError::Invalid {
            path: path.to_owned(),
            key,
            why,
        })?;
        Ok(c)
    }

    /// The robot's part.
    pub fn robot(&self) -> RobotParams {
        RobotParams {
            physics: self.physics,
            leg: self.leg,
            actuator: self.actuator,
            joints: self.joint_overrides(),
            limits: self.limits,
            initial: self.initial,
        }
    }

    /// The `[joints.<name>]` tables in joint order (a joint without one: no override).
    pub fn joint_overrides(&self) -> [JointOverride; shm_types::JOINT_COUNT] {
        std::array::from_fn(|i| {
            self.joints
                .get(robots::agile_pf_joint_names()[i])
                .copied()
                .unwrap_or_default()
        })
    }

    /// Joint `i`'s actuator: `[actuator]` with its `[joints.<name>]` keys.
    pub fn actuator_of(&self, i: usize) -> JointParams {
        self.joint_overrides()[i].apply(self.actuator)
    }

    /// What each joint's encoder reads above its angle, rad (`[joints.<name>] offset_rad`).
    pub fn encoder_offsets_rad(&self) -> [f64; shm_types::JOINT_COUNT] {
        self.joint_overrides().map(|o| o.offset())
    }

    /// Checks every value; `Err((table.key, why))`.
    pub fn validate(&self) -> Result<(), (String, String)> {
        self.validate_joint_names()?;
        self.robot()
            .validate()
            .map_err(|e| (format!("{}.{}", e.section, e.key), e.why.to_owned()))?;
        self.motor.validate().map_err(|e| {
            (
                format!("motor.{}", e.field),
                "must be finite and > 0".to_owned(),
            )
        })?;
        self.imu.validate()?;
        let mut ids = self.board.motor_ids;
        ids.sort_unstable();
        if ids.windows(2).any(|w| w[0] == w[1]) {
            return Err(("board.motor_ids".into(), "must be distinct".into()));
        }
        self.joystick.validate()?;
        self.faults
            .validate()
            .map_err(|(k, why)| (format!("faults.{k}"), why.to_owned()))
    }

    /// Every `[joints.<name>]` names one of the robot's joints.
    fn validate_joint_names(&self) -> Result<(), (String, String)> {
        if let Some(name) = self
            .joints
            .keys()
            .find(|n| !robots::agile_pf_joint_names().contains(&n.as_str()))
        {
            return Err((
                format!("joints.{name}"),
                format!(
                    "is no joint: the joints are {}",
                    robots::agile_pf_joint_names().join(", ")
                ),
            ));
        }
        Ok(())
    }
}

impl ImuParams {
    /// Checks the `[imu]` values: the rate, the phase within a period, the clock's error and
    /// wander, the noise levels, and every other value finite.
    fn validate(&self) -> Result<(), (String, String)> {
        let i = self;
        if !(i.rate_hz.is_finite() && i.rate_hz > 0.0 && i.rate_hz <= 1000.0) {
            return Err(("imu.rate_hz".into(), "must be in (0, 1000]".into()));
        }
        if let Some(p) = i.phase_us
            && !(p.is_finite() && p >= 0.0 && p < 1e6 / i.rate_hz)
        {
            return Err((
                "imu.phase_us".into(),
                format!("must be in [0, {}) (one period)", 1e6 / i.rate_hz),
            ));
        }
        if !(i.rate_error_ppm.is_finite() && i.rate_error_ppm.abs() <= 1000.0) {
            return Err(("imu.rate_error_ppm".into(), "must be within ±1000".into()));
        }
        if !(i.rate_wander_ppm.is_finite() && (0.0..=100.0).contains(&i.rate_wander_ppm)) {
            return Err(("imu.rate_wander_ppm".into(), "must be in [0, 100]".into()));
        }
        for (key, v) in [
            ("accel_noise_mps2", i.accel_noise_mps2),
            ("gyro_noise_radps", i.gyro_noise_radps),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err((format!("imu.{key}"), "must be finite and >= 0".into()));
            }
        }
        let finite = i
            .tilt_rpy_rad
            .iter()
            .chain(&i.gyro_bias_radps)
            .chain(&i.mag_nav_ut)
            .chain([&i.temperature_c, &i.pressure_pa])
            .all(|v| v.is_finite());
        if !finite {
            return Err(("imu".into(), "every value must be finite".into()));
        }
        Ok(())
    }
}

impl JoystickParams {
    /// Checks the `[joystick]` script: event times finite, non-negative and in order, button
    /// values 0 or 1.
    fn validate(&self) -> Result<(), (String, String)> {
        let mut last = 0.0;
        for (k, e) in self.events.iter().enumerate() {
            if !(e.t_s.is_finite() && e.t_s >= last) {
                return Err((
                    format!("joystick.events[{k}].t_s"),
                    "must be finite, >= 0 and in time order".into(),
                ));
            }
            if e.kind == EventKind::Button && !(0..=1).contains(&e.value) {
                return Err((
                    format!("joystick.events[{k}].value"),
                    "a button is 0 or 1".into(),
                ));
            }
            last = e.t_s;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_file_parses_and_carries_the_paper_numbers() {
        let c = SimConfig::shipped();
        assert_eq!(c.leg.thigh_length_m, 0.2);
        assert_eq!(c.leg.shank_length_m, 0.2);
        let linkage = 2.0 * (c.leg.thigh_mass_kg + c.leg.shank_mass_kg);
        assert!((linkage - 1.0).abs() < 1e-9, "linkage mass {linkage}");
        assert_eq!(c.actuator.torque_limit_nm, 90.0);
        assert_eq!(c.actuator.velocity_limit_rad_s, 15.0);
        assert_eq!(c.imu.rate_hz, 500.0);
        assert_eq!(
            c.faults,
            FaultParams::default(),
            "the shipped file injects no faults"
        );
        // The file spells out every robot parameter: nothing left to serde defaults.
        assert_eq!(c.robot().actuator, JointParams::EC_A8112);
    }

    #[test]
    fn an_unknown_key_is_refused_with_file_and_key() {
        let text = SHIPPED_TOML.replace("[leg]", "[leg]\nthigh_colour = 3");
        let e = SimConfig::from_toml(&text, "x/sim.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("x/sim.toml") && e.contains("thigh_colour"),
            "{e}"
        );
    }

    #[test]
    fn an_imu_phase_is_within_one_period() {
        let with =
            |p: &str| SHIPPED_TOML.replacen("\n[imu]\n", &format!("\n[imu]\nphase_us = {p}\n"), 1);
        let c = SimConfig::from_toml(&with("1600.0"), "s.toml").unwrap();
        assert_eq!(c.imu.phase_us, Some(1600.0));
        assert_eq!(SimConfig::shipped().imu.phase_us, None);
        for bad in ["2000.0", "-1.0", "nan"] {
            let e = SimConfig::from_toml(&with(bad), "s.toml")
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("s.toml") && e.contains("imu.phase_us"),
                "{bad}: {e}"
            );
        }
    }

    #[test]
    fn a_bad_value_names_file_and_key() {
        let text = SHIPPED_TOML.replace("rate_hz = 500.0", "rate_hz = -5.0");
        let e = SimConfig::from_toml(&text, "y.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("y.toml") && e.contains("imu.rate_hz"), "{e}");
        let text = SHIPPED_TOML.replace("torque_limit_nm = 90.0", "torque_limit_nm = 0.0");
        let e = SimConfig::from_toml(&text, "z.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("actuator.torque_limit_nm"), "{e}");
    }

    #[test]
    fn a_joint_table_overrides_that_joint_only_and_bad_ones_are_named() {
        let text = format!(
            "{SHIPPED_TOML}\n[joints.l_knee]\ndamping_nms_per_rad = 0.3\ndelay_s = 0.004\n\
             offset_rad = 0.01\n"
        );
        let c = SimConfig::from_toml(&text, "j.toml").unwrap();
        let knee = c.actuator_of(2);
        assert_eq!(knee.damping_nms_per_rad, 0.3);
        assert_eq!(knee.delay_s, 0.004);
        assert_eq!(knee.armature_kgm2, c.actuator.armature_kgm2);
        assert_eq!(c.actuator_of(5), c.actuator, "r_knee keeps [actuator]");
        assert_eq!(c.encoder_offsets_rad(), [0.0, 0.0, 0.01, 0.0, 0.0, 0.0]);
        assert_eq!(c.robot().actuator_of(2), knee);
        for (extra, key) in [
            ("[joints.l_elbow]\ndelay_s = 0.0\n", "joints.l_elbow"),
            (
                "[joints.r_knee]\ndamping_nms_per_rad = -1.0\n",
                "joints.r_knee.damping_nms_per_rad",
            ),
            (
                "[joints.r_knee]\noffset_rad = nan\n",
                "joints.r_knee.offset_rad",
            ),
            ("[joints.r_knee]\ncolour = 1.0\n", "colour"),
        ] {
            let e = SimConfig::from_toml(&format!("{SHIPPED_TOML}\n{extra}"), "j.toml")
                .unwrap_err()
                .to_string();
            assert!(e.contains("j.toml") && e.contains(key), "{extra}: {e}");
        }
    }

    #[test]
    fn a_missing_file_is_named() {
        let e = SimConfig::load(Path::new("/nonexistent/sim.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/sim.toml"), "{e}");
    }
}
