//! `apf replay RUN.mcap... [--policy CONFIG]`: a policy run offline on the observations a
//! recorded policy saw.
//!
//! Every recorded `policy_action` names the inputs its observation was built from: the IMU
//! sample and joint state (`imu_seq`, `joint_seq`, found in the recording as the newest sample
//! with that sequence number published before the observation was built), the velocity
//! command it used, and where its episode began (`episode_step` 0: history initialised, gait
//! phase 0). Replay feeds the same frames, in the same order, with the same episode starts, to
//! a policy loaded from its config, through the same observation builder and engine as the
//! service.
//!
//! - With the recorded policy (a config whose policy id is the recorded one; the default is
//!   the run's own, from `<run_dir>/manifest.toml` beside the recording): every action must
//!   come out as recorded, to `--tolerance-rad` (1e-5 rad) per joint target, valid where it
//!   was valid. That shows the observation path is deterministic and the recording complete.
//!   Any other result names the tick and joint, and exits 3.
//! - With a candidate: per joint, the target's difference to the recorded one (RMS, max and
//!   when), its invalid actions, the targets outside the robot profile's joint limits and the
//!   PD torques `kp (q_target − q) − kd dq` beyond the profile's torque limits, its contract
//!   against the profile; then a verdict by the limits documented on [`Limits`] (a refused
//!   contract fails it too). A failing verdict exits 3.
//!
//! Ticks whose input the recording lacks (a logger drop, a file that starts mid-episode) and
//! the rest of their episode are skipped and counted: a policy with memory cannot be started
//! in the middle of an episode.
//!
//! Bad files are refused, not read without end: a file larger than `--max-file-bytes`
//! (default 4 GiB; its length is checked before the read, and the read stops one byte past
//! the cap) and recordings of more than `--max-messages` messages in all (default 50 million)
//! are refused naming the file and the cap; so is a policy action published before the
//! previous action of the same policy (`header.publish_time_ns` going back: files given out of
//! order, or a corrupt one), naming the file and the message.

use anyhow::{Context, bail};
use inference::{BackendKind, Policy, SensorFrame};
use serde::{Deserialize, Serialize};
use shm_types::JOINT_COUNT;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Command line of `apf replay`.
#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// MCAP recordings of one run, in order (a logger that rotated wrote several).
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Policy config to run. The recorded policy's own config reproduces its actions; any
    /// other is a candidate compared with them. Default: the policy config of the recorded
    /// run's manifest (`<run_dir>/manifest.toml`, the run folder holding the recording's
    /// `log/`).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Engine for the policy: ort, tract or mlp.
    #[arg(long, default_value = "ort")]
    pub backend: BackendKind,
    /// Which recorded policy's ticks to replay (hex or decimal id; default: the policy with
    /// the most non-shadow actions in the recording, the one that drove).
    #[arg(long, value_parser = parse_id)]
    pub recorded: Option<u32>,
    /// Robot profile for a candidate's joint and torque limits (default: the recorded run's).
    #[arg(long)]
    pub profile: Option<PathBuf>,
    /// Largest difference from a recorded action that still counts as reproduced, rad.
    #[arg(long, default_value_t = 1e-5)]
    pub tolerance_rad: f64,
    /// Write the result as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write the result as a page here: the verdict, the per-joint table and each joint's
    /// recorded and replayed targets over the run (inline SVG, no scripts).
    #[arg(long)]
    pub html: Option<PathBuf>,
    /// Candidate limits (see `Limits`): the share of targets outside the joint limits, and
    /// of PD torques beyond the torque limits, that a candidate may have.
    #[arg(long, default_value_t = 0.01)]
    pub max_outside_limits: f64,
    /// See `--max-outside-limits`.
    #[arg(long, default_value_t = 0.10)]
    pub max_saturated: f64,
    /// `--max-file-bytes`, `--max-messages`.
    #[command(flatten)]
    pub caps: ReplayCaps,
}

/// The caps on what `apf replay` reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::Args)]
pub struct ReplayCaps {
    /// Refuse a recording file larger than this many bytes.
    #[arg(long, default_value_t = 4 << 30)]
    pub max_file_bytes: u64,
    /// Refuse recordings of more messages than this, all files together.
    #[arg(long, default_value_t = 50_000_000)]
    pub max_messages: u64,
}

impl Default for ReplayCaps {
    fn default() -> Self {
        ReplayCaps {
            max_file_bytes: 4 << 30,
            max_messages: 50_000_000,
        }
    }
}

