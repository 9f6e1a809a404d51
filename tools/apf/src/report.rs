//! The run report (`apf up --report FILE.json`) and the latency table, built from what the
//! process set publishes on the bus: latency snapshots, control status, sensor counters.

use rt::budget::{Budget, Verdict, gate_snapshots};
use serde::{Deserialize, Serialize};
use shm_types::{
    Bus, ControlStatus, Heartbeat, ImuSample, JointState, LatencySnapshot, PolicyContract,
    SafetyState, Subscriber, heartbeat_states,
};
use std::collections::BTreeMap;

pub use rt::latency::StageStats;

/// Counters of the run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counters {
    /// Control ticks run.
    pub control_ticks: u64,
    /// Control deadlines missed (`overrun_ticks + late_wakeup_ticks`).
    pub missed_ticks: u64,
    /// Missed through control's own work (overruns).
    #[serde(default)]
    pub overrun_ticks: u64,
    /// Missed with control's work inside its budget (woken late by the scheduler or host).
    #[serde(default)]
    pub late_wakeup_ticks: u64,
    /// Actions dropped as stale.
    pub stale_actions: u64,
    /// Actions dropped as invalid.
    pub invalid_actions: u64,
    /// Frames dropped for bad CRCs on the device links.
    pub crc_errors: u64,
    /// Policy hot-swaps.
    pub policy_swaps: u64,
    /// Operator commands (enable, e-stop) control accepted.
    #[serde(default)]
    pub operator_commands: u64,
    /// Operator commands control refused (stale, stamped in the future, another layout).
    #[serde(default)]
    pub rejected_commands: u64,
    /// A software e-stop was latched when the run ended.
    #[serde(default)]
    pub estop_latched: bool,
    /// Command writes to the actuators that failed.
    #[serde(default)]
    pub send_failures: u64,
    /// Bus samples control dropped: sent by a process outside the set, or of another layout.
    #[serde(default)]
    pub foreign_samples: u64,
    /// Times control reopened the actuator link after it dropped.
    #[serde(default)]
    pub link_reopens: u64,
    /// Actions control dropped because their policy's contract was not checked against the
    /// robot profile or was refused (`control::contract`).
    #[serde(default)]
    pub unchecked_actions: u64,
    /// The logger's failed file creations and writes (a full disk, an I/O error): an alarm.
    #[serde(default)]
    pub log_errors: u64,
    /// The logger could not write when the run ended (its last heartbeat said so).
    #[serde(default)]
    pub log_failing: bool,
}

/// One safety-state change.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateEntry {
    /// Seconds since the run started.
    pub t_s: f64,
    /// State name.
    pub state: String,
    /// Reason name ("" for none).
    pub reason: String,
}

/// A process's fate in the run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProcessEntry {
    /// Name.
    pub name: String,
    /// Restarts.
    pub restarts: u32,
}

/// The report (its keys are a contract: `tools/apf/README.md`; new keys are additions).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Run length, s.
    pub duration_s: f64,
    /// Per-stage latency.
    pub stages: BTreeMap<String, StageStats>,
    /// Budget verdicts.
    pub budgets: Vec<Verdict>,
    /// Counters.
    pub counters: Counters,
    /// Safety-state changes.
    pub states: Vec<StateEntry>,
    /// Processes and their restarts.
    pub processes: Vec<ProcessEntry>,
    /// Every budget held.
    pub budgets_ok: bool,
    /// The joint positions at the end of the last stand-up that handed over to the policy
    /// (else the last seen while standing up), rad, by joint name (empty when it never stood
    /// up): where stand-up brought the legs before the policy took over. A stand-up that a
    /// fault cut short does not count when a finished one exists.
    #[serde(default)]
    pub stand_up_q_rad: BTreeMap<String, f32>,
    /// What the simulator saw of the robot (manifests with `run.sim_summary`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sim: Option<SimOutcome>,
    /// How contended the machine was over the run (steal, CPU time outside the set): every
    /// latency above was measured under these conditions. `None` where /proc is unreadable.
    #[serde(default)]
    pub contention: Option<rt::host::Contention>,
    /// The run folder (`logs/` holds each process's log, control's missed-tick reports among
    /// them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run_dir: Option<String>,
    /// The robot profile the set ran with (its name).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub profile: Option<String>,
    /// The measured action delay against the range the set's policy was trained with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trained_delay: Option<TrainedDelay>,
    /// Where the action delay goes: its parts' means.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delay_parts: Option<DelayParts>,
    /// The schedule and engine the policy ran on, and why that engine, as its inference
    /// process stated them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_engine: Option<PolicyEngine>,
    /// Control's tick lock over the run, window by window (`crate::lock_trace`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lock: Option<crate::lock_trace::LockSummary>,
}

