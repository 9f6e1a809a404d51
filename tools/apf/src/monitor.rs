//! `apf monitor`: watch a running set live from another shell or over SSH.
//!
//! It finds the set by bus name (the registry entry `apf up` writes), subscribes to the latency
//! snapshots and the control status on the bus, reads the sensors' error counters, judges the
//! budgets of the manifest the set runs (`<run_dir>/manifest.toml`) and samples each process's
//! CPU and memory from `/proc`. The terminal UI redraws ~10 times a second; `q`, Esc or Ctrl-C
//! quits. `--once --json` collects for about a second and prints one snapshot instead.
//!
//! The monitor only watches: it never publishes, never signals a process, and a monitor that
//! is slow or killed cannot slow the set (subscribers with safe overflow drop the oldest).

use crate::manifest::Manifest;
use crate::status::{self, ProcSampler, ProcessRow, RunInfo};
use anyhow::Context as _;
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
use ratatui::layout::{Constraint, Layout};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Paragraph, Row, Table};
use rt::budget::{Budget, Verdict, gate_snapshots};
use serde::{Deserialize, Serialize};
use shm_types::{
    ControlStatus, Heartbeat, ImuSample, JointState, LatencySnapshot, PolicyContract, Subscriber,
    heartbeat_states,
};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// One stage as the monitor shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageView {
    /// Samples so far.
    pub count: u64,
    /// Median, ns.
    pub p50_ns: u64,
    /// 99th percentile, ns.
    pub p99_ns: u64,
    /// 99.9th percentile, ns.
    pub p999_ns: u64,
    /// Maximum, ns.
    pub max_ns: u64,
    /// Samples per second in the publisher's last interval.
    pub rate_hz: f64,
}

/// Counters shown under the tables.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct MonitorCounters {
    /// Control ticks run.
    pub control_ticks: u64,
    /// Control deadlines missed (`overrun_ticks + late_wakeup_ticks`).
    pub missed_ticks: u64,
    /// Missed through control's own work.
    pub overrun_ticks: u64,
    /// Missed with control's work inside its budget (woken late by the scheduler or host).
    pub late_wakeup_ticks: u64,
    /// Actions dropped as stale.
    pub stale_actions: u64,
    /// Actions dropped as invalid.
    pub invalid_actions: u64,
    /// Device frames dropped for bad CRCs (IMU + lower board).
    pub crc_errors: u64,
    /// Device frames dropped for bad framing (IMU + lower board).
    pub framing_errors: u64,
    /// Policy hot-swaps.
    pub policy_swaps: u64,
    /// The logger's failed writes (an alarm: a full disk, an I/O error).
    pub log_errors: u64,
    /// The logger cannot write now.
    pub log_failing: bool,
}

/// The safety state.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SafetyView {
    /// State name.
    pub state: String,
    /// Why it was entered ("" for none).
    pub reason: String,
    /// Seconds in this state.
    pub for_s: f64,
    /// When it was entered, on the set's monotonic clock (ns): the same value in two
    /// snapshots means no state change between them.
    pub since_ns: u64,
    /// A software e-stop is latched (`apf estop`; `apf estop --release` clears it).
    pub estop_latched: bool,
    /// Where the enable came from: "none", "joystick", "command", "auto".
    pub enable_source: String,
    /// Operator commands control accepted / refused.
    pub operator_commands: u64,
    /// Operator commands control refused (stale, from the future, another layout).
    pub rejected_commands: u64,
    /// Command writes to the actuators that failed.
    pub send_failures: u64,
    /// Samples control dropped as sent by a process outside the set (or another layout).
    pub foreign_samples: u64,
    /// Times control reopened the actuator link after it dropped.
    pub link_reopens: u64,
}

/// Everything one screen shows (and `--once --json` prints).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Snapshot {
    /// Bus root.
    pub bus: String,
    /// The run folder.
    pub run_dir: String,
    /// `apf up` still runs.
    pub up_alive: bool,
    /// Per-stage latency.
    pub stages: BTreeMap<String, StageView>,
    /// Budget verdicts (the running manifest's budgets).
    pub budgets: Vec<Verdict>,
    /// Counters.
    pub counters: MonitorCounters,
    /// Safety state (none before control published).
    pub safety: Option<SafetyView>,
    /// Processes.
    pub processes: Vec<ProcessRow>,
    /// How contended the machine is, over the last process sample's interval (~0.5 s):
    /// steal and CPU time used outside the set's processes.
    pub contention: Option<rt::host::Contention>,
    /// The measured action delay against the range the set's policy was trained with.
    pub trained_delay: Option<crate::report::TrainedDelay>,
    /// Where the action delay goes (its parts' means and p99s).
    pub delay_parts: Option<crate::report::DelayParts>,
    /// The action delay itself (mean and p99), beside its parts.
    pub action_delay: Option<rt::latency::StageStats>,
    /// The schedule and engine of the policy control drives, and why that engine.
    pub policy_engine: Option<crate::report::PolicyEngine>,
    /// Control's lock of its ticks to the IMU (none before control published).
    pub lock: Option<LockView>,
}

