//! The inference process: subscribe, build, infer, publish, at the policy rate.
//!
//! The loop runs on `CLOCK_MONOTONIC`, the epoch of control's 500 Hz ticks, by a
//! [`crate::schedule::Schedule`]: fixed deadlines `k·period + phase_offset`, or aligned to the
//! control tick that will apply the action (optionally started by the arrival of the IMU
//! sample or joint state it needs). Each step reads the newest IMU, joint state, joystick and
//! control status, and publishes one [`shm_types::PolicyAction`] stamped with the newest sensor
//! sample time: [`crate::step::StepStage`], a stage of the `rt` harness. Latency snapshots and
//! heartbeats go out from a helper thread about every 100 ms (`stats.rs`).

use crate::backend::BackendKind;
use crate::policy::{Policy, StepCounters};
use crate::schedule::{Schedule, Scheduler};
use crate::select::{BackendChoice, BackendRequest};
use crate::step::{Inputs, Limits, Recorders, Shared, StepStage};
use anyhow::Context as _;
use rt::budget::{Budget, Verdict, all_ok, gate};
use rt::clock::MonotonicClock;
use rt::latency::{LatencyAggregator, snapshot_of};
use rt::stage::Driver;
use rt::thread::RtSetup;
use shm_types::{
    Bus, Message as _, PolicyAction, PolicyContract, PublisherId, fixed_str, monotonic_ns,
};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// The inference budget from the paper: LibTorch on the RDKX5 took 12 ms per inference.
pub const INFERENCE_BUDGET_NS: u64 = 12_000_000;
/// Percentile the inference budget is judged at.
pub const INFERENCE_BUDGET_PERCENTILE: f64 = 99.9;

pub use crate::protocol::{
    CONTRACT_EVERY_NS, ShadowRole, heartbeat_state, joystick_command, stages,
};

/// How to run the service.
#[derive(Debug, Clone)]
pub struct ServiceOptions {
    /// Policy config.
    pub config: PathBuf,
    /// Robot profile the policy's contract is checked against at start (refused: no start);
    /// its inference budget replaces [`INFERENCE_BUDGET_NS`].
    pub profile: Option<PathBuf>,
    /// Engine: chosen per policy, or forced ([`crate::select`]).
    pub backend: BackendRequest,
    /// Instance number (two during a hot-swap).
    pub instance: u16,
    /// Start as a hot-swap candidate: mark actions SHADOW (computed, not for control to apply)
    /// until control reports this policy active, i.e. until a swap promoted it (see
    /// [`ShadowRole`]).
    pub shadow: bool,
    /// Pin the loop thread to this CPU.
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority of the loop thread.
    pub priority: Option<u8>,
    /// When the loop steps.
    pub timing: crate::schedule::Timing,
    /// IMU or joint state older than this at a tick is stale: no action is published.
    pub max_sensor_age_ns: u64,
    /// A joystick sample (or control status) older than this is ignored (zero command).
    pub command_timeout_ns: u64,
    /// Stop after this long (None: until SIGINT/SIGTERM).
    pub duration: Option<Duration>,
}

impl ServiceOptions {
    /// Defaults for `config`: the engine chosen per policy, instance 0, the default schedule,
    /// 50 ms sensor age limit, 500 ms command timeout.
    pub fn new(config: PathBuf) -> ServiceOptions {
        ServiceOptions {
            config,
            profile: None,
            backend: BackendRequest::Auto,
            instance: 0,
            shadow: false,
            cpu: None,
            priority: None,
            timing: crate::schedule::Timing::default(),
            max_sensor_age_ns: 50_000_000,
            command_timeout_ns: 500_000_000,
            duration: None,
        }
    }
}

