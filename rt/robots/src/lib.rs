//! The robot profile: every fact about one robot, stated once, and the policy contract that
//! a policy is checked against before it drives.
//!
//! A profile (`rt/robots/*.toml`) states the joint names and order, the stand pose, the
//! control and policy rates, the PD gains (one number, or one per joint), the action scale and
//! clip, the latency budgets (inference p99, action delay max, control jitter p99), the stale
//! limits and the joint limits. A profile may name a `base` profile and state only what
//! differs from it (the simulator's profile over the robot's): every key is then taken from
//! the profile that states it, the nearer one first.
//!
//! Control takes its robot keys from the profile (a key stated in both control's config and
//! the profile is refused, naming both files); the manifest's budgets come from it. A policy
//! carries a [`Contract`]: the facts it was trained with (joint order, default joint
//! positions, gains, action scale and clip, policy rate, the action delay range). [`check`]
//! compares the two and names every key that differs with both values; differences the policy
//! config allows on purpose ([`AllowedDifference`]) are reported, not refused.
//!
//! Parsing is strict: unknown keys, missing keys and values out of range are errors naming the
//! file and the key.

use serde::{Deserialize, Serialize};
use shm_types::JOINT_COUNT;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The shipped Agile-PF profile (`rt/robots/agile_pf.toml`, built into the binary), for what
/// has no profile of its own at hand: a config parsed alone (control's, the simulator's), the
/// simulators that stand in for Agile-PF, the logger's and bridge's labels of a wire array.
/// Code that has a profile uses that one.
pub fn agile_pf() -> &'static RobotProfile {
    static PROFILE: std::sync::LazyLock<RobotProfile> = std::sync::LazyLock::new(|| {
        let origin = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/agile_pf.toml"));
        RobotProfile::parse(include_str!("../agile_pf.toml"), origin).expect(
            "the shipped agile_pf.toml parses (tested: the_built_in_agile_pf_profile_parses)",
        )
    });
    &PROFILE
}

/// The joint names of [`agile_pf`], in wire order (every array of six on the bus is in its
/// profile's joint order): labels where no profile is at hand.
pub fn agile_pf_joint_names() -> [&'static str; JOINT_COUNT] {
    let joints = &agile_pf().joints;
    std::array::from_fn(|j| joints[j].as_str())
}

/// Longest chain of `base` profiles (a profile over a profile over ...).
pub const MAX_BASE_DEPTH: usize = 4;

/// One number for every joint, or one per joint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PerJoint {
    /// The same for every joint.
    All(f32),
    /// One per joint, in joint order.
    Each([f32; JOINT_COUNT]),
}

impl PerJoint {
    /// The value of every joint.
    pub fn values(self) -> [f32; JOINT_COUNT] {
        match self {
            PerJoint::All(v) => [v; JOINT_COUNT],
            PerJoint::Each(v) => v,
        }
    }
}

/// Limits of one joint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointLimit {
    /// Lowest position, rad.
    pub q_min_rad: f32,
    /// Highest position, rad.
    pub q_max_rad: f32,
    /// Largest torque magnitude, N·m.
    pub torque_nm: f32,
    /// Largest speed, rad/s.
    pub velocity_rad_s: f32,
}

/// A robot profile, complete and checked.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RobotProfile {
    /// The file it was read from.
    pub path: PathBuf,
    /// The base profiles it was laid over, nearest first.
    pub bases: Vec<PathBuf>,
    /// Short name (printed by `apf up`, in reports).
    pub name: String,
    /// Free text: which robot, what differs from its base.
    pub note: String,
    /// The profile stands for a simulated robot (`[robot] simulated = true`): only then may
    /// control stand it up without an operator (`auto_enable`, `auto_recover`). A profile
    /// that does not say so is a robot's (the safe default); a profile over a base takes it
    /// from the base when it does not state it.
    pub simulated: bool,
    /// Joint names in the order every joint array of the bus uses.
    pub joints: [String; JOINT_COUNT],
    /// The pose the stand-up goes to and a zero action means, rad.
    pub stand_pose_rad: [f32; JOINT_COUNT],
    /// Control loop rate, Hz.
    pub control_rate_hz: f64,
    /// Policy rate, Hz.
    pub policy_rate_hz: f64,
    /// PD position gain per joint, N·m/rad.
    pub kp: [f32; JOINT_COUNT],
    /// PD velocity gain per joint, N·m·s/rad.
    pub kd: [f32; JOINT_COUNT],
    /// q_des = scale · action + stand pose.
    pub action_scale: f32,
    /// Actions are clipped to ±clip.
    pub action_clip: f32,
    /// Inference latency budget at p99, ms.
    pub inference_budget_ms: f64,
    /// Action delay budget (command written − observation sample time), every action, ms.
    pub action_delay_budget_ms: f64,
    /// Control wake-up lateness budget at p99, ms.
    pub control_jitter_budget_ms: f64,
    /// The newest action is stale after this long, ms.
    pub stale_action_ms: f64,
    /// Joint state is stale after this long, ms.
    pub stale_joint_state_ms: f64,
    /// IMU is stale after this long, ms.
    pub stale_imu_ms: f64,
    /// Per-joint limits, in joint order.
    pub limits: [JointLimit; JOINT_COUNT],
    /// The robot's devices by name (`imu`, `board`, `joystick`): what a manifest's
    /// `{devices.NAME}` stands for. A value may use the manifest's `{run_dir}` (a simulator's
    /// ptys).
    pub devices: BTreeMap<String, String>,
    /// The CPU layout: the core each process of the set runs on, by process name (a manifest
    /// process without `cpu` takes it from here).
    pub cpus: BTreeMap<String, usize>,
}