/// Control's tick lock to the IMU, from its status.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LockView {
    /// "locked", "slewing" or "free".
    pub state: String,
    /// Phase error, µs (positive: the tick comes later than the lock wants it).
    pub phase_error_us: f64,
    /// How long after an IMU sample the lock places the tick, µs.
    pub lead_us: f64,
    /// Times the lock fell back to the free grid.
    pub losses: u64,
}

/// What a watcher knows of the set besides the bus: the budgets it judges and the action
/// delays its policy was trained with. `apf up` writes it to `<run_dir>/set.json`, which the
/// telemetry bridge hands to a remote `apf monitor`; a local monitor computes it the same way.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SetView {
    /// The bus root.
    pub bus: String,
    /// The run folder (on the robot).
    pub run_dir: String,
    /// The manifest's budgets, its robot profile's first.
    pub budgets: Vec<Budget>,
    /// Why there are none (the manifest copy failed to load).
    pub budget_note: Option<String>,
    /// The set's policy, by name.
    pub policy: Option<String>,
    /// The action delays (ms) it was trained with.
    pub trained_action_delay_ms: Option<[f64; 2]>,
}

impl SetView {
    /// From a running set's registry entry: its manifest copy and the policy config it names.
    pub fn of(info: &RunInfo) -> SetView {
        let (budgets, budget_note, trained) =
            match Manifest::load_copy(&info.manifest, &info.manifest_origin) {
                Ok((m, origin)) => {
                    let trained = m
                        .policy_config(&info.run_dir, &origin)
                        .and_then(|p| inference::PolicyConfig::load(&p).ok())
                        .map(|l| {
                            let c = l.config.contract();
                            (l.config.policy.name.clone(), c.action_delay_ms)
                        });
                    (m.budgets, None, trained)
                }
                Err(e) => (Vec::new(), Some(format!("{e:#}")), None),
            };
        SetView {
            bus: info.bus.clone(),
            run_dir: info.run_dir.display().to_string(),
            budgets,
            budget_note,
            trained_action_delay_ms: trained.as_ref().and_then(|t| t.1),
            policy: trained.map(|t| t.0),
        }
    }

    /// Writes `<run_dir>/set.json` (by `apf up`, once the set is registered).
    pub fn write(&self, run_dir: &std::path::Path) -> anyhow::Result<()> {
        let path = run_dir.join("set.json");
        std::fs::write(&path, serde_json::to_string_pretty(self)?)
            .with_context(|| format!("cannot write {}", path.display()))
    }
}

/// The latest of everything a monitor shows, wherever it came from (the bus here, or Zenoh
/// for `apf monitor --remote`).
#[derive(Debug, Default)]
pub struct View {
    /// The set.
    pub set: SetView,
    /// The newest snapshot of each stage.
    pub snapshots: BTreeMap<String, LatencySnapshot>,
    /// Control's last status.
    pub last_status: Option<ControlStatus>,
    /// The logger's last heartbeat: (errors, failing).
    pub log: (u64, bool),
    /// The IMU's (crc, framing) error counters.
    pub imu_errors: (u64, u64),
    /// The lower board's (crc, framing) error counters.
    pub joint_errors: (u64, u64),
    /// Processes.
    pub rows: Vec<ProcessRow>,
    /// Machine contention (a local monitor only).
    pub contention: Option<rt::host::Contention>,
    /// The newest policy contract of each policy id, with when it arrived.
    pub contracts: BTreeMap<u32, (u64, PolicyContract)>,
}

impl View {
    /// Takes a latency snapshot (cumulative: the newest of each stage is kept).
    pub fn latency(&mut self, s: LatencySnapshot) {
        let name = s.stage_name().to_string();
        let newer = self
            .snapshots
            .get(&name)
            .is_none_or(|old| s.header.publish_time_ns >= old.header.publish_time_ns);
        if newer {
            self.snapshots.insert(name, s);
        }
    }

    /// Takes a policy contract (its inference process's schedule and engine).
    pub fn contract(&mut self, c: PolicyContract) {
        self.contracts
            .insert(c.policy_id, (c.header.publish_time_ns, c));
    }

