//! The policy config: what a policy expects, in TOML, checked before anything runs.
//!
//! A config names the observation terms in order (each with a scale and optional clips), the
//! history kept of them, extra term groups, the model graph (one actor, or an encoder whose
//! outputs feed the actor with chosen parts), and how the model output becomes joint targets.
//! Every key is known (`deny_unknown_fields`) and every value is range-checked by
//! [`PolicyConfig::validate`]; files named in the config are relative to the config file.
//! `services/inference/README.md` documents each key; `policies/*.toml` are worked examples.

use serde::{Deserialize, Serialize};
use shm_types::JOINT_COUNT;
use std::hash::Hasher as _;
use std::path::{Path, PathBuf};

/// Largest history length accepted (a typo like 500 would silently cost memory and time).
pub const MAX_HISTORY_LENGTH: usize = 100;
/// Largest number of inputs one model may have.
pub const MAX_MODEL_INPUTS: usize = 4;
/// Largest policy rate accepted, Hz (the control loop runs at 500 Hz).
pub const MAX_RATE_HZ: f64 = 500.0;
/// Names that cannot be model names because parts use them.
pub const RESERVED_NAMES: [&str; 3] = ["observation", "history", "group"];

/// The whole config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// Name, rate and a free-text note.
    pub policy: PolicySection,
    /// Robot constants the terms need.
    pub robot: RobotSection,
    /// The per-step observation o_t: the term group kept in the history.
    pub observation: TermGroup,
    /// How many past observations are kept and in which order they are handed to a model.
    #[serde(default)]
    pub history: HistorySection,
    /// Extra term groups (not kept in history), referenced as `group.<name>`.
    #[serde(default)]
    pub groups: std::collections::BTreeMap<String, TermGroup>,
    /// The model graph, run in this order.
    pub models: Vec<ModelSection>,
    /// How the model output becomes joint targets.
    pub action: ActionSection,
    /// Differences from the robot profile the policy is allowed on purpose (each reported at
    /// every contract check): `[[allowed_difference]] key = "..." reason = "..."`.
    #[serde(default, rename = "allowed_difference")]
    pub allowed_differences: Vec<robots::AllowedDifference>,
    /// How the engine is chosen (`[backend]`).
    #[serde(default)]
    pub backend: BackendSection,
}

/// `[backend]`: what the choice of engine is checked on.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackendSection {
    /// Recorded sensor frames (JSON: `{"steps": [{"reset_before": false, "frame": {...}}]}`,
    /// the layout of `fixtures/reference_*.json`) the built-in MLP engine is checked on against
    /// the reference engine at load. Absent: frames drawn from the robot profile's ranges.
    #[serde(default)]
    pub check_frames: Option<PathBuf>,
}

/// `[policy]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySection {
    /// Human-readable name (reports, logs).
    pub name: String,
    /// Policy rate, Hz (50 for both shipped policies).
    pub rate_hz: f64,
    /// Free text: where the policy comes from, whether it is trained.
    #[serde(default)]
    pub note: String,
}

/// `[robot]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSection {
    /// Joint names in the order of the policy's joint arrays (the training config's
    /// `joint_names`). Checked against the robot profile's order.
    #[serde(default)]
    pub joints: Option<Vec<String>>,
    /// Joint angles for a zero action, rad, in the policy's joint order.
    pub default_joint_pos_rad: Vec<f32>,
    /// PD position gain it was trained with, N·m/rad: one, or one per joint.
    #[serde(default)]
    pub kp_nm_rad: Option<Scale>,
    /// PD velocity gain it was trained with, N·m·s/rad: one, or one per joint.
    #[serde(default)]
    pub kd_nm_s_rad: Option<Scale>,
    /// The range of action delays (observation sampled → command written) it was trained
    /// with, ms: `[min, max]`.
    #[serde(default)]
    pub trained_action_delay_ms: Option<[f64; 2]>,
}

/// A group of observation terms, concatenated in order, then clipped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TermGroup {
    /// Symmetric clip applied to the whole group after the terms are scaled (legged_gym
    /// `clip_observations`). Absent: no group clip.
    #[serde(default)]
    pub clip: Option<f32>,
    /// The terms, in order.
    pub terms: Vec<TermConfig>,
}