/// The schedule and engine a policy runs on, from the contract its inference process
/// publishes (`shm_types::PolicyContract`'s engine fields).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyEngine {
    /// The policy's id.
    pub policy_id: u32,
    /// The schedule's `--schedule` name ("" when not stated).
    pub schedule: String,
    /// The engine: "mlp", "ort", "tract" or "unknown".
    pub backend: String,
    /// Why: "forced", "mlp_matches", "mlp_cannot_run", "mlp_differs" or "unknown".
    pub reason: String,
    /// The MLP engine's largest |Δaction| against the reference engine at load, when checked.
    pub max_abs_delta: Option<f64>,
    /// Sensor frames that check ran on (0: none ran).
    pub check_frames: u32,
}

impl PolicyEngine {
    /// From a contract on the bus.
    pub fn of(c: &PolicyContract) -> PolicyEngine {
        PolicyEngine {
            policy_id: c.policy_id,
            schedule: c.schedule_name().to_string(),
            backend: shm_types::policy_engines::name(c.engine).to_string(),
            reason: shm_types::engine_reasons::name(c.engine_reason).to_string(),
            max_abs_delta: (c.engine_check_frames > 0).then_some(c.engine_max_delta as f64),
            check_frames: c.engine_check_frames,
        }
    }

    /// One line: `schedule grid, backend mlp: the built-in MLP engine runs the graph (...)`.
    pub fn line(&self) -> String {
        let check = match self.max_abs_delta {
            Some(d) => format!(
                "max |Δaction| {d:.1e} {} {:.0e} against the reference engine over {} frames",
                if d <= inference::MLP_TOLERANCE as f64 {
                    "<="
                } else {
                    ">"
                },
                inference::MLP_TOLERANCE,
                self.check_frames
            ),
            None => "not checked".to_string(),
        };
        let why = match self.reason.as_str() {
            "forced" if self.max_abs_delta.is_some() => format!("named by --backend ({check})"),
            "forced" => "named by --backend".to_string(),
            "mlp_matches" => format!("the built-in MLP engine runs the graph ({check})"),
            "mlp_cannot_run" => "the built-in MLP engine cannot run the graph (logs/inference.log \
                                 names the node)"
                .to_string(),
            "mlp_differs" => format!("the built-in MLP engine's actions differ ({check})"),
            _ => "not stated".to_string(),
        };
        let schedule = if self.schedule.is_empty() {
            "not stated"
        } else {
            &self.schedule
        };
        format!(
            "policy {:#010x}: schedule {schedule}, backend {}: {why}",
            self.policy_id, self.backend
        )
    }

    /// The engine of the policy control drives (`active`), else of the newest contract seen.
    pub fn pick(
        contracts: &BTreeMap<u32, (u64, PolicyContract)>,
        active: Option<u32>,
    ) -> Option<PolicyEngine> {
        let c = active
            .and_then(|id| contracts.get(&id))
            .or_else(|| contracts.values().max_by_key(|(at, _)| *at))?;
        Some(PolicyEngine::of(&c.1))
    }
}

/// The action delay split into its parts (control's `control::stages::ACTION_DELAY_PARTS`),
/// by their means: for every applied action the parts add up to its delay exactly, so their
/// means add up to the delay's mean (up to the histograms' 0.1 % resolution and the few
/// actions a part leaves out). Tells what dominates: waiting (sensor age, action → tick) or
/// work (observation, inference, write).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DelayParts {
    /// `action_delay`'s mean, µs.
    pub mean_us: f64,
    /// Each part: stage name, mean µs, share of the parts' sum.
    pub parts: Vec<DelayPart>,
    /// Sum of the parts' means, µs.
    pub sum_us: f64,
}

/// One part of [`DelayParts`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DelayPart {
    /// Stage name.
    pub stage: String,
    /// Mean, µs.
    pub mean_us: f64,
    /// p99, µs.
    pub p99_us: f64,
    /// Share of the parts' sum.
    pub share: f64,
}

impl DelayParts {
    /// From `stages` (a report's or a monitor snapshot's); `None` unless the action delay and
    /// every part have samples.
    pub fn of(stages: &BTreeMap<String, StageStats>) -> Option<DelayParts> {
        let delay = stages.get("action_delay").filter(|s| s.count > 0)?;
        let mut parts = Vec::new();
        for name in control::ACTION_DELAY_PARTS {
            let s = stages.get(name).filter(|s| s.count > 0)?;
            parts.push(DelayPart {
                stage: name.to_string(),
                mean_us: s.mean_ns as f64 / 1e3,
                p99_us: s.p99_ns as f64 / 1e3,
                share: 0.0,
            });
        }
        let sum_us: f64 = parts.iter().map(|p| p.mean_us).sum();
        for p in &mut parts {
            p.share = if sum_us > 0.0 {
                p.mean_us / sum_us
            } else {
                0.0
            };
        }
        Some(DelayParts {
            mean_us: delay.mean_ns as f64 / 1e3,
            parts,
            sum_us,
        })
    }

