//! A loaded policy: config + observation builder + model graph + action post-processing.
//!
//! [`Policy::load`] refuses a config whose model inputs or outputs disagree with the ONNX
//! files (names, sizes). [`Policy::step`] turns one [`SensorFrame`] into an [`ActionOutput`]
//! without allocating in the observation builder, and never returns an invalid action
//! without saying so in its flags.

use crate::backend::{Backend, BackendKind, ModelLoadError, RunError, load_model};
use crate::config::{
    ConfigLoadError, LastActionSource, LoadedConfig, ModelSection, PartRef, PolicyConfig,
};
use crate::observation::{NonFiniteObservation, ObservationBuilder, SensorFrame};
use shm_types::{JOINT_COUNT, action_flags};
use std::ops::Range;
use std::path::{Path, PathBuf};

/// A policy that cannot be loaded.
#[derive(Debug, thiserror::Error)]
pub enum PolicyLoadError {
    /// The config is unreadable or invalid.
    #[error(transparent)]
    Config(#[from] ConfigLoadError),
    /// A model file could not be loaded by the backend.
    // The cause is part of the message and deliberately not a `#[source]`: printed as an
    // anyhow chain it would otherwise appear twice.
    #[error("policy config {config}: model '{model}': {error}")]
    Model {
        /// The config file.
        config: PathBuf,
        /// The model's name in the config.
        model: String,
        /// Why.
        error: Box<ModelLoadError>,
    },
    /// The config and the model disagree on input or output names or sizes.
    #[error("policy config {config}: model '{model}' ({file}): {detail}")]
    Mismatch {
        /// The config file.
        config: PathBuf,
        /// The model's name in the config.
        model: String,
        /// The model file.
        file: PathBuf,
        /// What disagrees.
        detail: String,
    },
}

/// Where a slice of a model input comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Source {
    Observation,
    History,
    Group(usize),
    /// Earlier model `model`, backend output index `output`.
    ModelOutput {
        model: usize,
        output: usize,
    },
}

#[derive(Debug)]
struct Stage {
    name: String,
    backend: Box<dyn Backend>,
    /// Per backend input: the parts and where they go.
    feeds: Vec<Feed>,
}

/// One engine input's parts: where each comes from and where in the input it goes.
type Feed = Vec<(Source, Range<usize>)>;

/// Which of model `model`'s engine outputs is the config's output `output` (every config
/// output was matched to one when that model was loaded).
fn backend_output(stages: &[Stage], cfg: &PolicyConfig, model: usize, output: usize) -> usize {
    let name = &cfg.models[model].outputs[output].name;
    stages[model]
        .backend
        .outputs()
        .iter()
        .position(|s| &s.name == name)
        .expect("matched when that model was loaded")
}

/// Loads model `mi` of `loaded`'s graph with `kind` and checks it against the config: every
/// engine input fed, every config input and output found with its size. `stages` are the
/// models loaded before it (whose outputs it may read).
fn load_stage(
    loaded: &LoadedConfig,
    kind: BackendKind,
    builder: &ObservationBuilder,
    stages: &[Stage],
    mi: usize,
) -> Result<Stage, PolicyLoadError> {
    let m = &loaded.config.models[mi];
    let file = &loaded.model_files[mi];
    let backend = load_model(kind, file).map_err(|error| PolicyLoadError::Model {
        config: loaded.path.clone(),
        model: m.name.clone(),
        error: Box::new(error),
    })?;
    let mismatch = |detail: String| PolicyLoadError::Mismatch {
        config: loaded.path.clone(),
        model: m.name.clone(),
        file: file.clone(),
        detail,
    };
    for spec in backend.inputs() {
        if !m.inputs.iter().any(|i| i.name == spec.name) {
            return Err(mismatch(format!(
                "the model has input '{}' {:?} that the config does not feed (config \
                 inputs: {:?})",
                spec.name,
                spec.shape,
                m.inputs.iter().map(|i| &i.name).collect::<Vec<_>>()
            )));
        }
    }
    let feeds = feeds_of(
        &loaded.config,
        builder,
        stages,
        mi,
        backend.as_ref(),
        &mismatch,
    )?;
    check_outputs(m, backend.as_ref(), &mismatch)?;
    Ok(Stage {
        name: m.name.clone(),
        backend,
        feeds,
    })
}