    /// Takes a heartbeat.
    pub fn heartbeat(&mut self, h: &Heartbeat) {
        if h.process_name() == "logger" {
            self.log = (h.errors, h.state == heartbeat_states::FAILING);
        }
    }

    /// The screen, at `now_ns` on the set's clock; `up_alive`: whether the set still runs.
    pub fn snapshot(&self, now_ns: u64, up_alive: bool) -> Snapshot {
        let budgets = gate_snapshots(&self.set.budgets, |stage| self.snapshots.get(stage))
            .unwrap_or_default();
        let st = self.last_status;
        Snapshot {
            bus: self.set.bus.clone(),
            run_dir: self.set.run_dir.clone(),
            up_alive,
            stages: self.stage_views(),
            budgets,
            counters: self.counters(),
            safety: st.map(|s| safety_view(&s, now_ns)),
            processes: self.rows.clone(),
            contention: self.contention,
            trained_delay: self.trained_delay(),
            delay_parts: crate::report::DelayParts::of(
                &self
                    .snapshots
                    .iter()
                    .map(|(k, v)| (k.clone(), rt::latency::StageStats::from(v)))
                    .collect(),
            ),
            action_delay: self
                .snapshots
                .get("action_delay")
                .map(rt::latency::StageStats::from),
            lock: st.map(|s| LockView {
                state: shm_types::lock_states::name(s.lock_state).to_string(),
                phase_error_us: s.lock_phase_error_ns as f64 / 1e3,
                lead_us: s.lock_lead_ns as f64 / 1e3,
                losses: s.lock_losses,
            }),
            policy_engine: crate::report::PolicyEngine::pick(
                &self.contracts,
                st.map(|s| s.active_policy_id).filter(|id| *id != 0),
            ),
        }
    }

    /// Each stage's newest snapshot as a row: its percentiles and its rate over the
    /// snapshot's interval (0 for an empty interval).
    fn stage_views(&self) -> BTreeMap<String, StageView> {
        self.snapshots
            .iter()
            .map(|(k, s)| {
                (
                    k.clone(),
                    StageView {
                        count: s.count,
                        p50_ns: s.p50_ns,
                        p99_ns: s.p99_ns,
                        p999_ns: s.p999_ns,
                        max_ns: s.max_ns,
                        rate_hz: if s.interval_ns > 0 {
                            s.interval_count as f64 * 1e9 / s.interval_ns as f64
                        } else {
                            0.0
                        },
                    },
                )
            })
            .collect()
    }

    /// Control's counters from its last status (zero before one came), the device links'
    /// error counters and the logger's.
    fn counters(&self) -> MonitorCounters {
        let st = self.last_status;
        MonitorCounters {
            control_ticks: st.map_or(0, |s| s.ticks),
            missed_ticks: st.map_or(0, |s| s.missed_ticks),
            overrun_ticks: st.map_or(0, |s| s.overrun_ticks),
            late_wakeup_ticks: st.map_or(0, |s| s.late_wakeup_ticks),
            stale_actions: st.map_or(0, |s| s.stale_actions),
            invalid_actions: st.map_or(0, |s| s.invalid_actions),
            crc_errors: self.imu_errors.0 + self.joint_errors.0,
            framing_errors: self.imu_errors.1 + self.joint_errors.1,
            policy_swaps: st.map_or(0, |s| s.policy_swaps),
            log_errors: self.log.0,
            log_failing: self.log.1,
        }
    }

    /// The action delay against the range the set's policy was trained with (`None` without
    /// a policy or an `action_delay` snapshot with samples).
    fn trained_delay(&self) -> Option<crate::report::TrainedDelay> {
        let policy = self.set.policy.as_ref()?;
        let s = self.snapshots.get("action_delay")?;
        crate::report::TrainedDelay::of(
            &rt::latency::StageStats::from(s),
            policy,
            self.set.trained_action_delay_ms,
        )
    }
}

/// The safety state in control's status `s`, how long it has held at `now_ns`, and the
/// operator and link counters beside it.
fn safety_view(s: &ControlStatus, now_ns: u64) -> SafetyView {
    SafetyView {
        state: s.state().name().to_string(),
        reason: s.reason().name().to_string(),
        for_s: now_ns.saturating_sub(s.state_since_ns) as f64 / 1e9,
        since_ns: s.state_since_ns,
        estop_latched: s.estop_latched != 0,
        enable_source: crate::operator::enable_source_name(s.enable_source).to_string(),
        operator_commands: s.operator_commands,
        rejected_commands: s.rejected_commands,
        send_failures: s.send_failures,
        foreign_samples: s.foreign_samples,
        link_reopens: s.link_reopens,
    }
}