fn parse_id(s: &str) -> Result<u32, String> {
    let r = match s.strip_prefix("0x") {
        Some(h) => u32::from_str_radix(h, 16),
        None => s.parse(),
    };
    r.map_err(|e| format!("'{s}': not a policy id ({e})"))
}

/// What a candidate may do on the recorded run and still pass: no invalid action (NaN, or
/// beyond its clip), at most `max_outside_limits` of its joint targets outside the profile's
/// joint limits (control would clamp them), at most `max_saturated` of its PD torques beyond
/// the profile's torque limits (the motors could not follow).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Limits {
    /// Share of targets outside the joint limits.
    pub max_outside_limits: f64,
    /// Share of PD torques beyond the torque limits.
    pub max_saturated: f64,
}

// --- The recording ---------------------------------------------------------------------------

#[derive(Debug, Clone, Deserialize)]
struct Header {
    seq: u64,
    publish_time_ns: u64,
}

#[derive(Debug, Deserialize)]
struct Imu {
    header: Header,
    quat_wxyz: [f32; 4],
    gyro_rad_s: [f32; 3],
}

#[derive(Debug, Deserialize)]
struct Joint {
    q_rad: f32,
    dq_rad_s: f32,
}

#[derive(Debug, Deserialize)]
struct Joints {
    header: Header,
    joints: [Joint; JOINT_COUNT],
}

/// A recorded action, as the logger wrote it.
#[derive(Debug, Clone, Deserialize)]
struct Action {
    header: Header,
    q_target_rad: [f32; JOINT_COUNT],
    policy_id: u32,
    flags: u32,
    valid: bool,
    obs_built_ns: u64,
    imu_seq: u64,
    joint_seq: u64,
    command: [f32; 3],
    episode_step: u32,
}

/// The samples of one topic by sequence number: (publish time, index), oldest first.
#[derive(Default)]
struct BySeq(HashMap<u64, Vec<(u64, usize)>>);

impl BySeq {
    fn add(&mut self, seq: u64, publish_ns: u64, index: usize) {
        self.0.entry(seq).or_default().push((publish_ns, index));
    }
    /// The newest sample with `seq` published at or before `t_ns` (a restarted publisher
    /// counts from 1 again; its older namesakes were published earlier).
    fn find(&self, seq: u64, t_ns: u64) -> Option<usize> {
        self.0
            .get(&seq)?
            .iter()
            .filter(|(p, _)| *p <= t_ns)
            .max_by_key(|(p, _)| *p)
            .map(|(_, i)| *i)
    }
}

struct Recording {
    imu: Vec<Imu>,
    imu_by_seq: BySeq,
    joints: Vec<Joints>,
    joints_by_seq: BySeq,
    actions: Vec<Action>,
    truncated: bool,
}

fn read(files: &[PathBuf], caps: ReplayCaps) -> anyhow::Result<Recording> {
    let mut rec = Recording {
        imu: Vec::new(),
        imu_by_seq: BySeq::default(),
        joints: Vec::new(),
        joints_by_seq: BySeq::default(),
        actions: Vec::new(),
        truncated: false,
    };
    let mut messages = 0u64;
    // The newest publish time of each policy's actions so far.
    let mut last_action_ns: HashMap<u32, u64> = HashMap::new();
    for file in files {
        let buf = gap::data::read_capped(file, caps.max_file_bytes, "--max-file-bytes")?;
        let stream =
            mcap::MessageStream::new_with_options(&buf, mcap::read::Options::IgnoreEndMagic.into())
                .with_context(|| format!("{} is not an MCAP file", file.display()))?;
        for (index, m) in stream.enumerate() {
            let Ok(m) = m else {
                rec.truncated = true;
                break;
            };
            messages += 1;
            if messages > caps.max_messages {
                bail!(
                    "{}: message {}: more than {} messages in all, the cap (--max-messages \
                     raises it)",
                    file.display(),
                    index + 1,
                    caps.max_messages
                );
            }
            let what = || format!("{}: a message on {}", file.display(), m.channel.topic);
            match m.channel.topic.as_str() {
                "/apf/imu" => {
                    let s: Imu = serde_json::from_slice(&m.data).with_context(what)?;
                    rec.imu_by_seq
                        .add(s.header.seq, s.header.publish_time_ns, rec.imu.len());
                    rec.imu.push(s);
                }
                "/apf/joint_state" => {
                    let s: Joints = serde_json::from_slice(&m.data).with_context(what)?;
                    rec.joints_by_seq
                        .add(s.header.seq, s.header.publish_time_ns, rec.joints.len());
                    rec.joints.push(s);
                }
                "/apf/policy_action" => {
                    let a: Action = serde_json::from_slice(&m.data).with_context(|| {
                        format!(
                            "{} (recorded before policy actions named their inputs? apf replay \
                             needs a recording of this version)",
                            what()
                        )
                    })?;
                    let last = last_action_ns.entry(a.policy_id).or_default();
                    if a.header.publish_time_ns < *last {
                        bail!(
                            "{}: message {} ({}), header.publish_time_ns: {} is before the \
                             previous action of policy {:#010x} ({}): time goes back (files out \
                             of order, or a corrupt file)",
                            file.display(),
                            index + 1,
                            m.channel.topic,
                            a.header.publish_time_ns,
                            a.policy_id,
                            *last
                        );
                    }
                    *last = a.header.publish_time_ns;
                    rec.actions.push(a);
                }
                _ => {}
            }
        }
    }
    rec.actions.sort_by_key(|a| a.header.publish_time_ns);
    Ok(rec)
}

