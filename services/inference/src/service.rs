//! The inference process: subscribe, build, infer, publish, at the policy rate.
//!
//! The loop runs on `CLOCK_MONOTONIC`, the epoch of control's 500 Hz ticks, by a
//! [`crate::schedule::Schedule`]: fixed deadlines `k·period + phase_offset`, or aligned to the
//! control tick that will apply the action (optionally started by the arrival of the IMU
//! sample or joint state it needs). Each step reads the newest IMU, joint state, joystick and
//! control status, and publishes one [`PolicyAction`] stamped with the newest sensor sample
//! time. Latency snapshots and
//! heartbeats go out from a second, non-real-time thread about every 100 ms.

use crate::backend::BackendKind;
use crate::observation::SensorFrame;
use crate::policy::{Policy, StepCounters};
use crate::schedule::{Schedule, Scheduler};
use crate::select::{BackendChoice, BackendRequest};
use anyhow::Context as _;
use rt::budget::{Budget, Verdict, all_ok, gate};
use rt::clock::MonotonicClock;
use rt::latency::{LatencyAggregator, snapshot_of};
use rt::thread::RtSetup;
use shm_types::{
    Bus, Heartbeat, ImuSample, JointState, JoystickState, PolicyAction, PolicyContract,
    PublisherId, SafetyState, action_flags, fixed_str, monotonic_ns,
};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::time::Duration;

/// The inference budget from the paper: LibTorch on the RDKX5 took 12 ms per inference.
pub const INFERENCE_BUDGET_NS: u64 = 12_000_000;
/// Percentile the inference budget is judged at.
pub const INFERENCE_BUDGET_PERCENTILE: f64 = 99.9;

/// How often the policy contract is published again, ns.
pub const CONTRACT_EVERY_NS: u64 = 1_000_000_000;

/// Stage names of the latency snapshots this process publishes.
pub mod stages {
    /// Observation building (read of the inputs excluded).
    pub const OBSERVATION: &str = "observation";
    /// All models of the graph, inputs copied in and outputs out.
    pub const INFERENCE: &str = "inference";
    /// Age of the newest sensor sample when the observation was built.
    pub const SENSOR_AGE: &str = "sensor_age";
    /// Wake-up lateness of the policy loop.
    pub const WAKEUP: &str = "inference_wakeup";
}

/// Heartbeat `state` codes.
pub mod heartbeat_state {
    /// Publishing actions.
    pub const RUNNING: u32 = 0;
    /// Waiting for the first fresh IMU and joint state.
    pub const WAITING_FOR_INPUTS: u32 = 1;
    /// Inputs went stale: not publishing.
    pub const STALE_INPUTS: u32 = 2;
}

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