/// Per engine input of model `mi`: the config's parts that fill it and where each goes.
fn feeds_of(
    cfg: &PolicyConfig,
    builder: &ObservationBuilder,
    stages: &[Stage],
    mi: usize,
    backend: &dyn Backend,
    mismatch: &dyn Fn(String) -> PolicyLoadError,
) -> Result<Vec<Feed>, PolicyLoadError> {
    let m = &cfg.models[mi];
    let model_inputs: Vec<String> = backend.inputs().iter().map(|s| s.name.clone()).collect();
    let mut feeds = vec![Vec::new(); backend.inputs().len()];
    for input in &m.inputs {
        let Some(bi) = backend.inputs().iter().position(|s| s.name == input.name) else {
            return Err(mismatch(format!(
                "the config names input '{}' but the model's inputs are {model_inputs:?}",
                input.name
            )));
        };
        let mut offset = 0;
        for part in &input.parts {
            let r = cfg
                .resolve_part_before(part, mi)
                .map_err(|e| mismatch(format!("input '{}': {e}", input.name)))?;
            let n = cfg.part_size(&r);
            let source = match r {
                PartRef::Observation => Source::Observation,
                PartRef::History => Source::History,
                PartRef::Group(g) => {
                    Source::Group(builder.group_index(&g).expect("validated group reference"))
                }
                PartRef::ModelOutput { model, output } => Source::ModelOutput {
                    model,
                    output: backend_output(stages, cfg, model, output),
                },
            };
            feeds[bi].push((source, offset..offset + n));
            offset += n;
        }
        let spec = &backend.inputs()[bi];
        if offset != spec.len() {
            return Err(mismatch(format!(
                "input '{}': the config's parts {:?} give {offset} elements, the model \
                 expects shape {:?} = {} elements",
                input.name,
                input.parts,
                spec.shape,
                spec.len()
            )));
        }
    }
    Ok(feeds)
}

/// Every output the config names is one of the model's, of the config's size.
fn check_outputs(
    m: &ModelSection,
    backend: &dyn Backend,
    mismatch: &dyn Fn(String) -> PolicyLoadError,
) -> Result<(), PolicyLoadError> {
    let model_outputs: Vec<String> = backend.outputs().iter().map(|s| s.name.clone()).collect();
    for out in &m.outputs {
        let Some(spec) = backend.outputs().iter().find(|s| s.name == out.name) else {
            return Err(mismatch(format!(
                "the config names output '{}' but the model's outputs are \
                 {model_outputs:?}",
                out.name
            )));
        };
        if spec.len() != out.size {
            return Err(mismatch(format!(
                "output '{}': the config says {} elements, the model gives shape {:?} \
                 = {} elements",
                out.name,
                out.size,
                spec.shape,
                spec.len()
            )));
        }
    }
    Ok(())
}

/// The action's plan: which model output it is, its scale, clip, default pose and the
/// torque-aware clamp's gains and limits.
fn action_plan(loaded: &LoadedConfig, stages: &[Stage]) -> Result<ActionPlan, PolicyLoadError> {
    let cfg = &loaded.config;
    let a = &cfg.action;
    let (model, output) = match cfg.resolve_part_before(&a.source, cfg.models.len()) {
        Ok(PartRef::ModelOutput { model, output }) => {
            (model, backend_output(stages, cfg, model, output))
        }
        _ => unreachable!("validated: action.source names a model output"),
    };
    let mut default_q = [0.0; JOINT_COUNT];
    default_q.copy_from_slice(&cfg.robot.default_joint_pos_rad);
    let torque = cfg
        .torque_limit()
        .map_err(|(key, reason)| ConfigLoadError::Invalid {
            path: loaded.path.clone(),
            key,
            reason,
        })?
        .map(|t| (t.kp, t.kd, t.max_torque_nm));
    Ok(ActionPlan {
        model,
        output,
        scale: a.scale,
        clip: a.clip,
        default_q,
        torque,
        last_action: a.last_action,
    })
}