// --- The result ------------------------------------------------------------------------------

/// One recorded action the replay did not reproduce.
#[derive(Debug, Clone, Serialize)]
pub struct Mismatch {
    /// Index of the action among the replayed policy's recorded actions.
    pub tick: usize,
    /// Seconds after the first replayed action.
    pub t_s: f64,
    /// The joint that differs most.
    pub joint: String,
    /// Replayed target, rad.
    pub replayed_rad: f32,
    /// Recorded target, rad.
    pub recorded_rad: f32,
    /// Whether the recorded and the replayed action were valid.
    pub valid: [bool; 2],
}

/// Per joint: the candidate's targets against the recorded ones.
#[derive(Debug, Clone, Serialize)]
pub struct JointDifference {
    /// Joint name.
    pub joint: String,
    /// RMS of (candidate − recorded) target, rad.
    pub rms_rad: f64,
    /// Largest |candidate − recorded|, rad.
    pub max_rad: f64,
    /// When the largest was, s after the first replayed action.
    pub max_at_s: f64,
    /// Candidate targets outside the profile's joint limits.
    pub outside_limits: u64,
    /// Candidate PD torques beyond the profile's torque limit.
    pub saturated: u64,
}

/// What `apf replay` found.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    /// The recordings.
    pub files: Vec<String>,
    /// The recorded policy whose ticks were replayed.
    pub recorded_policy_id: u32,
    /// The policy run on them.
    pub policy: String,
    /// Its id.
    pub policy_id: u32,
    /// Its engine.
    pub backend: String,
    /// `reproduce` (the recorded policy) or `candidate`.
    pub mode: String,
    /// Recorded actions of the replayed policy.
    pub recorded_actions: usize,
    /// Actions replayed.
    pub replayed: usize,
    /// Actions skipped: their input is not in the recording, or their episode began before
    /// it (or at a skipped one).
    pub skipped: usize,
    /// Episodes replayed.
    pub episodes: usize,
    /// The file ended in the middle of a record (a run that was killed).
    pub truncated: bool,
    /// Reproduce: the largest target difference, rad.
    pub max_difference_rad: f64,
    /// Reproduce: the actions that did not come out as recorded (the first 20).
    pub mismatches: Vec<Mismatch>,
    /// Reproduce: how many did not.
    pub mismatch_count: usize,
    /// Candidate: per joint.
    pub joints: Vec<JointDifference>,
    /// Candidate: actions that were not valid (NaN, beyond the clip).
    pub invalid: u64,
    /// Candidate: the limits it was judged by.
    pub limits: Option<Limits>,
    /// Candidate: its contract against the robot profile (`None`: it matches; else the
    /// refusal, which fails the verdict).
    pub contract_refusal: Option<String>,
    /// Passed: reproduced every action, or a candidate within its limits.
    pub passed: bool,
    /// One line saying so.
    pub verdict: String,
    /// Per replayed tick: (s after the first, recorded targets, replayed targets), for the page.
    #[serde(skip)]
    pub series: Vec<(f64, [f32; JOINT_COUNT], [f32; JOINT_COUNT])>,
    /// The joint names, in order.
    #[serde(skip)]
    pub joint_names: Vec<String>,
}