/// Reads `sub`'s newest sample into `slot`; if it is a new one (another `seq`), its sample
/// stamp (for sensing's topics: when the frame arrived).
fn take_newer<M: shm_types::Message>(
    sub: &shm_types::Subscriber<M>,
    slot: &mut Option<M>,
) -> Option<u64> {
    match sub.latest() {
        Ok(Some(s)) => {
            let new = slot
                .as_ref()
                .is_none_or(|o| o.header().seq != s.header().seq);
            let at = s.header().sample_time_ns;
            *slot = Some(s);
            new.then_some(at)
        }
        _ => None,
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

/// Runs the service until `stop` is set (SIGINT/SIGTERM) or the duration passes.
pub fn run(opts: &ServiceOptions, stop: Arc<AtomicBool>) -> anyhow::Result<RunReport> {
    let (mut policy, profile, backend_choice) =
        load_policy(&opts.config, opts.profile.as_deref(), opts.backend)?;
    let node = format!("inference-{}", opts.instance);
    let bus = Bus::from_env(&node).with_context(|| format!("opening the bus as '{node}'"))?;
    // Observations are built only from the set's processes (shm_types::trust): a stray
    // publisher of IMU or joint samples must not steer the policy.
    let watch = shm_types::PeerWatch::from_env().context("reading the run folder's registry")?;
    let peers = watch.as_ref().map(shm_types::PeerWatch::peers);
    if peers.is_none() {
        tracing::warn!(
            "no run folder ({} unset): every publisher of the bus is believed",
            shm_types::trust::RUN_DIR_ENV
        );
    }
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
    let publisher_id = PublisherId::INFERENCE.instance(opts.instance);
    let mut action_pub = bus
        .policy_action()
        .and_then(|s| s.publisher(publisher_id))
        .context("creating the policy action publisher")?;
    // The contract, published off the loop by the statistics thread: control follows no
    // policy whose contract it has not checked.
    let contract = policy.config().config.contract();
    let mut contract_msg = contract.to_wire();
    contract_msg.policy_id = policy.id();
    contract_msg.digest = contract.digest();
    backend_choice.write_wire(&mut contract_msg);
    contract_msg.schedule = fixed_str(&schedule_name(opts.timing.schedule));

    let mut agg = LatencyAggregator::new();
    // 100 ms between drains at 50 Hz is 5 samples; the rings hold far more.
    let mut obs_rec = agg.stage(stages::OBSERVATION, 1024);
    let mut inf_rec = agg.stage(stages::INFERENCE, 1024);
    let mut age_rec = agg.stage(stages::SENSOR_AGE, 1024);
    let mut wake_rec = agg.stage(stages::WAKEUP, 1024);

    let shared = Arc::new(Shared::default());
    shared
        .state
        .store(heartbeat_state::WAITING_FOR_INPUTS, Ordering::Relaxed);
    let stats = {
        let shared = shared.clone();
        let stop = stop.clone();
        let node = format!("inference-{}-stats", opts.instance);
        std::thread::Builder::new()
            .name("inference-stats".into())
            .spawn(move || stats_thread(agg, &node, publisher_id, contract_msg, &shared, &stop))
            .context("starting the statistics thread")?
    };

    let period_ns = policy.period_ns();
    tracing::info!(
        policy = %policy.config().config.policy.name,
        policy_id = format_args!("{:#010x}", policy.id()),
        backend = %policy.backend(),
        period_ms = period_ns as f64 / 1e6,
        schedule = ?opts.timing.schedule,
        phase_offset_ms = opts.timing.phase_offset_ns as f64 / 1e6,
        shadow = opts.shadow,
        "inference running; waiting for fresh IMU and joint state"
    );
    let real_time = rt::node::RealTime::enter(&RtSetup::loop_thread(opts.cpu, opts.priority));

    let mut sched = Scheduler::new(MonotonicClock, opts.timing, period_ns);
    let end_ns = opts
        .duration
        .map(|d| monotonic_ns().saturating_add(d.as_nanos() as u64));
    let mut imu: Option<ImuSample> = None;
    let mut joints: Option<JointState> = None;
    let mut joy = None;
    let mut status = None;
    let mut was_fresh = false;
    let mut counts = LoopCounts::default();
    let policy_id = policy.id();
    let mut role = ShadowRole::new(opts.shadow, policy_id);
    // Steps since the episode began (0: the next step starts one).
    let mut episode_step: u32 = 0;

    while !stop.load(Ordering::Relaxed) && end_ns.is_none_or(|e| monotonic_ns() < e) {
        let wake = match opts.timing.schedule {
            Schedule::OnImu | Schedule::Locked => sched.wait(|| take_newer(&imu_sub, &mut imu)),
            Schedule::OnJoints => sched.wait(|| take_newer(&joint_sub, &mut joints)),
            Schedule::Grid | Schedule::BeforeTick => sched.wait(|| None),
        };
        let began = monotonic_ns();
        counts.ticks += 1;
        wake_rec.record(wake.lateness_ns);
        // Receive errors keep the last good value; staleness handles a dead connection.
        if let Ok(Some(s)) = imu_sub.latest() {
            imu = Some(s);
        }
        if let Ok(Some(s)) = joint_sub.latest() {
            joints = Some(s);
        }
        if let Ok(Some(s)) = joy_sub.latest() {
            joy = Some(s);
        }
        if let Ok(Some(s)) = status_sub.latest() {
            if role.observe(&s) {
                shared.promoted.store(true, Ordering::Relaxed);
            }
            status = Some(s);
        }
        let now = monotonic_ns();
        // A stamp from the future is never fresh (shm_types::stamp_age_ns).
        let fresh = |t: u64| shm_types::stamp_fresh(now, t, opts.max_sensor_age_ns);
        let (Some(i), Some(j)) = (imu.as_ref(), joints.as_ref()) else {
            counts.stale_ticks += 1;
            continue;
        };
        if !(fresh(i.header.sample_time_ns) && fresh(j.header.sample_time_ns)) {
            counts.stale_ticks += 1;
            if was_fresh {
                // The next action after the inputs come back starts a new episode.
                was_fresh = false;
                policy.reset();
                episode_step = 0;
                shared
                    .state
                    .store(heartbeat_state::STALE_INPUTS, Ordering::Relaxed);
            }
            continue;
        }
        if !was_fresh {
            was_fresh = true;
            shared
                .state
                .store(heartbeat_state::RUNNING, Ordering::Relaxed);
        }
        // Control not applying policy actions: every tick starts an episode, so the first
        // action control does apply comes from a freshly initialised history.
        if let Some(s) = status.as_ref()
            && shm_types::stamp_fresh(now, s.header.sample_time_ns, opts.command_timeout_ns)
            && s.state() != SafetyState::Policy
        {
            policy.reset();
            episode_step = 0;
        }
        let command = joystick_command(joy.as_ref(), now, opts.command_timeout_ns);
        let mut frame = SensorFrame {
            quat_wxyz: i.quat_wxyz,
            gyro_rad_s: i.gyro_rad_s,
            command,
            ..Default::default()
        };
        for (k, s) in j.joints.iter().enumerate() {
            frame.q_rad[k] = s.q_rad;
            frame.dq_rad_s[k] = s.dq_rad_s;
        }
        let sample_time = i.header.sample_time_ns.max(j.header.sample_time_ns);
        let (out, t) = policy.step_timed(&frame, monotonic_ns);
        obs_rec.record(t.obs_built_ns.saturating_sub(t.obs_start_ns));
        inf_rec.record(t.inference_end_ns.saturating_sub(t.inference_start_ns));
        age_rec.record(t.obs_start_ns.saturating_sub(sample_time));
        let action = PolicyAction {
            raw: out.raw,
            q_target_rad: out.q_target_rad,
            policy_id,
            flags: out.flags | role.flags(),
            obs_start_ns: t.obs_start_ns,
            obs_built_ns: t.obs_built_ns,
            inference_start_ns: t.inference_start_ns,
            inference_end_ns: t.inference_end_ns,
            imu_seq: i.header.seq,
            joint_seq: j.header.seq,
            command,
            episode_step,
            ..Default::default()
        };
        episode_step = episode_step.saturating_add(1);
        match action_pub.publish(action, sample_time) {
            Ok(_) => counts.published += 1,
            Err(_) => counts.publish_errors += 1,
        }
        sched.finished(&wake, began, monotonic_ns());
        shared.published.store(counts.published, Ordering::Relaxed);
    }
    // Teardown at normal priority (an early return leaves it the same way).
    drop(real_time);

    stop.store(true, Ordering::Relaxed);
    let mut agg = stats
        .join()
        .map_err(|_| anyhow::anyhow!("the statistics thread panicked"))?;
    agg.drain();
    let budgets = budgets(profile.as_ref());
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
    Ok(RunReport {
        policy: policy.config().config.policy.name.clone(),
        policy_id,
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

#[derive(Debug, Default)]
struct LoopCounts {
    ticks: u64,
    stale_ticks: u64,
    published: u64,
    publish_errors: u64,
}

#[derive(Debug, Default)]
struct Shared {
    state: AtomicU32,
    published: AtomicU64,
    /// A shadow process was promoted (the statistics thread logs it once).
    promoted: AtomicBool,
}

/// Whether this process's actions carry [`action_flags::SHADOW`].
///
/// A process started with `--shadow` is a hot-swap candidate. Control ignores its actions
/// until a swap request names its policy, and from then on follows that policy whatever the
/// flag says. Once control reports this policy as the active one
/// ([`shm_types::ControlStatus::active_policy_id`], turned at the first applied action), the
/// process is the one driving: it drops the flag for good, so its actions read as active in
/// the log, on the monitor and to a control restarted without the swap request. Only the
/// policy's own id promotes it; `apf swap-policy` refuses to swap to the policy already
/// driving, so no other process can be active under the same id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShadowRole {
    shadow: bool,
    policy_id: u32,
}

impl ShadowRole {
    /// A role for `policy_id`, starting as shadow if `shadow`.
    pub fn new(shadow: bool, policy_id: u32) -> ShadowRole {
        ShadowRole { shadow, policy_id }
    }

    /// Notes a control status. Returns true when this status promoted the process (once).
    pub fn observe(&mut self, status: &shm_types::ControlStatus) -> bool {
        let promoted =
            self.shadow && self.policy_id != 0 && status.active_policy_id == self.policy_id;
        if promoted {
            self.shadow = false;
        }
        promoted
    }

    /// Still a candidate: actions are shadow.
    pub fn is_shadow(&self) -> bool {
        self.shadow
    }

    /// The flags to add to every action: [`action_flags::SHADOW`] or nothing.
    pub fn flags(&self) -> u32 {
        if self.shadow { action_flags::SHADOW } else { 0 }
    }
}

/// Publishes latency snapshots and heartbeats every 100 ms and logs state changes, so the
/// loop thread never logs or touches a histogram. Returns the aggregator for the final gate.
fn stats_thread(
    mut agg: LatencyAggregator,
    node: &str,
    id: PublisherId,
    contract: PolicyContract,
    shared: &Shared,
    stop: &AtomicBool,
) -> LatencyAggregator {
    let started = monotonic_ns();
    let bus = match Bus::from_env(node) {
        Ok(b) => b,
        Err(e) => {
            tracing::error!("statistics thread: {e}; no latency snapshots or heartbeats");
            while !stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(100));
            }
            return agg;
        }
    };
    let mut lat_pub = bus.latency().and_then(|s| s.publisher(id));
    let mut hb_pub = bus.heartbeat().and_then(|s| s.publisher(id));
    let mut contract_pub = bus.policy_contract().and_then(|s| s.publisher(id));
    if let Err(e) = lat_pub
        .as_ref()
        .and(hb_pub.as_ref())
        .and(contract_pub.as_ref())
    {
        tracing::error!("statistics thread: {e}");
    }
    let mut last_state = u32::MAX;
    let mut last_contract_ns = 0;
    let mut publish = |agg: &mut LatencyAggregator, last_state: &mut u32| {
        let now = monotonic_ns();
        // Kept by the topic for a control that starts later, and sent again every second.
        if let Ok(p) = contract_pub.as_mut() {
            if (last_contract_ns == 0 || now.saturating_sub(last_contract_ns) >= CONTRACT_EVERY_NS)
                && p.publish(contract, now).is_ok()
            {
                last_contract_ns = now;
            } else {
                // A subscriber that came since gets the kept contract now, not at the next
                // publish (iceoryx2 hands history over when the publisher connects).
                let _ = p.connect();
            }
        }
        if let Ok(p) = lat_pub.as_mut() {
            for snap in agg.snapshots(now) {
                let _ = p.publish(snap, now);
            }
        }
        if shared.promoted.swap(false, Ordering::Relaxed) {
            tracing::info!(
                "promoted: control applies this policy's actions; they are no longer SHADOW"
            );
        }
        let state = shared.state.load(Ordering::Relaxed);
        if state != *last_state {
            match state {
                heartbeat_state::RUNNING => {
                    tracing::info!("fresh IMU and joint state: publishing actions")
                }
                heartbeat_state::STALE_INPUTS => {
                    tracing::warn!("IMU or joint state went stale: not publishing actions")
                }
                _ => {}
            }
            *last_state = state;
        }
        if let Ok(p) = hb_pub.as_mut() {
            let hb = Heartbeat {
                process: fixed_str(node.trim_end_matches("-stats")),
                pid: std::process::id(),
                state,
                started_ns: started,
                ..Default::default()
            };
            let _ = p.publish(hb, now);
        }
    };
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(100));
        publish(&mut agg, &mut last_state);
    }
    publish(&mut agg, &mut last_state);
    agg
}

/// The velocity command from the newest joystick message at `now`: zero when there is none,
/// the pad is disconnected, or sensing stopped publishing for `timeout_ns`. Freshness is the
/// *publish* time: a stick held still sends no events, so its sample time stays at the last
/// movement while sensing keeps republishing it.
pub fn joystick_command(joy: Option<&JoystickState>, now_ns: u64, timeout_ns: u64) -> [f32; 3] {
    match joy {
        Some(js)
            if js.connected != 0
                && shm_types::stamp_fresh(now_ns, js.header.publish_time_ns, timeout_ns) =>
        {
            [js.vx_m_s, js.vy_m_s, js.yaw_rate_rad_s]
        }
        _ => [0.0; 3],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