/// Subscriptions on the bus and the view they feed.
struct Watcher {
    // Believes only the set's processes (a stray `control_status` publisher must not show).
    _peers: shm_types::PeerWatch,
    info: RunInfo,
    view: View,
    latency: Subscriber<LatencySnapshot>,
    status: Subscriber<ControlStatus>,
    imu: Subscriber<ImuSample>,
    joints: Subscriber<JointState>,
    heartbeats: Subscriber<Heartbeat>,
    contracts: Subscriber<PolicyContract>,
    sampler: ProcSampler,
    last_proc_sample: Option<Instant>,
    host_base: Option<(rt::host::CpuTimes, Option<u64>, Instant)>,
    _bus: shm_types::Bus,
}

impl core::fmt::Debug for Watcher {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Watcher")
            .field("bus", &self.info.bus)
            .finish()
    }
}

impl Watcher {
    fn attach(bus_root: &str) -> anyhow::Result<Watcher> {
        let info = status::find_run(bus_root)?;
        let set = SetView::of(&info);
        let bus = shm_types::Bus::new(bus_root, &format!("apf-monitor-{}", std::process::id()))?;
        let watch =
            anyhow::Context::with_context(shm_types::PeerWatch::start(&info.run_dir), || {
                format!("reading the process registry in {}", info.run_dir.display())
            })?;
        let peers = Some(watch.peers());
        Ok(Watcher {
            _peers: watch,
            latency: bus.latency()?.subscriber(512)?.trusting(peers.clone()),
            status: bus
                .control_status()?
                .subscriber(64)?
                .trusting(peers.clone()),
            imu: bus.imu()?.subscriber(1)?.trusting(peers.clone()),
            joints: bus.joint_state()?.subscriber(1)?.trusting(peers.clone()),
            heartbeats: bus.heartbeat()?.subscriber(512)?.trusting(peers.clone()),
            contracts: bus.policy_contract()?.subscriber(16)?.trusting(peers),
            info,
            view: View {
                set,
                ..View::default()
            },
            sampler: ProcSampler::default(),
            last_proc_sample: None,
            host_base: None,
            _bus: bus,
        })
    }

    fn poll(&mut self) {
        while let Ok(Some(s)) = self.latency.recv() {
            self.view.latency(s);
        }
        while let Ok(Some(s)) = self.status.recv() {
            self.view.last_status = Some(s);
        }
        while let Ok(Some(h)) = self.heartbeats.recv() {
            self.view.heartbeat(&h);
        }
        while let Ok(Some(c)) = self.contracts.recv() {
            self.view.contract(c);
        }
        if let Ok(Some(s)) = self.imu.latest() {
            self.view.imu_errors = (s.crc_errors as u64, s.framing_errors as u64);
        }
        if let Ok(Some(s)) = self.joints.latest() {
            self.view.joint_errors = (s.crc_errors as u64, s.framing_errors as u64);
        }
        // CPU% over ~1 s reads steadier than over one frame.
        if self
            .last_proc_sample
            .is_none_or(|t| t.elapsed() >= Duration::from_millis(500))
        {
            self.view.rows = self.sampler.sample(&status::processes(&self.info.run_dir));
            self.last_proc_sample = Some(Instant::now());
            self.sample_host();
        }
    }

    /// Contention since the previous call: the machine's counters against the set's CPU
    /// time, which the process rows give as percent of one core over about the same interval.
    fn sample_host(&mut self) {
        let Ok(now) = rt::host::CpuTimes::read() else {
            return;
        };
        let tasks = rt::host::all_tasks_cpu_ticks().ok();
        if let Some((base, base_tasks, at)) = self.host_base {
            let window_s = at.elapsed().as_secs_f64();
            // Tick accounting is 10 ms coarse: a shorter window than the rows' would be noise.
            if window_s < 0.4 {
                return;
            }
            let own_core_s: f64 = self
                .view
                .rows
                .iter()
                .map(|r| r.cpu_percent / 100.0)
                .sum::<f64>()
                * window_s;
            let own_ticks = (own_core_s * rt::host::clock_ticks_per_s() as f64).round() as u64;
            self.view.contention = Some(match (base_tasks, tasks) {
                (Some(a), Some(b)) => rt::host::Contention::between_tasks(
                    &base,
                    &now,
                    own_ticks,
                    b.saturating_sub(a),
                    window_s,
                ),
                _ => rt::host::Contention::between(&base, &now, own_ticks, window_s),
            });
        }
        self.host_base = Some((now, tasks, Instant::now()));
    }

    fn snapshot(&self) -> Snapshot {
        self.view
            .snapshot(shm_types::monotonic_ns(), status::pid_alive(self.info.pid))
    }
}