/// A profile that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    /// The file could not be read.
    #[error("cannot read robot profile {path}: {error}")]
    Io {
        /// The profile file.
        path: PathBuf,
        /// The OS error.
        error: std::io::Error,
    },
    /// Not valid TOML, an unknown key, or a value of the wrong type.
    #[error("robot profile {path}: {message}")]
    Parse {
        /// The profile file.
        path: PathBuf,
        /// The parser's message (it names the key and line).
        message: String,
    },
    /// A key missing, out of range or inconsistent with another.
    #[error("robot profile {path}: key '{key}': {reason}")]
    Invalid {
        /// The profile file (the one that was asked for, over its bases).
        path: PathBuf,
        /// Dotted key, e.g. `gains.kp`.
        key: String,
        /// What is wrong.
        reason: String,
    },
}

/// The file as written: every key optional, so a profile over a base states only what differs.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProfileFile {
    base: Option<PathBuf>,
    #[serde(default)]
    robot: RobotPart,
    #[serde(default)]
    rates: RatesPart,
    #[serde(default)]
    gains: GainsPart,
    #[serde(default)]
    action: ActionPart,
    #[serde(default)]
    budgets: BudgetsPart,
    #[serde(default)]
    stale: StalePart,
    limits: Option<Vec<JointLimit>>,
    #[serde(default)]
    devices: BTreeMap<String, String>,
    #[serde(default)]
    cpus: BTreeMap<String, usize>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RobotPart {
    name: Option<String>,
    note: Option<String>,
    simulated: Option<bool>,
    joints: Option<Vec<String>>,
    stand_pose_rad: Option<Vec<f32>>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RatesPart {
    control_hz: Option<f64>,
    policy_hz: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct GainsPart {
    kp: Option<PerJoint>,
    kd: Option<PerJoint>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct ActionPart {
    scale: Option<f32>,
    clip: Option<f32>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct BudgetsPart {
    inference_ms: Option<f64>,
    action_delay_ms: Option<f64>,
    control_jitter_ms: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct StalePart {
    action_ms: Option<f64>,
    joint_state_ms: Option<f64>,
    imu_ms: Option<f64>,
}

/// Takes every key `over` lacks from `base`.
fn lay_over(mut over: ProfileFile, base: ProfileFile) -> ProfileFile {
    macro_rules! take {
        ($($section:ident . $key:ident),* $(,)?) => {
            $( if over.$section.$key.is_none() { over.$section.$key = base.$section.$key; } )*
        };
    }
    take!(
        robot.name,
        robot.note,
        robot.simulated,
        robot.joints,
        robot.stand_pose_rad,
        rates.control_hz,
        rates.policy_hz,
        gains.kp,
        gains.kd,
        action.scale,
        action.clip,
        budgets.inference_ms,
        budgets.action_delay_ms,
        budgets.control_jitter_ms,
        stale.action_ms,
        stale.joint_state_ms,
        stale.imu_ms,
    );
    if over.limits.is_none() {
        over.limits = base.limits;
    }
    // Key by key: a profile over a base names only the devices and cores that differ.
    for (k, v) in base.devices {
        over.devices.entry(k).or_insert(v);
    }
    for (k, v) in base.cpus {
        over.cpus.entry(k).or_insert(v);
    }
    over
}

impl RobotProfile {
    /// Reads a profile and its bases, and checks every key.
    pub fn load(path: &Path) -> Result<RobotProfile, ProfileError> {
        let mut file = read_part(path)?;
        let mut bases = Vec::new();
        let mut next = file.base.take().map(|b| resolve(path, &b));
        while let Some(base_path) = next {
            if bases.len() == MAX_BASE_DEPTH || bases.contains(&base_path) || base_path == path {
                return Err(ProfileError::Invalid {
                    path: path.to_path_buf(),
                    key: "base".into(),
                    reason: format!(
                        "the chain of bases loops or is longer than {MAX_BASE_DEPTH} ({})",
                        base_path.display()
                    ),
                });
            }
            let mut base = read_part(&base_path)?;
            next = base.base.take().map(|b| resolve(&base_path, &b));
            bases.push(base_path);
            file = lay_over(file, base);
        }
        Self::complete(path, bases, file)
    }

    /// Parses one profile without a base (tests; a `base` key is refused here).
    pub fn parse(text: &str, origin: &Path) -> Result<RobotProfile, ProfileError> {
        let file = parse_part(text, origin)?;
        if file.base.is_some() {
            return Err(invalid(
                origin,
                "base",
                "only a profile read from a file may name a base",
            ));
        }
        Self::complete(origin, Vec::new(), file)
    }

    /// The profile from its file laid over its bases: every key present, the joint arrays one
    /// per joint, every value in range; the first key that is not names the error.
    fn complete(
        path: &Path,
        bases: Vec<PathBuf>,
        f: ProfileFile,
    ) -> Result<RobotProfile, ProfileError> {
        let need = Need {
            path,
            over_bases: !bases.is_empty(),
        };
        let (joints, stand_pose_rad) =
            need.joints_and_pose(f.robot.joints, f.robot.stand_pose_rad)?;
        let limits = need.limits(f.limits)?;
        let p = RobotProfile {
            path: path.to_path_buf(),
            name: need.key(f.robot.name, "robot.name")?,
            note: f.robot.note.unwrap_or_default(),
            simulated: f.robot.simulated.unwrap_or(false),
            joints,
            stand_pose_rad,
            control_rate_hz: need.key(f.rates.control_hz, "rates.control_hz")?,
            policy_rate_hz: need.key(f.rates.policy_hz, "rates.policy_hz")?,
            kp: need.key(f.gains.kp, "gains.kp")?.values(),
            kd: need.key(f.gains.kd, "gains.kd")?.values(),
            action_scale: need.key(f.action.scale, "action.scale")?,
            action_clip: need.key(f.action.clip, "action.clip")?,
            inference_budget_ms: need.key(f.budgets.inference_ms, "budgets.inference_ms")?,
            action_delay_budget_ms: need
                .key(f.budgets.action_delay_ms, "budgets.action_delay_ms")?,
            control_jitter_budget_ms: need
                .key(f.budgets.control_jitter_ms, "budgets.control_jitter_ms")?,
            stale_action_ms: need.key(f.stale.action_ms, "stale.action_ms")?,
            stale_joint_state_ms: need.key(f.stale.joint_state_ms, "stale.joint_state_ms")?,
            stale_imu_ms: need.key(f.stale.imu_ms, "stale.imu_ms")?,
            limits,
            devices: f.devices,
            cpus: f.cpus,
            bases,
        };
        p.validate()
            .map_err(|(key, reason)| invalid(path, key, &reason))?;
        Ok(p)
    }

    /// Range checks; the error names the dotted key.
    fn validate(&self) -> Result<(), (&'static str, String)> {
        self.validate_names()?;
        self.validate_rates_gains_and_action()?;
        self.validate_budgets_and_stale()?;
        self.validate_devices_and_cpus()?;
        self.validate_limits_and_pose()
    }

    /// The profile's name is not blank; each joint's name has 1 to `CONTRACT_NAME_LEN`
    /// bytes and is named once.
    fn validate_names(&self) -> Result<(), (&'static str, String)> {
        if self.name.trim().is_empty() {
            return Err(("robot.name", "must not be empty".into()));
        }
        for (i, n) in self.joints.iter().enumerate() {
            if n.trim().is_empty() || n.len() > CONTRACT_NAME_LEN {
                return Err((
                    "robot.joints",
                    format!("name {i} ({n:?}) must have 1..={CONTRACT_NAME_LEN} bytes"),
                ));
            }
            if self.joints[..i].contains(n) {
                return Err(("robot.joints", format!("{n:?} is named twice")));
            }
        }
        Ok(())
    }

    /// The control rate is at most 10 kHz and the policy's at most control's; the gains are
    /// positive and bounded, the action's scale and clip positive.
    fn validate_rates_gains_and_action(&self) -> Result<(), (&'static str, String)> {
        let rate = |key, v: f64, max: f64| {
            if v.is_finite() && v > 0.0 && v <= max {
                Ok(())
            } else {
                Err((key, format!("{v} Hz must be within (0, {max}]")))
            }
        };
        rate("rates.control_hz", self.control_rate_hz, 10_000.0)?;
        rate("rates.policy_hz", self.policy_rate_hz, self.control_rate_hz)?;
        for (key, values, max) in [("gains.kp", &self.kp, 500.0), ("gains.kd", &self.kd, 50.0)] {
            if let Some(v) = values
                .iter()
                .find(|v| !(v.is_finite() && **v > 0.0 && **v <= max))
            {
                return Err((key, format!("{v} must be within (0, {max}]")));
            }
        }
        for (key, v) in [
            ("action.scale", self.action_scale),
            ("action.clip", self.action_clip),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err((key, format!("{v} must be a positive number")));
            }
        }
        Ok(())
    }

    /// Every budget and stale limit lies in (0, 10 s]; joint state is not stale sooner than
    /// one control period.
    fn validate_budgets_and_stale(&self) -> Result<(), (&'static str, String)> {
        let period_ms = 1e3 / self.control_rate_hz;
        for (key, v) in [
            ("budgets.inference_ms", self.inference_budget_ms),
            ("budgets.action_delay_ms", self.action_delay_budget_ms),
            ("budgets.control_jitter_ms", self.control_jitter_budget_ms),
            ("stale.action_ms", self.stale_action_ms),
            ("stale.joint_state_ms", self.stale_joint_state_ms),
            ("stale.imu_ms", self.stale_imu_ms),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 10_000.0) {
                return Err((key, format!("{v} ms must be within (0, 10000]")));
            }
        }
        if self.stale_joint_state_ms < period_ms {
            return Err((
                "stale.joint_state_ms",
                format!("shorter than one control period ({period_ms} ms)"),
            ));
        }
        Ok(())
    }

    /// Devices are named with `[A-Za-z0-9_-]` and have a path; processes' cores are below
    /// 4096.
    fn validate_devices_and_cpus(&self) -> Result<(), (&'static str, String)> {
        let name_ok = |n: &str| {
            !n.is_empty()
                && n.chars()
                    .all(|c| c.is_ascii_alphanumeric() || "_-".contains(c))
        };
        for (name, path) in &self.devices {
            if !name_ok(name) || path.trim().is_empty() {
                return Err((
                    "devices",
                    format!("{name:?} = {path:?}: a name of [A-Za-z0-9_-] and a path"),
                ));
            }
        }
        for (name, cpu) in &self.cpus {
            if !name_ok(name) || *cpu >= 4096 {
                return Err((
                    "cpus",
                    format!("{name:?} = {cpu}: a process name and a core below 4096"),
                ));
            }
        }
        Ok(())
    }

    /// Each joint's limits are finite with a range and positive torque and speed, and its
    /// stand pose lies inside them (checked joint by joint, limits first).
    fn validate_limits_and_pose(&self) -> Result<(), (&'static str, String)> {
        for (i, l) in self.limits.iter().enumerate() {
            let ok = l.q_min_rad.is_finite()
                && l.q_max_rad.is_finite()
                && l.q_min_rad < l.q_max_rad
                && l.torque_nm.is_finite()
                && l.torque_nm > 0.0
                && l.velocity_rad_s.is_finite()
                && l.velocity_rad_s > 0.0;
            if !ok {
                return Err((
                    "limits",
                    format!(
                        "joint {i} ({}): needs q_min_rad < q_max_rad and positive torque and speed",
                        self.joints[i]
                    ),
                ));
            }
            let q = self.stand_pose_rad[i];
            if !(q >= l.q_min_rad && q <= l.q_max_rad) {
                let hint = if q.abs() > core::f32::consts::TAU {
                    " (it looks like degrees: the pose is in radians)"
                } else {
                    ""
                };
                return Err((
                    "robot.stand_pose_rad",
                    format!(
                        "joint {i} ({}): {q} rad is outside its limits [{}, {}]{hint}",
                        self.joints[i], l.q_min_rad, l.q_max_rad
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Where a key of this profile is stated: the file, and the bases it was laid over.
    pub fn origin(&self) -> String {
        let mut s = self.path.display().to_string();
        for b in &self.bases {
            s.push_str(&format!(" over {}", b.display()));
        }
        s
    }
}

/// The keys a complete profile must state, for one profile file and its bases.
struct Need<'a> {
    /// The profile asked for.
    path: &'a Path,
    /// It was laid over bases (a missing key is missing in all of them).
    over_bases: bool,
}

impl Need<'_> {
    /// `value`, or the error that `key` is missing.
    fn key<T>(&self, value: Option<T>, key: &str) -> Result<T, ProfileError> {
        value.ok_or_else(|| {
            let mut reason = "missing".to_string();
            if self.over_bases {
                reason.push_str(" (in this profile and in its bases)");
            }
            invalid(self.path, key, &reason)
        })
    }

    /// The joint names and the stand pose, each present and one per joint.
    fn joints_and_pose(
        &self,
        joints: Option<Vec<String>>,
        pose: Option<Vec<f32>>,
    ) -> Result<([String; JOINT_COUNT], [f32; JOINT_COUNT]), ProfileError> {
        let joints_vec = self.key(joints, "robot.joints")?;
        let joints: [String; JOINT_COUNT] = joints_vec.clone().try_into().map_err(|_| {
            invalid(
                self.path,
                "robot.joints",
                &format!(
                    "{} names; the bus has {JOINT_COUNT} joints",
                    joints_vec.len()
                ),
            )
        })?;
        let pose = self.key(pose, "robot.stand_pose_rad")?;
        let stand_pose_rad: [f32; JOINT_COUNT] = pose.clone().try_into().map_err(|_| {
            invalid(
                self.path,
                "robot.stand_pose_rad",
                &format!("{} values; one per joint ({JOINT_COUNT})", pose.len()),
            )
        })?;
        Ok((joints, stand_pose_rad))
    }

    /// The `[[limits]]` tables, present and one per joint.
    fn limits(
        &self,
        limits: Option<Vec<JointLimit>>,
    ) -> Result<[JointLimit; JOINT_COUNT], ProfileError> {
        let limits_vec = self.key(limits, "limits")?;
        limits_vec.clone().try_into().map_err(|_| {
            invalid(
                self.path,
                "limits",
                &format!(
                    "{} [[limits]] tables; one per joint ({JOINT_COUNT})",
                    limits_vec.len()
                ),
            )
        })
    }
}

fn resolve(from: &Path, file: &Path) -> PathBuf {
    if file.is_absolute() {
        file.to_path_buf()
    } else {
        from.parent().unwrap_or(Path::new(".")).join(file)
    }
}

fn invalid(path: &Path, key: &str, reason: &str) -> ProfileError {
    ProfileError::Invalid {
        path: path.to_path_buf(),
        key: key.to_string(),
        reason: reason.to_string(),
    }
}

fn read_part(path: &Path) -> Result<ProfileFile, ProfileError> {
    let text = std::fs::read_to_string(path).map_err(|error| ProfileError::Io {
        path: path.to_path_buf(),
        error,
    })?;
    parse_part(&text, path)
}

fn parse_part(text: &str, path: &Path) -> Result<ProfileFile, ProfileError> {
    toml::from_str(text).map_err(|e| ProfileError::Parse {
        path: path.to_path_buf(),
        message: e.to_string().trim_end().to_string(),
    })
}

// --- The policy contract ---------------------------------------------------------------------

/// Longest joint name a contract carries on the bus, bytes.
pub const CONTRACT_NAME_LEN: usize = 24;

/// The keys of a contract, in the order they are checked and reported.
pub const CONTRACT_KEYS: [&str; 8] = [
    "joints",
    "default_joint_pos_rad",
    "kp",
    "kd",
    "action_scale",
    "action_clip",
    "policy_rate_hz",
    "action_delay_ms",
];

/// A difference between a policy's contract and the robot that the policy config allows on
/// purpose, with the reason (reported at every check).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AllowedDifference {
    /// One of [`CONTRACT_KEYS`].
    pub key: String,
    /// Why the difference is fine.
    pub reason: String,
}

/// What a policy was trained with, as far as the robot it drives must match it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Contract {
    /// Joint names in the order of the policy's joint arrays (absent: not stated).
    pub joints: Option<Vec<String>>,
    /// Joint angles for a zero action, rad.
    pub default_joint_pos_rad: [f32; JOINT_COUNT],
    /// The PD position gains it was trained with (absent: not stated).
    pub kp: Option<[f32; JOINT_COUNT]>,
    /// The PD velocity gains it was trained with (absent: not stated).
    pub kd: Option<[f32; JOINT_COUNT]>,
    /// q_des = scale · action + default.
    pub action_scale: f32,
    /// Actions are clipped to ±clip.
    pub action_clip: f32,
    /// Policy rate, Hz.
    pub policy_rate_hz: f64,
    /// The range of action delays it was trained with, ms (absent: not stated).
    pub action_delay_ms: Option<[f64; 2]>,
    /// Differences allowed on purpose.
    pub allowed: Vec<AllowedDifference>,
}

/// One key where the contract and the robot differ.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Difference {
    /// One of [`CONTRACT_KEYS`].
    pub key: &'static str,
    /// The policy's value, as text.
    pub policy: String,
    /// The robot's value, as text.
    pub robot: String,
    /// Why it matters, or where the two differ.
    pub detail: String,
    /// The reason the policy config gives for allowing it; `None`: refused.
    pub allowed: Option<String>,
}

impl core::fmt::Display for Difference {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "{}: policy {}, robot {}",
            self.key, self.policy, self.robot
        )?;
        if !self.detail.is_empty() {
            write!(f, " ({})", self.detail)?;
        }
        if let Some(r) = &self.allowed {
            write!(f, "; allowed: {r}")?;
        }
        Ok(())
    }
}

/// The outcome of [`check`]: every difference, allowed or not.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ContractCheck {
    /// The robot profile's name.
    pub profile: String,
    /// Every key that differs, in [`CONTRACT_KEYS`] order.
    pub differences: Vec<Difference>,
}

impl ContractCheck {
    /// The differences that refuse the policy.
    pub fn refused(&self) -> impl Iterator<Item = &Difference> {
        self.differences.iter().filter(|d| d.allowed.is_none())
    }
    /// The differences the policy config allows.
    pub fn allowed(&self) -> impl Iterator<Item = &Difference> {
        self.differences.iter().filter(|d| d.allowed.is_some())
    }
    /// No refused difference.
    pub fn passed(&self) -> bool {
        self.refused().next().is_none()
    }
    /// One line per refused difference, for an error message.
    pub fn refusal(&self) -> String {
        let lines: Vec<String> = self.refused().map(|d| format!("  {d}")).collect();
        format!(
            "the policy's contract does not match robot profile '{}':\n{}",
            self.profile,
            lines.join("\n")
        )
    }
}

/// Relative tolerance of gains, scales and rates (they are written as decimal numbers on both
/// sides: anything beyond rounding is a real difference).
const REL_TOL: f64 = 1e-6;
/// Tolerance on positions, rad (0.006°).
const POS_TOL_RAD: f32 = 1e-4;

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= REL_TOL * a.abs().max(b.abs()).max(1e-12)
}