    /// One line: `action delay mean 1251 µs = sensor age 259 (21 %) + ...`.
    pub fn line(&self) -> String {
        let parts: Vec<String> = self
            .parts
            .iter()
            .map(|p| {
                format!(
                    "{} {:.0} ({:.0} %)",
                    p.stage.trim_start_matches("delay_").replace('_', " "),
                    p.mean_us,
                    p.share * 100.0
                )
            })
            .collect();
        format!(
            "action delay mean {:.0} µs = {} = {:.0} µs",
            self.mean_us,
            parts.join(" + "),
            self.sum_us
        )
    }
}

/// The measured action delay against the trained one (`robot.trained_action_delay_ms` of the
/// manifest's policy config): a policy that sees delays it was never trained with behaves in
/// ways nobody tested.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainedDelay {
    /// The policy's name.
    pub policy: String,
    /// The trained range, ms (`None`: the config does not state it).
    pub trained_ms: Option<[f64; 2]>,
    /// Measured `action_delay` minimum, ms (reports before it was kept read 0).
    #[serde(default)]
    pub min_ms: f64,
    /// Measured `action_delay` p99, ms.
    pub p99_ms: f64,
    /// Measured `action_delay` maximum, ms.
    pub max_ms: f64,
    /// Every measured delay inside the trained range: the minimum at or above its low end,
    /// the maximum at or below its high end.
    pub inside: bool,
}

impl TrainedDelay {
    /// Compares the report's `action_delay` stage with `trained_ms`; `None` without samples.
    pub fn judge(r: &Report, policy: &str, trained_ms: Option<[f64; 2]>) -> Option<TrainedDelay> {
        let s = r.stages.get("action_delay")?;
        Self::of(s, policy, trained_ms)
    }

    /// The comparison from the `action_delay` stage's statistics; `None` without samples.
    pub fn of(
        s: &rt::latency::StageStats,
        policy: &str,
        trained_ms: Option<[f64; 2]>,
    ) -> Option<TrainedDelay> {
        if s.count == 0 {
            return None;
        }
        let ms = |ns: u64| ns as f64 / 1e6;
        let (min_ms, p99_ms, max_ms) = (ms(s.min_ns), ms(s.p99_ns), ms(s.max_ns));
        // A policy trained on delays in [lo, hi] has seen none outside: every sample must lie
        // within, so the low end is judged on the minimum as the high end on the maximum. The
        // histogram keeps values to 0.1 %: a minimum that rounds onto the low end is inside.
        let inside = trained_ms.is_some_and(|[lo, hi]| min_ms >= lo * 0.999 && max_ms <= hi);
        Some(TrainedDelay {
            policy: policy.to_string(),
            trained_ms,
            min_ms,
            p99_ms,
            max_ms,
            inside,
        })
    }

    /// One line for the table.
    pub fn line(&self) -> String {
        match self.trained_ms {
            Some([lo, hi]) => format!(
                "action delay min {:.2} ms, p99 {:.2} ms, max {:.2} ms: {} the range policy '{}' \
                 was trained with, [{lo}, {hi}] ms",
                self.min_ms,
                self.p99_ms,
                self.max_ms,
                if self.inside { "inside" } else { "OUTSIDE" },
                self.policy
            ),
            None => format!(
                "action delay min {:.2} ms, p99 {:.2} ms, max {:.2} ms: policy '{}' states no \
                 trained delay range",
                self.min_ms, self.p99_ms, self.max_ms, self.policy
            ),
        }
    }
}

/// The floating-base simulator's view of the run (from its summary file).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SimOutcome {
    /// The robot fell after the hoist let go.
    pub fell: bool,
    /// How far the base went while the script asked it to move (the displacement over each
    /// moving segment, added up; without a script: from the release on), m.
    pub distance_m: f64,
    /// Displacement from the release to the end of scoring, standing phases included, m.
    #[serde(default)]
    pub total_distance_m: f64,
    /// RMS of forward base velocity minus the commanded one, m/s (`None`: no command script
    /// or no sample).
    pub vx_tracking_rms: Option<f64>,
    /// The distance the command script asked for, m.
    #[serde(default)]
    pub commanded_distance_m: Option<f64>,
    /// Simulated time the hoist let go, s.
    #[serde(default)]
    pub released_at_s: Option<f64>,
    /// When it fell, s.
    #[serde(default)]
    pub fell_at_s: Option<f64>,
    /// Pushes applied.
    #[serde(default)]
    pub pushes_applied: u64,
}

impl SimOutcome {
    /// Reads a simulator summary (extra keys are ignored).
    pub fn load(path: &std::path::Path) -> anyhow::Result<SimOutcome> {
        use anyhow::Context as _;
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the sim summary {}", path.display()))?;
        serde_json::from_str(&text)
            .with_context(|| format!("sim summary {} is not a run summary", path.display()))
    }
}

