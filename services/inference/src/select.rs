//! Which engine runs a policy. Without `--backend`: the built-in MLP engine where it runs the
//! graph and its actions match the reference engine's (ONNX Runtime; with the `tract` feature,
//! tract where no runtime loads) to [`MLP_TOLERANCE`] on the check frames, ONNX Runtime
//! otherwise. `--backend`
//! forces one; a forced `mlp` is checked the same way and refused when it fails.
//!
//! The check frames are recorded sensor frames the policy config names
//! (`backend.check_frames`), or [`GENERATED_FRAMES`] frames drawn deterministically from the
//! robot profile's joint ranges (without a profile, around the policy's default pose). Both
//! engines step the whole policy (observation, history, every model, last action) through the
//! same frames; the check compares the action model's raw output.

use crate::backend::BackendKind;
use crate::config::{LoadedConfig, PolicyConfig};
use crate::observation::SensorFrame;
use crate::policy::{Policy, PolicyLoadError};
use rand::{RngExt as _, SeedableRng as _};
use shm_types::JOINT_COUNT;
use std::path::PathBuf;

/// The largest |Δaction| between the MLP engine and the reference for the MLP engine to run.
pub const MLP_TOLERANCE: f32 = 1e-5;
/// Frames drawn when the config names none.
pub const GENERATED_FRAMES: usize = 256;
/// A drawn episode's length: the history restarts this often.
const GENERATED_EPISODE: usize = 32;
/// Seed of the drawn frames (the same frames every load).
const GENERATED_SEED: u64 = 0x6d6c_7063_6865_636b;

/// What `--backend` asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BackendRequest {
    /// Chosen per policy (the default).
    #[default]
    Auto,
    /// This engine.
    Forced(BackendKind),
}

impl std::str::FromStr for BackendRequest {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "auto" => Ok(BackendRequest::Auto),
            _ => s
                .parse()
                .map(BackendRequest::Forced)
                .map_err(|_| format!("unknown backend '{s}': use 'auto', 'ort', 'tract' or 'mlp'")),
        }
    }
}

impl std::fmt::Display for BackendRequest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BackendRequest::Auto => f.write_str("auto"),
            BackendRequest::Forced(k) => f.write_str(k.name()),
        }
    }
}

/// Why the engine runs the policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ChoiceReason {
    /// `--backend` named it.
    Forced,
    /// The MLP engine runs the graph and matched the reference.
    MlpMatches,
    /// The MLP engine cannot run the graph.
    MlpCannotRun,
    /// The MLP engine's actions differ from the reference's by more than the tolerance.
    MlpDiffers,
}

impl ChoiceReason {
    /// The bus code (`shm_types::engine_reasons`).
    pub fn code(self) -> u32 {
        use shm_types::engine_reasons as r;
        match self {
            ChoiceReason::Forced => r::FORCED,
            ChoiceReason::MlpMatches => r::MLP_MATCHES,
            ChoiceReason::MlpCannotRun => r::MLP_CANNOT_RUN,
            ChoiceReason::MlpDiffers => r::MLP_DIFFERS,
        }
    }
}

/// Where the check frames came from.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameSource {
    /// The config's `backend.check_frames`.
    Recorded(PathBuf),
    /// Drawn from the ranges of this robot profile (its name), or around the policy's default
    /// pose without one.
    Generated(Option<String>),
}

impl std::fmt::Display for FrameSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameSource::Recorded(p) => write!(f, "recorded in {}", p.display()),
            FrameSource::Generated(Some(p)) => {
                write!(f, "drawn from robot profile '{p}''s joint ranges")
            }
            FrameSource::Generated(None) => {
                f.write_str("drawn around the policy's default pose (no robot profile)")
            }
        }
    }
}

/// One step of the check.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckStep {
    /// Start an episode before this step.
    pub reset_before: bool,
    /// The sensors.
    pub frame: SensorFrame,
}

/// The frames both engines step through.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckFrames {
    /// Where they came from.
    pub source: FrameSource,
    /// The steps.
    pub steps: Vec<CheckStep>,
}

/// The outcome of the MLP engine's check against the reference.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EquivalenceCheck {
    /// The engine compared with.
    pub reference: BackendKind,
    /// Frames stepped.
    pub frames: usize,
    /// Where they came from.
    pub source: FrameSource,
    /// Largest |Δaction| over every frame and joint (infinite where one engine's output was
    /// not finite and the other's was, or differed in kind).
    pub max_abs_delta: f32,
    /// The frame it was seen at.
    pub worst_frame: usize,
    /// The tolerance, [`MLP_TOLERANCE`].
    pub tolerance: f32,
}

impl EquivalenceCheck {
    /// Within the tolerance.
    pub fn passed(&self) -> bool {
        self.max_abs_delta <= self.tolerance
    }