fn fmt_joints(v: &[f32; JOINT_COUNT]) -> String {
    let parts: Vec<String> = v.iter().map(|x| format!("{x}")).collect();
    format!("[{}]", parts.join(", "))
}

/// Compares a contract with a robot profile. Pure: the same inputs give the same answer in
/// inference (at load), in control (at start and at every swap) and in `apf swap-policy`.
pub fn check(contract: &Contract, robot: &RobotProfile) -> ContractCheck {
    let mut out: Vec<Difference> = [
        joints_difference(contract, robot),
        pose_difference(contract, robot),
    ]
    .into_iter()
    .flatten()
    .collect();
    out.extend(gain_differences(contract, robot));
    out.extend(scale_and_rate_differences(contract, robot));
    out.extend(delay_difference(contract, robot));
    for d in &mut out {
        d.allowed = contract
            .allowed
            .iter()
            .find(|a| a.key == d.key)
            .map(|a| a.reason.clone());
    }
    ContractCheck {
        profile: robot.name.clone(),
        differences: out,
    }
}

/// A difference at `key`, not (yet) allowed.
fn differ(key: &'static str, policy: String, robot: String, detail: String) -> Difference {
    Difference {
        key,
        policy,
        robot,
        detail,
        allowed: None,
    }
}

/// Joint order: unstated, other names, or the same names in another order (the first
/// position where they part).
fn joints_difference(contract: &Contract, robot: &RobotProfile) -> Option<Difference> {
    match &contract.joints {
        None => Some(differ(
            "joints",
            "(not stated)".into(),
            format!("{:?}", robot.joints),
            "the policy config states no joint order, so nothing shows its arrays are in the \
             robot's"
                .into(),
        )),
        Some(names) if names.as_slice() != robot.joints.as_slice() => {
            let mut sorted_p = names.clone();
            let mut sorted_r = robot.joints.to_vec();
            sorted_p.sort();
            sorted_r.sort();
            let detail = if sorted_p == sorted_r {
                let i = names
                    .iter()
                    .zip(robot.joints.iter())
                    .position(|(a, b)| a != b)
                    .unwrap_or(0);
                format!(
                    "the same joints in another order: position {i} is {:?} for the policy, {:?} \
                     for the robot",
                    names[i], robot.joints[i]
                )
            } else {
                "other joint names".into()
            };
            Some(differ(
                "joints",
                format!("{names:?}"),
                format!("{:?}", robot.joints),
                detail,
            ))
        }
        Some(_) => None,
    }
}