/// Watches the bus during a run.
pub struct Collector {
    // Only the set's processes are believed (a stray publisher of `control_status` must not
    // write the run's states, nor a stray latency snapshot pass a budget).
    _peers: Option<shm_types::PeerWatch>,
    latency: Subscriber<LatencySnapshot>,
    status: Subscriber<ControlStatus>,
    imu: Subscriber<ImuSample>,
    joints: Subscriber<JointState>,
    heartbeats: Subscriber<Heartbeat>,
    contracts_sub: Subscriber<PolicyContract>,
    /// The newest contract of each policy, with when it arrived.
    contracts: BTreeMap<u32, (u64, PolicyContract)>,
    log_errors: u64,
    log_failing: bool,
    start_ns: u64,
    snapshots: BTreeMap<String, LatencySnapshot>,
    last_status: Option<ControlStatus>,
    lock: crate::lock_trace::LockTrace,
    states: Vec<StateEntry>,
    imu_crc: u64,
    joint_crc: u64,
    stand_up_joints: Option<JointState>,
    standing_joints: Option<JointState>,
}

impl core::fmt::Debug for Collector {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Collector")
            .field("stages", &self.snapshots.len())
            .finish()
    }
}

impl Collector {
    /// Subscribes to what the report needs, believing only the processes `run_dir`'s
    /// registries list (`shm_types::trust`; `None`: every publisher).
    pub fn new(
        bus: &Bus,
        start_ns: u64,
        run_dir: Option<&std::path::Path>,
    ) -> anyhow::Result<Collector> {
        let watch = anyhow::Context::context(
            run_dir.map(shm_types::PeerWatch::start).transpose(),
            "reading the run folder's process registry",
        )?;
        let peers = watch.as_ref().map(shm_types::PeerWatch::peers);
        Ok(Collector {
            _peers: watch,
            latency: bus.latency()?.subscriber(512)?.trusting(peers.clone()),
            status: bus
                .control_status()?
                .subscriber(512)?
                .trusting(peers.clone()),
            imu: bus.imu()?.subscriber(1)?.trusting(peers.clone()),
            joints: bus.joint_state()?.subscriber(1)?.trusting(peers.clone()),
            heartbeats: bus.heartbeat()?.subscriber(512)?.trusting(peers.clone()),
            contracts_sub: bus.policy_contract()?.subscriber(16)?.trusting(peers),
            contracts: BTreeMap::new(),
            log_errors: 0,
            log_failing: false,
            start_ns,
            snapshots: BTreeMap::new(),
            last_status: None,
            lock: Default::default(),
            states: Vec::new(),
            imu_crc: 0,
            joint_crc: 0,
            stand_up_joints: None,
            standing_joints: None,
        })
    }

    /// Drains everything that arrived.
    pub fn poll(&mut self) {
        while let Ok(Some(s)) = self.latency.recv() {
            let name = s.stage_name().to_string();
            // Cumulative snapshots: the one with more samples is the newer of a publisher.
            // With two publishers of one stage (a hot-swap) the live one keeps counting up.
            self.snapshots.insert(name, s);
        }
        while let Ok(Some(s)) = self.status.recv() {
            let changed = self.last_status.is_none_or(|l| {
                l.state != s.state || l.reason != s.reason || l.state_since_ns != s.state_since_ns
            });
            if changed
                && s.state() == SafetyState::Policy
                && self
                    .last_status
                    .is_some_and(|l| l.state() == SafetyState::StandUp)
                && self.standing_joints.is_some()
            {
                self.stand_up_joints = self.standing_joints;
            }
            if changed {
                self.states.push(StateEntry {
                    t_s: s.state_since_ns.saturating_sub(self.start_ns) as f64 / 1e9,
                    state: s.state().name().to_string(),
                    reason: s.reason().name().to_string(),
                });
            }
            self.lock
                .observe(&s, s.header.publish_time_ns.saturating_sub(self.start_ns));
            self.last_status = Some(s);
        }
        while let Ok(Some(h)) = self.heartbeats.recv() {
            if h.process_name() == "logger" {
                self.log_errors = self.log_errors.max(h.errors);
                self.log_failing = h.state == heartbeat_states::FAILING;
            }
        }
        while let Ok(Some(c)) = self.contracts_sub.recv() {
            self.contracts
                .insert(c.policy_id, (shm_types::monotonic_ns(), c));
        }
        if let Ok(Some(s)) = self.imu.latest() {
            self.imu_crc = self.imu_crc.max(s.crc_errors as u64);
        }
        if let Ok(Some(s)) = self.joints.latest() {
            self.joint_crc = self.joint_crc.max(s.crc_errors as u64);
            if self
                .last_status
                .is_some_and(|l| l.state() == SafetyState::StandUp)
            {
                self.standing_joints = Some(s);
            }
        }
    }

    /// The schedule and engine of the policy control drives (or of the newest contract).
    pub fn policy_engine(&self) -> Option<PolicyEngine> {
        let active = self
            .last_status
            .map(|s| s.active_policy_id)
            .filter(|id| *id != 0);
        PolicyEngine::pick(&self.contracts, active)
    }

