//! `apf policy import PARAMS.yaml`: a policy's contract from the training (or deploy) config a
//! user already has, legged_gym / IsaacLab style.
//!
//! Read (under one top-level section such as `PointfootCfg`, or at the top): `joint_names`;
//! `init_state.default_joint_angle` (or `default_joint_angles`), by joint name; `control`
//! `stiffness` and `damping` (one number, or by joint name or name part, as legged_gym matches
//! them), `action_scale_pos` (or `action_scale`), `decimation`; `normalization.clip_scales`
//! `clip_actions` and `clip_observations`; `normalization.obs_scales` `ang_vel`, `dof_pos`,
//! `dof_vel`; `size.obs_history_length`. The policy rate is `1 / (sim dt · decimation)`: the
//! simulation step is not in a deploy config, so `--sim-dt-s` gives it.
//!
//! Prints the contract as the `[robot]`, `[policy]` and `[action]` keys of a policy config
//! (written with `--out`). With `--config`, every imported fact is compared with that policy
//! config (contract keys, observation scales and clip, history length), and with `--profile`
//! the imported contract, with the config's allowed differences, is checked against the robot
//! profile. Any difference: exit 3.
//!
//! A file larger than `--max-file-bytes` (default 16 MiB) or of more than `--max-lines` lines
//! (default 100 000) is refused naming the cap, before it is parsed.

use anyhow::{Context, bail};
use serde::Deserialize;
use shm_types::JOINT_COUNT;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Command line of `apf policy`.
#[derive(Debug, clap::Subcommand)]
pub enum PolicyCommand {
    /// A policy's contract from its training config (legged_gym / IsaacLab `params.yaml`).
    Import(ImportArgs),
}

/// Command line of `apf policy import`.
#[derive(Debug, clap::Args)]
pub struct ImportArgs {
    /// The training (or deploy) config, YAML.
    pub params: PathBuf,
    /// The simulation step the policy was trained with, s (policy rate = 1 / (dt · decimation)).
    #[arg(long)]
    pub sim_dt_s: Option<f64>,
    /// A policy config to compare every imported fact with.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// A robot profile to check the imported contract against.
    #[arg(long)]
    pub profile: Option<PathBuf>,
    /// Write the contract's policy-config keys (TOML) here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Refuse a config file larger than this many bytes.
    #[arg(long, default_value_t = DEFAULT_MAX_FILE_BYTES)]
    pub max_file_bytes: u64,
    /// Refuse a config file of more lines than this.
    #[arg(long, default_value_t = DEFAULT_MAX_LINES)]
    pub max_lines: usize,
}

/// Default `--max-file-bytes`: 16 MiB, far above any training config.
pub const DEFAULT_MAX_FILE_BYTES: u64 = 16 << 20;
/// Default `--max-lines`.
pub const DEFAULT_MAX_LINES: usize = 100_000;

/// A number, or numbers by joint name (or a part of one).
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
enum ByJoint {
    All(f64),
    Named(BTreeMap<String, f64>),
}

impl ByJoint {
    /// The value of each joint: an exact name first, else the longest name part it contains
    /// (legged_gym's rule for `stiffness: {hip: 40}`).
    fn resolve(&self, joints: &[String], key: &str) -> anyhow::Result<[f32; JOINT_COUNT]> {
        let mut out = [0.0; JOINT_COUNT];
        for (o, j) in out.iter_mut().zip(joints) {
            *o = match self {
                ByJoint::All(v) => *v as f32,
                ByJoint::Named(m) => m
                    .get(j)
                    .or_else(|| {
                        m.iter()
                            .filter(|(part, _)| j.contains(part.as_str()))
                            .max_by_key(|(part, _)| part.len())
                            .map(|(_, v)| v)
                    })
                    .map(|v| *v as f32)
                    .with_context(|| format!("{key} gives no value for joint {j}"))?,
            };
        }
        Ok(out)
    }
}