/// One observation term.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TermConfig {
    /// What the term is.
    pub kind: TermKind,
    /// Multiplier: one number, or one per element. Default 1.
    #[serde(default)]
    pub scale: Option<Scale>,
    /// Clip applied to the raw quantity before scaling (e.g. the vendor clips the joystick
    /// command to ±1 before scaling it).
    #[serde(default)]
    pub input_clip: Option<Clip>,
    /// Clip applied after scaling.
    #[serde(default)]
    pub clip: Option<Clip>,
    /// `gait_clock` only: gait frequency, Hz. The phase advances by `frequency_hz / rate_hz`
    /// each policy step, before sin/cos are taken.
    #[serde(default)]
    pub frequency_hz: Option<f64>,
    /// `gait_clock` only: what happens when the phase passes 1 (default `modulo`).
    #[serde(default)]
    pub wrap: Option<PhaseWrap>,
    /// `constant` only: the values.
    #[serde(default)]
    pub values: Option<Vec<f32>>,
}

/// The kinds of observation term.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TermKind {
    /// Gyro, body frame, rad/s (3).
    BaseAngVel,
    /// World gravity direction (0, 0, -1) in the body frame, from the IMU orientation (3).
    ProjectedGravity,
    /// Joint positions minus `robot.default_joint_pos_rad`, rad (6).
    JointPos,
    /// Joint velocities, rad/s (6).
    JointVel,
    /// The previous action (see `action.last_action`) (6).
    LastAction,
    /// Joystick command: forward m/s, sideways m/s, yaw rate rad/s (3).
    Command,
    /// sin(2π φ), cos(2π φ) of a phase φ advancing at `frequency_hz` (2).
    GaitClock,
    /// Fixed `values`.
    Constant,
}

impl TermKind {
    /// Snake-case name, as written in the config.
    pub fn name(self) -> &'static str {
        match self {
            TermKind::BaseAngVel => "base_ang_vel",
            TermKind::ProjectedGravity => "projected_gravity",
            TermKind::JointPos => "joint_pos",
            TermKind::JointVel => "joint_vel",
            TermKind::LastAction => "last_action",
            TermKind::Command => "command",
            TermKind::GaitClock => "gait_clock",
            TermKind::Constant => "constant",
        }
    }

    /// Elements the term contributes (`constant`: its values' length).
    pub fn fixed_size(self) -> Option<usize> {
        match self {
            TermKind::BaseAngVel | TermKind::ProjectedGravity | TermKind::Command => Some(3),
            TermKind::JointPos | TermKind::JointVel | TermKind::LastAction => Some(JOINT_COUNT),
            TermKind::GaitClock => Some(2),
            TermKind::Constant => None,
        }
    }
}

/// What the gait phase does when it passes 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PhaseWrap {
    /// φ ← φ − 1 (legged_gym's `remainder`).
    Modulo,
    /// φ ← 0 (what the LimX deploy code does: `if (phase > 1) phase = 0`).
    Reset,
}

/// A scale: one number for all elements, or one per element.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Scale {
    /// Same for every element.
    Scalar(f32),
    /// One per element.
    PerElement(Vec<f32>),
}

/// A clip: `c` means [-c, c]; `[lo, hi]` is a range.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Clip {
    /// [-c, c].
    Symmetric(f32),
    /// [lo, hi].
    Range([f32; 2]),
}

impl Clip {
    /// The range as (lo, hi).
    pub fn bounds(self) -> (f32, f32) {
        match self {
            Clip::Symmetric(c) => (-c, c),
            Clip::Range([lo, hi]) => (lo, hi),
        }
    }
}

/// `[history]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HistorySection {
    /// Observations kept, the current one included (1 = only the current one).
    pub length: usize,
    /// Order in which the `history` part hands them to a model.
    pub order: HistoryOrder,
    /// What fills the past slots at the start of an episode.
    pub init: HistoryInit,
}

impl Default for HistorySection {
    fn default() -> Self {
        HistorySection {
            length: 1,
            order: HistoryOrder::OldestFirst,
            init: HistoryInit::FirstObservation,
        }
    }
}

/// History order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HistoryOrder {
    /// [o_{t-H+1} … o_t] (the LimX deploy code).
    OldestFirst,
    /// [o_t … o_{t-H+1}] (the Agile-PF paper's o_t^H).
    NewestFirst,
}

/// History initialisation at the start of an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HistoryInit {
    /// Every past slot holds a copy of the first observation.
    FirstObservation,
    /// Past slots are zero.
    Zeros,
}

/// `[[models]]`: one ONNX model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// Name other parts use: `<name>.<output>`.
    pub name: String,
    /// ONNX file, relative to the config file.
    pub file: PathBuf,
    /// The model's inputs, each built from parts.
    pub inputs: Vec<ModelInput>,
    /// The model's outputs used, with their sizes.
    pub outputs: Vec<ModelOutput>,
}