    /// In words: `max |Δaction| 3.1e-7 <= 1e-5 against ort over 256 frames drawn ...`.
    pub fn describe(&self) -> String {
        format!(
            "max |Δaction| {:.2e} {} {:.0e} against {} over {} frames {}{}",
            self.max_abs_delta,
            if self.passed() { "<=" } else { ">" },
            self.tolerance,
            self.reference,
            self.frames,
            self.source,
            if self.passed() {
                String::new()
            } else {
                format!(" (worst at frame {})", self.worst_frame)
            }
        )
    }
}

/// The engine chosen and why.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BackendChoice {
    /// The engine.
    pub kind: BackendKind,
    /// Why.
    pub reason: ChoiceReason,
    /// The MLP engine's refusal, when it could not load the graph.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub refusal: Option<String>,
    /// The check against the reference, when one ran.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub check: Option<EquivalenceCheck>,
}

impl BackendChoice {
    /// One line: the engine and why.
    pub fn line(&self) -> String {
        let why = match self.reason {
            ChoiceReason::Forced => "named by --backend".to_string(),
            ChoiceReason::MlpMatches => "the built-in MLP engine runs the graph".to_string(),
            ChoiceReason::MlpCannotRun => format!(
                "the built-in MLP engine cannot run the graph: {}",
                self.refusal.as_deref().unwrap_or("")
            ),
            ChoiceReason::MlpDiffers => "the built-in MLP engine's actions differ".to_string(),
        };
        match &self.check {
            Some(c) => format!("backend {}: {why}; {}", self.kind, c.describe()),
            None => format!("backend {}: {why}", self.kind),
        }
    }

    /// Writes the choice into the contract the process publishes.
    pub fn write_wire(&self, m: &mut shm_types::PolicyContract) {
        use shm_types::policy_engines as e;
        m.engine = match self.kind {
            BackendKind::Ort => e::ORT,
            BackendKind::Tract => e::TRACT,
            BackendKind::Mlp => e::MLP,
        };
        m.engine_reason = self.reason.code();
        if let Some(c) = &self.check {
            m.engine_max_delta = c.max_abs_delta;
            m.engine_check_frames = c.frames.min(u32::MAX as usize) as u32;
        }
    }
}