/// Default pose: the first joint whose angle differs from the robot's stand pose by more
/// than `POS_TOL_RAD`.
fn pose_difference(contract: &Contract, robot: &RobotProfile) -> Option<Difference> {
    let pose = &contract.default_joint_pos_rad;
    let i = (0..JOINT_COUNT).find(|&i| (pose[i] - robot.stand_pose_rad[i]).abs() > POS_TOL_RAD)?;
    Some(differ(
        "default_joint_pos_rad",
        fmt_joints(pose),
        fmt_joints(&robot.stand_pose_rad),
        format!(
            "joint {i} ({}) differs by {:.4} rad",
            robot.joints[i],
            pose[i] - robot.stand_pose_rad[i]
        ),
    ))
}

/// Gains, `kp` then `kd`: unstated, or the first joint where they differ.
fn gain_differences(contract: &Contract, robot: &RobotProfile) -> Vec<Difference> {
    let mut out = Vec::new();
    for (key, policy, robot_v) in [("kp", contract.kp, robot.kp), ("kd", contract.kd, robot.kd)] {
        match policy {
            None => out.push(differ(
                key,
                "(not stated)".into(),
                fmt_joints(&robot_v),
                String::new(),
            )),
            Some(p) => {
                if let Some(i) =
                    (0..JOINT_COUNT).find(|&i| !close(f64::from(p[i]), f64::from(robot_v[i])))
                {
                    out.push(differ(
                        key,
                        fmt_joints(&p),
                        fmt_joints(&robot_v),
                        format!("first at joint {i} ({})", robot.joints[i]),
                    ));
                }
            }
        }
    }
    out
}