/// The run folder of a recording: `<run_dir>/log/x.mcap`.
fn run_dir_of(file: &Path) -> Option<PathBuf> {
    let dir = file.canonicalize().ok()?.parent()?.parent()?.to_path_buf();
    dir.join("manifest.toml").is_file().then_some(dir)
}

/// The recorded run's manifest, if the recording sits in a run folder.
fn run_manifest(
    file: &Path,
) -> Option<(crate::manifest::Manifest, crate::manifest::Origin, PathBuf)> {
    let run_dir = run_dir_of(file)?;
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("run.json")).ok()?).ok()?;
    let origin_name = info["manifest_origin"].as_str().unwrap_or("");
    let (m, origin) =
        crate::manifest::Manifest::load_copy(&run_dir.join("manifest.toml"), origin_name).ok()?;
    Some((m, origin, run_dir))
}

/// The policy config to replay: `--policy`, else the recorded run's.
fn policy_path(
    args: &ReplayArgs,
    run: Option<&(crate::manifest::Manifest, crate::manifest::Origin, PathBuf)>,
) -> anyhow::Result<PathBuf> {
    Ok(match (&args.policy, run) {
        (Some(p), _) => p.clone(),
        (None, Some((m, origin, run_dir))) => m
            .policy_config(run_dir, origin)
            .context("the recorded run's manifest has no apf:inference --config: give --policy")?,
        (None, None) => bail!(
            "{} is not in a run folder of `apf up` (<run_dir>/log/): give --policy",
            args.files[0].display()
        ),
    })
}

/// The recorded policy whose ticks are replayed: `--recorded`, else the one with the most
/// non-shadow actions.
fn recorded_policy(args: &ReplayArgs, rec: &Recording) -> anyhow::Result<u32> {
    if let Some(id) = args.recorded {
        return Ok(id);
    }
    let mut counts: HashMap<u32, usize> = HashMap::new();
    for a in &rec.actions {
        if a.flags & shm_types::action_flags::SHADOW == 0 {
            *counts.entry(a.policy_id).or_default() += 1;
        }
    }
    counts
        .into_iter()
        .max_by_key(|(id, n)| (*n, *id))
        .map(|(id, _)| id)
        .context("the recording holds no policy action")
}

/// An empty report of replaying `policy` on `recorded_actions` actions of `recorded_id`.
fn empty_report(
    args: &ReplayArgs,
    policy: &Policy,
    (recorded_id, recorded_actions): (u32, usize),
    truncated: bool,
    joint_names: Vec<String>,
) -> ReplayReport {
    let reproduce = policy.id() == recorded_id;
    ReplayReport {
        files: args.files.iter().map(|f| f.display().to_string()).collect(),
        recorded_policy_id: recorded_id,
        policy: policy.config().config.policy.name.clone(),
        policy_id: policy.id(),
        backend: policy.backend().to_string(),
        mode: if reproduce { "reproduce" } else { "candidate" }.into(),
        recorded_actions,
        replayed: 0,
        skipped: 0,
        episodes: 0,
        truncated,
        max_difference_rad: 0.0,
        mismatches: Vec::new(),
        mismatch_count: 0,
        joints: Vec::new(),
        invalid: 0,
        limits: None,
        contract_refusal: None,
        passed: false,
        verdict: String::new(),
        series: Vec::new(),
        joint_names,
    }
}

/// The sensor frame an action was computed from, if its IMU and joint samples are in the
/// recording.
fn frame_of(rec: &Recording, a: &Action) -> Option<SensorFrame> {
    let i = rec.imu_by_seq.find(a.imu_seq, a.obs_built_ns)?;
    let j = rec.joints_by_seq.find(a.joint_seq, a.obs_built_ns)?;
    let (imu, js) = (&rec.imu[i], &rec.joints[j]);
    let mut frame = SensorFrame {
        quat_wxyz: imu.quat_wxyz,
        gyro_rad_s: imu.gyro_rad_s,
        command: a.command,
        ..Default::default()
    };
    for (k, s) in js.joints.iter().enumerate() {
        frame.q_rad[k] = s.q_rad;
        frame.dq_rad_s[k] = s.dq_rad_s;
    }
    Some(frame)
}

