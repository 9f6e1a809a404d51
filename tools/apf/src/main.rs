//! `apf`: the Agile-PF command line.
//!
//! - `apf up [MANIFEST] [--duration S] [--report FILE.json]`: start the process set (without a
//!   manifest: the built-in simulated robot), supervise it, print the latency table at the end.
//! - `apf gap ...`: sim-to-real gap diagnosis.
//! - `apf log check FILE` / `apf log export FILE ...`: verify and export MCAP recordings.
//! - `apf board info|hold|zero DEVICE`: the lower board on its own, for bring-up.
//! - `apf doctor [--manifest M]`: what this machine grants for real-time work; with a manifest,
//!   whether the set's files, configs, policies and devices are in place.
//! - `apf swap-policy CONFIG [--bus B] [--run-dir D] [--replay RUN.mcap]`: hot-swap the policy
//!   of a running set.
//! - `apf policy import PARAMS.yaml [--config C] [--profile P]`: a policy contract from its
//!   training config.
//! - `apf replay RUN.mcap... [--policy CONFIG]`: a policy run offline on a recording's
//!   observations (the recorded one reproduces its actions; a candidate is compared).
//! - `apf monitor [--bus B] [--once --json]`: watch a running set live (terminal UI).
//! - `apf status [--bus B]` / `apf down [--bus B]`: look at / orderly stop a running set.
//! - `apf enable [--bus B]`: the operator's enable (passive → stand-up → policy).
//! - `apf estop [--bus B] [--release]`: latch (or release) the software e-stop.
//! - `apf systemd MANIFEST [--out DIR]`: the set as systemd units, for the robot.
//! - `apf bundle --manifest M --out F.tar.gz`: the robot's install bundle.
//! - `apf plot-walk TRACE.csv --out FILE.svg`: base velocity vs command of a simulated walk.
//! - `apf service NAME ...` (hidden): run one service of the set in this process; `apf up`
//!   starts each child this way, so one `cargo run -p apf` builds everything it needs.