/// What a run did, and the budget verdicts.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunReport {
    /// Policy name.
    pub policy: String,
    /// Policy id.
    pub policy_id: u32,
    /// Engine.
    pub backend: BackendKind,
    /// Why that engine (and the MLP engine's check, when one ran).
    pub backend_choice: BackendChoice,
    /// Loop ticks.
    pub ticks: u64,
    /// Deadlines missed (the loop was late by whole periods; aligned schedules: targets
    /// skipped).
    pub overruns: u64,
    /// The schedule and what it counted (late steps, triggered starts).
    pub schedule: crate::schedule::Timing,
    /// The scheduler's counters.
    pub schedule_counters: crate::schedule::Counters,
    /// The lead an aligned schedule ended with, ns.
    pub lead_ns: u64,
    /// Ticks without an action because IMU or joint state was missing or stale.
    pub stale_ticks: u64,
    /// Actions published (valid or not).
    pub published: u64,
    /// Publish failures.
    pub publish_errors: u64,
    /// What the policy steps produced.
    pub steps: StepCounters,
    /// Latency per stage (ns percentiles over the whole run).
    pub stages: Vec<StageSummary>,
    /// Budget verdicts.
    pub budgets: Vec<Verdict>,
    /// Every budget passed.
    pub passed: bool,
}

/// Percentiles of one stage.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StageSummary {
    /// Stage name.
    pub stage: String,
    /// Its percentiles.
    #[serde(flatten)]
    pub stats: rt::latency::StageStats,
}

/// The budgets this service is judged by: the profile's inference budget at p99, or without a
/// profile the paper's ([`INFERENCE_BUDGET_NS`] at [`INFERENCE_BUDGET_PERCENTILE`]).
pub fn budgets(profile: Option<&robots::RobotProfile>) -> Vec<Budget> {
    match profile {
        Some(p) => rt::budget::of_profile(p)
            .into_iter()
            .filter(|b| b.stage == stages::INFERENCE)
            .collect(),
        None => vec![Budget::new(
            stages::INFERENCE,
            INFERENCE_BUDGET_PERCENTILE,
            INFERENCE_BUDGET_NS,
        )],
    }
}

/// A policy's contract refused by a robot profile: start-up stops with this (the message
/// names every refused key with both values).
#[derive(Debug, Clone, thiserror::Error)]
#[error("policy '{policy}': {refusal}")]
pub struct ContractRefused {
    /// The policy's name.
    pub policy: String,
    /// [`robots::ContractCheck::refusal`].
    pub refusal: String,
}

/// Checks a policy's contract against a robot profile: every allowed difference is logged as
/// a warning; any other difference is a [`ContractRefused`] error.
pub fn check_contract(
    config: &crate::config::PolicyConfig,
    profile: &robots::RobotProfile,
) -> Result<robots::ContractCheck, ContractRefused> {
    let verdict = robots::check(&config.contract(), profile);
    for d in verdict.allowed() {
        tracing::warn!(
            "policy '{}' differs from robot profile '{}' on purpose: {d}",
            config.policy.name,
            profile.name
        );
    }
    if verdict.passed() {
        Ok(verdict)
    } else {
        Err(ContractRefused {
            policy: config.policy.name.clone(),
            refusal: verdict.refusal(),
        })
    }
}

/// Loads the robot profile and the policy config, checks the contract, and loads the policy on
/// the engine `request` asks for (chosen per policy for [`BackendRequest::Auto`]), logging the
/// choice and why.
pub fn load_policy(
    config: &std::path::Path,
    profile: Option<&std::path::Path>,
    request: BackendRequest,
) -> anyhow::Result<(Policy, Option<robots::RobotProfile>, BackendChoice)> {
    let profile = profile.map(robots::RobotProfile::load).transpose()?;
    let loaded = crate::config::PolicyConfig::load(config)
        .and_then(|l| l.for_robot(profile.as_ref()))
        .map_err(crate::policy::PolicyLoadError::from)
        .with_context(|| format!("loading policy {}", config.display()))?;
    if let Some(p) = &profile {
        check_contract(&loaded.config, p)?;
        tracing::info!(
            "policy '{}' matches robot profile '{}' ({})",
            loaded.config.policy.name,
            p.name,
            p.origin()
        );
    }
    let (policy, choice) = crate::select::choose(&loaded, request, profile.as_ref())
        .with_context(|| format!("loading policy {}", config.display()))?;
    match choice.reason {
        crate::select::ChoiceReason::MlpDiffers => tracing::warn!("{}", choice.line()),
        _ => tracing::info!("{}", choice.line()),
    }
    Ok((policy, profile, choice))
}

