//! `sim_mujoco.toml`: start pose, hoist, pushes, a commanded-velocity script, fall detection,
//! and the MJCF to load.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::JOINT_COUNT;

/// The shipped file, compiled in.
pub const SHIPPED_TOML: &str = include_str!("../sim_mujoco.toml");
/// Its path in the repository (for messages).
pub const SHIPPED_PATH: &str = "tools/sim_mujoco/sim_mujoco.toml";

/// Everything the MuJoCo backend adds to a `sim.toml`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MujocoConfig {
    /// MJCF file; empty: the committed Agile-PF model.
    #[serde(default)]
    pub model: String,
    /// What the simulator drives and reads in `model` (default: the Agile-PF model's names).
    #[serde(default)]
    pub names: crate::model::ModelNames,
    /// Start state.
    pub initial: Initial,
    /// The hoist.
    pub hoist: Hoist,
    /// What the times of `pushes` and `command.segments` count from.
    #[serde(default)]
    pub script_time: ScriptTime,
    /// Velocity kicks, in time order.
    #[serde(default)]
    pub pushes: Vec<Push>,
    /// Commanded velocities, played on the joystick pty and scored against the base.
    #[serde(default)]
    pub command: Option<CommandScript>,
    /// When the robot counts as fallen.
    pub fall: Fall,
}

/// The clock of the scripted pushes and commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScriptTime {
    /// Simulated time since the simulator started.
    #[default]
    Sim,
    /// Time since the hoist let go (nothing plays before it).
    Release,
}

/// A walk script: velocity commands in time order, each held until the next. The simulator
/// turns them into stick positions on its joystick pty (the inverse of sensing's mapping, so
/// sensing publishes these velocities), and the command travels the way a user's does:
/// pad → sensing → inference (whose policy configuration scales it for the policy). The run
/// summary scores the base against them.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandScript {
    /// Sensing's joystick mapping (TOML, `devices::joystick::JoystickMapping`); empty: its
    /// default (the Xbox layout sensing uses without `--joystick-map`). Relative to this file.
    #[serde(default)]
    pub mapping: String,
    /// After each change of command, this long is left out of the tracking score, s.
    #[serde(default = "default_settle")]
    pub settle_s: f64,
    /// The script ends here (on its clock): distance and tracking are scored up to it, not
    /// over whatever the run does after it, s. Default: never (the whole run).
    #[serde(default)]
    pub end_s: Option<f64>,
    /// The commands.
    pub segments: Vec<CommandSegment>,
}

fn default_settle() -> f64 {
    1.0
}

/// One command, held from `t_s` until the next one.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandSegment {
    /// Start, s (on the [`ScriptTime`] clock).
    pub t_s: f64,
    /// Forward velocity (heading frame), m/s.
    #[serde(default)]
    pub vx_mps: f64,
    /// Leftward velocity, m/s.
    #[serde(default)]
    pub vy_mps: f64,
    /// Yaw rate, counter-clockwise, rad/s.
    #[serde(default)]
    pub yaw_rate_radps: f64,
}

impl CommandScript {
    /// The command in force at script time `t_s` (zero before the first segment).
    pub fn at(&self, t_s: f64) -> CommandSegment {
        let mut now = CommandSegment {
            t_s: 0.0,
            vx_mps: 0.0,
            vy_mps: 0.0,
            yaw_rate_radps: 0.0,
        };
        for s in &self.segments {
            if s.t_s <= t_s {
                now = *s;
            } else {
                break;
            }
        }
        now
    }

    /// The index of the segment in force at script time `t_s` (`None` before the first).
    pub fn index_at(&self, t_s: f64) -> Option<usize> {
        self.segments.iter().rposition(|s| s.t_s <= t_s)
    }