/// One model input and the parts it is concatenated from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelInput {
    /// The input's name in the ONNX graph.
    pub name: String,
    /// Parts, in order: `observation` (o_t), `history` (the kept observations in
    /// `history.order`), `group.<name>`, `<model>.<output>` of an earlier model.
    pub parts: Vec<String>,
}

/// One model output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelOutput {
    /// The output's name in the ONNX graph.
    pub name: String,
    /// Elements (batch dimension of 1 included).
    pub size: usize,
}

/// `[action]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSection {
    /// The model output that is the action: `<model>.<output>` of size 6.
    pub source: String,
    /// q_des = scale · action + default.
    pub scale: f32,
    /// Actions are clipped to ±clip (legged_gym `clip_actions`). A model output beyond it is
    /// flagged out of range and not published as valid.
    pub clip: f32,
    /// Which action the `last_action` term sees next step.
    #[serde(default = "default_last_action")]
    pub last_action: LastActionSource,
    /// Torque-aware clamp: keep Kp (q_des − q) − Kd dq within ±max_torque_nm.
    #[serde(default)]
    pub torque_limit: Option<TorqueLimit>,
}

fn default_last_action() -> LastActionSource {
    LastActionSource::Clipped
}

/// Which action is fed back as `last_action`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LastActionSource {
    /// The model output after the ±clip (legged_gym training).
    Clipped,
    /// After the torque-aware clamp too (the LimX C++ deploy code clamps in place).
    Applied,
}

/// The PD gains and torque limit of the torque-aware clamp.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TorqueLimit {
    /// Position gain, N·m/rad: one, or one per joint. Absent: `robot.kp_nm_rad`.
    #[serde(default)]
    pub kp_nm_rad: Option<Scale>,
    /// Velocity gain, N·m·s/rad: one, or one per joint. Absent: `robot.kd_nm_s_rad`.
    #[serde(default)]
    pub kd_nm_s_rad: Option<Scale>,
    /// Torque limit, N·m: one, or one per joint; the one the policy was trained with. Absent:
    /// the robot profile's `[[limits]] torque_nm` per joint ([`PolicyConfig::take_robot_limits`]),
    /// so the actuators' limit is written once, in the profile.
    #[serde(default)]
    pub max_torque_nm: Option<Scale>,
}

/// The torque-aware clamp, per joint (see [`PolicyConfig::torque_limit`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TorqueClamp {
    /// Position gain, N·m/rad.
    pub kp: [f32; JOINT_COUNT],
    /// Velocity gain, N·m·s/rad.
    pub kd: [f32; JOINT_COUNT],
    /// Torque limit, N·m.
    pub max_torque_nm: [f32; JOINT_COUNT],
}

/// A config that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigLoadError {
    /// The file could not be read.
    // Causes are in the messages, not `#[source]`s, so an anyhow chain prints them once.
    #[error("cannot read policy config {path}: {error}")]
    Io {
        /// The config file.
        path: PathBuf,
        /// The OS error.
        error: std::io::Error,
    },
    /// Not valid TOML, an unknown key, or a value of the wrong type.
    #[error("policy config {path}: {message}")]
    Parse {
        /// The config file.
        path: PathBuf,
        /// The parser's message (it names the key and line).
        message: String,
    },
    /// A value out of range or inconsistent with another.
    #[error("policy config {path}: key '{key}': {reason}")]
    Invalid {
        /// The config file.
        path: PathBuf,
        /// Dotted key, e.g. `observation.terms[2].scale`.
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// A model file named in the config could not be read.
    #[error("policy config {path}: key '{key}': cannot read model file {file}: {error}")]
    ModelFile {
        /// The config file.
        path: PathBuf,
        /// Dotted key of the file entry.
        key: String,
        /// The resolved file.
        file: PathBuf,
        /// The OS error.
        error: std::io::Error,
    },
}

/// A part of a model input, resolved.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PartRef {
    /// The current observation o_t.
    Observation,
    /// The kept observations, in `history.order`.
    History,
    /// An extra term group.
    Group(String),
    /// Output `output` of model number `model`.
    ModelOutput {
        /// Index into `models`.
        model: usize,
        /// Index into that model's `outputs`.
        output: usize,
    },
}

/// A config read from disk, validated, with its files resolved and its id computed.
#[derive(Debug, Clone)]
pub struct LoadedConfig {
    /// The parsed config.
    pub config: PolicyConfig,
    /// The config file.
    pub path: PathBuf,
    /// Model files, resolved against the config's folder, in `models` order.
    pub model_files: Vec<PathBuf>,
    /// Stable id of this policy: FNV-1a over the config text and every model file's bytes,
    /// never 0 (0 means "no policy" on the bus).
    pub policy_id: u32,
    /// `backend.check_frames`, resolved against the config's folder.
    pub check_frames: Option<PathBuf>,
}

