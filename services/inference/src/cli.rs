//! The `apf-inference` command line, shared by the binary and `apf service inference`.

use crate::observation::SensorFrame;
use crate::schedule::{Schedule, Timing};
use crate::select::BackendRequest;
use crate::service::{self, RunReport, ServiceOptions};
use anyhow::Context as _;
use clap::Parser;
use std::path::PathBuf;
use std::time::Duration;

/// Runs an ONNX policy at its rate: IMU + joint state + joystick in, policy actions out.
#[derive(Debug, Parser)]
#[command(name = "apf-inference", version)]
struct Cli {
    /// `--cpu`, `--priority`, `--duration` (rt::node).
    #[command(flatten)]
    common: rt::node::CommonArgs,
    /// Policy config (TOML); model paths in it are relative to it.
    #[arg(long)]
    config: PathBuf,
    /// Robot profile (TOML) the policy's contract is checked against before it runs: any
    /// refused difference (joint order, default pose, gains, action scale or clip, rate,
    /// trained delay range) is a start-up error naming the key and both values. It also sets
    /// the inference budget.
    #[arg(long)]
    profile: Option<PathBuf>,
    /// Inference engine: auto (mlp where it runs the graph and its actions match ONNX
    /// Runtime's to 1e-5 on the check frames, else ort), ort (ONNX Runtime), tract (pure Rust;
    /// only in a build with the `tract` feature) or mlp (built-in engine for
    /// multi-layer-perceptron graphs, the fastest at batch 1; refused unless it passes the same
    /// check).
    #[arg(long, default_value = "auto", value_parser = backend_in_build)]
    backend: BackendRequest,
    /// Instance number (two inference processes run during a hot-swap).
    #[arg(long, default_value_t = 0)]
    instance: u16,
    /// Start as a hot-swap candidate: actions are marked SHADOW (computed and published, not
    /// for control to apply) until control reports this policy active, then never again.
    #[arg(long)]
    shadow: bool,
    /// When the policy steps: `locked` (the default: on the arrival of every period-th IMU
    /// sample, awaited in a --window-us window; control locks its ticks to the same samples),
    /// `grid` (deadlines k·period + --phase-offset-us), `before-tick` (a lead before the
    /// control tick that applies the action: --lead-us, or --margin-us plus the recent steps'
    /// 90th percentile), `on-imu` / `on-joints` (as before-tick, but started by the arrival of
    /// a new IMU sample / joint state within --window-us before that).
    #[arg(long, value_enum, default_value_t = Schedule::Locked)]
    schedule: Schedule,
    /// `grid`: deadlines are k·period + this offset on CLOCK_MONOTONIC, µs. With control's
    /// 500 Hz ticks on multiples of 2 ms, 1000 puts inference half-way between two control
    /// ticks.
    #[arg(long, default_value_t = 1000)]
    phase_offset_us: u64,
    /// Aligned schedules: the least time between an action's publication and the control
    /// tick that applies it, µs.
    #[arg(long, default_value_t = 50)]
    margin_us: u64,
    /// Aligned schedules: a fixed lead before the control tick, µs (default: adapted, the
    /// margin plus the 90th percentile of the last 50 steps).
    #[arg(long)]
    lead_us: Option<u64>,
    /// `on-imu` / `on-joints`: how long before the step's start the trigger sample is
    /// awaited, µs: shorter than the trigger's period (2000 for a 500 Hz IMU), or an older
    /// sample can start the step. `locked`: the window around the sample's due time.
    #[arg(long, default_value_t = 1000)]
    window_us: u64,
    /// IMU or joint state older than this is stale: no action is published, ms.
    #[arg(long, default_value_t = 50.0)]
    max_sensor_age_ms: f64,
    /// Joystick (and control status) older than this is ignored, ms.
    #[arg(long, default_value_t = 500.0)]
    command_timeout_ms: f64,
    /// Write the run report (counters, stage percentiles, budget verdicts) as JSON here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Exit with status 2 when the inference budget fails.
    #[arg(long)]
    gate: bool,
    /// Load and check the config and models, run one step on a neutral frame, and exit.
    #[arg(long)]
    check: bool,
}

/// `--backend`: a request this build can serve (tract is refused without the `tract` feature,
/// naming the command that builds it in).
fn backend_in_build(s: &str) -> Result<BackendRequest, String> {
    let request: BackendRequest = s.parse()?;
    if let BackendRequest::Forced(kind) = request {
        kind.check_built().map_err(|e| e.to_string())?;
    }
    Ok(request)
}

/// Parses the process's arguments (without a program name) as the process will, so a launcher
/// refuses what the process would before starting it (an unknown flag, an engine this build
/// leaves out).
pub fn check_args(args: &[String]) -> anyhow::Result<()> {
    let argv = std::iter::once("apf-inference".to_string()).chain(args.iter().cloned());
    // clap's first line, once (its source would repeat the reason; its help hint is for a
    // terminal).
    Cli::try_parse_from(argv).map_err(|e| {
        let text = e.to_string();
        let first = text.lines().next().unwrap_or_default();
        anyhow::anyhow!("{}", first.trim_start_matches("error: "))
    })?;
    Ok(())
}