mod board;
mod bundle;
mod doctor;
#[cfg(feature = "bridge")]
mod foxglove_plot;
mod inputs;
mod lock_trace;
mod manifest;
mod monitor;
mod operator;
mod pidfile;
mod plot;
mod policy_import;
#[cfg(feature = "bridge")]
mod remote;
mod replay;
mod report;
#[cfg(feature = "bridge")]
mod ros2_bag;
mod services;
mod slow_actions;
mod status;
mod supervisor;
mod swap;
mod systemd;

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[derive(Debug, Parser)]
#[command(
    name = "apf",
    version,
    about = "Run, watch and diagnose the Agile-PF process set"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Start the process set from a deploy manifest and supervise it.
    Up(UpArgs),
    /// Sim-to-real gap diagnosis.
    #[command(subcommand)]
    Gap(gap::cli::GapCommand),
    /// Check and export MCAP recordings.
    #[command(subcommand)]
    Log(logger::LogCommand),
    /// The lower board on its own (bring-up): `info`, `hold` one joint, `zero` joints.
    #[command(subcommand)]
    Board(board::BoardCommand),
    /// Check what this machine grants for real-time work, and with --manifest that the set's
    /// files, configs, policies and devices are in place.
    Doctor(doctor::DoctorArgs),
    /// Watch a running set live: latency, budgets, safety state, processes.
    Monitor {
        /// Bus root of the set (default: $APF_BUS, else "apf").
        #[arg(long)]
        bus: Option<String>,
        /// Collect for about a second and print one snapshot instead of the UI.
        #[arg(long)]
        once: bool,
        /// With --once: print it as JSON (the only format so far).
        #[arg(long, requires = "once")]
        json: bool,
        #[command(flatten)]
        remote: RemoteArgs,
    },
    /// One line per process of a running set: pid, alive, restarts, CPU, memory, state. With
    /// --remote: every robot and bus a bridge there shows.
    Status {
        /// Bus root of the set (default: $APF_BUS, else "apf"; with --remote: every bus).
        #[arg(long)]
        bus: Option<String>,
        #[command(flatten)]
        remote: RemoteArgs,
        /// With --remote: also listen this many seconds and print each topic's rate.
        #[arg(long, requires = "remote", value_name = "SECONDS")]
        window: Option<f64>,
        /// With --remote: print JSON.
        #[arg(long, requires = "remote")]
        json: bool,
    },
    /// Orderly stop of a running set (damping first, logger last); checks no shared memory
    /// of the bus is left.
    Down {
        /// Bus root of the set (default: $APF_BUS, else "apf").
        #[arg(long)]
        bus: Option<String>,
        /// Seconds to wait for `apf up` to finish stopping.
        #[arg(long, default_value_t = 60.0)]
        timeout: f64,
    },
    /// The operator's enable: control leaves passive (or a damping whose fault has cleared,
    /// with no e-stop latched) and stands the robot up, then the policy drives. With
    /// --remote it keeps running and sends the bridge a deadman 10 times a second until
    /// Ctrl-C: when the deadman stops (Ctrl-C, this tool or its network gone), the bridge
    /// e-stops the robot.
    Enable {
        /// Bus root of the set (default: $APF_BUS, else "apf").
        #[arg(long)]
        bus: Option<String>,
        /// Seconds to wait for control to act on it.
        #[arg(long, default_value_t = 2.0)]
        timeout: f64,
        #[command(flatten)]
        remote: RemoteArgs,
    },
    /// Software e-stop: the motors go to the safe mode (damping, or zero torque per
    /// `estop_mode`) on control's next tick and stay there, latched, also across a control
    /// restart. `--release` clears the latch; the robot then stays safe until `apf enable`.
    Estop {
        /// Bus root of the set (default: $APF_BUS, else "apf").
        #[arg(long)]
        bus: Option<String>,
        /// Release a latched e-stop instead.
        #[arg(long)]
        release: bool,
        /// Seconds to wait for control to act on it.
        #[arg(long, default_value_t = 2.0)]
        timeout: f64,
        #[command(flatten)]
        remote: RemoteArgs,
    },
    /// Replace the driving policy without a restart: start CONFIG in shadow, judge it, switch.
    SwapPolicy(swap::SwapArgs),
    /// Policy configs: `import` a contract from a training config (legged_gym / IsaacLab
    /// `params.yaml`; exit 3 when it differs from `--config` or `--profile`).
    #[command(subcommand)]
    Policy(policy_import::PolicyCommand),
    /// Run a policy offline on the observations of a recorded run: the recorded policy must
    /// reproduce every recorded action; a candidate is compared with them (exit 3: not
    /// reproduced, or the candidate fails its limits).
    Replay(replay::ReplayArgs),
    /// Where a recorded run's slowest actions lost their time: sample late on its way, the
    /// policy step, control's tick woken late, or waiting for a tick (from the run's MCAP).
    SlowActions(slow_actions::SlowArgs),
    /// Write systemd units (one per process, plus apf.target) for a deploy manifest.
    Systemd(systemd::SystemdArgs),
    /// Pack the robot's install bundle: binary, manifest, configs, models, ONNX Runtime,
    /// systemd units and install.sh.
    Bundle(bundle::BundleArgs),
    /// Plot base velocity against the command from a simulator's walk trace (SVG).
    PlotWalk(plot::PlotArgs),
    /// Plot fields of one channel of a live Foxglove view (`apf up --bridge
    /// --bridge-foxglove`), headless, over the Foxglove WebSocket protocol (SVG).
    #[cfg(feature = "bridge")]
    FoxglovePlot(foxglove_plot::FoxglovePlotArgs),
    /// Run one service in this process (used by `apf up`).
    #[command(hide = true)]
    Service {
        /// Service name.
        name: String,
        /// Its arguments.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
}

