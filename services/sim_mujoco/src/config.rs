//! `sim_mujoco.toml`: start pose, hoist, pushes, fall detection, and the MJCF to load.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::JOINT_COUNT;

/// The shipped file, compiled in.
pub const SHIPPED_TOML: &str = include_str!("../sim_mujoco.toml");
/// Its path in the repository (for messages).
pub const SHIPPED_PATH: &str = "services/sim_mujoco/sim_mujoco.toml";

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
    /// Velocity kicks, in time order.
    #[serde(default)]
    pub pushes: Vec<Push>,
    /// When the robot counts as fallen.
    pub fall: Fall,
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
    /// Simulated time it lets go, s; `None`: never.
    #[serde(default)]
    pub release_s: Option<f64>,
}

/// A velocity kick.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Push {
    /// Simulated time, s.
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
        if !c.model.is_empty() && Path::new(&c.model).is_relative() {
            let dir = path.parent().unwrap_or(Path::new("."));
            c.model = dir.join(&c.model).display().to_string();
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
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if !finite(&self.initial.base_m) {
            return Err(("initial.base_m".into(), "must be finite"));
        }
        if !finite(&self.initial.q_rad) {
            return Err(("initial.q_rad".into(), "must be finite"));
        }
        if let Some(t) = self.hoist.release_s
            && !(t.is_finite() && t >= 0.0)
        {
            return Err(("hoist.release_s".into(), "must be a time >= 0 s"));
        }
        let mut last = 0.0;
        for (i, p) in self.pushes.iter().enumerate() {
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
        if !(self.fall.min_base_height_m.is_finite()) {
            return Err(("fall.min_base_height_m".into(), "must be finite"));
        }
        if !(self.fall.max_tilt_rad.is_finite() && self.fall.max_tilt_rad > 0.0) {
            return Err(("fall.max_tilt_rad".into(), "must be finite and > 0"));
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
    }
}