#[derive(Debug)]
struct ActionPlan {
    model: usize,
    output: usize,
    scale: f32,
    clip: f32,
    default_q: [f32; JOINT_COUNT],
    torque: Option<([f32; JOINT_COUNT], [f32; JOINT_COUNT], [f32; JOINT_COUNT])>,
    last_action: LastActionSource,
}

/// What one step produced.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ActionOutput {
    /// Model output after the ±clip (zeros when non-finite).
    pub raw: [f32; JOINT_COUNT],
    /// After the torque-aware clamp: `q_target = scale · applied + default`.
    pub applied: [f32; JOINT_COUNT],
    /// Joint targets, rad (zeros unless valid or merely out of range).
    pub q_target_rad: [f32; JOINT_COUNT],
    /// `shm_types::action_flags`: VALID, or NON_FINITE / OUT_OF_RANGE, or 0 when the model
    /// failed to run.
    pub flags: u32,
}

impl ActionOutput {
    /// True when control may apply it.
    pub fn is_valid(&self) -> bool {
        self.flags & action_flags::VALID != 0
    }
}

/// Counts of what the steps produced.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct StepCounters {
    /// Steps run.
    pub steps: u64,
    /// Valid actions.
    pub valid: u64,
    /// Observations or model outputs with a NaN or infinity.
    pub non_finite: u64,
    /// Model outputs beyond the action clip.
    pub out_of_range: u64,
    /// Model runs that failed.
    pub run_errors: u64,
}

/// A policy ready to run.
#[derive(Debug)]
pub struct Policy {
    config: LoadedConfig,
    kind: BackendKind,
    builder: ObservationBuilder,
    stages: Vec<Stage>,
    action: ActionPlan,
    last_action: [f32; JOINT_COUNT],
    reset_pending: bool,
    counters: StepCounters,
}

impl Policy {
    /// Loads a config and its models with `kind`, checking that they agree. Without a robot
    /// profile, a torque-aware clamp needs its own `max_torque_nm` ([`Policy::load_for_robot`]).
    pub fn load(config_path: &Path, kind: BackendKind) -> Result<Policy, PolicyLoadError> {
        let loaded = PolicyConfig::load(config_path)?;
        Policy::from_loaded(loaded, kind)
    }

    /// Like [`Policy::load`], on `profile`'s robot: a torque-aware clamp without its own limit
    /// takes the profile's ([`LoadedConfig::for_robot`]).
    pub fn load_for_robot(
        config_path: &Path,
        profile: Option<&robots::RobotProfile>,
        kind: BackendKind,
    ) -> Result<Policy, PolicyLoadError> {
        let loaded = PolicyConfig::load(config_path)?.for_robot(profile)?;
        Policy::from_loaded(loaded, kind)
    }

    /// Like [`Policy::load`] from an already loaded config.
    pub fn from_loaded(loaded: LoadedConfig, kind: BackendKind) -> Result<Policy, PolicyLoadError> {
        let cfg = &loaded.config;
        let builder = ObservationBuilder::new(cfg);
        let mut stages: Vec<Stage> = Vec::with_capacity(cfg.models.len());
        for mi in 0..cfg.models.len() {
            let stage = load_stage(&loaded, kind, &builder, &stages, mi)?;
            stages.push(stage);
        }
        let action = action_plan(&loaded, &stages)?;
        Ok(Policy {
            config: loaded,
            kind,
            builder,
            stages,
            action,
            last_action: [0.0; JOINT_COUNT],
            reset_pending: true,
            counters: StepCounters::default(),
        })
    }