#[derive(Debug, Default, Deserialize)]
struct InitState {
    default_joint_angle: Option<ByJoint>,
    default_joint_angles: Option<ByJoint>,
}

#[derive(Debug, Default, Deserialize)]
struct Control {
    stiffness: Option<ByJoint>,
    damping: Option<ByJoint>,
    action_scale_pos: Option<f64>,
    action_scale: Option<f64>,
    decimation: Option<u32>,
}

#[derive(Debug, Default, Deserialize)]
struct ClipScales {
    clip_observations: Option<f64>,
    clip_actions: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
struct ObsScales {
    ang_vel: Option<f64>,
    dof_pos: Option<f64>,
    dof_vel: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
struct Normalization {
    #[serde(default)]
    clip_scales: ClipScales,
    #[serde(default)]
    obs_scales: ObsScales,
}

#[derive(Debug, Default, Deserialize)]
struct Size {
    obs_history_length: Option<usize>,
}

/// The keys read; everything else in the file is ignored.
#[derive(Debug, Default, Deserialize)]
struct Params {
    joint_names: Option<Vec<String>>,
    #[serde(default)]
    init_state: InitState,
    #[serde(default)]
    control: Control,
    #[serde(default)]
    normalization: Normalization,
    #[serde(default)]
    size: Size,
}

/// What was imported.
#[derive(Debug, Clone)]
pub struct Imported {
    /// The contract.
    pub contract: robots::Contract,
    /// Observation scales: (term kind, scale).
    pub obs_scales: Vec<(&'static str, f32)>,
    /// Observation clip.
    pub obs_clip: Option<f32>,
    /// History length.
    pub history: Option<usize>,
}

/// The config's keys: under its one top-level section (`PointfootCfg:`), or at the top.
fn read_keys(text: &str, origin: &str) -> anyhow::Result<Params> {
    let doc: yaml_serde::Value =
        yaml_serde::from_str(text).with_context(|| format!("{origin} is not YAML"))?;
    // One top-level section (`PointfootCfg:`) holding the keys, or the keys at the top.
    let root = match &doc {
        yaml_serde::Value::Mapping(m) if m.len() == 1 && !m.contains_key("joint_names") => {
            m.values().next().cloned().unwrap_or_default()
        }
        other => other.clone(),
    };
    yaml_serde::from_value(root).with_context(|| format!("{origin}: reading its keys"))
}

/// The policy rate, `1 / (sim dt · decimation)`, Hz; refused without both or when not finite.
fn policy_rate(
    origin: &str,
    sim_dt_s: Option<f64>,
    decimation: Option<u32>,
) -> anyhow::Result<f64> {
    let policy_rate_hz = match (sim_dt_s, decimation) {
        (Some(dt), Some(dec)) if dt.is_finite() && dt > 0.0 && dec > 0 => {
            1.0 / (dt * f64::from(dec))
        }
        (None, Some(dec)) => bail!(
            "{origin}: control.decimation is {dec}; give --sim-dt-s (the simulation step it \
             was trained with) for the policy rate"
        ),
        (_, None) => bail!("{origin}: no control.decimation"),
        (Some(dt), Some(dec)) => bail!("--sim-dt-s {dt} and decimation {dec} give no rate"),
    };
    if !(policy_rate_hz.is_finite() && policy_rate_hz > 0.0) {
        bail!("{origin}: --sim-dt-s and control.decimation give no finite policy rate");
    }
    Ok(policy_rate_hz)
}

/// Reads a legged_gym / IsaacLab-style config.
pub fn import(text: &str, origin: &str, sim_dt_s: Option<f64>) -> anyhow::Result<Imported> {
    let p = read_keys(text, origin)?;
    let joints = p
        .joint_names
        .with_context(|| format!("{origin}: no joint_names"))?;
    if joints.len() != JOINT_COUNT {
        bail!(
            "{origin}: joint_names has {} names; the bus has {JOINT_COUNT} joints",
            joints.len()
        );
    }
    let pose = p
        .init_state
        .default_joint_angle
        .or(p.init_state.default_joint_angles)
        .with_context(|| format!("{origin}: no init_state.default_joint_angle(s)"))?
        .resolve(&joints, "init_state.default_joint_angle")?;
    let kp = p
        .control
        .stiffness
        .map(|s| s.resolve(&joints, "control.stiffness"))
        .transpose()?;
    let kd = p
        .control
        .damping
        .map(|s| s.resolve(&joints, "control.damping"))
        .transpose()?;
    let action_scale = p
        .control
        .action_scale_pos
        .or(p.control.action_scale)
        .with_context(|| format!("{origin}: no control.action_scale(_pos)"))?;
    let action_clip = p
        .normalization
        .clip_scales
        .clip_actions
        .with_context(|| format!("{origin}: no normalization.clip_scales.clip_actions"))?;
    let policy_rate_hz = policy_rate(origin, sim_dt_s, p.control.decimation)?;
    let mut obs_scales = Vec::new();
    for (kind, v) in [
        ("base_ang_vel", p.normalization.obs_scales.ang_vel),
        ("joint_pos", p.normalization.obs_scales.dof_pos),
        ("joint_vel", p.normalization.obs_scales.dof_vel),
    ] {
        if let Some(v) = v {
            obs_scales.push((kind, v as f32));
        }
    }
    Ok(Imported {
        contract: robots::Contract {
            joints: Some(joints),
            default_joint_pos_rad: pose,
            kp,
            kd,
            action_scale: action_scale as f32,
            action_clip: action_clip as f32,
            policy_rate_hz,
            // Not in a training config's standard keys.
            action_delay_ms: None,
            allowed: Vec::new(),
        },
        obs_scales,
        obs_clip: p
            .normalization
            .clip_scales
            .clip_observations
            .map(|v| v as f32),
        history: p.size.obs_history_length,
    })
}

/// The contract as policy-config keys.
pub fn as_toml(i: &Imported) -> String {
    let c = &i.contract;
    let list = |v: &[f32]| {
        v.iter()
            .map(|x| format!("{x:?}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let mut s = String::from("[policy]\n");
    s.push_str(&format!("rate_hz = {:?}\n\n[robot]\n", c.policy_rate_hz));
    if let Some(j) = &c.joints {
        let names: Vec<String> = j.iter().map(|n| format!("{n:?}")).collect();
        s.push_str(&format!("joints = [{}]\n", names.join(", ")));
    }
    s.push_str(&format!(
        "default_joint_pos_rad = [{}]\n",
        list(&c.default_joint_pos_rad)
    ));
    if let Some(kp) = c.kp {
        s.push_str(&format!("kp_nm_rad = [{}]\n", list(&kp)));
    }
    if let Some(kd) = c.kd {
        s.push_str(&format!("kd_nm_s_rad = [{}]\n", list(&kd)));
    }
    s.push_str("# trained_action_delay_ms = [min, max]  (not in the training config: state it)\n");
    s.push_str(&format!(
        "\n[action]\nscale = {:?}\nclip = {:?}\n",
        c.action_scale, c.action_clip
    ));
    s
}

/// Where the imported facts and a policy config differ: (key, imported, config).
pub fn compare(i: &Imported, config: &inference::PolicyConfig) -> Vec<(String, String, String)> {
    let mut out = compare_contract(&i.contract, &config.contract());
    out.extend(compare_observation(i, config));
    out
}

/// A difference: (key, imported, config).
type Difference = (String, String, String);

/// Debug text of a value, as the differences show it.
fn fmt(v: &dyn std::fmt::Debug) -> String {
    format!("{v:?}")
}

/// Equal within a relative 1e-6.
fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1e-9)
}

/// Every joint's values [`close`].
fn close6(a: &[f32; JOINT_COUNT], b: &[f32; JOINT_COUNT]) -> bool {
    a.iter()
        .zip(b)
        .all(|(x, y)| close(f64::from(*x), f64::from(*y)))
}

/// Where the imported contract and the config's differ: joints, pose, gains, action, rate.
fn compare_contract(c: &robots::Contract, mine: &robots::Contract) -> Vec<Difference> {
    let mut out = Vec::new();
    if c.joints != mine.joints {
        out.push(("robot.joints".into(), fmt(&c.joints), fmt(&mine.joints)));
    }
    if !close6(&c.default_joint_pos_rad, &mine.default_joint_pos_rad) {
        out.push((
            "robot.default_joint_pos_rad".into(),
            fmt(&c.default_joint_pos_rad),
            fmt(&mine.default_joint_pos_rad),
        ));
    }
    for (key, a, b) in [
        ("robot.kp_nm_rad", c.kp, mine.kp),
        ("robot.kd_nm_s_rad", c.kd, mine.kd),
    ] {
        let same = match (a, b) {
            (Some(a), Some(b)) => close6(&a, &b),
            (None, None) => true,
            _ => false,
        };
        if !same {
            let show = |v: Option<[f32; JOINT_COUNT]>| v.map_or("(not stated)".into(), |v| fmt(&v));
            out.push((key.into(), show(a), show(b)));
        }
    }
    for (key, a, b) in [
        ("action.scale", c.action_scale, mine.action_scale),
        ("action.clip", c.action_clip, mine.action_clip),
    ] {
        if !close(f64::from(a), f64::from(b)) {
            out.push((key.into(), fmt(&a), fmt(&b)));
        }
    }
    if !close(c.policy_rate_hz, mine.policy_rate_hz) {
        out.push((
            "policy.rate_hz".into(),
            fmt(&c.policy_rate_hz),
            fmt(&mine.policy_rate_hz),
        ));
    }
    out
}

/// Where the imported observation (scales, clip, history) and the config's differ.
fn compare_observation(i: &Imported, config: &inference::PolicyConfig) -> Vec<Difference> {
    let mut out = Vec::new();
    for (kind, scale) in &i.obs_scales {
        let term = config
            .observation
            .terms
            .iter()
            .find(|t| format!("{:?}", t.kind).to_lowercase() == kind.replace('_', ""));
        let theirs = term.map(|t| inference::expand_scale(t.scale.as_ref(), 1)[0]);
        match theirs {
            Some(v) if close(f64::from(v), f64::from(*scale)) => {}
            other => out.push((
                format!("observation.terms[{kind}].scale"),
                fmt(scale),
                other.map_or("(no such term)".into(), |v| fmt(&v)),
            )),
        }
    }
    if let Some(clip) = i.obs_clip
        && config
            .observation
            .clip
            .is_none_or(|c| !close(f64::from(c), f64::from(clip)))
    {
        out.push((
            "observation.clip".into(),
            fmt(&clip),
            config.observation.clip.map_or("(none)".into(), |v| fmt(&v)),
        ));
    }
    if let Some(h) = i.history
        && h != config.history.length
    {
        out.push((
            "history.length".into(),
            fmt(&h),
            fmt(&config.history.length),
        ));
    }
    out
}

/// The config at `path`, refused beyond `max_bytes` or `max_lines` (naming the cap and its
/// flag) before anything parses it.
fn read_params(path: &std::path::Path, max_bytes: u64, max_lines: usize) -> anyhow::Result<String> {
    let text = gap::data::read_text_capped(path, max_bytes, "--max-file-bytes")?;
    let lines = text.lines().count();
    if lines > max_lines {
        bail!(
            "{}: {lines} lines, more than the {max_lines}-line cap (--max-lines raises it)",
            path.display()
        );
    }
    Ok(text)
}

/// `apf policy ...`; `false` when something differs.
pub fn run(cmd: &PolicyCommand) -> anyhow::Result<bool> {
    let PolicyCommand::Import(args) = cmd;
    let text = read_params(&args.params, args.max_file_bytes, args.max_lines)?;
    let mut imported = import(&text, &args.params.display().to_string(), args.sim_dt_s)?;
    let toml = as_toml(&imported);
    println!("# contract imported from {}\n{toml}", args.params.display());
    if let Some(out) = &args.out {
        std::fs::write(out, &toml).with_context(|| format!("cannot write {}", out.display()))?;
    }
    let mut ok = true;
    if let Some(path) = &args.config {
        let loaded = inference::PolicyConfig::load(path)?;
        let diffs = compare(&imported, &loaded.config);
        if diffs.is_empty() {
            println!(
                "policy config {}: every imported fact matches",
                path.display()
            );
        } else {
            ok = false;
            println!("policy config {}: differs from the import:", path.display());
            for (key, a, b) in &diffs {
                println!("  {key}: imported {a}, config {b}");
            }
        }
        // The config's own statements the import cannot make, and its allowances.
        imported.contract.action_delay_ms = loaded.config.robot.trained_action_delay_ms;
        imported.contract.allowed = loaded.config.allowed_differences.clone();
    }
    if let Some(path) = &args.profile {
        let profile = robots::RobotProfile::load(path)?;
        let verdict = robots::check(&imported.contract, &profile);
        if verdict.passed() {
            println!(
                "robot profile '{}': the imported contract matches",
                profile.name
            );
            for d in verdict.allowed() {
                println!("  {d}");
            }
        } else {
            ok = false;
            println!("{}", verdict.refusal());
        }
    }
    Ok(ok)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn name_parts_resolve_as_legged_gym_matches_them() {
        let joints: Vec<String> = ["abad_L", "hip_L", "knee_L", "abad_R", "hip_R", "knee_R"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let m: ByJoint =
            yaml_serde::from_str("{abad: 40.0, hip: 41.0, knee_L: 43.0, knee: 42.0}").unwrap();
        assert_eq!(
            m.resolve(&joints, "stiffness").unwrap(),
            [40.0, 41.0, 43.0, 40.0, 41.0, 42.0]
        );
        let m: ByJoint = yaml_serde::from_str("{abad: 40.0}").unwrap();
        let e = m
            .resolve(&joints, "control.stiffness")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("control.stiffness") && e.contains("hip_L"),
            "{e}"
        );
    }

    #[test]
    fn a_rate_needs_the_simulation_step() {
        let text = "joint_names: [a, b, c, d, e, f]\ninit_state:\n  default_joint_angles: 0.0\n\
                    control:\n  stiffness: 20.0\n  damping: 0.5\n  action_scale: 0.5\n  \
                    decimation: 4\nnormalization:\n  clip_scales:\n    clip_actions: 100.0\n";
        let e = import(text, "p.yaml", None).unwrap_err().to_string();
        assert!(e.contains("--sim-dt-s"), "{e}");
        let i = import(text, "p.yaml", Some(0.005)).unwrap();
        assert!((i.contract.policy_rate_hz - 50.0).abs() < 1e-9);
        assert_eq!(i.contract.kp, Some([20.0; 6]));
        assert!(as_toml(&i).contains("rate_hz = 50.0"));
        for dt in [f64::INFINITY, f64::NAN, 0.0, -0.005, 1e-320] {
            let e = import(text, "p.yaml", Some(dt)).unwrap_err().to_string();
            assert!(e.contains("rate"), "{dt}: {e}");
        }
    }

    #[test]
    fn a_config_beyond_its_caps_is_refused_naming_the_cap() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("params.yaml");
        std::fs::write(&path, "a: 1\nb: 2\nc: 3\n").unwrap();
        let len = std::fs::metadata(&path).unwrap().len();
        assert!(read_params(&path, len, 3).is_ok());
        let e = read_params(&path, len - 1, 3).unwrap_err().to_string();
        assert!(
            e.contains("params.yaml")
                && e.contains(&format!("{}-byte cap", len - 1))
                && e.contains("--max-file-bytes"),
            "{e}"
        );
        let e = read_params(&path, len, 2).unwrap_err().to_string();
        assert!(e.contains("2-line cap") && e.contains("--max-lines"), "{e}");
    }
}