#[derive(Debug, clap::Args)]
struct UpArgs {
    /// Deploy manifest (TOML). Without it: the built-in simulated robot.
    manifest: Option<PathBuf>,
    /// Stop after this many seconds (else run until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
    /// Write the run report (JSON) here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Folder for logs and device links (default: a new folder under /tmp).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Bus root (default: the manifest's, else $APF_BUS, else "apf").
    #[arg(long)]
    bus: Option<String>,
    /// Fault injection, for tests: panic this many seconds after the set started (the
    /// supervisor must still stop it in order, control damping first).
    #[arg(long, hide = true)]
    inject_panic_after_s: Option<f64>,
    /// Add the telemetry bridge (`apf:bridge`, read-only) as the set's last process, listening
    /// on this Zenoh endpoint (default: loopback, tcp/127.0.0.1:7447); a laptop then watches
    /// with a Zenoh subscriber on `apf/<robot>/<bus>/**`. An endpoint off loopback must be
    /// `tls/` with TLS and authentication in `--bridge-zenoh-config`.
    #[arg(long, num_args = 0..=1, default_missing_value = "tcp/127.0.0.1:7447", value_name = "ENDPOINT")]
    bridge: Option<String>,
    /// With `--bridge`: the operator commands a remote operator may send through it
    /// (`estop`, `estop_release`, `enable`, comma-separated; the list must hold `estop`).
    /// Default: none, the bridge is read-only.
    #[arg(
        long,
        value_delimiter = ',',
        requires = "bridge",
        value_name = "COMMANDS"
    )]
    bridge_commands: Vec<String>,
    /// With `--bridge-commands`: who may send them (users of the usrpwd dictionary, or mTLS
    /// certificate common names), comma-separated; required.
    #[arg(long, value_delimiter = ',', requires = "bridge", value_name = "NAMES")]
    bridge_operators: Vec<String>,
    /// With `--bridge`: the bridge's Zenoh config file (JSON5: TLS, user/password).
    #[arg(long, requires = "bridge", value_name = "FILE")]
    bridge_zenoh_config: Option<PathBuf>,
    /// With `--bridge`: also serve the Foxglove app's WebSocket protocol on HOST:PORT
    /// (`127.0.0.1:8765`; keep it on loopback, it has no authentication).
    #[arg(long, requires = "bridge", value_name = "HOST:PORT")]
    bridge_foxglove: Option<String>,
    /// With `--bridge`: also publish the topics to ROS 2 the way its Zenoh middleware does
    /// (rmw_zenoh: node `/<robot>/apf_bridge`, CDR, read-only) in this ROS domain (default 0).
    #[arg(
        long,
        requires = "bridge",
        num_args = 0..=1,
        default_missing_value = "0",
        value_name = "DOMAIN"
    )]
    bridge_ros2: Option<u32>,
}