    /// The config this policy was loaded from.
    pub fn config(&self) -> &LoadedConfig {
        &self.config
    }

    /// Stable id (hash of config and model files).
    pub fn id(&self) -> u32 {
        self.config.policy_id
    }

    /// The backend running the models.
    pub fn backend(&self) -> BackendKind {
        self.kind
    }

    /// Policy period, ns.
    pub fn period_ns(&self) -> u64 {
        (1e9 / self.config.config.policy.rate_hz).round() as u64
    }

    /// The observation builder (its buffers hold the last step's observation and groups).
    pub fn observation(&self) -> &ObservationBuilder {
        &self.builder
    }

    /// Input `input` (by name) of model `model` (by name) as fed in the last step.
    pub fn model_input(&self, model: &str, input: &str) -> Option<&[f32]> {
        let s = self.stages.iter().find(|s| s.name == model)?;
        let i = s.backend.inputs().iter().position(|t| t.name == input)?;
        Some(s.backend.input(i))
    }

    /// Output `output` of model `model` from the last run.
    pub fn model_output(&self, model: &str, output: &str) -> Option<&[f32]> {
        let s = self.stages.iter().find(|s| s.name == model)?;
        let i = s.backend.outputs().iter().position(|t| t.name == output)?;
        Some(s.backend.output(i))
    }

    /// The action model's output from the last run, before the clip: what the engines are
    /// compared on ([`crate::select`]).
    pub fn action_model_output(&self) -> &[f32] {
        self.stages[self.action.model]
            .backend
            .output(self.action.output)
    }

    /// Forgets the steps run so far (the load-time engine check's): counters zeroed, the next
    /// step starts an episode.
    pub(crate) fn forget_steps(&mut self) {
        self.counters = StepCounters::default();
        self.reset_pending = true;
    }

    /// The action the `last_action` term will see next step.
    pub fn last_action(&self) -> &[f32; JOINT_COUNT] {
        &self.last_action
    }

    /// What the steps produced so far.
    pub fn counters(&self) -> StepCounters {
        self.counters
    }

    /// Starts a new episode at the next step: history re-initialised, gait phases from 0,
    /// last action zero.
    pub fn reset(&mut self) {
        self.reset_pending = true;
    }

    /// Builds the observation (and history) for this step.
    pub fn build_observation(&mut self, frame: &SensorFrame) -> Result<(), NonFiniteObservation> {
        if self.reset_pending {
            self.builder.reset();
            self.last_action = [0.0; JOINT_COUNT];
            self.reset_pending = false;
        }
        if !frame_is_finite(frame) {
            return Err(NonFiniteObservation);
        }
        self.builder.build(frame, &self.last_action)
    }

    /// Feeds every model its inputs and runs them in order.
    pub fn run_models(&mut self) -> Result<(), RunError> {
        for k in 0..self.stages.len() {
            let (done, rest) = self.stages.split_at_mut(k);
            let stage = &mut rest[0];
            for (i, feed) in stage.feeds.iter().enumerate() {
                let dst = stage.backend.input_mut(i);
                for (source, range) in feed {
                    let d = &mut dst[range.clone()];
                    match *source {
                        Source::Observation => d.copy_from_slice(self.builder.observation()),
                        Source::History => self.builder.write_history(d),
                        Source::Group(g) => d.copy_from_slice(self.builder.group_at(g)),
                        Source::ModelOutput { model, output } => {
                            d.copy_from_slice(done[model].backend.output(output));
                        }
                    }
                }
            }
            stage.backend.run()?;
        }
        Ok(())
    }