/// Reproduce: compares a replayed action with the recorded one and counts a mismatch.
fn compare_reproduced(
    report: &mut ReplayReport,
    (tick, t_s): (usize, f64),
    a: &Action,
    out: &inference::ActionOutput,
    tolerance_rad: f64,
) {
    let (k, d) = (0..JOINT_COUNT)
        .map(|k| {
            let d = f64::from(out.q_target_rad[k]) - f64::from(a.q_target_rad[k]);
            (k, if d.is_nan() { f64::INFINITY } else { d.abs() })
        })
        .fold((0, 0.0), |best, x| if x.1 > best.1 { x } else { best });
    let both_nan = out.q_target_rad[k].is_nan() && a.q_target_rad[k].is_nan();
    let d = if both_nan { 0.0 } else { d };
    report.max_difference_rad = report.max_difference_rad.max(d);
    if d > tolerance_rad || out.is_valid() != a.valid {
        report.mismatch_count += 1;
        if report.mismatches.len() < 20 {
            report.mismatches.push(Mismatch {
                tick,
                t_s,
                joint: report.joint_names[k].clone(),
                replayed_rad: out.q_target_rad[k],
                recorded_rad: a.q_target_rad[k],
                valid: [a.valid, out.is_valid()],
            });
        }
    }
}

/// Candidate: per joint, its squared differences from the recorded targets, its largest
/// difference (and when), its targets outside the joint limits and its saturated torques.
#[derive(Default)]
struct CandidateTally {
    /// Sum of squared differences, rad².
    sq: [f64; JOINT_COUNT],
    /// (largest |difference|, rad; when, s).
    max: [(f64, f64); JOINT_COUNT],
    /// Targets outside the joint limits.
    outside: [u64; JOINT_COUNT],
    /// PD torques beyond the torque limits.
    saturated: [u64; JOINT_COUNT],
}

impl CandidateTally {
    /// Adds one replayed action at `t_s`, against the recorded one, the frame and the profile.
    fn add(
        &mut self,
        t_s: f64,
        a: &Action,
        (out, frame): (&inference::ActionOutput, &SensorFrame),
        p: &robots::RobotProfile,
    ) {
        for k in 0..JOINT_COUNT {
            let (q_c, q_r) = (out.q_target_rad[k], a.q_target_rad[k]);
            let d = f64::from(q_c) - f64::from(q_r);
            let d = if d.is_finite() { d } else { f64::INFINITY };
            self.sq[k] += d * d;
            if d.abs() > self.max[k].0 {
                self.max[k] = (d.abs(), t_s);
            }
            let lim = p.limits[k];
            if !(q_c >= lim.q_min_rad && q_c <= lim.q_max_rad) {
                self.outside[k] += 1;
            }
            let (q, dq) = (frame.q_rad[k], frame.dq_rad_s[k]);
            let tau = p.kp[k] * (q_c - q) - p.kd[k] * dq;
            // A NaN torque counts as beyond the limit.
            if tau.is_nan() || tau.abs() > lim.torque_nm {
                self.saturated[k] += 1;
            }
        }
    }
}

/// Reproduce: the verdict on the replayed actions.
fn reproduce_verdict(report: &mut ReplayReport, tolerance_rad: f64) {
    report.passed = report.mismatch_count == 0 && report.replayed > 0;
    report.verdict = if report.replayed == 0 {
        "FAILED: no action could be replayed (are the inputs in the recording?)".into()
    } else if report.passed {
        format!(
            "REPRODUCED: {} of {} recorded actions, max difference {:.2e} rad (tolerance \
             {:.0e}), {} skipped",
            report.replayed,
            report.recorded_actions,
            report.max_difference_rad,
            tolerance_rad,
            report.skipped
        )
    } else {
        format!(
            "NOT REPRODUCED: {} of {} replayed actions differ by more than {:.0e} rad or in \
             validity (max {:.2e} rad): the observation path is not deterministic or the \
             recording is incomplete",
            report.mismatch_count, report.replayed, tolerance_rad, report.max_difference_rad
        )
    };
}