fn main() -> std::process::ExitCode {
    rt::node::init_logging();
    let cli = Cli::parse();
    let result = match cli.cmd {
        Cmd::Up(args) => up(args),
        Cmd::Gap(cmd) => match gap::cli::run(cmd) {
            Ok(true) => Ok(true),
            Ok(false) => return std::process::ExitCode::from(2),
            Err(e) => Err(e),
        },
        #[cfg(feature = "bridge")]
        Cmd::Log(logger::LogCommand::Export {
            file,
            ros2: Some(dir),
            ..
        }) => ros2_bag::run(&file, &dir).map(|_| true),
        Cmd::Log(cmd) => logger::run_log_command(cmd).map(|_| true),
        Cmd::Doctor(args) => doctor::run(&args),
        Cmd::Board(cmd) => board::run(&cmd),
        Cmd::Monitor {
            bus,
            once,
            json: _,
            remote,
        } => monitor_command(bus, once, &remote),
        Cmd::Status {
            bus,
            remote,
            window,
            json,
        } => match remote.remote {
            Some(_) => remote_status(&remote, bus.as_deref(), window, json),
            None => status::status(&bus_or_default(bus)).map(|_| true),
        },
        Cmd::Down { bus, timeout } => down_command(bus, timeout),
        Cmd::Enable {
            bus,
            timeout,
            remote,
        } => operator_command(bus, operator::Command::Enable, timeout, &remote),
        Cmd::Estop {
            bus,
            release,
            timeout,
            remote,
        } => operator_command(
            bus,
            if release {
                operator::Command::Release
            } else {
                operator::Command::Estop
            },
            timeout,
            &remote,
        ),
        Cmd::SwapPolicy(args) => swap::run(args).map(|_| true),
        Cmd::Replay(args) => replay::run(&args),
        Cmd::SlowActions(args) => slow_actions::run(&args).map(|_| true),
        Cmd::Policy(cmd) => policy_import::run(&cmd),
        Cmd::Systemd(args) => systemd::run(args).map(|_| true),
        Cmd::Bundle(args) => bundle::run(args).map(|_| true),
        Cmd::PlotWalk(args) => plot::run(&args).map(|_| true),
        #[cfg(feature = "bridge")]
        Cmd::FoxglovePlot(args) => foxglove_plot::run(&args).map(|_| true),
        // A built-in service exits as its own binary would (rt::node), a panic in any of its
        // threads included.
        Cmd::Service { name, args } => {
            let program = format!("apf-{name}");
            rt::node::exit_on_panic(&program);
            return rt::node::exit_status(&program, services::run(&name, args));
        }
    };
    exit_code(result)
}