    /// Builds the report.
    pub fn report(
        &self,
        duration_s: f64,
        budgets: &[Budget],
        processes: Vec<ProcessEntry>,
    ) -> anyhow::Result<Report> {
        let stages: BTreeMap<String, StageStats> = self
            .snapshots
            .iter()
            .map(|(k, s)| (k.clone(), StageStats::from(s)))
            .collect();
        let verdicts = gate_snapshots(budgets, |stage| self.snapshots.get(stage))?;
        let st = self.last_status.unwrap_or_default();
        Ok(Report {
            duration_s,
            delay_parts: DelayParts::of(&stages),
            policy_engine: self.policy_engine(),
            lock: self.lock.summary(),
            stages,
            profile: None,
            trained_delay: None,
            budgets_ok: verdicts.iter().all(|v| v.ok),
            budgets: verdicts,
            counters: Counters {
                control_ticks: st.ticks,
                missed_ticks: st.missed_ticks,
                overrun_ticks: st.overrun_ticks,
                late_wakeup_ticks: st.late_wakeup_ticks,
                stale_actions: st.stale_actions,
                invalid_actions: st.invalid_actions,
                crc_errors: self.imu_crc + self.joint_crc,
                policy_swaps: st.policy_swaps,
                operator_commands: st.operator_commands,
                rejected_commands: st.rejected_commands,
                estop_latched: st.estop_latched != 0,
                send_failures: st.send_failures,
                foreign_samples: st.foreign_samples,
                link_reopens: st.link_reopens,
                unchecked_actions: st.unchecked_actions,
                log_errors: self.log_errors,
                log_failing: self.log_failing,
            },
            states: self.states.clone(),
            processes,
            stand_up_q_rad: self
                .stand_up_joints
                .or(self.standing_joints)
                .map(|js| {
                    robots::agile_pf_joint_names()
                        .iter()
                        .zip(js.joints.iter())
                        .map(|(n, j)| (n.to_string(), j.q_rad))
                        .collect()
                })
                .unwrap_or_default(),
            sim: None,
            contention: None,
            run_dir: None,
        })
    }
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1e3)
}

/// The latency table, counters and verdicts, for a terminal.
pub fn table(r: &Report) -> String {
    let mut out = stage_rows(&r.stages);
    out.push('\n');
    out.push_str(&budget_lines(&r.budgets));
    out.push_str(&delay_and_engine_lines(r));
    out.push_str(&counter_lines(&r.counters));
    out.push_str(&machine_lines(r.contention.as_ref()));
    out.push_str(&states_line(&r.states));
    if let Some(sim) = &r.sim {
        out.push_str(&sim_line(sim));
    }
    out
}

/// The table's head and one row per stage: count, p50, p99, p99.9 and max in µs.
fn stage_rows(stages: &BTreeMap<String, StageStats>) -> String {
    let mut out = format!(
        "{:<22} {:>9} {:>10} {:>10} {:>10} {:>10}\n",
        "stage", "count", "p50 µs", "p99 µs", "p99.9 µs", "max µs"
    );
    for (name, s) in stages {
        out.push_str(&format!(
            "{:<22} {:>9} {:>10} {:>10} {:>10} {:>10}\n",
            name,
            s.count,
            us(s.p50_ns),
            us(s.p99_ns),
            us(s.p999_ns),
            us(s.max_ns)
        ));
    }
    out
}

/// One line per budget: its percentile, limit, observation and verdict.
fn budget_lines(budgets: &[Verdict]) -> String {
    let mut out = String::new();
    for v in budgets {
        let p = if v.percentile >= 100.0 {
            "max".to_string()
        } else {
            format!("p{}", v.percentile)
        };
        out.push_str(&format!(
            "budget {:<16} {:>6} <= {:>9} µs: {:>9} µs  {}\n",
            v.name,
            p,
            us(v.limit_ns),
            us(v.observed_ns),
            if v.ok {
                "PASS"
            } else if v.samples == 0 {
                "FAIL (no samples)"
            } else {
                "FAIL"
            }
        ));
    }
    out
}

/// The action delay against the trained range and by its parts (each when known), the
/// policy's schedule and engine, and the tick lock over the run (when traced).
fn delay_and_engine_lines(r: &Report) -> String {
    let mut out = String::new();
    if let Some(t) = &r.trained_delay {
        out.push_str(&t.line());
        out.push('\n');
    }
    if let Some(d) = &r.delay_parts {
        out.push_str(&d.line());
        out.push('\n');
    }
    match &r.policy_engine {
        Some(e) => out.push_str(&e.line()),
        None => out.push_str("policy schedule and backend: not stated (no policy contract seen)"),
    }
    out.push('\n');
    if let Some(l) = &r.lock {
        out.push_str(&l.lines());
    }
    out
}