/// `apf monitor --once --json`: collects for `collect`, prints one snapshot.
pub fn once_json(bus: &str, collect: Duration) -> anyhow::Result<()> {
    let mut w = Watcher::attach(bus)?;
    let end = Instant::now() + collect;
    w.poll();
    while Instant::now() < end {
        std::thread::sleep(Duration::from_millis(50));
        w.poll();
    }
    // The last CPU reading is up to ~1 s old: take a fresh one (over >= 0.5 s).
    w.last_proc_sample = None;
    w.poll();
    println!("{}", serde_json::to_string_pretty(&w.snapshot())?);
    Ok(())
}

/// What the terminal UI draws from: the bus here, or a bridge over Zenoh.
pub trait Source {
    /// Takes everything that arrived.
    fn poll(&mut self);
    /// The screen.
    fn snapshot(&self) -> Snapshot;
    /// Why there are no budgets, if so.
    fn budget_note(&self) -> Option<&str>;
}

impl Source for Watcher {
    fn poll(&mut self) {
        Watcher::poll(self)
    }
    fn snapshot(&self) -> Snapshot {
        Watcher::snapshot(self)
    }
    fn budget_note(&self) -> Option<&str> {
        self.view.set.budget_note.as_deref()
    }
}

/// `apf monitor`: the live terminal UI.
pub fn run_tui(bus: &str) -> anyhow::Result<()> {
    tui(Watcher::attach(bus)?)
}

/// The live terminal UI on any source.
pub fn tui(mut w: impl Source) -> anyhow::Result<()> {
    let mut terminal = ratatui::try_init()
        .map_err(|e| anyhow::anyhow!("cannot open the terminal for the monitor UI: {e}"))?;
    let result = (|| -> anyhow::Result<()> {
        loop {
            w.poll();
            let snap = w.snapshot();
            terminal.draw(|f| draw(f, &snap, w.budget_note()))?;
            if event::poll(Duration::from_millis(100))?
                && let Event::Key(k) = event::read()?
                && k.kind == KeyEventKind::Press
                && (matches!(k.code, KeyCode::Char('q') | KeyCode::Esc)
                    || (k.code == KeyCode::Char('c')
                        && k.modifiers.contains(KeyModifiers::CONTROL)))
            {
                return Ok(());
            }
        }
    })();
    ratatui::restore();
    result
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1e3)
}

fn state_color(state: &str) -> Color {
    match state {
        "policy" => Color::Green,
        "stand_up" => Color::Yellow,
        "passive" => Color::Cyan,
        _ => Color::Red,
    }
}

fn draw(f: &mut ratatui::Frame<'_>, s: &Snapshot, budget_note: Option<&str>) {
    let n_stages = s.stages.len().max(1) as u16;
    let n_budgets = s.budgets.len().max(1) as u16 + u16::from(s.trained_delay.is_some());
    let n_delay = delay_lines(s).len() as u16;
    let n_procs = s.processes.len().max(1) as u16;
    let [head, stages, budgets, delay, counters, procs, foot] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(n_stages + 3),
        Constraint::Length(n_budgets + 2),
        Constraint::Length(n_delay + 2),
        Constraint::Length(4),
        Constraint::Length(n_procs + 3),
        Constraint::Min(1),
    ])
    .areas(f.area());
    f.render_widget(Paragraph::new(head_line(s)), head);
    f.render_widget(stage_table(s), stages);
    f.render_widget(
        Paragraph::new(budget_lines(s, budget_note))
            .block(Block::default().borders(Borders::ALL).title(" budgets ")),
        budgets,
    );
    f.render_widget(
        Paragraph::new(delay_lines(s)).block(
            Block::default()
                .borders(Borders::ALL)
                .title(" action delay "),
        ),
        delay,
    );
    f.render_widget(
        Paragraph::new(counter_lines(s))
            .block(Block::default().borders(Borders::ALL).title(" counters ")),
        counters,
    );
    f.render_widget(process_table(s), procs);
    f.render_widget(
        Paragraph::new(format!("q quits · run folder {}", s.run_dir))
            .style(Style::default().fg(Color::DarkGray)),
        foot,
    );
}