/// The exit status of a command's result: 0 passed, 3 failed its check, 2 a usage error,
/// 1 any other error (printed).
fn exit_code(result: anyhow::Result<bool>) -> std::process::ExitCode {
    match result {
        Ok(true) => std::process::ExitCode::SUCCESS,
        Ok(false) => std::process::ExitCode::from(3),
        Err(e) if e.downcast_ref::<UsageError>().is_some() => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// `apf monitor`: over the bridge with --remote, else on this machine's bus (once as JSON,
/// or the terminal view).
fn monitor_command(bus: Option<String>, once: bool, remote: &RemoteArgs) -> anyhow::Result<bool> {
    if remote.remote.is_some() {
        return remote_monitor(remote, bus.as_deref(), once);
    }
    let bus = bus_or_default(bus);
    if once {
        monitor::once_json(&bus, Duration::from_secs(1)).map(|_| true)
    } else {
        monitor::run_tui(&bus).map(|_| true)
    }
}

/// `apf down`: `timeout` is checked here, so a bad one is a usage error.
fn down_command(bus: Option<String>, timeout: f64) -> anyhow::Result<bool> {
    if timeout.is_finite() && timeout > 0.0 && timeout <= 3600.0 {
        status::down(&bus_or_default(bus), Duration::from_secs_f64(timeout)).map(|_| true)
    } else {
        Err(UsageError(format!("--timeout {timeout} must be within (0, 3600] s")).into())
    }
}

/// Where the bridge is, and which set behind it.
#[derive(Debug, Clone, clap::Args)]
struct RemoteArgs {
    /// Watch over Zenoh through a telemetry bridge: the endpoint it listens on (or a router),
    /// e.g. `tcp/192.168.1.20:7447`.
    #[arg(long, value_name = "ENDPOINT")]
    remote: Option<String>,
    /// With --remote: the robot's name (default: the only one the endpoint shows).
    #[arg(long, requires = "remote")]
    robot: Option<String>,
    /// With --remote: a Zenoh config file (JSON5) for TLS or user/password; --remote
    /// replaces its connect endpoints.
    #[arg(long, requires = "remote", value_name = "FILE")]
    zenoh_config: Option<PathBuf>,
}

/// A bad argument or manifest value, found before anything started: exit status 2 (as clap's
/// own usage errors).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct UsageError(String);

/// `apf enable` / `apf estop`: `timeout` is checked here, so a bad one is a usage error.
fn operator_command(
    bus: Option<String>,
    cmd: operator::Command,
    timeout: f64,
    remote: &RemoteArgs,
) -> anyhow::Result<bool> {
    if !(timeout.is_finite() && timeout > 0.0 && timeout <= 600.0) {
        return Err(UsageError(format!(
            "--timeout must be within (0, 600] s, got {timeout}"
        ))
        .into());
    }
    let timeout = Duration::from_secs_f64(timeout);
    if remote.remote.is_some() {
        #[cfg(feature = "bridge")]
        return remote::command(remote, bus.as_deref(), cmd, timeout).map(|_| true);
        #[cfg(not(feature = "bridge"))]
        return Err(no_bridge_feature());
    }
    operator::send(&bus_or_default(bus), cmd, timeout).map(|_| true)
}

#[cfg(not(feature = "bridge"))]
fn no_bridge_feature() -> anyhow::Error {
    UsageError(
        "--remote needs the `bridge` feature: this apf was built without it (build it with \
         --features bridge)"
            .into(),
    )
    .into()
}

/// `apf monitor --remote`.
fn remote_monitor(remote: &RemoteArgs, bus: Option<&str>, once: bool) -> anyhow::Result<bool> {
    #[cfg(feature = "bridge")]
    return if once {
        remote::monitor_once_json(remote, bus, Duration::from_secs(1)).map(|_| true)
    } else {
        remote::monitor_tui(remote, bus).map(|_| true)
    };
    #[cfg(not(feature = "bridge"))]
    {
        let _ = (remote, bus, once);
        Err(no_bridge_feature())
    }
}

/// `apf status --remote`.
fn remote_status(
    remote: &RemoteArgs,
    bus: Option<&str>,
    window: Option<f64>,
    json: bool,
) -> anyhow::Result<bool> {
    let window = match window {
        Some(w) if !(w.is_finite() && w > 0.0 && w <= 3600.0) => {
            return Err(UsageError(format!("--window {w} must be within (0, 3600] s")).into());
        }
        w => w.map(Duration::from_secs_f64),
    };
    #[cfg(feature = "bridge")]
    return remote::status(remote, bus, window, json).map(|_| true);
    #[cfg(not(feature = "bridge"))]
    {
        let _ = (remote, bus, window, json);
        Err(no_bridge_feature())
    }
}

/// `--bus`, else `$APF_BUS`, else "apf".
fn bus_or_default(bus: Option<String>) -> String {
    bus.or_else(|| std::env::var("APF_BUS").ok())
        .unwrap_or_else(|| "apf".to_string())
}

/// Runs the set; returns whether every budget held.
fn up(args: UpArgs) -> anyhow::Result<bool> {
    let manifest_text = match &args.manifest {
        Some(p) => std::fs::read_to_string(p)
            .with_context(|| format!("cannot read manifest {}", p.display()))?,
        None => manifest::BUILTIN_SIM.to_string(),
    };
    // Everything is checked before any child starts: a bad value is a usage error (exit 2).
    let (mut m, origin) = manifest::Manifest::load(args.manifest.as_deref())
        .map_err(|e| UsageError(format!("{e:#}")))?;
    if let Some(endpoint) = &args.bridge {
        if m.processes.iter().any(|p| p.name == "bridge") {
            return Err(UsageError(format!(
                "--bridge: manifest {} already has a process named `bridge`",
                origin.name
            ))
            .into());
        }
        // Last: started after the others, stopped first (the stop runs in reverse).
        let profile = m.profile.as_ref().map(|p| p.path.as_path());
        m.processes.push(bridge_process(&args, endpoint, profile));
    }
    if let Some(d) = args.duration
        && !(d.is_finite() && d > 0.0 && d <= 1e7)
    {
        return Err(UsageError(format!("--duration {d} must be within (0, 10^7] s")).into());
    }
    let run_dir_for_check = args.run_dir.clone().unwrap_or_default();
    manifest::check_services(&m, &origin, &run_dir_for_check, &manifest::repo_dir())
        .map_err(|e| UsageError(format!("{e:#}")))?;
    let bus_root = args
        .bus
        .clone()
        .or(m.run.bus.clone())
        .or_else(|| std::env::var("APF_BUS").ok())
        .unwrap_or_else(|| "apf".to_string());
    // The bus's private folder, refused when it or any of its files is someone else's.
    shm_types::BusPlace::of(&bus_root)
        .and_then(|p| p.prepare())
        .map_err(|e| UsageError(format!("{e}")))?;
    let run_dir = match args.run_dir.clone() {
        Some(d) => d,
        None => std::env::temp_dir().join(format!("apf-run-{}", std::process::id())),
    };
    status::create_run_dir(&run_dir).map_err(|e| UsageError(format!("{e:#}")))?;
    announce(&m, &origin, &bus_root, &run_dir);

    let stop = rt::node::stop_flag()?;

    // Registry entry, run.json and the manifest copy: how monitor/status/down find this set.
    // The source as an absolute path: a watcher resolves `{manifest_dir}` against its folder.
    let source = args
        .manifest
        .as_deref()
        .and_then(|p| p.canonicalize().ok())
        .map_or_else(|| origin.name.clone(), |p| p.display().to_string());
    let info = status::register(&run_dir, &bus_root, &manifest_text, &source)?;
    // For watchers that cannot read the run folder (a remote `apf monitor`, via the bridge).
    if let Err(e) = monitor::SetView::of(&info).write(&run_dir) {
        tracing::warn!("{e:#}: a remote monitor will show no budgets");
    }
    let _registered = Registered(&bus_root);
    run_set(&args, &m, origin, &bus_root, &run_dir, stop)
}

/// The set's registry entry; unregistered on every way out, a panic's unwinding included.
struct Registered<'a>(&'a str);

impl Drop for Registered<'_> {
    /// Removes the set from the registry.
    fn drop(&mut self) {
        status::unregister(self.0);
    }
}

