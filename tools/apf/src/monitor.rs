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
    ControlStatus, Heartbeat, ImuSample, JointState, LatencySnapshot, Subscriber, heartbeat_states,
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
    /// Where the action delay goes (its parts' means).
    pub delay_parts: Option<crate::report::DelayParts>,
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

    /// Takes a heartbeat.
    pub fn heartbeat(&mut self, h: &Heartbeat) {
        if h.process_name() == "logger" {
            self.log = (h.errors, h.state == heartbeat_states::FAILING);
        }
    }

    /// The screen, at `now_ns` on the set's clock; `up_alive`: whether the set still runs.
    pub fn snapshot(&self, now_ns: u64, up_alive: bool) -> Snapshot {
        let stages = self
            .snapshots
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
            .collect();
        let budgets = gate_snapshots(&self.set.budgets, |stage| self.snapshots.get(stage))
            .unwrap_or_default();
        let st = self.last_status;
        Snapshot {
            bus: self.set.bus.clone(),
            run_dir: self.set.run_dir.clone(),
            up_alive,
            stages,
            budgets,
            counters: MonitorCounters {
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
            },
            safety: st.map(|s| SafetyView {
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
            }),
            processes: self.rows.clone(),
            contention: self.contention,
            trained_delay: self.set.policy.as_ref().and_then(|policy| {
                let s = self.snapshots.get("action_delay")?;
                crate::report::TrainedDelay::of(
                    &rt::latency::StageStats::from(s),
                    policy,
                    self.set.trained_action_delay_ms,
                )
            }),
            delay_parts: crate::report::DelayParts::of(
                &self
                    .snapshots
                    .iter()
                    .map(|(k, v)| (k.clone(), rt::latency::StageStats::from(v)))
                    .collect(),
            ),
        }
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
            heartbeats: bus.heartbeat()?.subscriber(512)?.trusting(peers),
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
    let n_budgets = s.budgets.len().max(1) as u16
        + u16::from(s.trained_delay.is_some())
        + u16::from(s.delay_parts.is_some());
    let n_procs = s.processes.len().max(1) as u16;
    let [head, stages, budgets, counters, procs, foot] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(n_stages + 3),
        Constraint::Length(n_budgets + 2),
        Constraint::Length(4),
        Constraint::Length(n_procs + 3),
        Constraint::Min(1),
    ])
    .areas(f.area());

    let (state, reason, for_s) = s
        .safety
        .as_ref()
        .map_or(("no control status yet", "", 0.0), |v| {
            (v.state.as_str(), v.reason.as_str(), v.for_s)
        });
    let mut head_spans = vec![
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
        head_spans.push(Span::raw(format!(" ({reason})")));
    }
    head_spans.push(Span::raw(format!(" for {for_s:.1}s")));
    if let Some(v) = &s.safety {
        if v.estop_latched {
            head_spans.push(Span::styled(
                "  E-STOP LATCHED (apf estop --release, then apf enable)",
                Style::default().fg(Color::Red).add_modifier(Modifier::BOLD),
            ));
        }
        head_spans.push(Span::raw(format!("  enabled by {}", v.enable_source)));
        if v.send_failures > 0 {
            head_spans.push(Span::styled(
                format!("  failed writes {}", v.send_failures),
                Style::default().fg(Color::Red),
            ));
        }
        if v.link_reopens > 0 {
            head_spans.push(Span::styled(
                format!("  link reopened {}", v.link_reopens),
                Style::default().fg(Color::Yellow),
            ));
        }
        if v.foreign_samples > 0 {
            head_spans.push(Span::styled(
                format!("  foreign samples {}", v.foreign_samples),
                Style::default().fg(Color::Red),
            ));
        }
        if v.rejected_commands > 0 {
            head_spans.push(Span::styled(
                format!("  refused commands {}", v.rejected_commands),
                Style::default().fg(Color::Red),
            ));
        }
    }
    if s.counters.log_errors > 0 {
        head_spans.push(Span::styled(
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
        head_spans.push(Span::styled(
            "  apf up is gone",
            Style::default().fg(Color::Red),
        ));
    }
    f.render_widget(Paragraph::new(Line::from(head_spans)), head);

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
    let rows = s.stages.iter().map(|(name, v)| {
        Row::new([
            name.clone(),
            v.count.to_string(),
            format!("{:.0}", v.rate_hz),
            us(v.p50_ns),
            us(v.p99_ns),
            us(v.p999_ns),
            us(v.max_ns),
        ])
    });
    let widths = [
        Constraint::Length(18),
        Constraint::Length(9),
        Constraint::Length(8),
        Constraint::Length(9),
        Constraint::Length(9),
        Constraint::Length(9),
        Constraint::Length(9),
    ];
    f.render_widget(
        Table::new(rows, widths)
            .header(header)
            .block(Block::default().borders(Borders::ALL).title(" latency ")),
        stages,
    );

    let budget_lines: Vec<Line<'_>> = if s.budgets.is_empty() {
        vec![Line::raw(
            budget_note.map_or("no budgets in the manifest".to_string(), |n| n.to_string()),
        )]
    } else {
        s.budgets
            .iter()
            .map(|v| {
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
            })
            .collect()
    };
    let mut budget_lines = budget_lines;
    if let Some(t) = &s.trained_delay {
        let color = if t.inside { Color::Green } else { Color::Red };
        budget_lines.push(Line::styled(t.line(), Style::default().fg(color)));
    }
    if let Some(d) = &s.delay_parts {
        budget_lines.push(Line::raw(d.line()));
    }
    f.render_widget(
        Paragraph::new(budget_lines)
            .block(Block::default().borders(Borders::ALL).title(" budgets ")),
        budgets,
    );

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
    f.render_widget(
        Paragraph::new(vec![counter_line, host_line])
            .block(Block::default().borders(Borders::ALL).title(" counters ")),
        counters,
    );

    let header = Row::new([
        "process", "pid", "alive", "restarts", "cpu %", "rss MiB", "state",
    ])
    .style(Style::default().add_modifier(Modifier::BOLD));
    let rows = s.processes.iter().map(|p| {
        Row::new([
            p.name.clone(),
            p.pid.map_or("-".to_string(), |x| x.to_string()),
            if p.alive { "yes" } else { "no" }.to_string(),
            p.restarts.to_string(),
            // Not measured (a remote monitor): "-".
            if p.cpu_percent.is_nan() {
                "-".to_string()
            } else {
                format!("{:.1}", p.cpu_percent)
            },
            if p.cpu_percent.is_nan() {
                "-".to_string()
            } else {
                format!("{:.1}", p.rss_bytes as f64 / (1024.0 * 1024.0))
            },
            p.state.clone(),
        ])
        .style(if p.alive {
            Style::default()
        } else {
            Style::default().fg(Color::Red)
        })
    });
    let widths = [
        Constraint::Length(12),
        Constraint::Length(8),
        Constraint::Length(6),
        Constraint::Length(9),
        Constraint::Length(7),
        Constraint::Length(8),
        Constraint::Length(6),
    ];
    f.render_widget(
        Table::new(rows, widths)
            .header(header)
            .block(Block::default().borders(Borders::ALL).title(" processes ")),
        procs,
    );
    f.render_widget(
        Paragraph::new(format!("q quits · run folder {}", s.run_dir))
            .style(Style::default().fg(Color::DarkGray)),
        foot,
    );
}