/// The tick and action counters (after a blank line), then a line for each fault or alarm
/// that happened: failed writes and reopened links, foreign samples, unchecked actions, the
/// logger's failures, operator commands and a latched e-stop.
fn counter_lines(c: &Counters) -> String {
    let mut out = format!(
        "\nticks {}  missed {} (overrun {}, late wake-up {})  stale actions {}  invalid actions {}  \
         crc errors {}  policy swaps {}\n",
        c.control_ticks,
        c.missed_ticks,
        c.overrun_ticks,
        c.late_wakeup_ticks,
        c.stale_actions,
        c.invalid_actions,
        c.crc_errors,
        c.policy_swaps
    );
    if c.send_failures > 0 || c.link_reopens > 0 {
        out.push_str(&format!(
            "command writes failed {}  actuator link reopened {} time(s)\n",
            c.send_failures, c.link_reopens
        ));
    }
    if c.foreign_samples > 0 {
        out.push_str(&format!(
            "foreign samples dropped by control {} (sent by a process outside the set)\n",
            c.foreign_samples
        ));
    }
    if c.unchecked_actions > 0 {
        out.push_str(&format!(
            "actions control did not use for their policy's contract {} (not yet checked \
             against the robot profile: a few at start, before the contract arrives; or \
             refused: see logs/control.log)\n",
            c.unchecked_actions
        ));
    }
    out.push_str(&alarm_and_operator_lines(c));
    out
}

/// The logger's alarm (when it failed writes) and the operator commands (when any came or an
/// e-stop is latched).
fn alarm_and_operator_lines(c: &Counters) -> String {
    let mut out = String::new();
    if c.log_errors > 0 {
        out.push_str(&format!(
            "ALARM: the logger failed {} writes (a full disk?){}; see logs/logger.log\n",
            c.log_errors,
            if c.log_failing {
                ", and could not write at the end"
            } else {
                ", then wrote again"
            }
        ));
    }
    if c.operator_commands + c.rejected_commands > 0 || c.estop_latched {
        out.push_str(&format!(
            "operator commands {} (refused {}){}\n",
            c.operator_commands,
            c.rejected_commands,
            if c.estop_latched {
                "  E-STOP LATCHED at the end"
            } else {
                ""
            }
        ));
    }
    out
}

/// How contended the machine was, with a note when the figures were taken on a busy one.
fn machine_lines(contention: Option<&rt::host::Contention>) -> String {
    match contention {
        Some(h) => {
            let mut out = format!("machine: {h}\n");
            if h.contended {
                out.push_str(
                    "note: measured on a CONTENDED machine: the latencies and late wake-ups \
                     above include time other work took\n",
                );
            }
            out
        }
        None => "machine: contention unknown (/proc/stat unreadable)\n".to_string(),
    }
}

/// The safety states in order, each with its time and reason (when it has one).
fn states_line(states: &[StateEntry]) -> String {
    let states: Vec<String> = states
        .iter()
        .map(|s| {
            if s.reason.is_empty() {
                format!("{:.2}s {}", s.t_s, s.state)
            } else {
                format!("{:.2}s {} ({})", s.t_s, s.state, s.reason)
            }
        })
        .collect();
    format!("states: {}\n", states.join(" → "))
}