/// The engine could not be chosen.
#[derive(Debug, thiserror::Error)]
pub enum SelectError {
    /// A policy could not be loaded.
    #[error(transparent)]
    Load(#[from] PolicyLoadError),
    /// `backend.check_frames` is unreadable or not frames.
    #[error("policy config {config}: backend.check_frames {file}: {detail}")]
    Frames {
        /// The config file.
        config: PathBuf,
        /// The frames file.
        file: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// `--backend mlp` on a policy whose actions the MLP engine does not reproduce.
    #[error("policy config {config}: --backend mlp refused: {detail}")]
    MlpRefused {
        /// The config file.
        config: PathBuf,
        /// The check's figures.
        detail: String,
    },
}

/// Loads `loaded`'s policy on the engine `request` asks for, choosing per policy for
/// [`BackendRequest::Auto`] (see the module's doc). `profile` gives the generated frames'
/// ranges.
pub fn choose(
    loaded: &LoadedConfig,
    request: BackendRequest,
    profile: Option<&robots::RobotProfile>,
) -> Result<(Policy, BackendChoice), SelectError> {
    let load = |kind| Policy::from_loaded(loaded.clone(), kind);
    let chosen = |kind, reason, refusal, check| BackendChoice {
        kind,
        reason,
        refusal,
        check,
    };
    let forced = match request {
        BackendRequest::Forced(BackendKind::Mlp) => true,
        BackendRequest::Forced(kind) => {
            return Ok((load(kind)?, chosen(kind, ChoiceReason::Forced, None, None)));
        }
        BackendRequest::Auto => false,
    };
    let mut mlp = match load(BackendKind::Mlp) {
        Ok(p) => p,
        Err(e) if forced => return Err(e.into()),
        Err(e) => {
            let ort = load(BackendKind::Ort)?;
            let why = ChoiceReason::MlpCannotRun;
            return Ok((
                ort,
                chosen(BackendKind::Ort, why, Some(e.to_string()), None),
            ));
        }
    };
    let mut reference = load_reference(loaded)?;
    let frames = check_frames(loaded, profile)?;
    let check = compare(&mut mlp, &mut reference, &frames);
    match (check.passed(), forced) {
        (true, true) => Ok((
            mlp,
            chosen(BackendKind::Mlp, ChoiceReason::Forced, None, Some(check)),
        )),
        (true, false) => Ok((
            mlp,
            chosen(
                BackendKind::Mlp,
                ChoiceReason::MlpMatches,
                None,
                Some(check),
            ),
        )),
        (false, true) => Err(SelectError::MlpRefused {
            config: loaded.path.clone(),
            detail: check.describe(),
        }),
        (false, false) => {
            let kind = reference.backend();
            Ok((
                reference,
                chosen(kind, ChoiceReason::MlpDiffers, None, Some(check)),
            ))
        }
    }
}

/// The engine the MLP engine is checked against: ONNX Runtime, or with the `tract` feature
/// tract where the runtime does not load (the runtime's error is returned when neither does).
fn load_reference(loaded: &LoadedConfig) -> Result<Policy, PolicyLoadError> {
    match Policy::from_loaded(loaded.clone(), BackendKind::Ort) {
        Ok(p) => Ok(p),
        Err(ort) if BackendKind::Tract.is_built() => {
            tracing::warn!("{ort}: the built-in MLP engine is checked against tract instead");
            Policy::from_loaded(loaded.clone(), BackendKind::Tract).map_err(|_| ort)
        }
        Err(ort) => Err(ort),
    }
}

/// Steps `candidate` and `reference` through `frames` (each from a fresh episode) and compares
/// their action models' raw outputs. Both forget these steps afterwards.
pub fn compare(
    candidate: &mut Policy,
    reference: &mut Policy,
    frames: &CheckFrames,
) -> EquivalenceCheck {
    candidate.forget_steps();
    reference.forget_steps();
    let (mut max_abs_delta, mut worst_frame) = (0.0f32, 0);
    for (k, step) in frames.steps.iter().enumerate() {
        if step.reset_before {
            candidate.reset();
            reference.reset();
        }
        candidate.step(&step.frame);
        reference.step(&step.frame);
        let a = candidate.action_model_output();
        let b = reference.action_model_output();
        let d = a
            .iter()
            .zip(b)
            .map(|(x, y)| delta(*x, *y))
            .fold(0.0f32, f32::max);
        if d > max_abs_delta {
            (max_abs_delta, worst_frame) = (d, k);
        }
    }
    candidate.forget_steps();
    reference.forget_steps();
    EquivalenceCheck {
        reference: reference.backend(),
        frames: frames.steps.len(),
        source: frames.source.clone(),
        max_abs_delta,
        worst_frame,
        tolerance: MLP_TOLERANCE,
    }
}

/// |x − y|, with equal non-finite values alike (0) and a non-finite against anything else
/// infinitely far.
fn delta(x: f32, y: f32) -> f32 {
    if x == y || (x.is_nan() && y.is_nan()) {
        0.0
    } else if x.is_finite() && y.is_finite() {
        (x - y).abs()
    } else {
        f32::INFINITY
    }
}

/// The config's recorded frames, or frames drawn from `profile`'s ranges.
pub fn check_frames(
    loaded: &LoadedConfig,
    profile: Option<&robots::RobotProfile>,
) -> Result<CheckFrames, SelectError> {
    match &loaded.check_frames {
        Some(file) => Ok(CheckFrames {
            source: FrameSource::Recorded(file.clone()),
            steps: recorded(file).map_err(|detail| SelectError::Frames {
                config: loaded.path.clone(),
                file: file.clone(),
                detail,
            })?,
        }),
        None => Ok(CheckFrames {
            source: FrameSource::Generated(profile.map(|p| p.name.clone())),
            steps: generated(&loaded.config, profile),
        }),
    }
}

#[derive(serde::Deserialize)]
struct RecordedFile {
    steps: Vec<RecordedStep>,
}

#[derive(serde::Deserialize)]
struct RecordedStep {
    #[serde(default)]
    reset_before: bool,
    frame: RecordedFrame,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct RecordedFrame {
    quat_wxyz: [f32; 4],
    gyro_rad_s: [f32; 3],
    q_rad: [f32; JOINT_COUNT],
    dq_rad_s: [f32; JOINT_COUNT],
    command: [f32; 3],
}

fn recorded(file: &std::path::Path) -> Result<Vec<CheckStep>, String> {
    let text = std::fs::read_to_string(file).map_err(|e| format!("cannot read it: {e}"))?;
    let f: RecordedFile =
        serde_json::from_str(&text).map_err(|e| format!("not a frames file: {e}"))?;
    if f.steps.is_empty() {
        return Err("holds no steps".into());
    }
    Ok(f.steps
        .into_iter()
        .map(|s| CheckStep {
            reset_before: s.reset_before,
            frame: SensorFrame {
                quat_wxyz: s.frame.quat_wxyz,
                gyro_rad_s: s.frame.gyro_rad_s,
                q_rad: s.frame.q_rad,
                dq_rad_s: s.frame.dq_rad_s,
                command: s.frame.command,
            },
        })
        .collect())
}

/// [`GENERATED_FRAMES`] frames, the same every call: joint angles uniform over the profile's
/// limits (without a profile, the default pose ± 0.5 rad), joint speeds over ± its speed limits
/// (± 10 rad/s), gyro ± 4 rad/s, roll and pitch ± 0.6 rad with any yaw, commands ± 1.
fn generated(cfg: &PolicyConfig, profile: Option<&robots::RobotProfile>) -> Vec<CheckStep> {
    let mut rng = rand_xoshiro::SplitMix64::seed_from_u64(GENERATED_SEED);
    let mut u = |lo: f32, hi: f32| lo + (hi - lo) * rng.random::<f64>() as f32;
    let mut q_range = [(0.0f32, 0.0f32); JOINT_COUNT];
    let mut dq_max = [10.0f32; JOINT_COUNT];
    for i in 0..JOINT_COUNT {
        let q0 = cfg
            .robot
            .default_joint_pos_rad
            .get(i)
            .copied()
            .unwrap_or(0.0);
        q_range[i] = (q0 - 0.5, q0 + 0.5);
        if let Some(p) = profile {
            q_range[i] = (p.limits[i].q_min_rad, p.limits[i].q_max_rad);
            dq_max[i] = p.limits[i].velocity_rad_s;
        }
    }
    (0..GENERATED_FRAMES)
        .map(|k| {
            let (roll, pitch) = (u(-0.6, 0.6), u(-0.6, 0.6));
            let yaw = u(-std::f32::consts::PI, std::f32::consts::PI);
            let mut frame = SensorFrame {
                quat_wxyz: quat_zyx(yaw, pitch, roll),
                gyro_rad_s: [u(-4.0, 4.0), u(-4.0, 4.0), u(-4.0, 4.0)],
                command: [u(-1.0, 1.0), u(-1.0, 1.0), u(-1.0, 1.0)],
                ..Default::default()
            };
            for i in 0..JOINT_COUNT {
                frame.q_rad[i] = u(q_range[i].0, q_range[i].1);
                frame.dq_rad_s[i] = u(-dq_max[i], dq_max[i]);
            }
            CheckStep {
                reset_before: k % GENERATED_EPISODE == 0,
                frame,
            }
        })
        .collect()
}

/// The attitude `yaw` about z, then `pitch` about y, then `roll` about x, as `[w, x, y, z]`.
fn quat_zyx(yaw: f32, pitch: f32, roll: f32) -> [f32; 4] {
    let (sy, cy) = (yaw / 2.0).sin_cos();
    let (sp, cp) = (pitch / 2.0).sin_cos();
    let (sr, cr) = (roll / 2.0).sin_cos();
    [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_parse_and_name_themselves() {
        assert_eq!("auto".parse(), Ok(BackendRequest::Auto));
        assert_eq!("mlp".parse(), Ok(BackendRequest::Forced(BackendKind::Mlp)));
        assert_eq!(
            "onnxruntime".parse(),
            Ok(BackendRequest::Forced(BackendKind::Ort))
        );
        let e = "torch".parse::<BackendRequest>().unwrap_err();
        assert!(e.contains("'torch'") && e.contains("'auto'"), "{e}");
        assert_eq!(
            BackendRequest::Forced(BackendKind::Tract).to_string(),
            "tract"
        );
        assert_eq!(BackendRequest::default().to_string(), "auto");
    }

    #[test]
    fn deltas_treat_matching_non_finite_values_alike_and_others_as_infinitely_far() {
        assert_eq!(delta(1.0, 1.5), 0.5);
        assert_eq!(delta(f32::NAN, f32::NAN), 0.0);
        assert_eq!(delta(f32::INFINITY, f32::INFINITY), 0.0);
        assert_eq!(delta(f32::NAN, 0.0), f32::INFINITY);
        assert_eq!(delta(f32::INFINITY, f32::NEG_INFINITY), f32::INFINITY);
        assert_eq!(delta(3.0, f32::INFINITY), f32::INFINITY);
    }

    #[test]
    fn the_zyx_quaternion_is_unit_and_matches_single_axis_rotations() {
        let q = quat_zyx(0.0, 0.0, 0.4);
        assert!((q[0] - 0.2f32.cos()).abs() < 1e-6 && (q[1] - 0.2f32.sin()).abs() < 1e-6);
        let q = quat_zyx(0.0, -0.3, 0.0);
        assert!((q[2] - (-0.15f32).sin()).abs() < 1e-6);
        let q = quat_zyx(1.1, 0.0, 0.0);
        assert!((q[3] - 0.55f32.sin()).abs() < 1e-6);
        let q = quat_zyx(2.0, -0.5, 0.3);
        let n: f32 = q.iter().map(|v| v * v).sum();
        assert!((n - 1.0).abs() < 1e-5, "{n}");
    }
}