/// Runs the service until `stop` is set (SIGINT/SIGTERM) or the duration passes: the policy
/// loop ([`StepStage`]) on the calling thread under the `--cpu` / `--priority` set-up, driven
/// free-running (its [`Scheduler`] paces it), the statistics thread a helper beside it.
pub fn run(opts: &ServiceOptions, stop: Arc<AtomicBool>) -> anyhow::Result<RunReport> {
    let (policy, profile, backend_choice) =
        load_policy(&opts.config, opts.profile.as_deref(), opts.backend)?;
    let node = format!("inference-{}", opts.instance);
    let bus = Bus::from_env(&node).with_context(|| format!("opening the bus as '{node}'"))?;
    let mut trust = Trust::from_env()?;
    let inputs = subscribe(&bus, trust.peers())?;
    let publisher_id = PublisherId::INFERENCE.instance(opts.instance);
    let action_pub = bus
        .policy_action()
        .and_then(|s| s.publisher(publisher_id))
        .context("creating the policy action publisher")?;
    // The contract, published off the loop by the statistics thread: control follows no
    // policy whose contract it has not checked.
    let contract_msg = contract_message(&policy, &backend_choice, opts.timing.schedule);

    let mut agg = LatencyAggregator::new();
    let recorders = Recorders::new(&mut agg);
    let shared = Arc::new(Shared::default());
    shared
        .state
        .store(heartbeat_state::WAITING_FOR_INPUTS, Ordering::Relaxed);
    log_start(&policy, opts);
    let real_time = rt::node::RealTime::enter(&RtSetup::loop_thread(opts.cpu, opts.priority));
    // Helpers told or spawned after this thread pinned itself know to keep off its core.
    trust.loop_pinned();
    let stats = crate::stats::spawn(
        agg,
        format!("inference-{}-stats", opts.instance),
        publisher_id,
        contract_msg,
        shared.clone(),
        stop.clone(),
    )
    .context("starting the statistics thread")?;

    let sched = Scheduler::new(MonotonicClock, opts.timing, policy.period_ns());
    let limits = Limits {
        max_sensor_age_ns: opts.max_sensor_age_ns,
        command_timeout_ns: opts.command_timeout_ns,
        end_ns: opts
            .duration
            .map(|d| monotonic_ns().saturating_add(d.as_nanos() as u64)),
    };
    let mut stage = StepStage::new(
        policy,
        sched,
        inputs,
        action_pub,
        recorders,
        shared,
        limits,
        opts.shadow,
    );
    stage.signal_arrivals(bus.arrival_notifier(PolicyAction::TOPIC)?);
    let ran = Driver::free_running(MonotonicClock).run(&mut stage, &stop);
    // Teardown at normal priority (an early return leaves it the same way).
    drop(real_time);

    stop.store(true, Ordering::Relaxed);
    let agg = stats
        .join()
        .map_err(|_| anyhow::anyhow!("the statistics thread panicked"))?;
    ran?;
    report(&stage, agg, profile.as_ref(), backend_choice)
}

/// The run folder's trust table ([`shm_types::trust`]): observations are built only from the
/// set's processes, a stray publisher of IMU or joint samples must not steer the policy. The
/// watch's thread reads the folder at normal priority before the loop thread is pinned and
/// keeps the table up to date for the whole run; once told the loop thread pinned itself
/// ([`Trust::loop_pinned`]) it moves off that core ([`rt::thread::become_helper`]).
#[derive(Debug)]
struct Trust {
    // Fields drop in order: the sender first, so that the watch's thread, which may still
    // wait on it, can end when the watch is dropped.
    pinned: Option<std::sync::mpsc::Sender<()>>,
    watch: Option<shm_types::PeerWatch>,
}