/// Candidate: the per-joint table, the contract check and the verdict against the limits.
fn candidate_verdict(
    report: &mut ReplayReport,
    args: &ReplayArgs,
    tally: &CandidateTally,
    policy: &Policy,
    p: &robots::RobotProfile,
) {
    let n = report.replayed.max(1) as f64;
    report.joints = (0..JOINT_COUNT)
        .map(|k| JointDifference {
            joint: report.joint_names[k].clone(),
            rms_rad: (tally.sq[k] / n).sqrt(),
            max_rad: tally.max[k].0,
            max_at_s: tally.max[k].1,
            outside_limits: tally.outside[k],
            saturated: tally.saturated[k],
        })
        .collect();
    let limits = Limits {
        max_outside_limits: args.max_outside_limits,
        max_saturated: args.max_saturated,
    };
    report.limits = Some(limits);
    let total = n * JOINT_COUNT as f64;
    let out_share = tally.outside.iter().sum::<u64>() as f64 / total;
    let sat_share = tally.saturated.iter().sum::<u64>() as f64 / total;
    let mut why = Vec::new();
    let contract = robots::check(&policy.config().config.contract(), p);
    if !contract.passed() {
        report.contract_refusal = Some(contract.refusal());
        why.push(contract.refusal());
    }
    if report.replayed == 0 {
        why.push("no action could be replayed".to_string());
    }
    if report.invalid > 0 {
        why.push(format!(
            "{} invalid actions (NaN or beyond the clip)",
            report.invalid
        ));
    }
    if out_share > limits.max_outside_limits {
        why.push(format!(
            "{:.1} % of its targets outside the joint limits (limit {:.1} %)",
            100.0 * out_share,
            100.0 * limits.max_outside_limits
        ));
    }
    if sat_share > limits.max_saturated {
        why.push(format!(
            "{:.1} % of its PD torques beyond the torque limits (limit {:.1} %)",
            100.0 * sat_share,
            100.0 * limits.max_saturated
        ));
    }
    report.passed = why.is_empty();
    let worst = report
        .joints
        .iter()
        .max_by(|a, b| a.rms_rad.total_cmp(&b.rms_rad))
        .map(|j| format!("{} (RMS {:.4} rad)", j.joint, j.rms_rad))
        .unwrap_or_default();
    report.verdict = if report.passed {
        format!(
            "PASS: {} ticks replayed, no invalid action, {:.1} % of targets outside the \
             joint limits, {:.1} % of torques saturated; it differs most on {worst}",
            report.replayed,
            100.0 * out_share,
            100.0 * sat_share
        )
    } else {
        format!("FAIL: {}", why.join("; "))
    };
}

/// Runs the replay.
pub fn replay(args: &ReplayArgs) -> anyhow::Result<ReplayReport> {
    let rec = read(&args.files, args.caps)?;
    let run = run_manifest(&args.files[0]);
    let policy_path = policy_path(args, run.as_ref())?;
    let profile = match (&args.profile, &run) {
        (Some(p), _) => Some(robots::RobotProfile::load(p)?),
        (None, Some((m, _, _))) => m.profile.clone(),
        (None, None) => None,
    };
    // On the robot's profile as inference ran it: a clamp without its own limit takes the
    // profile's.
    let mut policy = Policy::load_for_robot(&policy_path, profile.as_ref(), args.backend)
        .with_context(|| format!("loading policy {}", policy_path.display()))?;
    let recorded_id = recorded_policy(args, &rec)?;
    let actions: Vec<&Action> = rec
        .actions
        .iter()
        .filter(|a| a.policy_id == recorded_id)
        .collect();
    anyhow::ensure!(
        !actions.is_empty(),
        "the recording holds no action of policy {recorded_id:#010x}"
    );
    let reproduce = policy.id() == recorded_id;
    if !reproduce && profile.is_none() {
        bail!("a candidate is judged against the robot's limits: give --profile");
    }
    let t0 = actions[0].header.publish_time_ns;
    let names: Vec<String> = match &profile {
        Some(p) => p.joints.to_vec(),
        None => robots::agile_pf_joint_names()
            .iter()
            .map(|s| s.to_string())
            .collect(),
    };

    let mut report = empty_report(
        args,
        &policy,
        (recorded_id, actions.len()),
        rec.truncated,
        names,
    );
    let mut tally = CandidateTally::default();
    let mut in_episode = false;
    for (tick, a) in actions.iter().enumerate() {
        if a.episode_step == 0 {
            policy.reset();
            in_episode = true;
            report.episodes += 1;
        }
        let frame = if in_episode { frame_of(&rec, a) } else { None };
        let Some(frame) = frame else {
            // The rest of this episode cannot be replayed: the policy's memory lacks a step.
            in_episode = false;
            report.skipped += 1;
            continue;
        };
        let out = policy.step(&frame);
        report.replayed += 1;
        let t_s = a.header.publish_time_ns.saturating_sub(t0) as f64 / 1e9;
        report.series.push((t_s, a.q_target_rad, out.q_target_rad));
        if reproduce {
            compare_reproduced(&mut report, (tick, t_s), a, &out, args.tolerance_rad);
        } else {
            let p = profile.as_ref().expect("checked above");
            if !out.is_valid() {
                report.invalid += 1;
            }
            tally.add(t_s, a, (&out, &frame), p);
        }
    }
    if reproduce {
        reproduce_verdict(&mut report, args.tolerance_rad);
    } else {
        let p = profile.as_ref().expect("checked above");
        candidate_verdict(&mut report, args, &tally, &policy, p);
    }
    Ok(report)
}