/// Runs the inference process from its command line (`args[0]` is the program name), as the
/// `apf-inference` binary and `apf service inference ...` do. Installs a `tracing` subscriber
/// unless one is already set.
pub fn main_from_args(args: Vec<String>) -> anyhow::Result<()> {
    let cli = Cli::try_parse_from(args)?;
    if cli.check {
        return check(&cli);
    }
    let ms = |v: f64, flag: &str| -> anyhow::Result<u64> {
        anyhow::ensure!(v.is_finite() && v > 0.0, "--{flag} must be > 0 (got {v})");
        Ok((v * 1e6) as u64)
    };
    let opts = ServiceOptions {
        config: cli.config.clone(),
        profile: cli.profile.clone(),
        backend: cli.backend,
        instance: cli.instance,
        shadow: cli.shadow,
        cpu: cli.common.cpu,
        priority: cli.common.priority,
        timing: Timing {
            schedule: cli.schedule,
            phase_offset_ns: cli.phase_offset_us * 1000,
            margin_ns: cli.margin_us * 1000,
            lead_ns: cli.lead_us.map(|us| us * 1000),
            window_ns: cli.window_us * 1000,
        },
        max_sensor_age_ns: ms(cli.max_sensor_age_ms, "max-sensor-age-ms")?,
        command_timeout_ns: ms(cli.command_timeout_ms, "command-timeout-ms")?,
        duration: match cli.common.duration {
            Some(s) if s.is_finite() && s > 0.0 => Some(Duration::from_secs_f64(s)),
            Some(s) => anyhow::bail!("--duration must be > 0 seconds (got {s})"),
            None => None,
        },
    };
    let report = service::run(&opts, rt::node::stop_flag()?)?;
    print_report(&report);
    if let Some(path) = &cli.report {
        let json = serde_json::to_string_pretty(&report).context("serialising the report")?;
        std::fs::write(path, json + "\n")
            .with_context(|| format!("writing the report {}", path.display()))?;
    }
    if cli.gate && !report.passed {
        return Err(rt::node::Exit::new(2, BudgetFailed.to_string()).into());
    }
    Ok(())
}

/// `--gate` was given and a budget failed (the process exits with status 2 on it, through
/// [`rt::node::Exit`]).
#[derive(Debug, Clone, Copy, thiserror::Error)]
#[error("the inference budget failed (see the report above)")]
pub struct BudgetFailed;

fn check(cli: &Cli) -> anyhow::Result<()> {
    let (mut policy, profile, choice) =
        service::load_policy(&cli.config, cli.profile.as_deref(), cli.backend)
            .with_context(|| format!("checking policy {}", cli.config.display()))?;
    let cfg = &policy.config().config;
    println!(
        "policy '{}' id {:#010x}: {} Hz, observation {} elements, history {}, {} model(s), backend {}",
        cfg.policy.name,
        policy.id(),
        cfg.policy.rate_hz,
        cfg.observation_size(),
        cfg.history.length,
        cfg.models.len(),
        policy.backend()
    );
    println!("{}", choice.line());
    let mut frame = SensorFrame {
        quat_wxyz: [1.0, 0.0, 0.0, 0.0],
        ..Default::default()
    };
    frame
        .q_rad
        .copy_from_slice(&cfg.robot.default_joint_pos_rad);
    let out = policy.step(&frame);
    println!(
        "one step on the stand pose: flags {:#x}, q_target_rad {:?}",
        out.flags, out.q_target_rad
    );
    if let Some(profile) = &profile {
        let verdict = service::check_contract(&policy.config().config, profile)?;
        println!(
            "contract {:#018x}: matches robot profile '{}' ({}){}",
            policy.config().config.contract().digest(),
            profile.name,
            profile.origin(),
            if verdict.allowed().next().is_some() {
                ", with allowed differences:"
            } else {
                ""
            }
        );
        for d in verdict.allowed() {
            println!("  {d}");
        }
    }
    anyhow::ensure!(
        out.is_valid(),
        "the policy's action on the stand pose is not valid (flags {:#x})",
        out.flags
    );
    Ok(())
}

fn print_report(r: &RunReport) {
    println!(
        "apf-inference: policy '{}' ({:#010x}, {}): {} ticks, {} actions published ({} valid, {} \
         non-finite, {} out of range, {} run errors), {} stale ticks, {} overruns",
        r.policy,
        r.policy_id,
        r.backend,
        r.ticks,
        r.published,
        r.steps.valid,
        r.steps.non_finite,
        r.steps.out_of_range,
        r.steps.run_errors,
        r.stale_ticks,
        r.overruns
    );
    println!("  {}", r.backend_choice.line());
    let c = r.schedule_counters;
    println!(
        "  schedule {:?}: lead {:.0} µs at the end, {} late steps (applied a tick later), {} started by a fresh sample, {} at the deadline without one",
        r.schedule.schedule,
        r.lead_ns as f64 / 1e3,
        c.late_steps,
        c.triggered,
        c.untriggered
    );
    for s in &r.stages {
        println!(
            "  stage {:<17} n={:<7} p50 {:>9.1} µs  p99 {:>9.1} µs  p99.9 {:>9.1} µs  max {:>9.1} µs",
            s.stage,
            s.stats.count,
            s.stats.p50_ns as f64 / 1e3,
            s.stats.p99_ns as f64 / 1e3,
            s.stats.p999_ns as f64 / 1e3,
            s.stats.max_ns as f64 / 1e3
        );
    }
    for v in &r.budgets {
        println!(
            "  budget {} p{} <= {:.3} ms: observed {:.3} ms over {} samples: {}",
            v.name,
            v.percentile,
            v.limit_ns as f64 / 1e6,
            v.observed_ns as f64 / 1e6,
            v.samples,
            if v.ok { "PASSED" } else { "FAILED" }
        );
    }
}