/// The process `apf up --bridge ENDPOINT` adds: the telemetry bridge, with its --bridge-*
/// options and the set's robot profile (its joint names label the forwarded joints).
fn bridge_process(
    args: &UpArgs,
    endpoint: &str,
    profile: Option<&std::path::Path>,
) -> manifest::ProcessSpec {
    let mut a = vec!["--listen".to_string(), endpoint.to_string()];
    if let Some(p) = profile {
        a.push("--profile".into());
        a.push(p.display().to_string());
    }
    if !args.bridge_commands.is_empty() {
        a.push("--remote-commands".into());
        a.push(args.bridge_commands.join(","));
    }
    if !args.bridge_operators.is_empty() {
        a.push("--remote-operators".into());
        a.push(args.bridge_operators.join(","));
    }
    if let Some(f) = &args.bridge_zenoh_config {
        // The child may run elsewhere: the path as seen from here.
        a.push("--zenoh-config".into());
        a.push(
            std::path::absolute(f)
                .unwrap_or(f.clone())
                .display()
                .to_string(),
        );
    }
    if let Some(f) = &args.bridge_foxglove {
        a.push("--foxglove".into());
        a.push(f.clone());
    }
    if let Some(domain) = args.bridge_ros2 {
        a.push("--ros2".into());
        a.push("--ros2-domain".into());
        a.push(domain.to_string());
    }
    manifest::ProcessSpec {
        name: "bridge".into(),
        command: "apf:bridge".into(),
        args: a,
        cpu: None,
        priority: None,
        ready_file: None,
        restart: manifest::RestartPolicy {
            max: 5,
            backoff_ms: 200,
            window_s: 600.0,
        },
    }
}