/// The top line: bus, safety state and what needs an operator's eye.
fn head_line(s: &Snapshot) -> Line<'static> {
    let (state, reason, for_s) = s
        .safety
        .as_ref()
        .map_or(("no control status yet", "", 0.0), |v| {
            (v.state.as_str(), v.reason.as_str(), v.for_s)
        });
    let mut spans = vec![
        Span::styled(
            format!("apf monitor  bus {}  ", s.bus),
            Style::default().add_modifier(Modifier::BOLD),
        ),
        Span::raw("state "),
        Span::styled(
            state.to_string(),
            Style::default()
                .fg(state_color(state))
                .add_modifier(Modifier::BOLD),
        ),
    ];
    if !reason.is_empty() {
        spans.push(Span::raw(format!(" ({reason})")));
    }
    spans.push(Span::raw(format!(" for {for_s:.1}s")));
    if let Some(v) = &s.safety {
        spans.extend(safety_spans(v));
    }
    if s.counters.log_errors > 0 {
        spans.push(Span::styled(
            format!(
                "  LOG {} ({} failed writes)",
                if s.counters.log_failing {
                    "NOT WRITTEN"
                } else {
                    "recovered"
                },
                s.counters.log_errors
            ),
            Style::default().fg(Color::Red).add_modifier(Modifier::BOLD),
        ));
    }
    if !s.up_alive {
        spans.push(Span::styled(
            "  apf up is gone",
            Style::default().fg(Color::Red),
        ));
    }
    Line::from(spans)
}

/// The safety view's alarms: a latched e-stop, the enable's source, link and command trouble.
fn safety_spans(v: &SafetyView) -> Vec<Span<'static>> {
    let red = Style::default().fg(Color::Red);
    let mut spans = Vec::new();
    if v.estop_latched {
        spans.push(Span::styled(
            "  E-STOP LATCHED (apf estop --release, then apf enable)",
            red.add_modifier(Modifier::BOLD),
        ));
    }
    spans.push(Span::raw(format!("  enabled by {}", v.enable_source)));
    let counted = [
        (v.send_failures, "failed writes", red),
        (
            v.link_reopens,
            "link reopened",
            Style::default().fg(Color::Yellow),
        ),
        (v.foreign_samples, "foreign samples", red),
        (v.rejected_commands, "refused commands", red),
    ];
    for (n, what, style) in counted {
        if n > 0 {
            spans.push(Span::styled(format!("  {what} {n}"), style));
        }
    }
    spans
}

/// Every stage's percentiles and rate.
fn stage_table(s: &Snapshot) -> Table<'static> {
    let header = Row::new([
        "stage",
        "count",
        "rate Hz",
        "p50 µs",
        "p99 µs",
        "p99.9 µs",
        "max µs",
    ])
    .style(Style::default().add_modifier(Modifier::BOLD));
    let rows: Vec<Row<'static>> = s
        .stages
        .iter()
        .map(|(name, v)| {
            Row::new([
                name.clone(),
                v.count.to_string(),
                format!("{:.0}", v.rate_hz),
                us(v.p50_ns),
                us(v.p99_ns),
                us(v.p999_ns),
                us(v.max_ns),
            ])
        })
        .collect();
    let widths = [
        Constraint::Length(18),
        Constraint::Length(9),
        Constraint::Length(8),
        Constraint::Length(9),
        Constraint::Length(9),
        Constraint::Length(9),
        Constraint::Length(9),
    ];
    Table::new(rows, widths)
        .header(header)
        .block(Block::default().borders(Borders::ALL).title(" latency "))
}

/// The budget verdicts and the measured delay against the trained range.
fn budget_lines(s: &Snapshot, budget_note: Option<&str>) -> Vec<Line<'static>> {
    let mut lines: Vec<Line<'static>> = if s.budgets.is_empty() {
        vec![Line::raw(
            budget_note.map_or("no budgets in the manifest".to_string(), |n| n.to_string()),
        )]
    } else {
        s.budgets.iter().map(budget_line).collect()
    };
    if let Some(t) = &s.trained_delay {
        let color = if t.inside { Color::Green } else { Color::Red };
        lines.push(Line::styled(t.line(), Style::default().fg(color)));
    }
    lines
}

fn budget_line(v: &Verdict) -> Line<'static> {
    let p = if v.percentile >= 100.0 {
        "max".to_string()
    } else {
        format!("p{}", v.percentile)
    };
    let (verdict, color) = if v.ok {
        ("PASS", Color::Green)
    } else if v.samples == 0 {
        ("NO SAMPLES", Color::Yellow)
    } else {
        ("FAIL", Color::Red)
    };
    Line::from(vec![
        Span::raw(format!(
            "{:<16} {:>6} {:>10} µs <= {:>10} µs  ",
            v.name,
            p,
            us(v.observed_ns),
            us(v.limit_ns)
        )),
        Span::styled(
            verdict,
            Style::default().fg(color).add_modifier(Modifier::BOLD),
        ),
    ])
}