/// What the simulator saw: fell or stayed up, the distance against the commanded one, the
/// forward-velocity tracking and the pushes.
fn sim_line(sim: &SimOutcome) -> String {
    let opt = |v: Option<f64>, unit: &str| v.map_or("-".to_string(), |v| format!("{v:.3} {unit}"));
    format!(
        "sim: {}  distance {:.2} m (commanded {})  vx tracking rms {}  pushes {}\n",
        if sim.fell { "FELL" } else { "stayed up" },
        sim.distance_m,
        opt(sim.commanded_distance_m, "m"),
        opt(sim.vx_tracking_rms, "m/s"),
        sim.pushes_applied
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_report_serialises_to_the_contract_keys() {
        let mut r = Report {
            duration_s: 30.0,
            ..Default::default()
        };
        r.stages.insert(
            "inference".into(),
            StageStats {
                count: 1,
                min_ns: 1,
                p50_ns: 2,
                p99_ns: 3,
                p999_ns: 4,
                max_ns: 5,
                mean_ns: 3,
            },
        );
        r.states.push(StateEntry {
            t_s: 0.0,
            state: "passive".into(),
            reason: "".into(),
        });
        let v: serde_json::Value = serde_json::to_value(&r).unwrap();
        for k in ["duration_s", "stages", "budgets", "counters", "states"] {
            assert!(v.get(k).is_some(), "{k}");
        }
        for k in ["count", "p50_ns", "p99_ns", "p999_ns", "max_ns"] {
            assert!(v["stages"]["inference"].get(k).is_some(), "{k}");
        }
        for k in [
            "control_ticks",
            "missed_ticks",
            "overrun_ticks",
            "late_wakeup_ticks",
            "stale_actions",
            "invalid_actions",
            "crc_errors",
            "policy_swaps",
        ] {
            assert!(v["counters"].get(k).is_some(), "{k}");
        }
        assert_eq!(v["states"][0]["state"], "passive");
        // The delay against the trained range: inside, outside, unstated.
        r.stages.insert(
            "action_delay".into(),
            StageStats {
                count: 10,
                min_ns: 800_000,
                p50_ns: 1_000_000,
                p99_ns: 1_300_000,
                p999_ns: 1_400_000,
                max_ns: 1_500_000,
                mean_ns: 1_100_000,
            },
        );
        let t = TrainedDelay::judge(&r, "p", Some([0.0, 20.0])).unwrap();
        assert!(t.inside && t.line().contains("inside"), "{}", t.line());
        let t = TrainedDelay::judge(&r, "p", Some([0.0, 1.0])).unwrap();
        assert!(!t.inside && t.line().contains("OUTSIDE"), "{}", t.line());
        let t = TrainedDelay::judge(&r, "p", Some([5.0, 20.0])).unwrap();
        assert!(
            !t.inside,
            "a delay shorter than any trained one is outside too"
        );
        // The low end is judged on every sample: a p99 above it does not make the shortest
        // delays (0.8 ms here) ones the policy was trained with.
        let t = TrainedDelay::judge(&r, "p", Some([1.0, 20.0])).unwrap();
        assert!(
            !t.inside && t.line().contains("min 0.80 ms"),
            "{}",
            t.line()
        );
        let t = TrainedDelay::judge(&r, "p", Some([0.8, 20.0])).unwrap();
        assert!(t.inside, "a minimum on the low end is inside: {}", t.line());
        let t = TrainedDelay::judge(&r, "p", None).unwrap();
        assert!(!t.inside && t.line().contains("states no"), "{}", t.line());
        r.trained_delay = Some(t);
        assert!(table(&r).contains("states no trained delay range"));
        assert!(table(&r).contains("inference"));
        assert!(table(&r).contains("contention unknown"));
        // A contended run says so beside its figures.
        let before = rt::host::CpuTimes::default();
        let after = rt::host::CpuTimes {
            user: 600,
            idle: 300,
            steal: 100,
            ..Default::default()
        };
        r.contention = Some(rt::host::Contention::between(&before, &after, 100, 30.0));
        let t = table(&r);
        assert!(t.contains("steal 10.0 %, outside CPU 50.0 %"), "{t}");
        assert!(t.contains("CONTENDED machine"), "{t}");
        let v: serde_json::Value = serde_json::to_value(&r).unwrap();
        assert_eq!(v["contention"]["contended"], true);
        assert_eq!(v["contention"]["steal_pct"], 10.0);
    }

    /// Two reports that between them take every branch of `table`: one with every optional
    /// line present (failing budgets, a lock trace, alarms, a contended machine, a simulator
    /// outcome), one with none.
    fn table_reports() -> [Report; 2] {
        let stage = |n: u64| StageStats {
            count: 10 * n,
            min_ns: 100 * n,
            p50_ns: 1_000 * n,
            p99_ns: 2_500 * n,
            p999_ns: 3_050 * n,
            max_ns: 4_000 * n,
            mean_ns: 1_200 * n,
        };
        let mut full = Report {
            duration_s: 30.0,
            ..Default::default()
        };
        full.stages.insert("action_delay".into(), stage(100));
        for (i, name) in control::ACTION_DELAY_PARTS.iter().enumerate() {
            full.stages.insert(name.to_string(), stage(i as u64 + 1));
        }
        full.stages.insert("inference".into(), stage(7));
        let verdict = |name: &str, percentile: f64, samples: u64, ok: bool| Verdict {
            name: name.into(),
            percentile,
            limit_ns: 2_000_000,
            observed_ns: 1_234_567,
            samples,
            ok,
        };
        full.budgets = vec![
            verdict("inference", 99.0, 10, true),
            verdict("action_delay", 100.0, 10, false),
            verdict("control_jitter", 99.9, 0, false),
        ];
        full.trained_delay = TrainedDelay::judge(&full, "walk", Some([0.5, 20.0]));
        full.delay_parts = DelayParts::of(&full.stages);
        full.policy_engine = Some(PolicyEngine {
            policy_id: 0xabcd,
            schedule: "grid".into(),
            backend: "mlp".into(),
            reason: "mlp_matches".into(),
            max_abs_delta: Some(1e-7),
            check_frames: 64,
        });
        full.lock = Some(crate::lock_trace::LockSummary {
            windows: vec![crate::lock_trace::LockWindow {
                from_s: 0.0,
                to_s: 30.0,
                locked_share: 0.98,
                error_min_us: -3.5,
                error_mean_us: 0.25,
                error_max_us: 4.0,
                lead_min_us: 80.0,
                lead_max_us: 120.0,
            }],
            losses: 1,
            final_state: "locked".into(),
        });
        full.counters = Counters {
            control_ticks: 15_000,
            missed_ticks: 3,
            overrun_ticks: 1,
            late_wakeup_ticks: 2,
            stale_actions: 4,
            invalid_actions: 5,
            crc_errors: 6,
            policy_swaps: 7,
            operator_commands: 8,
            rejected_commands: 9,
            estop_latched: true,
            send_failures: 10,
            foreign_samples: 11,
            link_reopens: 12,
            unchecked_actions: 13,
            log_errors: 14,
            log_failing: true,
        };
        let after = rt::host::CpuTimes {
            user: 600,
            idle: 300,
            steal: 100,
            ..Default::default()
        };
        full.contention = Some(rt::host::Contention::between(
            &rt::host::CpuTimes::default(),
            &after,
            100,
            30.0,
        ));
        full.states = vec![
            StateEntry {
                t_s: 0.0,
                state: "passive".into(),
                reason: "".into(),
            },
            StateEntry {
                t_s: 1.5,
                state: "fault".into(),
                reason: "stale_imu".into(),
            },
        ];
        full.sim = Some(SimOutcome {
            fell: true,
            distance_m: 1.234,
            commanded_distance_m: Some(2.0),
            vx_tracking_rms: None,
            pushes_applied: 2,
            ..Default::default()
        });
        let mut bare = Report::default();
        bare.counters.log_errors = 1;
        bare.counters.rejected_commands = 1;
        bare.contention = Some(rt::host::Contention {
            contended: false,
            ..full.contention.unwrap()
        });
        [full, bare]
    }

    #[test]
    fn the_table_prints_each_line_in_order_and_leaves_out_what_did_not_happen() {
        let [full, bare] = table_reports();
        let head = "stage                      count     p50 µs     p99 µs   p99.9 µs     max µs\n";
        // The lines other types write are taken from them: this checks the table's own text
        // and the order of everything.
        let expected = format!(
            "{head}\
             action_delay                1000      100.0      250.0      305.0      400.0\n\
             action_to_tick                50        5.0       12.5       15.2       20.0\n\
             delay_inference               30        3.0        7.5        9.2       12.0\n\
             delay_observation             20        2.0        5.0        6.1        8.0\n\
             delay_publish                 40        4.0       10.0       12.2       16.0\n\
             delay_sensor_age              10        1.0        2.5        3.0        4.0\n\
             inference                     70        7.0       17.5       21.4       28.0\n\
             tick_to_write                 60        6.0       15.0       18.3       24.0\n\
             \n\
             budget inference           p99 <=    2000.0 µs:    1234.6 µs  PASS\n\
             budget action_delay        max <=    2000.0 µs:    1234.6 µs  FAIL\n\
             budget control_jitter    p99.9 <=    2000.0 µs:    1234.6 µs  FAIL (no samples)\n\
             {}\n{}\n{}\n{}\
             \n\
             ticks 15000  missed 3 (overrun 1, late wake-up 2)  stale actions 4  invalid actions 5  \
             crc errors 6  policy swaps 7\n\
             command writes failed 10  actuator link reopened 12 time(s)\n\
             foreign samples dropped by control 11 (sent by a process outside the set)\n\
             actions control did not use for their policy's contract 13 (not yet checked against \
             the robot profile: a few at start, before the contract arrives; or refused: see \
             logs/control.log)\n\
             ALARM: the logger failed 14 writes (a full disk?), and could not write at the end; \
             see logs/logger.log\n\
             operator commands 8 (refused 9)  E-STOP LATCHED at the end\n\
             machine: {}\n\
             note: measured on a CONTENDED machine: the latencies and late wake-ups above \
             include time other work took\n\
             states: 0.00s passive → 1.50s fault (stale_imu)\n\
             sim: FELL  distance 1.23 m (commanded 2.000 m)  vx tracking rms -  pushes 2\n",
            full.trained_delay.as_ref().unwrap().line(),
            full.delay_parts.as_ref().unwrap().line(),
            full.policy_engine.as_ref().unwrap().line(),
            full.lock.as_ref().unwrap().lines(),
            full.contention.unwrap(),
        );
        assert_eq!(table(&full), expected);
        let expected = format!(
            "{head}\n\
             policy schedule and backend: not stated (no policy contract seen)\n\
             \n\
             ticks 0  missed 0 (overrun 0, late wake-up 0)  stale actions 0  invalid actions 0  \
             crc errors 0  policy swaps 0\n\
             ALARM: the logger failed 1 writes (a full disk?), then wrote again; see \
             logs/logger.log\n\
             operator commands 0 (refused 1)\n\
             machine: {}\n\
             states: \n",
            bare.contention.unwrap(),
        );
        assert_eq!(table(&bare), expected);
        assert!(table(&Report::default()).ends_with(
            "policy swaps 0\nmachine: contention unknown (/proc/stat unreadable)\nstates: \n"
        ));
    }
}