/// The action's scale and clip, then the policy rate, each beyond rounding.
fn scale_and_rate_differences(contract: &Contract, robot: &RobotProfile) -> Vec<Difference> {
    let mut out = Vec::new();
    for (key, p, r) in [
        ("action_scale", contract.action_scale, robot.action_scale),
        ("action_clip", contract.action_clip, robot.action_clip),
    ] {
        if !close(f64::from(p), f64::from(r)) {
            out.push(differ(key, format!("{p}"), format!("{r}"), String::new()));
        }
    }
    if !close(contract.policy_rate_hz, robot.policy_rate_hz) {
        out.push(differ(
            "policy_rate_hz",
            format!("{} Hz", contract.policy_rate_hz),
            format!("{} Hz", robot.policy_rate_hz),
            String::new(),
        ));
    }
    out
}

/// The delay the robot allows must be inside what the policy was trained with: unstated, or
/// a budget past the trained range's end.
fn delay_difference(contract: &Contract, robot: &RobotProfile) -> Option<Difference> {
    let budget = robot.action_delay_budget_ms;
    match contract.action_delay_ms {
        None => Some(differ(
            "action_delay_ms",
            "(not stated)".into(),
            format!("up to {budget} ms"),
            "the policy config states no trained delay range".into(),
        )),
        Some([lo, hi]) if budget > hi + 1e-9 => Some(differ(
            "action_delay_ms",
            format!("[{lo}, {hi}] ms"),
            format!("up to {budget} ms"),
            "the robot applies actions older than any the policy was trained with".into(),
        )),
        Some(_) => None,
    }
}