impl LoadedConfig {
    /// The config as it runs on `profile`'s robot: the clamp's torque limit taken from the
    /// profile where the config states none ([`PolicyConfig::take_robot_limits`]). Without a
    /// profile the config is returned as it is (a clamp without its limit is then refused when
    /// the policy is built).
    pub fn for_robot(
        mut self,
        profile: Option<&robots::RobotProfile>,
    ) -> Result<LoadedConfig, ConfigLoadError> {
        if let Some(p) = profile {
            self.config
                .take_robot_limits(p)
                .map_err(|(key, reason)| ConfigLoadError::Invalid {
                    path: self.path.clone(),
                    key,
                    reason,
                })?;
        }
        Ok(self)
    }
}

impl PolicyConfig {
    /// Parses TOML text (no file access, no validation).
    pub fn from_toml(text: &str) -> Result<PolicyConfig, String> {
        toml::from_str(text).map_err(|e| e.to_string())
    }

    /// Reads, parses, validates and resolves a config file, and computes its policy id.
    pub fn load(path: &Path) -> Result<LoadedConfig, ConfigLoadError> {
        let text = std::fs::read_to_string(path).map_err(|error| ConfigLoadError::Io {
            path: path.to_path_buf(),
            error,
        })?;
        let config = PolicyConfig::from_toml(&text).map_err(|message| ConfigLoadError::Parse {
            path: path.to_path_buf(),
            message: message.trim_end().to_string(),
        })?;
        config
            .validate()
            .map_err(|(key, reason)| ConfigLoadError::Invalid {
                path: path.to_path_buf(),
                key,
                reason,
            })?;
        let dir = path.parent().unwrap_or(Path::new("."));
        let mut hash = Fnv1a::new();
        hash.write(text.as_bytes());
        let mut model_files = Vec::new();
        for (i, m) in config.models.iter().enumerate() {
            let file = resolve_file(dir, &m.file);
            let bytes = std::fs::read(&file).map_err(|error| ConfigLoadError::ModelFile {
                path: path.to_path_buf(),
                key: format!("models[{i}].file"),
                file: file.clone(),
                error,
            })?;
            hash.write(&bytes);
            model_files.push(file);
        }
        let id = hash.finish32();
        Ok(LoadedConfig {
            path: path.to_path_buf(),
            model_files,
            policy_id: if id == 0 { 1 } else { id },
            check_frames: config
                .backend
                .check_frames
                .as_ref()
                .map(|f| resolve_file(dir, f)),
            config,
        })
    }

    /// The facts the policy was trained with, as the robot it drives must match them
    /// (`robots::check`): joint order, default pose, gains, action scale and clip, rate,
    /// trained delay range, and the differences allowed on purpose.
    pub fn contract(&self) -> robots::Contract {
        let six = |v: &[f32]| -> [f32; JOINT_COUNT] {
            let mut out = [f32::NAN; JOINT_COUNT];
            for (o, x) in out.iter_mut().zip(v) {
                *o = *x;
            }
            out
        };
        let gain = |g: &Option<Scale>| g.as_ref().map(|g| six(&expand_scale(Some(g), JOINT_COUNT)));
        robots::Contract {
            joints: self.robot.joints.clone(),
            default_joint_pos_rad: six(&self.robot.default_joint_pos_rad),
            kp: gain(&self.robot.kp_nm_rad),
            kd: gain(&self.robot.kd_nm_s_rad),
            action_scale: self.action.scale,
            action_clip: self.action.clip,
            policy_rate_hz: self.policy.rate_hz,
            action_delay_ms: self.robot.trained_action_delay_ms,
            allowed: self.allowed_differences.clone(),
        }
    }

    /// The torque-aware clamp's gains and limit per joint: `Ok(None)` without the clamp, an
    /// error (dotted key, reason) when the clamp has no torque limit yet: neither the config
    /// states one nor [`PolicyConfig::take_robot_limits`] took the profile's.
    pub fn torque_limit(&self) -> Result<Option<TorqueClamp>, (String, String)> {
        let Some(t) = self.action.torque_limit.as_ref() else {
            return Ok(None);
        };
        let six = |g: &Scale| -> [f32; JOINT_COUNT] {
            let mut out = [0.0; JOINT_COUNT];
            out.copy_from_slice(&expand_scale(Some(g), JOINT_COUNT));
            out
        };
        let max = t.max_torque_nm.as_ref().ok_or_else(|| {
            (
                "action.torque_limit.max_torque_nm".to_string(),
                "missing, and no robot profile (--profile) to take the actuators' \
                 [[limits]] torque_nm from: give one or the other"
                    .to_string(),
            )
        })?;
        // Validated: each gain is given here or in [robot], exactly once.
        let (Some(kp), Some(kd)) = (
            t.kp_nm_rad.as_ref().or(self.robot.kp_nm_rad.as_ref()),
            t.kd_nm_s_rad.as_ref().or(self.robot.kd_nm_s_rad.as_ref()),
        ) else {
            return Ok(None);
        };
        Ok(Some(TorqueClamp {
            kp: six(kp),
            kd: six(kd),
            max_torque_nm: six(max),
        }))
    }