    /// Turns the action model's output into joint targets and flags, and remembers the
    /// action for the next observation. `frame` is the step's sensor frame (the torque-aware
    /// clamp needs q and dq).
    pub fn finish_action(&mut self, frame: &SensorFrame) -> ActionOutput {
        let a = &self.action;
        let out = self.stages[a.model].backend.output(a.output);
        let mut o = ActionOutput::default();
        if !out.iter().all(|v| v.is_finite()) {
            return self.non_finite();
        }
        let mut out_of_range = false;
        for i in 0..JOINT_COUNT {
            let r = out[i];
            out_of_range |= r.abs() > a.clip;
            let clipped = r.clamp(-a.clip, a.clip);
            let mut applied = clipped;
            if let Some((kp, kd, tau)) = &a.torque {
                // Kp (q_des − q) − Kd dq ∈ [−τ, τ] with q_des = scale·a + q0, solved for a.
                let base = frame.q_rad[i] - a.default_q[i];
                let lo = (base + (kd[i] * frame.dq_rad_s[i] - tau[i]) / kp[i]) / a.scale;
                let hi = (base + (kd[i] * frame.dq_rad_s[i] + tau[i]) / kp[i]) / a.scale;
                // max/min rather than clamp: never panics, even on a NaN bound.
                applied = clipped.max(lo).min(hi);
            }
            o.raw[i] = clipped;
            o.applied[i] = applied;
            o.q_target_rad[i] = a.scale * applied + a.default_q[i];
        }
        if !o.q_target_rad.iter().all(|q| q.is_finite()) {
            return self.non_finite();
        }
        self.last_action = match a.last_action {
            LastActionSource::Clipped => o.raw,
            LastActionSource::Applied => o.applied,
        };
        if out_of_range {
            self.counters.out_of_range += 1;
            o.flags = action_flags::OUT_OF_RANGE;
        } else {
            self.counters.valid += 1;
            o.flags = action_flags::VALID;
        }
        o
    }

    fn non_finite(&mut self) -> ActionOutput {
        self.counters.non_finite += 1;
        // A NaN must not reach the history or the last action: start over once inputs are sane.
        self.reset_pending = true;
        ActionOutput {
            flags: action_flags::NON_FINITE,
            ..Default::default()
        }
    }

    /// One whole step: observation, models, action.
    pub fn step(&mut self, frame: &SensorFrame) -> ActionOutput {
        self.step_timed(frame, || 0).0
    }

    /// Like [`Policy::step`], stamping the stages with `now` (ns on the caller's clock).
    pub fn step_timed(
        &mut self,
        frame: &SensorFrame,
        mut now: impl FnMut() -> u64,
    ) -> (ActionOutput, StepTimes) {
        self.counters.steps += 1;
        let mut t = StepTimes {
            obs_start_ns: now(),
            ..Default::default()
        };
        let built = self.build_observation(frame);
        t.obs_built_ns = now();
        if built.is_err() {
            t.inference_start_ns = t.obs_built_ns;
            t.inference_end_ns = t.obs_built_ns;
            return (self.non_finite(), t);
        }
        t.inference_start_ns = t.obs_built_ns;
        let ran = self.run_models();
        t.inference_end_ns = now();
        if ran.is_err() {
            self.counters.run_errors += 1;
            return (ActionOutput::default(), t);
        }
        (self.finish_action(frame), t)
    }
}

/// When the stages of one step ran.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StepTimes {
    /// Observation building started.
    pub obs_start_ns: u64,
    /// Observation built (= inference start).
    pub obs_built_ns: u64,
    /// Models started.
    pub inference_start_ns: u64,
    /// Models finished.
    pub inference_end_ns: u64,
}

fn frame_is_finite(f: &SensorFrame) -> bool {
    f.quat_wxyz
        .iter()
        .chain(&f.gyro_rad_s)
        .chain(&f.q_rad)
        .chain(&f.dq_rad_s)
        .chain(&f.command)
        .all(|v| v.is_finite())
}