    /// The horizontal distance the commands ask for from script time 0 to `end_s`, m
    /// (speed × time; a pure turn asks for none).
    pub fn distance_m(&self, end_s: f64) -> f64 {
        let mut d = 0.0;
        for (i, s) in self.segments.iter().enumerate() {
            let until = self.segments.get(i + 1).map_or(end_s, |n| n.t_s).min(end_s);
            if until > s.t_s {
                d += (until - s.t_s) * s.vx_mps.hypot(s.vy_mps);
            }
        }
        d
    }
}

/// Start state.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Initial {
    /// Base frame position, m.
    pub base_m: [f64; 3],
    /// Joint positions, rad, project order.
    pub q_rad: [f64; JOINT_COUNT],
}

/// The hoist holding the base.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hoist {
    /// Simulated time it lets go, s; `None`: never (unless `release_on_policy`).
    #[serde(default)]
    pub release_s: Option<f64>,
    /// Let go once the control service reports the policy state on the bus, as an operator
    /// lowers the real robot once its policy runs.
    #[serde(default)]
    pub release_on_policy: bool,
    /// With `release_on_policy`: how long after the policy state it lets go, s.
    #[serde(default)]
    pub release_delay_s: f64,
}

/// A velocity kick.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Push {
    /// When, s (on the [`ScriptTime`] clock).
    pub t_s: f64,
    /// Added to the base's linear velocity (world frame), m/s.
    pub dv_mps: [f64; 3],
}

/// Fall detection.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fall {
    /// Base below this height: fallen, m.
    pub min_base_height_m: f64,
    /// Base tilted beyond this angle from upright: fallen, rad.
    pub max_tilt_rad: f64,
}

/// Reading or checking `sim_mujoco.toml` failed; names the file and key.
#[derive(Debug, thiserror::Error)]
pub enum MujocoConfigError {
    /// Unreadable file.
    #[error("cannot read {path}: {source}")]
    Read {
        /// File.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// Not valid TOML for this schema (the message names the key).
    #[error("{path}: {message}")]
    Parse {
        /// File.
        path: String,
        /// toml's message.
        message: String,
    },
    /// A value out of range.
    #[error("{path}: `{key}` {why}")]
    Invalid {
        /// File.
        path: String,
        /// Key.
        key: String,
        /// What is wrong.
        why: &'static str,
    },
}

/// Whether every value is finite.
fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl CommandScript {
    /// Checks `[command]`: the settle time, the end after the last segment, the segments in
    /// time order with finite velocities.
    fn validate(&self) -> Result<(), (String, &'static str)> {
        let c = self;
        if !(c.settle_s.is_finite() && c.settle_s >= 0.0) {
            return Err(("command.settle_s".into(), "must be >= 0 s"));
        }
        if let Some(e) = c.end_s
            && !(e.is_finite() && c.segments.last().is_none_or(|l| e >= l.t_s))
        {
            return Err((
                "command.end_s".into(),
                "must be finite and not before the last segment",
            ));
        }
        let mut last = 0.0;
        for (i, s) in c.segments.iter().enumerate() {
            if !(s.t_s.is_finite() && s.t_s >= last) {
                return Err((
                    format!("command.segments[{i}].t_s"),
                    "must be finite, >= 0 and in time order",
                ));
            }
            if !finite(&[s.vx_mps, s.vy_mps, s.yaw_rate_radps]) {
                return Err((
                    format!("command.segments[{i}]"),
                    "velocities must be finite",
                ));
            }
            last = s.t_s;
        }
        Ok(())
    }
}

/// Checks `[[pushes]]`: in time order, finite velocity changes.
fn validate_pushes(pushes: &[Push]) -> Result<(), (String, &'static str)> {
    let mut last = 0.0;
    for (i, p) in pushes.iter().enumerate() {
        if !(p.t_s.is_finite() && p.t_s >= last) {
            return Err((
                format!("pushes[{i}].t_s"),
                "must be finite, >= 0 and in time order",
            ));
        }
        if !finite(&p.dv_mps) {
            return Err((format!("pushes[{i}].dv_mps"), "must be finite"));
        }
        last = p.t_s;
    }
    Ok(())
}

impl MujocoConfig {
    /// The shipped configuration.
    pub fn shipped() -> MujocoConfig {
        MujocoConfig::from_toml(SHIPPED_TOML, SHIPPED_PATH).expect("shipped sim_mujoco.toml")
    }