/// Says what is starting: the manifest, the bus and the logs, the robot profile's budgets,
/// and which processes stand the robot up without an operator.
fn announce(
    m: &manifest::Manifest,
    origin: &manifest::Origin,
    bus_root: &str,
    run_dir: &std::path::Path,
) {
    eprintln!(
        "apf up: {} ({} processes), bus '{}', logs in {}",
        origin.name,
        m.processes.len(),
        bus_root,
        run_dir.join("logs").display()
    );
    match &m.profile {
        Some(p) => eprintln!(
            "apf up: robot profile '{}' ({}): budgets inference p99 <= {} ms, action delay <= {} \
             ms, control jitter p99 <= {} ms",
            p.name,
            p.origin(),
            p.inference_budget_ms,
            p.action_delay_budget_ms,
            p.control_jitter_budget_ms
        ),
        None => eprintln!(
            "apf up: no robot profile (no process has --profile): no policy contract is checked"
        ),
    }
    for p in m.processes.iter().filter(|p| {
        p.args
            .iter()
            .any(|a| a == "--auto-enable" || a == "--auto-recover")
    }) {
        eprintln!(
            "apf up: `{}` runs with --auto-enable/--auto-recover: it stands the simulated robot \
             up without an operator's enable (a restarted `{}` stays passive until enabled)",
            p.name, p.name
        );
    }
}

/// Writes the processes' pids and restarts into the run folder, for `apf status`.
fn write_processes(sup: &supervisor::Supervisor, run_dir: &std::path::Path) {
    let procs: Vec<status::ProcessInfo> = sup
        .restarts()
        .into_iter()
        .map(|(name, restarts)| status::ProcessInfo {
            pid: sup.pid(&name),
            name,
            restarts,
        })
        .collect();
    if let Err(e) = status::write_processes(run_dir, &procs) {
        tracing::warn!("{e:#}");
    }
}