impl Trust {
    /// From the run folder in `APF_RUN_DIR`; without one every publisher is believed (with a
    /// warning).
    fn from_env() -> anyhow::Result<Trust> {
        let (pinned, wait) = std::sync::mpsc::channel::<()>();
        let watch = shm_types::PeerWatch::from_env_with(move || {
            // Returns when the loop thread was pinned, or set-up ended without it.
            let _ = wait.recv();
            rt::thread::become_helper();
        })
        .context("reading the run folder's registry")?;
        if watch.is_none() {
            tracing::warn!(
                "no run folder ({} unset): every publisher of the bus is believed",
                shm_types::trust::RUN_DIR_ENV
            );
        }
        Ok(Trust {
            pinned: Some(pinned),
            watch,
        })
    }

    /// The table for `Subscriber::trusting` (`None`: believe everyone).
    fn peers(&self) -> Option<Arc<shm_types::Peers>> {
        self.watch.as_ref().map(shm_types::PeerWatch::peers)
    }

    /// The loop thread has pinned itself: the watch's thread moves off its core.
    fn loop_pinned(&mut self) {
        self.pinned.take();
    }
}

/// The step's four subscriptions, believing only `peers` (`None`: everyone).
fn subscribe(bus: &Bus, peers: Option<Arc<shm_types::Peers>>) -> anyhow::Result<Inputs> {
    let imu_sub = bus
        .imu()
        .and_then(|s| s.subscriber(1))
        .context("subscribing to IMU samples")?
        .trusting(peers.clone());
    let joint_sub = bus
        .joint_state()
        .and_then(|s| s.subscriber(1))
        .context("subscribing to joint state")?
        .trusting(peers.clone());
    let joy_sub = bus
        .joystick()
        .and_then(|s| s.subscriber(1))
        .context("subscribing to the joystick")?
        .trusting(peers.clone());
    let status_sub = bus
        .control_status()
        .and_then(|s| s.subscriber(1))
        .context("subscribing to control status")?
        .trusting(peers);
    Ok(Inputs::new(imu_sub, joint_sub, joy_sub, status_sub))
}

/// The policy contract as published: the config's, with the policy's id, the engine chosen
/// and the schedule.
fn contract_message(
    policy: &Policy,
    backend_choice: &BackendChoice,
    schedule: Schedule,
) -> PolicyContract {
    let contract = policy.config().config.contract();
    let mut msg = contract.to_wire();
    msg.policy_id = policy.id();
    msg.digest = contract.digest();
    backend_choice.write_wire(&mut msg);
    msg.schedule = fixed_str(&schedule_name(schedule));
    msg
}

fn log_start(policy: &Policy, opts: &ServiceOptions) {
    tracing::info!(
        policy = %policy.config().config.policy.name,
        policy_id = format_args!("{:#010x}", policy.id()),
        backend = %policy.backend(),
        period_ms = policy.period_ns() as f64 / 1e6,
        schedule = ?opts.timing.schedule,
        phase_offset_ms = opts.timing.phase_offset_ns as f64 / 1e6,
        shadow = opts.shadow,
        "inference running; waiting for fresh IMU and joint state"
    );
}