/// Prints the report as a table.
pub fn print(r: &ReplayReport) {
    println!(
        "replay of {} recorded actions of policy {:#010x} with '{}' ({:#010x}, {}), {}: {} \
         replayed in {} episode(s), {} skipped{}",
        r.recorded_actions,
        r.recorded_policy_id,
        r.policy,
        r.policy_id,
        r.backend,
        r.mode,
        r.replayed,
        r.episodes,
        r.skipped,
        if r.truncated {
            " (a recording ends mid-record)"
        } else {
            ""
        }
    );
    for m in &r.mismatches {
        println!(
            "  tick {} at {:.3} s: {} replayed {} rad, recorded {} rad (valid recorded/replayed \
             {:?})",
            m.tick, m.t_s, m.joint, m.replayed_rad, m.recorded_rad, m.valid
        );
    }
    if !r.joints.is_empty() {
        println!(
            "  {:<14} {:>10} {:>10} {:>9} {:>9} {:>9}",
            "joint", "RMS rad", "max rad", "at s", "outside", "saturated"
        );
        for j in &r.joints {
            println!(
                "  {:<14} {:>10.4} {:>10.4} {:>9.2} {:>9} {:>9}",
                j.joint, j.rms_rad, j.max_rad, j.max_at_s, j.outside_limits, j.saturated
            );
        }
    }
    println!("{}", r.verdict);
}

/// Each joint's recorded and replayed targets over the run, one panel per joint (SVG).
fn plot(r: &ReplayReport) -> anyhow::Result<String> {
    use plotters::prelude::*;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (1100, 900)).into_drawing_area();
        root.fill(&WHITE)?;
        let t_max = r.series.last().map_or(1.0, |s| s.0).max(1e-3);
        for (k, panel) in root.split_evenly((3, 2)).iter().enumerate() {
            let finite = |v: f32| v.is_finite().then_some(f64::from(v));
            let values = r
                .series
                .iter()
                .flat_map(|(_, a, b)| [finite(a[k]), finite(b[k])])
                .flatten();
            let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                (lo.min(v), hi.max(v))
            });
            let (lo, hi) = if lo.is_finite() {
                (lo, hi)
            } else {
                (-1.0, 1.0)
            };
            let pad = 0.1 * (hi - lo).max(0.01);
            let name = r.joint_names.get(k).map_or("", String::as_str);
            let mut chart = ChartBuilder::on(panel)
                .caption(format!("{name} target, rad"), ("sans-serif", 16))
                .margin(10)
                .x_label_area_size(30)
                .y_label_area_size(56)
                .build_cartesian_2d(0.0..t_max, (lo - pad)..(hi + pad))?;
            chart.configure_mesh().x_desc("s").draw()?;
            // Side 0: recorded, 1: replayed.
            let line = |side: usize| {
                r.series
                    .iter()
                    .filter_map(|s| {
                        let v = if side == 0 { s.1[k] } else { s.2[k] };
                        finite(v).map(|v| (s.0, v))
                    })
                    .collect::<Vec<_>>()
            };
            chart
                .draw_series(LineSeries::new(line(0), BLUE.stroke_width(2)))?
                .label("recorded")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
            chart
                .draw_series(LineSeries::new(line(1), RED.stroke_width(1)))?
                .label(if r.mode == "reproduce" {
                    "replayed"
                } else {
                    "candidate"
                })
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()?;
        }
        root.present()?;
    }
    Ok(svg)
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// The page: verdict, the figures, the plot.
pub fn html(r: &ReplayReport) -> anyhow::Result<String> {
    let mut page = String::from(
        "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>apf replay</title>\n\
         <style>body{font-family:sans-serif;margin:2em}td,th{padding:2px 10px;text-align:right}\
         th:first-child,td:first-child{text-align:left}</style></head><body>\n",
    );
    page.push_str(&format!(
        "<h1>apf replay: {}</h1>\n<p><b>{}</b></p>\n<p>{} recorded actions of policy \
         {:#010x}; run with '{}' ({:#010x}, {}), {} replayed in {} episode(s), {} skipped. \
         Recordings: {}.</p>\n",
        escape(&r.mode),
        escape(&r.verdict),
        r.recorded_actions,
        r.recorded_policy_id,
        escape(&r.policy),
        r.policy_id,
        escape(&r.backend),
        r.replayed,
        r.episodes,
        r.skipped,
        escape(&r.files.join(", "))
    ));
    if !r.joints.is_empty() {
        page.push_str(
            "<table><tr><th>joint</th><th>RMS rad</th><th>max rad</th><th>at s</th>\
             <th>outside limits</th><th>saturated</th></tr>\n",
        );
        for j in &r.joints {
            page.push_str(&format!(
                "<tr><td>{}</td><td>{:.4}</td><td>{:.4}</td><td>{:.2}</td><td>{}</td><td>{}</td></tr>\n",
                escape(&j.joint),
                j.rms_rad,
                j.max_rad,
                j.max_at_s,
                j.outside_limits,
                j.saturated
            ));
        }
        page.push_str("</table>\n");
    }
    if r.mode == "reproduce" {
        page.push_str(&format!(
            "<p>Largest difference {:.3e} rad; {} action(s) not reproduced.</p>\n",
            r.max_difference_rad, r.mismatch_count
        ));
    }
    page.push_str(&plot(r)?);
    page.push_str("\n</body></html>\n");
    Ok(page)
}