/// Starts the set, supervises it until it is stopped or its time is up, stops it and writes
/// the report; returns whether every budget held.
fn run_set(
    args: &UpArgs,
    m: &manifest::Manifest,
    origin: manifest::Origin,
    bus_root: &str,
    run_dir: &std::path::Path,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<bool> {
    let bus = shm_types::Bus::new(bus_root, "apf-up")?;
    let start_ns = shm_types::monotonic_ns();
    let mut collector = report::Collector::new(&bus, start_ns, Some(run_dir))?;
    // The simulator writes its summary when it stops; one left by an earlier run in the same
    // folder must not stand in for this run's.
    let sim_summary = m
        .run
        .sim_summary
        .as_ref()
        .map(|p| std::path::PathBuf::from(manifest::substitute(p, run_dir, &origin)));
    if let Some(p) = &sim_summary {
        let _ = std::fs::remove_file(p);
    }
    // Contention over the whole run: the set is this process and its children (the
    // supervisor reaps them); adopted processes are added before they stop.
    let contention = rt::host::ContentionMeter::start()
        .map_err(|e| eprintln!("apf up: cannot measure contention: {e}"))
        .ok();
    // Checked in Manifest::parse: finite, positive, bounded.
    let ready_timeout = Duration::from_secs_f64(m.run.ready_timeout_s.unwrap_or(20.0));
    let stop_timeout = Duration::from_secs_f64(m.run.stop_timeout_s.unwrap_or(3.0));
    // The policy the set starts with: its trained delay range is compared with the measured.
    let policy = m
        .policy_config(run_dir, &origin)
        .and_then(|p| inference::PolicyConfig::load(&p).ok())
        .map(|l| l.config);
    let mut sup = supervisor::Supervisor::new(run_dir, origin, bus_root, &m.processes)?
        .with_stop_timeout(stop_timeout);
    if let Err(e) = sup.start_all(ready_timeout) {
        sup.stop_all(stop_timeout);
        return Err(e);
    }
    write_processes(&sup, run_dir);
    let started = Instant::now();
    supervise(args, &mut sup, &mut collector, run_dir, &stop, started);
    let duration_s = started.elapsed().as_secs_f64();
    let adopted_ticks = stop_set(&mut sup, &mut collector, started, stop_timeout);
    let processes = sup
        .restarts()
        .into_iter()
        .map(|(name, restarts)| report::ProcessEntry { name, restarts })
        .collect();
    let mut rep = collector.report(duration_s, &m.budgets, processes)?;
    rep.contention = contention.and_then(|c| c.finish_with(adopted_ticks).ok());
    rep.run_dir = Some(run_dir.display().to_string());
    rep.profile = m.profile.as_ref().map(|p| p.name.clone());
    if let Some(policy) = &policy {
        let c = policy.contract();
        rep.trained_delay =
            report::TrainedDelay::judge(&rep, &policy.policy.name, c.action_delay_ms);
    }
    if let Some(path) = &sim_summary {
        match report::SimOutcome::load(path) {
            Ok(s) => rep.sim = Some(s),
            Err(e) => eprintln!("apf up: no `sim` block in the report: {e:#}"),
        }
    }
    println!("{}", report::table(&rep));
    if let Some(path) = &args.report {
        let json = serde_json::to_string_pretty(&rep)?;
        std::fs::write(path, json)
            .with_context(|| format!("cannot write report {}", path.display()))?;
        eprintln!("apf up: report written to {}", path.display());
    }
    Ok(rep.budgets_ok)
}

/// The supervisor's loop, from `started` (the process list just written) until `stop` is
/// set or --duration is up: collects the bus's reports, restarts what exits and keeps the run
/// folder's process list current.
fn supervise(
    args: &UpArgs,
    sup: &mut supervisor::Supervisor,
    collector: &mut report::Collector,
    run_dir: &std::path::Path,
    stop: &AtomicBool,
    started: Instant,
) {
    let mut processes_written = Instant::now();
    let deadline = args.duration.map(|d| started + Duration::from_secs_f64(d));
    let panic_at = args
        .inject_panic_after_s
        .map(|s| started + Duration::from_secs_f64(s.clamp(0.0, 1e6)));
    while !stop.load(Ordering::Relaxed) && deadline.is_none_or(|d| Instant::now() < d) {
        if panic_at.is_some_and(|t| Instant::now() >= t) {
            panic!("--inject-panic-after-s: the supervisor panics on purpose");
        }
        collector.poll();
        if processes_written.elapsed() >= Duration::from_millis(500) {
            write_processes(sup, run_dir);
            processes_written = Instant::now();
        }
        for name in sup.poll() {
            eprintln!(
                "apf up: `{name}` exited; its log: {}",
                sup.log_path(&name)
                    .map(|p| p.display().to_string())
                    .unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Prints the run's events and stops the set in order (control first, then the rest);
/// returns the CPU ticks of the processes a swap adopted.
fn stop_set(
    sup: &mut supervisor::Supervisor,
    collector: &mut report::Collector,
    started: Instant,
    stop_timeout: Duration,
) -> u64 {
    for (t, e) in sup.events_since(started) {
        if !matches!(e, supervisor::Event::Started { .. }) {
            eprintln!("apf up: {t:7.2}s {e:?}");
        }
    }
    // Orderly stop: control goes to damping on SIGTERM before it exits; give the others a
    // moment to publish their final snapshots.
    sup.terminate("control");
    let settle = Instant::now() + Duration::from_millis(300);
    while Instant::now() < settle {
        collector.poll();
        std::thread::sleep(Duration::from_millis(10));
    }
    let adopted_ticks = sup.adopted_cpu_ticks();
    sup.stop_all(stop_timeout);
    collector.poll();
    adopted_ticks
}