/// What the run did: the loop's and the scheduler's counts, the stages' percentiles and the
/// budget verdicts (the last latency samples drained first).
fn report(
    stage: &StepStage,
    mut agg: LatencyAggregator,
    profile: Option<&robots::RobotProfile>,
    backend_choice: BackendChoice,
) -> anyhow::Result<RunReport> {
    agg.drain();
    let budgets = budgets(profile);
    let verdicts = gate(&budgets, |s| agg.histogram(s)).context("judging the budgets")?;
    let stage_summaries = agg
        .stage_names()
        .map(|name| {
            let s = agg
                .histogram(name)
                .map(|h| snapshot_of(name, h))
                .unwrap_or_default();
            StageSummary {
                stage: name.to_string(),
                stats: (&s).into(),
            }
        })
        .collect();
    let (policy, sched, counts) = (stage.policy(), stage.scheduler(), stage.counts());
    Ok(RunReport {
        policy: policy.config().config.policy.name.clone(),
        policy_id: policy.id(),
        backend: policy.backend(),
        backend_choice,
        ticks: counts.ticks,
        overruns: sched.counters().skipped_targets,
        schedule: sched.timing(),
        schedule_counters: sched.counters(),
        lead_ns: sched.lead_ns(),
        stale_ticks: counts.stale_ticks,
        published: counts.published,
        publish_errors: counts.publish_errors,
        steps: policy.counters(),
        stages: stage_summaries,
        passed: all_ok(&verdicts),
        budgets: verdicts,
    })
}

/// A schedule's `--schedule` name.
fn schedule_name(s: Schedule) -> String {
    use clap::ValueEnum as _;
    s.to_possible_value()
        .map_or_else(|| format!("{s:?}"), |v| v.get_name().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::{JoystickState, action_flags};

    #[test]
    fn a_stick_held_still_keeps_commanding_while_sensing_republishes_it() {
        let mut js = JoystickState {
            vx_m_s: 0.33,
            yaw_rate_rad_s: -0.2,
            connected: 1,
            ..Default::default()
        };
        // Moved 3 s ago, republished 10 ms ago: still the command.
        js.header.sample_time_ns = 1_000_000_000;
        js.header.publish_time_ns = 3_990_000_000;
        let timeout = 500_000_000;
        assert_eq!(
            joystick_command(Some(&js), 4_000_000_000, timeout),
            [0.33, 0.0, -0.2]
        );
        // Sensing went quiet for longer than the timeout: zero.
        assert_eq!(
            joystick_command(Some(&js), 4_600_000_000, timeout),
            [0.0; 3]
        );
        // Published "an hour from now": invalid, not fresh, so no command.
        js.header.publish_time_ns = 4_000_000_000 + 3_600_000_000_000;
        assert_eq!(
            joystick_command(Some(&js), 4_000_000_000, timeout),
            [0.0; 3]
        );
        js.header.publish_time_ns = 3_990_000_000;
        js.connected = 0;
        assert_eq!(
            joystick_command(Some(&js), 4_000_000_000, timeout),
            [0.0; 3]
        );
        assert_eq!(joystick_command(None, 4_000_000_000, timeout), [0.0; 3]);
    }

    #[test]
    fn a_shadow_candidate_turns_active_once_control_applies_its_policy_and_stays_so() {
        let status = |active: u32| shm_types::ControlStatus {
            active_policy_id: active,
            ..Default::default()
        };
        let mut role = ShadowRole::new(true, 0x4491_d12e);
        assert_eq!(role.flags(), action_flags::SHADOW);
        // Control drives the old policy, or none: still a candidate.
        assert!(!role.observe(&status(0xced2_40d9)));
        assert!(!role.observe(&status(0)));
        assert!(role.is_shadow());
        // The first applied action of this policy: promoted, once.
        assert!(role.observe(&status(0x4491_d12e)));
        assert_eq!(role.flags(), 0);
        assert!(!role.observe(&status(0x4491_d12e)));
        // A restarted control reports no active policy until it applies one: still driving.
        assert!(!role.observe(&status(0)));
        assert_eq!(role.flags(), 0);
        // The set's own process is never shadow, whatever control reports.
        let mut own = ShadowRole::new(false, 0xced2_40d9);
        assert!(!own.observe(&status(0x4491_d12e)));
        assert_eq!(own.flags(), 0);
    }
}