/// Where the action delay goes, part by part (mean, p99, share of the mean with a bar), its
/// total, and the schedule and engine the policy runs on.
fn delay_lines(s: &Snapshot) -> Vec<Line<'static>> {
    let bold = Style::default().add_modifier(Modifier::BOLD);
    let mut lines = Vec::new();
    match &s.delay_parts {
        Some(d) => {
            lines.push(Line::styled(
                format!(
                    "{:<16} {:>9} {:>9} {:>6}",
                    "part", "mean µs", "p99 µs", "share"
                ),
                bold,
            ));
            for p in &d.parts {
                let name = p.stage.trim_start_matches("delay_").replace('_', " ");
                let bar = "█".repeat((p.share * 30.0).round() as usize);
                lines.push(Line::raw(format!(
                    "{name:<16} {:>9.1} {:>9.1} {:>5.0} % {bar}",
                    p.mean_us,
                    p.p99_us,
                    p.share * 100.0
                )));
            }
            let p99 = s.action_delay.map_or(0.0, |a| a.p99_ns as f64 / 1e3);
            lines.push(Line::styled(
                format!(
                    "{:<16} {:>9.1} {:>9.1}   (parts' means add up to {:.1})",
                    "action delay", d.mean_us, p99, d.sum_us
                ),
                bold,
            ));
        }
        None => lines.push(Line::raw("no applied actions yet: no delay parts")),
    }
    lines.push(match &s.policy_engine {
        Some(e) => Line::raw(e.line()),
        None => Line::raw("schedule and backend: no policy contract seen yet"),
    });
    if let Some(l) = &s.lock {
        let color = match l.state.as_str() {
            "locked" => Color::Green,
            "slewing" => Color::Yellow,
            _ => Color::Cyan,
        };
        lines.push(Line::from(vec![
            Span::raw("tick lock to the IMU: "),
            Span::styled(
                l.state.clone(),
                Style::default().fg(color).add_modifier(Modifier::BOLD),
            ),
            Span::raw(format!(
                ", phase error {:+.1} µs, lead {:.0} µs, lost {} time(s)",
                l.phase_error_us, l.lead_us, l.losses
            )),
        ]));
    }
    lines
}

/// Control's counters and how contended the host is.
fn counter_lines(s: &Snapshot) -> Vec<Line<'static>> {
    let c = &s.counters;
    let warn = |n: u64| {
        if n == 0 {
            Style::default()
        } else {
            Style::default().fg(Color::Red)
        }
    };
    let counter_line = Line::from(vec![
        Span::raw(format!("ticks {}  ", c.control_ticks)),
        Span::styled(
            format!(
                "missed {} (overrun {}, late {})",
                c.missed_ticks, c.overrun_ticks, c.late_wakeup_ticks
            ),
            warn(c.overrun_ticks),
        ),
        Span::raw("  "),
        Span::styled(format!("stale {}", c.stale_actions), warn(c.stale_actions)),
        Span::raw("  "),
        Span::styled(
            format!("invalid {}", c.invalid_actions),
            warn(c.invalid_actions),
        ),
        Span::raw("  "),
        Span::styled(format!("crc {}", c.crc_errors), warn(c.crc_errors)),
        Span::raw("  "),
        Span::styled(
            format!("dropped frames {}", c.framing_errors),
            warn(c.framing_errors),
        ),
        Span::raw(format!("  swaps {}", c.policy_swaps)),
    ]);
    let host_line = Line::from(vec![match &s.contention {
        Some(h) => Span::styled(
            format!(
                "host: steal {:.1} % outside {:.1} % ({})",
                h.steal_pct,
                h.outside_cpu_pct,
                h.verdict()
            ),
            if h.contended {
                Style::default().fg(Color::Yellow)
            } else {
                Style::default()
            },
        ),
        None => Span::raw("host: contention unknown"),
    }]);
    vec![counter_line, host_line]
}