    /// Fills the torque-aware clamp's limit from the robot profile's per-joint
    /// `[[limits]] torque_nm` when the config states none.
    ///
    /// A config that states its own `max_torque_nm` (the limit it was trained with) keeps it,
    /// but one above the profile's limit at any joint is refused, not clamped to the profile:
    /// the policy was trained expecting torques the actuators cannot give, so its clamp and
    /// its `last_action = "applied"` feedback would silently differ from training; like any
    /// other contract difference, that is the operator's decision to make in the file.
    /// On error returns (dotted key, reason), the reason naming the profile's value.
    pub fn take_robot_limits(
        &mut self,
        profile: &robots::RobotProfile,
    ) -> Result<(), (String, String)> {
        let Some(t) = self.action.torque_limit.as_mut() else {
            return Ok(());
        };
        let robot: Vec<f32> = profile.limits.iter().map(|l| l.torque_nm).collect();
        let Some(own) = &t.max_torque_nm else {
            t.max_torque_nm = Some(Scale::PerElement(robot));
            return Ok(());
        };
        let own = expand_scale(Some(own), JOINT_COUNT);
        for (i, (&mine, &limit)) in own.iter().zip(&robot).enumerate() {
            if mine > limit {
                return Err((
                    "action.torque_limit.max_torque_nm".to_string(),
                    format!(
                        "{mine} N·m at joint {i} ({}) is above robot profile '{}''s limit \
                         {limit} N·m ({}: [[limits]] torque_nm): lower it, or leave the key out \
                         to use the profile's",
                        profile.joints[i],
                        profile.name,
                        profile.origin()
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Checks every range and cross-reference. On error returns (dotted key, reason).
    pub fn validate(&self) -> Result<(), (String, String)> {
        let err = |key: &str, reason: String| Err((key.to_string(), reason));
        let p = &self.policy;
        if p.name.trim().is_empty() {
            return err("policy.name", "must not be empty".into());
        }
        if !(p.rate_hz.is_finite() && p.rate_hz > 0.0 && p.rate_hz <= MAX_RATE_HZ) {
            return err(
                "policy.rate_hz",
                format!("{} is outside (0, {MAX_RATE_HZ}]", p.rate_hz),
            );
        }
        check_vec(
            "robot.default_joint_pos_rad",
            &self.robot.default_joint_pos_rad,
            JOINT_COUNT,
        )?;
        self.contract().validate()?;
        self.validate_group("observation", &self.observation)?;
        for (name, g) in &self.groups {
            if !is_identifier(name) {
                return err(
                    &format!("groups.{name}"),
                    "group names are letters, digits and '_'".into(),
                );
            }
            self.validate_group(&format!("groups.{name}"), g)?;
        }
        let h = &self.history;
        if h.length == 0 || h.length > MAX_HISTORY_LENGTH {
            return err(
                "history.length",
                format!("{} is outside 1..={MAX_HISTORY_LENGTH}", h.length),
            );
        }
        if self.models.is_empty() {
            return err("models", "at least one model is needed".into());
        }
        for (i, m) in self.models.iter().enumerate() {
            self.validate_model(i, m)?;
        }
        self.validate_action()
    }

    /// Checks model `i` of the graph (its name, inputs and outputs).
    fn validate_model(&self, i: usize, m: &ModelSection) -> Result<(), (String, String)> {
        let err = |key: &str, reason: String| Err((key.to_string(), reason));
        let key = format!("models[{i}]");
        if !is_identifier(&m.name) || RESERVED_NAMES.contains(&m.name.as_str()) {
            return err(
                &format!("{key}.name"),
                format!(
                    "'{}' is not a usable model name (letters, digits, '_'; not one of {:?})",
                    m.name, RESERVED_NAMES
                ),
            );
        }
        if self.models[..i].iter().any(|o| o.name == m.name) {
            return err(
                &format!("{key}.name"),
                format!("'{}' is used twice", m.name),
            );
        }
        if m.inputs.is_empty() || m.inputs.len() > MAX_MODEL_INPUTS {
            return err(
                &format!("{key}.inputs"),
                format!(
                    "{} inputs; 1..={MAX_MODEL_INPUTS} supported",
                    m.inputs.len()
                ),
            );
        }
        for (j, input) in m.inputs.iter().enumerate() {
            if input.parts.is_empty() {
                return err(
                    &format!("{key}.inputs[{j}].parts"),
                    "an input needs at least one part".into(),
                );
            }
            for (k, part) in input.parts.iter().enumerate() {
                if let Err(reason) = self.resolve_part_before(part, i) {
                    return err(&format!("{key}.inputs[{j}].parts[{k}]"), reason);
                }
            }
        }
        if m.outputs.is_empty() {
            return err(
                &format!("{key}.outputs"),
                "at least one output is needed".into(),
            );
        }
        for (j, o) in m.outputs.iter().enumerate() {
            if o.size == 0 {
                return err(&format!("{key}.outputs[{j}].size"), "must be > 0".into());
            }
            if m.outputs[..j].iter().any(|p| p.name == o.name) {
                return err(
                    &format!("{key}.outputs[{j}].name"),
                    format!("'{}' is listed twice", o.name),
                );
            }
        }
        Ok(())
    }

    /// Checks the action: its source, scale, clip, the gains and the torque-aware clamp.
    fn validate_action(&self) -> Result<(), (String, String)> {
        let err = |key: &str, reason: String| Err((key.to_string(), reason));
        let a = &self.action;
        match self.resolve_part_before(&a.source, self.models.len()) {
            Ok(PartRef::ModelOutput { model, output }) => {
                let size = self.models[model].outputs[output].size;
                if size != JOINT_COUNT {
                    return err(
                        "action.source",
                        format!(
                            "'{}' has {size} elements; an action has {JOINT_COUNT}",
                            a.source
                        ),
                    );
                }
            }
            Ok(_) => return err("action.source", "must name a model output".into()),
            Err(reason) => return err("action.source", reason),
        }
        if !(a.scale.is_finite() && a.scale > 0.0) {
            return err(
                "action.scale",
                format!("{} must be finite and > 0", a.scale),
            );
        }
        if !(a.clip.is_finite() && a.clip > 0.0) {
            return err("action.clip", format!("{} must be finite and > 0", a.clip));
        }
        for (key, gain, zero_ok) in [
            ("robot.kp_nm_rad", &self.robot.kp_nm_rad, false),
            ("robot.kd_nm_s_rad", &self.robot.kd_nm_s_rad, true),
        ] {
            if let Some(g) = gain {
                check_positive_scale(key, g, zero_ok)?;
            }
        }
        self.validate_torque_limit()
    }

    /// Checks `[action.torque_limit]`: the gains given once, the torque limits positive; without
    /// it, no `last_action = "applied"`.
    fn validate_torque_limit(&self) -> Result<(), (String, String)> {
        let err = |key: &str, reason: String| Err((key.to_string(), reason));
        let a = &self.action;
        if let Some(t) = &a.torque_limit {
            for (key, own, robot, zero_ok) in [
                ("kp_nm_rad", &t.kp_nm_rad, &self.robot.kp_nm_rad, false),
                ("kd_nm_s_rad", &t.kd_nm_s_rad, &self.robot.kd_nm_s_rad, true),
            ] {
                let full = format!("action.torque_limit.{key}");
                match (own, robot) {
                    (Some(_), Some(_)) => {
                        return err(
                            &full,
                            format!(
                                "given twice: here and as robot.{key}; keep robot.{key} (the \
                                 gains the policy was trained with)"
                            ),
                        );
                    }
                    (None, None) => {
                        return err(&full, format!("missing: give robot.{key}"));
                    }
                    (Some(g), None) => check_positive_scale(&full, g, zero_ok)?,
                    (None, Some(_)) => {}
                }
            }
            if let Some(max) = &t.max_torque_nm {
                check_positive_scale("action.torque_limit.max_torque_nm", max, false)?;
            }
        } else if a.last_action == LastActionSource::Applied {
            // Harmless, but almost certainly a mistake: "applied" only differs with a clamp.
            return err(
                "action.last_action",
                "'applied' needs [action.torque_limit] (without it, use 'clipped')".into(),
            );
        }
        Ok(())
    }

    fn validate_group(&self, key: &str, g: &TermGroup) -> Result<(), (String, String)> {
        if g.terms.is_empty() {
            return Err((format!("{key}.terms"), "at least one term is needed".into()));
        }
        if let Some(c) = g.clip
            && !(c.is_finite() && c > 0.0)
        {
            return Err((format!("{key}.clip"), format!("{c} must be finite and > 0")));
        }
        for (i, t) in g.terms.iter().enumerate() {
            self.validate_term(&format!("{key}.terms[{i}]"), t)?;
        }
        Ok(())
    }

    /// Checks one observation term, `tk` its dotted key.
    fn validate_term(&self, tk: &str, t: &TermConfig) -> Result<(), (String, String)> {
        let size = match t.kind {
            TermKind::Constant => match &t.values {
                Some(v) if !v.is_empty() => {
                    check_vec(&format!("{tk}.values"), v, v.len())?;
                    v.len()
                }
                _ => {
                    return Err((
                        format!("{tk}.values"),
                        "a constant term needs a non-empty 'values' list".into(),
                    ));
                }
            },
            kind => {
                if t.values.is_some() {
                    return Err((
                        format!("{tk}.values"),
                        format!("only 'constant' terms take values, not '{}'", kind.name()),
                    ));
                }
                kind.fixed_size().unwrap_or(0)
            }
        };
        match (t.kind, t.frequency_hz) {
            (TermKind::GaitClock, Some(f)) => {
                let nyquist = self.policy.rate_hz / 2.0;
                if !(f.is_finite() && f > 0.0 && f < nyquist) {
                    return Err((
                        format!("{tk}.frequency_hz"),
                        format!("{f} is outside (0, {nyquist}) (half the policy rate)"),
                    ));
                }
            }
            (TermKind::GaitClock, None) => {
                return Err((
                    format!("{tk}.frequency_hz"),
                    "a gait_clock term needs frequency_hz".into(),
                ));
            }
            (kind, Some(_)) => {
                return Err((
                    format!("{tk}.frequency_hz"),
                    format!(
                        "only gait_clock terms take a frequency, not '{}'",
                        kind.name()
                    ),
                ));
            }
            _ => {}
        }
        if t.wrap.is_some() && t.kind != TermKind::GaitClock {
            return Err((
                format!("{tk}.wrap"),
                format!("only gait_clock terms take 'wrap', not '{}'", t.kind.name()),
            ));
        }
        if let Some(s) = &t.scale {
            match s {
                Scale::Scalar(v) if !v.is_finite() => {
                    return Err((format!("{tk}.scale"), format!("{v} is not finite")));
                }
                Scale::PerElement(v) => check_vec(&format!("{tk}.scale"), v, size)?,
                _ => {}
            }
        }
        for (name, clip) in [("input_clip", t.input_clip), ("clip", t.clip)] {
            if let Some(c) = clip {
                let (lo, hi) = c.bounds();
                if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                    return Err((
                        format!("{tk}.{name}"),
                        format!("[{lo}, {hi}] is not a finite range with lo < hi"),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Resolves a part name for a model at index `model_index` (only earlier models' outputs
    /// are visible).
    pub fn resolve_part_before(&self, part: &str, model_index: usize) -> Result<PartRef, String> {
        match part {
            "observation" => return Ok(PartRef::Observation),
            "history" => return Ok(PartRef::History),
            _ => {}
        }
        let Some((head, tail)) = part.split_once('.') else {
            return Err(format!(
                "unknown part '{part}': use observation, history, group.<name> or <model>.<output>"
            ));
        };
        if head == "group" {
            return if self.groups.contains_key(tail) {
                Ok(PartRef::Group(tail.to_string()))
            } else {
                Err(format!("no group '{tail}' in [groups]"))
            };
        }
        let Some(m) = self.models.iter().position(|m| m.name == head) else {
            return Err(format!("no model named '{head}'"));
        };
        if m >= model_index {
            return Err(format!(
                "model '{head}' runs at or after this point; only earlier models' outputs can be used"
            ));
        }
        match self.models[m].outputs.iter().position(|o| o.name == tail) {
            Some(o) => Ok(PartRef::ModelOutput {
                model: m,
                output: o,
            }),
            None => Err(format!("model '{head}' lists no output '{tail}'")),
        }
    }

    /// Size of one observation o_t.
    pub fn observation_size(&self) -> usize {
        group_size(&self.observation)
    }

    /// Size of a resolved part.
    pub fn part_size(&self, part: &PartRef) -> usize {
        match part {
            PartRef::Observation => self.observation_size(),
            PartRef::History => self.observation_size() * self.history.length,
            PartRef::Group(g) => self.groups.get(g).map_or(0, group_size),
            PartRef::ModelOutput { model, output } => self.models[*model].outputs[*output].size,
        }
    }
}

/// Elements of a term group.
pub fn group_size(g: &TermGroup) -> usize {
    g.terms.iter().map(term_size).sum()
}

/// Elements of one term.
pub fn term_size(t: &TermConfig) -> usize {
    t.kind
        .fixed_size()
        .unwrap_or_else(|| t.values.as_ref().map_or(0, Vec::len))
}

/// Resolves a file named in a config: a relative path is relative to the config's folder.
pub fn resolve_file(config_dir: &Path, file: &Path) -> PathBuf {
    if file.is_absolute() {
        file.to_path_buf()
    } else {
        config_dir.join(file)
    }
}

/// The workspace root, from this crate's manifest folder at compile time.
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn is_identifier(s: &str) -> bool {
    !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
}

fn check_vec(key: &str, v: &[f32], len: usize) -> Result<(), (String, String)> {
    if v.len() != len {
        return Err((
            key.to_string(),
            format!("has {} elements, {len} expected", v.len()),
        ));
    }
    if let Some(x) = v.iter().find(|x| !x.is_finite()) {
        return Err((key.to_string(), format!("{x} is not finite")));
    }
    Ok(())
}

fn check_positive_scale(key: &str, s: &Scale, zero_ok: bool) -> Result<(), (String, String)> {
    let ok = |v: f32| v.is_finite() && (v > 0.0 || (zero_ok && v == 0.0));
    let bound = if zero_ok { ">= 0" } else { "> 0" };
    match s {
        Scale::Scalar(v) if !ok(*v) => {
            Err((key.to_string(), format!("{v} must be finite and {bound}")))
        }
        Scale::PerElement(v) => {
            check_vec(key, v, JOINT_COUNT)?;
            match v.iter().find(|x| !ok(**x)) {
                Some(x) => Err((key.to_string(), format!("{x} must be finite and {bound}"))),
                None => Ok(()),
            }
        }
        _ => Ok(()),
    }
}

/// Expands a [`Scale`] to `n` elements (absent: all 1).
pub fn expand_scale(s: Option<&Scale>, n: usize) -> Vec<f32> {
    match s {
        None => vec![1.0; n],
        Some(Scale::Scalar(v)) => vec![*v; n],
        Some(Scale::PerElement(v)) => v.clone(),
    }
}

/// 32-bit FNV-1a (the `fnv` crate's 64-bit FNV-1a, folded): stable across machines, builds
/// and Rust versions, unlike `std`'s hasher.
#[derive(Default)]
struct Fnv1a(fnv::FnvHasher);

impl Fnv1a {
    fn new() -> Fnv1a {
        Fnv1a::default()
    }
    fn write(&mut self, bytes: &[u8]) {
        self.0.write(bytes);
    }
    fn finish32(self) -> u32 {
        let h = self.0.finish();
        (h ^ (h >> 32)) as u32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a_matches_the_published_test_vectors() {
        // 64-bit FNV-1a of "" and "a" (from the FNV reference), folded.
        let mut h = Fnv1a::new();
        assert_eq!(h.0.finish(), 0xcbf2_9ce4_8422_2325);
        h.write(b"a");
        assert_eq!(h.0.finish(), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(h.finish32(), 0xaf63_dc4c ^ 0x8601_ec8c);
    }

    /// A shipped policy keeps the id the hand-written FNV-1a this replaced gave it: the same
    /// bytes (config text, then each model file) through that loop, folded the same way.
    #[test]
    fn a_shipped_policy_keeps_its_id() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/agile_pf.toml");
        let loaded = PolicyConfig::load(&path).unwrap();
        let mut h = 0xcbf2_9ce4_8422_2325u64;
        let mut write = |bytes: &[u8]| {
            for &b in bytes {
                h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
            }
        };
        write(&std::fs::read(&path).unwrap());
        for file in &loaded.model_files {
            write(&std::fs::read(file).unwrap());
        }
        let want = (h ^ (h >> 32)) as u32;
        assert_eq!(loaded.policy_id, if want == 0 { 1 } else { want });
    }

    #[test]
    fn clip_bounds_cover_both_forms() {
        assert_eq!(Clip::Symmetric(2.0).bounds(), (-2.0, 2.0));
        assert_eq!(Clip::Range([-1.0, 3.0]).bounds(), (-1.0, 3.0));
    }

    #[test]
    fn files_are_relative_to_the_config_folder() {
        let dir = Path::new("/cfg");
        assert_eq!(
            resolve_file(dir, Path::new("a.onnx")),
            PathBuf::from("/cfg/a.onnx")
        );
        assert_eq!(
            resolve_file(dir, Path::new("/abs/a.onnx")),
            PathBuf::from("/abs/a.onnx")
        );
    }
}