impl Contract {
    /// The contract of a policy trained on exactly this robot, with the action delays
    /// `delay_ms` (a template for a new policy config, and what the checks compare against).
    pub fn of_robot(robot: &RobotProfile, delay_ms: [f64; 2]) -> Contract {
        Contract {
            joints: Some(robot.joints.to_vec()),
            default_joint_pos_rad: robot.stand_pose_rad,
            kp: Some(robot.kp),
            kd: Some(robot.kd),
            action_scale: robot.action_scale,
            action_clip: robot.action_clip,
            policy_rate_hz: robot.policy_rate_hz,
            action_delay_ms: Some(delay_ms),
            allowed: Vec::new(),
        }
    }

    /// A key in `allowed` that is not a contract key, or empty reasons.
    pub fn validate(&self) -> Result<(), (String, String)> {
        for (i, a) in self.allowed.iter().enumerate() {
            if !CONTRACT_KEYS.contains(&a.key.as_str()) {
                return Err((
                    format!("allowed_difference[{i}].key"),
                    format!(
                        "{:?} is not a contract key (one of {CONTRACT_KEYS:?})",
                        a.key
                    ),
                ));
            }
            if a.reason.trim().is_empty() {
                return Err((
                    format!("allowed_difference[{i}].reason"),
                    "say why the difference is fine".into(),
                ));
            }
        }
        if let Some(names) = &self.joints {
            if names.len() != JOINT_COUNT {
                return Err((
                    "robot.joints".into(),
                    format!("{} names; the bus has {JOINT_COUNT} joints", names.len()),
                ));
            }
            if let Some(n) = names
                .iter()
                .find(|n| n.is_empty() || n.len() > CONTRACT_NAME_LEN)
            {
                return Err((
                    "robot.joints".into(),
                    format!("{n:?} must have 1..={CONTRACT_NAME_LEN} bytes"),
                ));
            }
        }
        if let Some([lo, hi]) = self.action_delay_ms
            && !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo <= hi)
        {
            return Err((
                "robot.trained_action_delay_ms".into(),
                format!("[{lo}, {hi}] must be a range 0 <= min <= max"),
            ));
        }
        Ok(())
    }

    /// Digest of every value (FNV-1a 64 over a canonical encoding), published with the
    /// contract so two processes can tell they speak of the same one.
    pub fn digest(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for b in bytes {
                h ^= u64::from(*b);
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        };
        let wire = self.to_wire();
        for n in &wire.joint_names {
            eat(n);
        }
        for a in [&wire.default_joint_pos_rad, &wire.kp, &wire.kd] {
            for x in a {
                eat(&x.to_le_bytes());
            }
        }
        for x in [wire.action_scale, wire.action_clip] {
            eat(&x.to_le_bytes());
        }
        for x in [
            wire.policy_rate_hz,
            wire.action_delay_min_ms,
            wire.action_delay_max_ms,
        ] {
            eat(&x.to_le_bytes());
        }
        eat(&wire.stated.to_le_bytes());
        eat(&wire.allowed.to_le_bytes());
        h
    }

    /// The contract as the fixed-size bus message (digest left 0; see [`Contract::digest`]).
    pub fn to_wire(&self) -> shm_types::PolicyContract {
        let mut m = shm_types::PolicyContract::default();
        let mut stated = 0;
        if let Some(names) = &self.joints {
            stated |= shm_types::contract_stated::JOINTS;
            for (slot, n) in m.joint_names.iter_mut().zip(names) {
                let b = n.as_bytes();
                let len = b.len().min(slot.len());
                slot[..len].copy_from_slice(&b[..len]);
            }
        }
        m.default_joint_pos_rad = self.default_joint_pos_rad;
        if let Some(kp) = self.kp {
            stated |= shm_types::contract_stated::KP;
            m.kp = kp;
        }
        if let Some(kd) = self.kd {
            stated |= shm_types::contract_stated::KD;
            m.kd = kd;
        }
        m.action_scale = self.action_scale;
        m.action_clip = self.action_clip;
        m.policy_rate_hz = self.policy_rate_hz;
        if let Some([lo, hi]) = self.action_delay_ms {
            stated |= shm_types::contract_stated::ACTION_DELAY;
            m.action_delay_min_ms = lo;
            m.action_delay_max_ms = hi;
        }
        m.stated = stated;
        for a in &self.allowed {
            if let Some(i) = CONTRACT_KEYS.iter().position(|k| *k == a.key) {
                m.allowed |= 1 << i;
            }
        }
        m
    }

    /// A contract read back from the bus. Allowed differences keep their keys; their reasons
    /// are not carried (the policy's own process reports them).
    pub fn from_wire(m: &shm_types::PolicyContract) -> Contract {
        let stated = |bit| m.stated & bit != 0;
        let joints = stated(shm_types::contract_stated::JOINTS).then(|| {
            m.joint_names
                .iter()
                .map(|n| {
                    let end = n.iter().position(|b| *b == 0).unwrap_or(n.len());
                    String::from_utf8_lossy(&n[..end]).into_owned()
                })
                .collect()
        });
        let allowed = CONTRACT_KEYS
            .iter()
            .enumerate()
            .filter(|(i, _)| m.allowed & (1 << i) != 0)
            .map(|(_, k)| AllowedDifference {
                key: (*k).to_string(),
                reason: "allowed by the policy config".into(),
            })
            .collect();
        Contract {
            joints,
            default_joint_pos_rad: m.default_joint_pos_rad,
            kp: stated(shm_types::contract_stated::KP).then_some(m.kp),
            kd: stated(shm_types::contract_stated::KD).then_some(m.kd),
            action_scale: m.action_scale,
            action_clip: m.action_clip,
            policy_rate_hz: m.policy_rate_hz,
            action_delay_ms: stated(shm_types::contract_stated::ACTION_DELAY)
                .then_some([m.action_delay_min_ms, m.action_delay_max_ms]),
            allowed,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_built_in_agile_pf_profile_parses() {
        let p = agile_pf();
        assert_eq!(p.name, "agile_pf");
        let from_file =
            RobotProfile::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("agile_pf.toml"))
                .unwrap();
        assert_eq!(agile_pf_joint_names().map(String::from), from_file.joints);
    }

    /// The robot's set on the simulator's devices runs the robot's profile with only the
    /// devices, the cores, the stale limits and the name changed: still a robot's profile.
    #[test]
    fn the_profile_for_the_simulators_devices_is_the_robots_but_its_devices() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
        let on_sim = RobotProfile::load(&dir.join("agile_pf_on_sim_devices.toml")).unwrap();
        assert_eq!(on_sim.bases, vec![dir.join("agile_pf.toml")]);
        assert!(
            !on_sim.simulated,
            "nothing may stand it up without an operator"
        );
        assert_eq!(on_sim.devices["board"], "{run_dir}/dev/board");
        assert_eq!(on_sim.cpus["control"], 1);
        let sim = RobotProfile::load(&dir.join("agile_pf_sim.toml")).unwrap();
        assert_eq!(on_sim.stale_joint_state_ms, sim.stale_joint_state_ms);
        assert_eq!(on_sim.stale_imu_ms, sim.stale_imu_ms);
        let robot = agile_pf();
        let as_robot = RobotProfile {
            path: robot.path.clone(),
            bases: robot.bases.clone(),
            name: robot.name.clone(),
            note: robot.note.clone(),
            stale_joint_state_ms: robot.stale_joint_state_ms,
            stale_imu_ms: robot.stale_imu_ms,
            devices: robot.devices.clone(),
            cpus: robot.cpus.clone(),
            ..on_sim
        };
        assert_eq!(&as_robot, robot);
    }

    /// A complete profile (joints a-f; abad, hip, knee limits for each leg).
    fn agile() -> String {
        let mut text = String::from(
            r#"
[robot]
name = "test"
joints = ["a", "b", "c", "d", "e", "f"]
stand_pose_rad = [0.0, 0.8, 1.6, 0.0, 0.8, 1.6]
[rates]
control_hz = 500.0
policy_hz = 50.0
[gains]
kp = 30.0
kd = [1.5, 1.5, 1.5, 1.5, 1.5, 1.5]
[action]
scale = 0.25
clip = 100.0
[budgets]
inference_ms = 12.0
action_delay_ms = 20.0
control_jitter_ms = 1.0
[stale]
action_ms = 40.0
joint_state_ms = 20.0
imu_ms = 50.0
"#,
        );
        for (lo, hi) in [(-0.5, 0.5), (-2.1, 2.1), (0.0, 2.5)].repeat(2) {
            text.push_str(&format!(
                "[[limits]]\nq_min_rad = {lo:?}\nq_max_rad = {hi:?}\ntorque_nm = 90.0\n\
                 velocity_rad_s = 15.0\n"
            ));
        }
        text
    }

    fn profile() -> RobotProfile {
        RobotProfile::parse(&agile(), Path::new("robots/test.toml")).unwrap()
    }

    fn matching(p: &RobotProfile) -> Contract {
        Contract::of_robot(p, [0.0, 25.0])
    }

    #[test]
    fn a_profile_reads_with_scalar_and_per_joint_gains() {
        let p = profile();
        assert_eq!(p.kp, [30.0; 6]);
        assert_eq!(p.kd, [1.5; 6]);
        assert_eq!(p.action_delay_budget_ms, 20.0);
    }

    #[test]
    fn unknown_missing_and_out_of_range_keys_name_the_file_and_key() {
        let origin = Path::new("robots/x.toml");
        let e = RobotProfile::parse(&agile().replace("kp = 30.0", "kpp = 30.0"), origin)
            .unwrap_err()
            .to_string();
        assert!(e.contains("robots/x.toml") && e.contains("kpp"), "{e}");
        let e = RobotProfile::parse(&agile().replace("imu_ms = 50.0", ""), origin)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("robots/x.toml") && e.contains("stale.imu_ms") && e.contains("missing"),
            "{e}"
        );
        let e = RobotProfile::parse(&agile().replace("kp = 30.0", "kp = -1.0"), origin)
            .unwrap_err()
            .to_string();
        assert!(e.contains("'gains.kp'"), "{e}");
        let e = RobotProfile::parse(
            &agile().replace("stand_pose_rad = [0.0, 0.8", "stand_pose_rad = [0.9, 0.8"),
            origin,
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("'robot.stand_pose_rad'") && e.contains("joint 0 (a)"),
            "{e}"
        );
        let e = RobotProfile::parse(&agile().replace("\"f\"]", "\"a\"]"), origin)
            .unwrap_err()
            .to_string();
        assert!(e.contains("'robot.joints'") && e.contains("twice"), "{e}");
    }

    #[test]
    fn a_profile_over_a_base_takes_what_it_does_not_state_from_the_base() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("robot.toml"),
            format!("{}[devices]\nimu = \"/dev/ttyUSB0\"\nboard = \"/dev/ttyACM0\"\n[cpus]\ncontrol = 6\n", agile()),
        )
        .unwrap();
        std::fs::write(
            dir.path().join("sim.toml"),
            "base = \"robot.toml\"\n[robot]\nname = \"sim\"\n[stale]\nimu_ms = 80.0\n\
             [devices]\nimu = \"{run_dir}/dev/imu\"\n[cpus]\nsim = 0\n",
        )
        .unwrap();
        let p = RobotProfile::load(&dir.path().join("sim.toml")).unwrap();
        assert_eq!(p.devices["imu"], "{run_dir}/dev/imu");
        assert_eq!(p.devices["board"], "/dev/ttyACM0");
        assert_eq!((p.cpus["control"], p.cpus["sim"]), (6, 0));
        assert_eq!(p.name, "sim");
        assert_eq!(p.stale_imu_ms, 80.0);
        assert_eq!(p.stale_joint_state_ms, 20.0);
        assert_eq!(p.kp, [30.0; 6]);
        assert_eq!(p.bases, vec![dir.path().join("robot.toml")]);
        assert!(p.origin().contains("over"), "{}", p.origin());
        // A loop of bases is refused.
        std::fs::write(dir.path().join("loop.toml"), "base = \"loop.toml\"\n").unwrap();
        let e = RobotProfile::load(&dir.path().join("loop.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("'base'") && e.contains("loops"), "{e}");
        // A key missing everywhere says so.
        std::fs::write(
            dir.path().join("bare.toml"),
            agile().replace("imu_ms = 50.0", ""),
        )
        .unwrap();
        std::fs::write(dir.path().join("over.toml"), "base = \"bare.toml\"\n").unwrap();
        let e = RobotProfile::load(&dir.path().join("over.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("stale.imu_ms") && e.contains("its bases"), "{e}");
    }

    #[test]
    fn a_matching_contract_passes() {
        let p = profile();
        let c = check(&matching(&p), &p);
        assert!(c.passed() && c.differences.is_empty(), "{c:?}");
    }

    #[test]
    fn every_key_that_differs_is_named_with_both_values() {
        let p = profile();
        type Alter = Box<dyn Fn(&mut Contract)>;
        let cases: Vec<(&str, Alter, &str)> = vec![
            (
                "joints",
                Box::new(|c: &mut Contract| c.joints.as_mut().unwrap().swap(0, 3)),
                "another order",
            ),
            (
                "joints",
                Box::new(|c: &mut Contract| c.joints = None),
                "not stated",
            ),
            (
                "default_joint_pos_rad",
                Box::new(|c: &mut Contract| c.default_joint_pos_rad[2] += 0.1),
                "joint 2 (c)",
            ),
            (
                "kp",
                Box::new(|c: &mut Contract| c.kp = Some([42.0; 6])),
                "42",
            ),
            ("kd", Box::new(|c: &mut Contract| c.kd = None), "not stated"),
            (
                "action_scale",
                Box::new(|c: &mut Contract| c.action_scale = 0.5),
                "0.5",
            ),
            (
                "action_clip",
                Box::new(|c: &mut Contract| c.action_clip = 1.0),
                "1",
            ),
            (
                "policy_rate_hz",
                Box::new(|c: &mut Contract| c.policy_rate_hz = 100.0),
                "100 Hz",
            ),
            (
                "action_delay_ms",
                Box::new(|c: &mut Contract| c.action_delay_ms = Some([0.0, 10.0])),
                "older than any",
            ),
        ];
        for (key, alter, shows) in cases {
            let mut c = matching(&p);
            alter(&mut c);
            let r = check(&c, &p);
            assert!(!r.passed(), "{key}: {r:?}");
            assert_eq!(r.differences.len(), 1, "{key}: {r:?}");
            let d = &r.differences[0];
            assert_eq!(d.key, key);
            let msg = r.refusal();
            assert!(
                msg.contains(key) && msg.contains(shows) && msg.contains("robot"),
                "{msg}"
            );
            // Allowed on purpose: passes, reported with the reason.
            c.allowed.push(AllowedDifference {
                key: key.into(),
                reason: "on purpose".into(),
            });
            let r = check(&c, &p);
            assert!(r.passed(), "{key}: {r:?}");
            assert_eq!(r.allowed().count(), 1);
            assert!(
                r.allowed()
                    .next()
                    .unwrap()
                    .to_string()
                    .contains("on purpose")
            );
        }
    }

    #[test]
    fn the_wire_form_carries_every_checked_value_and_the_digest_sees_each() {
        let p = profile();
        let mut c = matching(&p);
        c.allowed.push(AllowedDifference {
            key: "kd".into(),
            reason: "x".into(),
        });
        let back = Contract::from_wire(&c.to_wire());
        assert_eq!(back.joints, c.joints);
        assert_eq!(back.kp, c.kp);
        assert_eq!(back.action_delay_ms, c.action_delay_ms);
        assert_eq!(back.allowed[0].key, "kd");
        assert_eq!(check(&back, &p).differences, check(&c, &p).differences);
        let d = c.digest();
        let mut other = c.clone();
        other.action_scale = 0.26;
        assert_ne!(other.digest(), d);
        let mut other = c.clone();
        other.kp = None;
        assert_ne!(other.digest(), d);
        assert_eq!(c.clone().digest(), d);
    }

    #[test]
    fn allowed_keys_must_be_contract_keys_with_a_reason() {
        let p = profile();
        let mut c = matching(&p);
        c.allowed.push(AllowedDifference {
            key: "gains".into(),
            reason: "x".into(),
        });
        let (key, why) = c.validate().unwrap_err();
        assert!(key.contains("allowed_difference[0]") && why.contains("not a contract key"));
    }
}