/// Each process: pid, alive, restarts, CPU, memory, state.
fn process_table(s: &Snapshot) -> Table<'static> {
    let header = Row::new([
        "process", "pid", "alive", "restarts", "cpu %", "rss MiB", "state",
    ])
    .style(Style::default().add_modifier(Modifier::BOLD));
    // Not measured (a remote monitor): "-".
    let measured = |p: &ProcessRow, v: f64| {
        if p.cpu_percent.is_nan() {
            "-".to_string()
        } else {
            format!("{v:.1}")
        }
    };
    let rows: Vec<Row<'static>> = s
        .processes
        .iter()
        .map(|p| {
            Row::new([
                p.name.clone(),
                p.pid.map_or("-".to_string(), |x| x.to_string()),
                if p.alive { "yes" } else { "no" }.to_string(),
                p.restarts.to_string(),
                measured(p, p.cpu_percent),
                measured(p, p.rss_bytes as f64 / (1024.0 * 1024.0)),
                p.state.clone(),
            ])
            .style(if p.alive {
                Style::default()
            } else {
                Style::default().fg(Color::Red)
            })
        })
        .collect();
    let widths = [
        Constraint::Length(12),
        Constraint::Length(8),
        Constraint::Length(6),
        Constraint::Length(9),
        Constraint::Length(7),
        Constraint::Length(8),
        Constraint::Length(6),
    ];
    Table::new(rows, widths)
        .header(header)
        .block(Block::default().borders(Borders::ALL).title(" processes "))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratatui::backend::TestBackend;

    fn stage(name: &str, mean_us: u64, p99_us: u64) -> LatencySnapshot {
        LatencySnapshot {
            stage: shm_types::fixed_str(name),
            count: 500,
            p50_ns: mean_us * 1000,
            p99_ns: p99_us * 1000,
            p999_ns: p99_us * 1000,
            max_ns: p99_us * 1000,
            mean_ns: mean_us * 1000,
            interval_count: 5,
            interval_ns: 100_000_000,
            ..Default::default()
        }
    }

    /// The screen as text, drawn into a test terminal.
    fn screen(s: &Snapshot) -> String {
        let mut t = ratatui::Terminal::new(TestBackend::new(120, 60)).unwrap();
        t.draw(|f| draw(f, s, None)).unwrap();
        let buf = t.backend().buffer();
        (0..buf.area.height)
            .map(|y| {
                (0..buf.area.width)
                    .map(|x| buf[(x, y)].symbol())
                    .collect::<String>()
            })
            .collect::<Vec<_>>()
            .join("\n")
    }

    #[test]
    fn the_screen_shows_each_delay_part_the_total_and_the_policys_schedule_and_engine() {
        let mut v = View::default();
        // Parts adding up to a 1000 µs mean: sensor age 400, observation 10, inference 20,
        // publish 30, action → tick 500, tick → write 40.
        let means = [400, 10, 20, 30, 500, 40];
        for (name, mean) in control::ACTION_DELAY_PARTS.iter().zip(means) {
            v.latency(stage(name, mean, mean * 2));
        }
        v.latency(stage("action_delay", 1000, 1900));
        let mut c = PolicyContract {
            policy_id: 0x6604_f588,
            engine: shm_types::policy_engines::MLP,
            engine_reason: shm_types::engine_reasons::MLP_MATCHES,
            engine_max_delta: 2.5e-7,
            engine_check_frames: 256,
            schedule: shm_types::fixed_str("grid"),
            ..Default::default()
        };
        v.contract(c);
        // Another policy's contract (a swap's candidate) while control drives the first.
        c.policy_id = 0x1234_5678;
        c.engine = shm_types::policy_engines::ORT;
        c.header.publish_time_ns = 5;
        v.contract(c);
        v.last_status = Some(ControlStatus {
            active_policy_id: 0x6604_f588,
            lock_state: shm_types::lock_states::LOCKED,
            lock_phase_error_ns: -12_300,
            lock_lead_ns: 310_000,
            lock_losses: 1,
            ..Default::default()
        });
        let snap = v.snapshot(0, true);
        let d = snap.delay_parts.as_ref().expect("every part has samples");
        assert_eq!(d.parts.len(), control::ACTION_DELAY_PARTS.len());
        assert!(
            (d.sum_us - 1000.0).abs() < 1e-9 && d.mean_us == 1000.0,
            "{d:?}"
        );
        let e = snap.policy_engine.as_ref().unwrap();
        assert_eq!((e.backend.as_str(), e.schedule.as_str()), ("mlp", "grid"));
        let text = screen(&snap);
        for want in [
            "action delay",
            "sensor age",
            "observation",
            "inference",
            "action to tick",
            "tick to write",
            "1900.0",
            "policy 0x6604f588: schedule grid, backend mlp",
            "max |Δaction| 2.5e-7 <= 1e-5",
            "tick lock to the IMU: locked, phase error -12.3 µs, lead 310 µs, lost 1 time(s)",
        ] {
            assert!(text.contains(want), "`{want}` missing:\n{text}");
        }
        // Shares: action → tick is half the mean, drawn as the longest bar.
        let row = text.lines().find(|l| l.contains("action to tick")).unwrap();
        assert!(
            row.contains(" 50 %") && row.contains(&"█".repeat(15)),
            "{row}"
        );
        // Without applied actions or a contract, the panel says so.
        let text = screen(&View::default().snapshot(0, true));
        assert!(text.contains("no applied actions yet"), "{text}");
        assert!(text.contains("no policy contract seen yet"), "{text}");
    }
}