    /// Reads and checks `path`; a relative `model` is taken relative to the file's folder.
    pub fn load(path: &Path) -> Result<MujocoConfig, MujocoConfigError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| MujocoConfigError::Read {
            path: name.clone(),
            source,
        })?;
        let mut c = MujocoConfig::from_toml(&text, &name)?;
        let dir = path.parent().unwrap_or(Path::new("."));
        if !c.model.is_empty() && Path::new(&c.model).is_relative() {
            c.model = dir.join(&c.model).display().to_string();
        }
        if let Some(cmd) = c.command.as_mut()
            && !cmd.mapping.is_empty()
            && Path::new(&cmd.mapping).is_relative()
        {
            cmd.mapping = dir.join(&cmd.mapping).display().to_string();
        }
        Ok(c)
    }

    /// Parses and checks TOML text (`path` names it in errors).
    pub fn from_toml(text: &str, path: &str) -> Result<MujocoConfig, MujocoConfigError> {
        let c: MujocoConfig = toml::from_str(text).map_err(|e| MujocoConfigError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        c.validate()
            .map_err(|(key, why)| MujocoConfigError::Invalid {
                path: path.to_owned(),
                key,
                why,
            })?;
        Ok(c)
    }

    /// Checks every value; the error names the key.
    pub fn validate(&self) -> Result<(), (String, &'static str)> {
        if !finite(&self.initial.base_m) {
            return Err(("initial.base_m".into(), "must be finite"));
        }
        if !finite(&self.initial.q_rad) {
            return Err(("initial.q_rad".into(), "must be finite"));
        }
        self.validate_hoist()?;
        if let Some(c) = &self.command {
            c.validate()?;
        }
        validate_pushes(&self.pushes)?;
        if !(self.fall.min_base_height_m.is_finite()) {
            return Err(("fall.min_base_height_m".into(), "must be finite"));
        }
        if !(self.fall.max_tilt_rad.is_finite() && self.fall.max_tilt_rad > 0.0) {
            return Err(("fall.max_tilt_rad".into(), "must be finite and > 0"));
        }
        Ok(())
    }

    /// Checks `[hoist]`: one way to let go, times >= 0, and a hoist that lets go when the
    /// script's clock starts at the release.
    fn validate_hoist(&self) -> Result<(), (String, &'static str)> {
        if let Some(t) = self.hoist.release_s
            && !(t.is_finite() && t >= 0.0)
        {
            return Err(("hoist.release_s".into(), "must be a time >= 0 s"));
        }
        if self.hoist.release_on_policy && self.hoist.release_s.is_some() {
            return Err((
                "hoist.release_on_policy".into(),
                "cannot be set together with hoist.release_s (one way to let go)",
            ));
        }
        if !(self.hoist.release_delay_s.is_finite() && self.hoist.release_delay_s >= 0.0) {
            return Err(("hoist.release_delay_s".into(), "must be >= 0 s"));
        }
        if self.script_time == ScriptTime::Release
            && self.hoist.release_s.is_none()
            && !self.hoist.release_on_policy
        {
            return Err((
                "script_time".into(),
                "is \"release\" but the hoist never lets go (set hoist.release_s or release_on_policy)",
            ));
        }
        Ok(())
    }

    /// The MJCF to load: `None` for the committed model.
    pub fn model_path(&self) -> Option<PathBuf> {
        (!self.model.is_empty()).then(|| PathBuf::from(&self.model))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_file_parses() {
        let c = MujocoConfig::shipped();
        assert_eq!(c.hoist.release_s, Some(5.0));
        assert_eq!(c.initial.q_rad, [0.0, 0.8, 1.6, 0.0, 0.8, 1.6]);
        assert!(c.model_path().is_none());
    }

    #[test]
    fn a_relative_model_path_is_relative_to_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("configs");
        std::fs::create_dir(&sub).unwrap();
        let text = SHIPPED_TOML.replace("model = \"\"", "model = \"../models/robot.xml\"");
        std::fs::write(sub.join("m.toml"), text).unwrap();
        let c = MujocoConfig::load(&sub.join("m.toml")).unwrap();
        assert_eq!(
            c.model_path().unwrap(),
            sub.join("../models/robot.xml"),
            "{c:?}"
        );
    }

    #[test]
    fn the_tron1_files_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let c = MujocoConfig::load(&dir.join("tron1_mujoco.toml")).unwrap();
        assert_eq!(c.names.gyro, "gyro");
        assert!(c.model.ends_with("robot_nobasemesh.xml"));
        let s = sim::config::SimConfig::load(&dir.join("tron1_sim.toml")).unwrap();
        assert_eq!(s.actuator.torque_limit_nm, 80.0);
    }

    #[test]
    fn the_command_script_holds_each_command_and_adds_up_the_distance() {
        let text = format!(
            "{SHIPPED_TOML}\n[command]\n\
             [[command.segments]]\nt_s = 3.0\nvx_mps = 0.5\n\
             [[command.segments]]\nt_s = 13.0\nyaw_rate_radps = 0.5\n\
             [[command.segments]]\nt_s = 16.0\n"
        );
        let c = MujocoConfig::from_toml(&text, "x.toml").unwrap();
        let cmd = c.command.unwrap();
        assert_eq!(cmd.at(1.0).vx_mps, 0.0);
        assert_eq!(cmd.at(3.0).vx_mps, 0.5);
        assert_eq!(cmd.at(12.9).vx_mps, 0.5);
        assert_eq!(cmd.at(14.0).yaw_rate_radps, 0.5);
        assert_eq!(cmd.at(14.0).vx_mps, 0.0);
        assert!((cmd.distance_m(20.0) - 5.0).abs() < 1e-12);
        assert!((cmd.distance_m(8.0) - 2.5).abs() < 1e-12);
        assert_eq!(cmd.settle_s, 1.0);
        assert_eq!(cmd.index_at(2.0), None);
        assert_eq!(cmd.index_at(3.5), Some(0));
        assert_eq!(cmd.index_at(13.5), Some(1));
        assert_eq!(cmd.index_at(99.0), Some(2));
    }

    #[test]
    fn errors_name_the_file_and_key() {
        let bad = SHIPPED_TOML.replace("release_s = 5.0", "release_s = -1.0");
        let e = MujocoConfig::from_toml(&bad, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.toml") && e.contains("hoist.release_s"), "{e}");
        let bad = format!("{SHIPPED_TOML}\n[[pushes]]\nt_s = 2.0\ndv_mps = [0.0, 1.0]\n");
        let e = MujocoConfig::from_toml(&bad, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.toml") && e.contains("dv_mps"), "{e}");
        let bad = SHIPPED_TOML.replace("[hoist]", "[hoist]\nheight = 1.0");
        let e = MujocoConfig::from_toml(&bad, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("height"), "{e}");
        let bad = SHIPPED_TOML.replace(
            "release_s = 5.0",
            "release_s = 5.0\nrelease_on_policy = true",
        );
        let e = MujocoConfig::from_toml(&bad, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("hoist.release_on_policy"), "{e}");
        let bad = SHIPPED_TOML.replace("release_s = 5.0", "");
        let bad = format!("script_time = \"release\"\n{bad}");
        let e = MujocoConfig::from_toml(&bad, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("script_time"), "{e}");
        let bad = format!(
            "{SHIPPED_TOML}\n[command]\n[[command.segments]]\nt_s = 3.0\n[[command.segments]]\nt_s = 1.0\n"
        );
        let e = MujocoConfig::from_toml(&bad, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("command.segments[1].t_s"), "{e}");
    }
}