/// `apf replay`: the report printed (and written with `--json`, `--html`); `false` when it
/// did not pass.
pub fn run(args: &ReplayArgs) -> anyhow::Result<bool> {
    let r = replay(args)?;
    print(&r);
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&r)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    if let Some(path) = &args.html {
        std::fs::write(path, html(&r)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(r.passed)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An MCAP file of policy actions of policy 7 published at `times_ns`.
    fn recording(path: &Path, times_ns: &[u64]) {
        let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
        let mut w = mcap::Writer::new(file).unwrap();
        let channel = w
            .add_channel(0, "/apf/policy_action", "json", &Default::default())
            .unwrap();
        for (k, &t) in times_ns.iter().enumerate() {
            let (zeros, command) = ([0.0f32; JOINT_COUNT], [0.0f32; 3]);
            let a = serde_json::json!({
                "header": {"seq": k, "publish_time_ns": t},
                "q_target_rad": zeros, "policy_id": 7, "flags": 1, "valid": true,
                "obs_built_ns": t, "imu_seq": k, "joint_seq": k, "command": command,
                "episode_step": k,
            });
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence: k as u32,
                log_time: t,
                publish_time: t,
            };
            w.write_to_known_channel(&header, a.to_string().as_bytes())
                .unwrap();
        }
        w.finish().unwrap();
    }

    #[test]
    fn recordings_beyond_their_caps_or_going_back_in_time_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("good.mcap");
        recording(&good, &[1_000, 2_000, 3_000]);
        let caps = ReplayCaps::default();
        assert_eq!(
            read(std::slice::from_ref(&good), caps)
                .unwrap()
                .actions
                .len(),
            3
        );

        let len = std::fs::metadata(&good).unwrap().len();
        let small = ReplayCaps {
            max_file_bytes: len - 1,
            ..caps
        };
        let e = format!(
            "{:#}",
            read(std::slice::from_ref(&good), small).err().unwrap()
        );
        assert!(
            e.contains("good.mcap") && e.contains(&format!("{}-byte cap", len - 1)),
            "{e}"
        );
        let few = ReplayCaps {
            max_messages: 2,
            ..caps
        };
        let e = format!(
            "{:#}",
            read(std::slice::from_ref(&good), few).err().unwrap()
        );
        assert!(
            e.contains("good.mcap: message 3") && e.contains("--max-messages"),
            "{e}"
        );

        let back = dir.path().join("back.mcap");
        recording(&back, &[1_000, 3_000, 2_000]);
        let e = format!("{:#}", read(&[back], caps).err().unwrap());
        assert!(
            e.contains("back.mcap: message 3") && e.contains("header.publish_time_ns: 2000"),
            "{e}"
        );
        // Files given out of order go back in time too.
        let later = dir.path().join("later.mcap");
        recording(&later, &[5_000]);
        let e = format!("{:#}", read(&[later, good], caps).err().unwrap());
        assert!(e.contains("good.mcap: message 1"), "{e}");
    }
}
