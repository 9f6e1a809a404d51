//! `apf swap-policy CONFIG`: replace the driving policy without a restart.
//!
//! 1. Checks that control is in `policy` and that CONFIG is a different policy (its
//!    `policy_id`, a hash of the config and model files, differs from the active one).
//! 2. Starts a candidate `apf service inference --config CONFIG --instance K --shadow` on the
//!    same bus (log: `<run_dir>/logs/inference-K.log`, pid: `<run_dir>/adopted/inference-K.pid`),
//!    while the old process keeps driving, confined from exec to the old process's CPUs (or
//!    `--cpu`; in the built-in set, core 0, not the control core). It loads, warms up, fills its observation history
//!    from live data and publishes SHADOW actions, which control ignores.
//! 3. Judges it: `--valid-actions` shadow actions in a row valid (no NaN, no out-of-range flag)
//!    and its latency snapshot's `inference` p99 within `--inference-budget-ms`. The first
//!    invalid action, a latency over budget, an exit of the candidate or the timeout refuses
//!    the swap: the candidate is stopped, nothing else changes, the reason is printed and the
//!    exit status is non-zero.
//! 4. Asks control for the switch through its operator socket in the run folder, which
//!    publishes the `SwapRequest` (`shm_types`; the protocol is in `control::swap`); control
//!    switches at a tick boundary and reports the new `active_policy_id` at the first applied
//!    action of the new policy. The
//!    time from request to that tick is the switch-over time, printed. If it does not switch
//!    in time, the old policy is requested back and the candidate stopped.
//! 5. Sends SIGTERM to the old process (`<run_dir>/pids/inference.pid`); it exits with status
//!    0, which the supervisor does not restart. `pids/inference.pid` then names the new
//!    process, so a later swap or a `kill -9` drill finds the one driving.
//!
//! The promoted process is adopted, not restarted: `apf up` stops every process listed in
//! `<run_dir>/adopted/` when it stops, but does not restart it if it crashes (control damps
//! on its stale actions, like for any dead input).
//!
//! Never does: apply anything itself, touch a process it did not start other than the old
//! inference named by the pid file, or leave a refused candidate running.

use anyhow::{Context, bail};
use nix::sched::{CpuSet, sched_getaffinity, sched_setaffinity};
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use shm_types::{Bus, ControlStatus, LatencySnapshot, PolicyAction, PublisherId, SafetyState};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Command line of `apf swap-policy`.
#[derive(Debug, clap::Args)]
pub struct SwapArgs {
    /// Policy config (TOML) of the new policy.
    pub config: PathBuf,
    /// Bus root of the running set (default: $APF_BUS, else "apf").
    #[arg(long)]
    pub bus: Option<String>,
    /// Run folder of the set (`apf up --run-dir`); default: from the run registry
    /// `<runtime>/runs/<bus>.json`.
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Give up after this long without a verdict, s.
    #[arg(long, default_value_t = 20.0)]
    pub timeout_s: f64,
    /// Shadow actions in a row that must be valid.
    #[arg(long, default_value_t = 25)]
    pub valid_actions: u32,
    /// Budget on the candidate's inference latency at p99, ms (default: the robot profile's,
    /// else 12).
    #[arg(long)]
    pub inference_budget_ms: Option<f64>,
    /// Robot profile the candidate's contract is checked against before it starts (default:
    /// the one the driving inference process runs with, from its command line). The
    /// candidate runs with it too, and control checks the contract again before it switches.
    #[arg(long)]
    pub profile: Option<PathBuf>,
    /// CPU for the candidate: its policy loop is pinned there and the whole process confined
    /// to it (default: confined to the old process's CPUs).
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Before anything starts, replay the candidate on this recording of the set (`apf
    /// replay`, e.g. `<run_dir>/log/*.mcap`; repeat for several files) and refuse the swap
    /// unless it passes the replay limits (no invalid action, targets and PD torques within
    /// the robot profile's limits; `apf replay --help`).
    #[arg(long)]
    pub replay: Vec<PathBuf>,
    /// Extra arguments for the candidate inference process (e.g. `--backend tract`).
    #[arg(long = "inference-arg", allow_hyphen_values = true)]
    pub inference_args: Vec<String>,
}

/// What a successful swap measured.
#[derive(Debug, Clone, Copy)]
pub struct SwapOutcome {
    /// Policy driving before.
    pub from_policy_id: u32,
    /// Policy driving now.
    pub to_policy_id: u32,
    /// Request published → control tick that applied the new policy's first action, ns.
    pub switch_over_ns: u64,
    /// Candidate start → verdict, ns.
    pub judged_after_ns: u64,
    /// Ticks control missed between the request and the switch.
    pub missed_ticks: u64,
    /// Of those, missed through control's own work (the swap's fault if any is).
    pub overrun_ticks: u64,
}

const PROCESS: &str = "inference";

/// Runs the swap; an `Err` is a refusal (or a broken setup) with its reason.
pub fn run(args: SwapArgs) -> anyhow::Result<()> {
    let o = swap(&args)?;
    println!(
        "swap-policy: {:#010x} -> {:#010x}; judged in {:.2} s; switch-over {:.3} ms (request -> \
         first applied action of the new policy); missed ticks during the switch: {} (overrun \
         {}, late wake-up {})",
        o.from_policy_id,
        o.to_policy_id,
        o.judged_after_ns as f64 / 1e9,
        o.switch_over_ns as f64 / 1e6,
        o.missed_ticks,
        o.overrun_ticks,
        o.missed_ticks - o.overrun_ticks
    );
    Ok(())
}

fn find_run_dir(bus: &str, given: Option<&Path>) -> anyhow::Result<PathBuf> {
    if let Some(d) = given {
        return Ok(d.to_path_buf());
    }
    let entry = crate::status::registry_path(bus);
    let text = std::fs::read_to_string(&entry).with_context(|| {
        format!(
            "no --run-dir and no run registry entry {} for bus '{bus}'",
            entry.display()
        )
    })?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("run registry entry {} is not JSON", entry.display()))?;
    let dir = v["run_dir"]
        .as_str()
        .with_context(|| format!("run registry entry {}: no `run_dir`", entry.display()))?;
    Ok(PathBuf::from(dir))
}

/// The engine the candidate will run (`--inference-arg --backend X`; the service's default,
/// ort, otherwise), so a replay runs the same.
fn candidate_backend(inference_args: &[String]) -> anyhow::Result<inference::BackendKind> {
    let value = inference_args.iter().enumerate().find_map(|(i, a)| {
        if a == "--backend" {
            inference_args.get(i + 1).cloned()
        } else {
            a.strip_prefix("--backend=").map(str::to_string)
        }
    });
    match value {
        Some(v) => v
            .parse()
            .map_err(|e| anyhow::anyhow!("--inference-arg --backend {v}: {e}")),
        None => Ok(inference::BackendKind::Ort),
    }
}

/// The `--profile` a running process was started with (from `/proc/<pid>/cmdline`).
fn profile_of(pid: i32) -> Option<PathBuf> {
    let raw = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
    let words: Vec<String> = raw
        .split(|b| *b == 0)
        .map(|w| String::from_utf8_lossy(w).into_owned())
        .collect();
    words.iter().enumerate().find_map(|(i, w)| {
        if w == "--profile" {
            words.get(i + 1).map(PathBuf::from)
        } else {
            w.strip_prefix("--profile=").map(PathBuf::from)
        }
    })
}

fn read_pid(path: &Path) -> anyhow::Result<i32> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    shm_types::trust::pid_in_file(&text)
        .and_then(|p| i32::try_from(p).ok())
        .with_context(|| format!("{} does not hold a pid", path.display()))
}

/// Alive and not a zombie.
fn alive(pid: i32) -> bool {
    if kill(Pid::from_raw(pid), None).is_err() {
        return false;
    }
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        // The state letter follows the parenthesised command name.
        Ok(s) => s
            .rsplit_once(") ")
            .is_none_or(|(_, rest)| !rest.starts_with('Z')),
        Err(_) => false,
    }
}

fn log_tail(path: &Path, lines: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let tail: Vec<&str> = text.lines().rev().take(lines).collect();
    tail.into_iter().rev().collect::<Vec<_>>().join("\n")
}

/// The candidate process; stopped on drop unless promoted.
struct Candidate {
    child: Option<Child>,
    pid_file: PathBuf,
    log: PathBuf,
}

impl Candidate {
    fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = kill(Pid::from_raw(c.id() as i32), Signal::SIGTERM);
            let deadline = Instant::now() + Duration::from_secs(3);
            loop {
                match c.try_wait() {
                    Ok(Some(_)) => break,
                    Ok(None) if Instant::now() < deadline => {
                        std::thread::sleep(Duration::from_millis(10))
                    }
                    _ => {
                        let _ = c.kill();
                        let _ = c.wait();
                        break;
                    }
                }
            }
        }
        if !self.pid_file.as_os_str().is_empty() {
            let _ = std::fs::remove_file(&self.pid_file);
        }
    }

    /// Leaves it running, adopted by the set.
    fn promote(mut self) {
        self.child = None;
        // Its pid file stays: `apf up` stops it with the set.
        self.pid_file = PathBuf::new();
    }
}

impl Drop for Candidate {
    fn drop(&mut self) {
        self.stop();
    }
}

fn refuse(reason: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("swap refused: {reason}; nothing changed, the old policy keeps driving")
}

/// The running set a swap works on: its bus, its run folder and the driving process.
struct Set {
    /// Bus root.
    bus_root: String,
    /// Run folder (`apf up --run-dir`).
    run_dir: PathBuf,
    /// The driving inference's pid file.
    old_pid_file: PathBuf,
    /// The driving inference's pid.
    old_pid: i32,
}

/// Finds the running set and its driving inference, which must be alive and identifiable.
fn find_set(args: &SwapArgs) -> anyhow::Result<Set> {
    let bus_root = args
        .bus
        .clone()
        .or_else(|| std::env::var("APF_BUS").ok())
        .unwrap_or_else(|| "apf".to_string());
    let run_dir = find_run_dir(&bus_root, args.run_dir.as_deref())?;
    let old_pid_file = run_dir.join("pids").join(format!("{PROCESS}.pid"));
    let old_pid = read_pid(&old_pid_file)?;
    if !alive(old_pid) {
        bail!(
            "the driving {PROCESS} (pid {old_pid} from {}) is not running",
            old_pid_file.display()
        );
    }
    // The tool signals this pid at the end: it must still be the set's process.
    if let Err(why) = crate::pidfile::check(old_pid, &old_pid_file) {
        bail!("the driving {PROCESS} cannot be identified: {why}");
    }
    Ok(Set {
        bus_root,
        run_dir,
        old_pid_file,
        old_pid,
    })
}

/// Loads the robot profile (`--profile`, else the driving inference's) and checks the
/// candidate's contract against it; returns the profile's path and the profile.
fn checked_profile(
    args: &SwapArgs,
    old_pid: i32,
    loaded: &inference::LoadedConfig,
) -> anyhow::Result<(Option<PathBuf>, Option<robots::RobotProfile>)> {
    let profile_path = match &args.profile {
        Some(p) => Some(p.clone()),
        None => profile_of(old_pid),
    };
    let profile = profile_path
        .as_deref()
        .map(robots::RobotProfile::load)
        .transpose()
        .map_err(|e| refuse(format!("the robot profile does not load: {e}")))?;
    match &profile {
        Some(p) => {
            let verdict = robots::check(&loaded.config.contract(), p);
            if !verdict.passed() {
                return Err(refuse(verdict.refusal()));
            }
            eprintln!(
                "swap-policy: the candidate's contract matches robot profile '{}' ({})",
                p.name,
                p.origin()
            );
            for d in verdict.allowed() {
                eprintln!("swap-policy: differs on purpose: {d}");
            }
        }
        None => eprintln!(
            "swap-policy: no robot profile (the driving inference runs without --profile): the \
             candidate's contract is not checked"
        ),
    }
    Ok((profile_path, profile))
}

/// Control's status now, which must be driving a policy other than `new_id`.
fn driving_status(
    args: &SwapArgs,
    bus_root: &str,
    status_sub: &shm_types::Subscriber<ControlStatus>,
    new_id: u32,
) -> anyhow::Result<ControlStatus> {
    let status = wait_status(status_sub, Duration::from_secs(2))
        .with_context(|| format!("no control status on bus '{bus_root}': is the set running?"))?;
    if status.state() != SafetyState::Policy {
        return Err(refuse(format!(
            "control is in {:?} ({:?}), a swap needs it driving a policy",
            status.state(),
            status.reason()
        )));
    }
    if status.active_policy_id == new_id {
        return Err(refuse(format!(
            "policy {new_id:#010x} ({}) is already driving",
            args.config.display()
        )));
    }
    Ok(status)
}

/// Replays the candidate on the `--replay` recordings (if any); refuses unless it passes.
fn replay_candidate(
    args: &SwapArgs,
    old_id: u32,
    profile_path: Option<&Path>,
) -> anyhow::Result<()> {
    if args.replay.is_empty() {
        return Ok(());
    }
    let r = crate::replay::replay(&crate::replay::ReplayArgs {
        files: args.replay.clone(),
        policy: Some(args.config.clone()),
        backend: candidate_backend(&args.inference_args)?,
        recorded: Some(old_id),
        profile: profile_path.map(Path::to_path_buf),
        tolerance_rad: 1e-5,
        json: None,
        html: None,
        max_outside_limits: 0.01,
        max_saturated: 0.10,
        caps: crate::replay::ReplayCaps::default(),
    })
    .map_err(|e| refuse(format!("the replay failed: {e:#}")))?;
    crate::replay::print(&r);
    if !r.passed {
        return Err(refuse(format!("the replay: {}", r.verdict)));
    }
    Ok(())
}

/// A started candidate: the process, its instance number and when it started.
struct Started {
    /// The candidate process.
    cand: Candidate,
    /// Its inference instance number.
    instance: u16,
    /// When it was spawned.
    started: Instant,
}

/// The command that runs the candidate inference in shadow as instance `name`, its output
/// appended to `out`.
fn candidate_command(
    args: &SwapArgs,
    set: &Set,
    profile_path: Option<&Path>,
    (instance, name): (u16, &str),
    out: std::fs::File,
) -> anyhow::Result<Command> {
    let exe = std::env::current_exe().context("cannot find the apf binary itself")?;
    let mut cmd = Command::new(exe);
    cmd.args(["service", PROCESS, "--config"])
        .arg(&args.config)
        .args(["--instance", &instance.to_string(), "--shadow"])
        .args(&args.inference_args);
    if let Some(p) = profile_path {
        cmd.arg("--profile").arg(p);
    }
    if let Some(cpu) = args.cpu {
        cmd.args(["--cpu", &cpu.to_string()]);
    }
    cmd.env("APF_BUS", &set.bus_root)
        .env("APF_RUN_DIR", &set.run_dir)
        .env("APF_PROCESS", name)
        .stdin(Stdio::null())
        .stdout(out.try_clone()?)
        .stderr(out)
        // Its own process group: a Ctrl-C meant for this tool does not reach it once adopted.
        .process_group(0);
    Ok(cmd)
}

/// Starts the candidate in shadow, confined to the old process's CPUs (or `--cpu`), and
/// registers it in the set's `adopted` folder.
fn start_candidate(
    args: &SwapArgs,
    set: &Set,
    profile_path: Option<&Path>,
    new_id: u32,
) -> anyhow::Result<Started> {
    let adopted = set.run_dir.join("adopted");
    std::fs::create_dir_all(&adopted)
        .with_context(|| format!("cannot create {}", adopted.display()))?;
    let instance = (1u16..)
        .find(|k| !adopted.join(format!("{PROCESS}-{k}.pid")).exists())
        .context("no free inference instance number")?;
    let name = format!("{PROCESS}-{instance}");
    let logs = set.run_dir.join("logs");
    std::fs::create_dir_all(&logs)?;
    let log = logs.join(format!("{name}.log"));
    let out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)
        .with_context(|| format!("cannot open {}", log.display()))?;
    let mut cmd = candidate_command(args, set, profile_path, (instance, &name), out)?;
    // The whole candidate (model loading, its runtime's threads, warm-up) runs on the old
    // one's CPUs from its first instruction. Left to the scheduler it lands on the idle
    // control core, and on a kernel without full preemption its system calls there delay
    // control's wake-ups.
    let cpus = candidate_cpus(set.old_pid, args.cpu);
    if let Some(cpu_set) = cpus {
        // SAFETY: the closure runs in the child between fork and exec and only makes the
        // sched_setaffinity system call, which is async-signal-safe; it allocates nothing.
        unsafe {
            cmd.pre_exec(move || {
                sched_setaffinity(Pid::from_raw(0), &cpu_set).map_err(std::io::Error::from)
            });
        }
    }
    let started = Instant::now();
    let child = cmd
        .spawn()
        .context("cannot start the candidate inference")?;
    let pid_file = adopted.join(format!("{name}.pid"));
    // Held before the write: a candidate that cannot be registered is stopped on the error.
    let cand = Candidate {
        child: Some(child),
        pid_file: pid_file.clone(),
        log,
    };
    // The set's registry (pid and start time, shm_types::trust): control believes the
    // candidate's actions only once this is written. The child is not reaped yet, so the pid
    // is its own.
    shm_types::trust::write_pid_file(&pid_file, cand.child.as_ref().map_or(0, Child::id))
        .with_context(|| format!("cannot write {}", pid_file.display()))?;
    eprintln!(
        "swap-policy: candidate {name} (pid {}, policy {new_id:#010x}) started in shadow on \
         CPUs {}; log {}",
        cand.child.as_ref().map_or(0, Child::id),
        cpus.map_or("any".to_string(), |s| format!("{:?}", cpu_list(&s))),
        cand.log.display()
    );
    Ok(Started {
        cand,
        instance,
        started,
    })
}

/// Waits up to 2 s for control to apply the new policy's first action after the request
/// sent at `requested`; the reason otherwise.
fn wait_switched(
    status_sub: &shm_types::Subscriber<ControlStatus>,
    status: &ControlStatus,
    requested: u64,
    new_id: u32,
) -> Result<ControlStatus, &'static str> {
    let deadline = Instant::now() + Duration::from_secs(2);
    loop {
        if let Ok(Some(s)) = status_sub.latest()
            && s.header.sample_time_ns >= requested
        {
            if s.active_policy_id == new_id {
                return Ok(s);
            }
            if s.rejected_commands > status.rejected_commands {
                return Err(
                    "control refused the request: it follows no policy whose contract it has \
                     not checked against its robot profile (control's log says which key \
                     differs), nor one it is not receiving; the old one was requested back",
                );
            }
            if s.state() != SafetyState::Policy {
                return Err("control left the policy state; the old one was requested back");
            }
        }
        if Instant::now() > deadline {
            return Err(
                "control did not apply an action of the new policy within 2 s; the old one was \
                 requested back",
            );
        }
        std::thread::sleep(Duration::from_micros(500));
    }
}

/// Asks control to switch from `old_id` to `new_id` and waits for the first applied action
/// of the new policy; on failure requests the old one back and stops the candidate. Returns
/// the request's time and the status that showed the switch.
fn switch_over(
    set: &Set,
    status_sub: &shm_types::Subscriber<ControlStatus>,
    status: &ControlStatus,
    (old_id, new_id): (u32, u32),
    cand: &mut Candidate,
) -> anyhow::Result<(u64, ControlStatus)> {
    if status.state() != SafetyState::Policy || status.active_policy_id != old_id {
        return Err(refuse(format!(
            "control changed while judging: {:?} ({:?}), active policy {:#010x}",
            status.state(),
            status.reason(),
            status.active_policy_id
        )));
    }
    let requested = request_swap(&set.run_dir, new_id, old_id)?;
    match wait_switched(status_sub, status, requested, new_id) {
        Ok(s) => Ok((requested, s)),
        Err(why) => {
            if let Err(e) = request_swap(&set.run_dir, old_id, new_id) {
                eprintln!("swap-policy: requesting the old policy back: {e:#}");
            }
            cand.stop();
            Err(refuse(why))
        }
    }
}

/// Stops the old inference (SIGTERM, SIGKILL after 5 s), drops its pid file if an earlier
/// swap adopted it, and registers the candidate in its place.
fn retire_old(set: &Set, cand: Candidate) -> anyhow::Result<()> {
    let old_pid = set.old_pid;
    let _ = kill(Pid::from_raw(old_pid), Signal::SIGTERM);
    let deadline = Instant::now() + Duration::from_secs(5);
    while alive(old_pid) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    if alive(old_pid) {
        eprintln!("swap-policy: the old {PROCESS} (pid {old_pid}) ignored SIGTERM: killing it");
        let _ = kill(Pid::from_raw(old_pid), Signal::SIGKILL);
    }
    // An old process adopted by an earlier swap is gone now: drop its pid file.
    if let Ok(rd) = std::fs::read_dir(set.run_dir.join("adopted")) {
        for e in rd.flatten() {
            if std::fs::read_to_string(e.path())
                .is_ok_and(|t| shm_types::trust::pid_in_file(&t) == u32::try_from(old_pid).ok())
            {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    let new_pid = cand.child.as_ref().map_or(0, Child::id);
    shm_types::trust::write_pid_file(&set.old_pid_file, new_pid)
        .with_context(|| format!("cannot write {}", set.old_pid_file.display()))?;
    cand.promote();
    Ok(())
}

/// The swap: checks the candidate, starts it in shadow, judges it, switches control over
/// and retires the old process.
fn swap(args: &SwapArgs) -> anyhow::Result<SwapOutcome> {
    anyhow::ensure!(
        args.timeout_s.is_finite() && args.timeout_s > 0.0,
        "--timeout-s must be > 0"
    );
    let set = find_set(args)?;
    let loaded = inference::PolicyConfig::load(&args.config)
        .map_err(|e| refuse(format!("the new policy config does not load: {e}")))?;
    let new_id = loaded.policy_id;
    // The candidate's contract against the robot: refused here, before anything starts.
    let (profile_path, profile) = checked_profile(args, set.old_pid, &loaded)?;
    let inference_budget_ms = args
        .inference_budget_ms
        .or(profile.as_ref().map(|p| p.inference_budget_ms))
        .unwrap_or(12.0);

    let bus = Bus::new(&set.bus_root, "apf-swap-policy")?;
    let status_sub = bus.control_status()?.subscriber(1)?;
    let actions = bus.policy_action()?.subscriber(256)?;
    let latency = bus.latency()?.subscriber(256)?;
    let status = driving_status(args, &set.bus_root, &status_sub, new_id)?;
    let old_id = status.active_policy_id;

    // The candidate on the recorded run, before it starts.
    replay_candidate(args, old_id, profile_path.as_deref())?;
    let Started {
        mut cand,
        instance,
        started,
    } = start_candidate(args, &set, profile_path.as_deref(), new_id)?;
    judge(
        args,
        inference_budget_ms,
        &mut cand,
        (instance, new_id),
        (&actions, &latency),
        started,
    )?;
    let judged_after_ns = started.elapsed().as_nanos() as u64;

    // Ask control to switch, and wait for the first applied action of the new policy.
    let status = status_sub.latest().ok().flatten().unwrap_or(status);
    let (requested, switched) =
        switch_over(&set, &status_sub, &status, (old_id, new_id), &mut cand)?;
    let switch_over_ns = switched.header.sample_time_ns.saturating_sub(requested);
    let missed_ticks = switched.missed_ticks.saturating_sub(status.missed_ticks);
    let overrun_ticks = switched
        .overrun_ticks
        .saturating_sub(status.overrun_ticks)
        .min(missed_ticks);

    // The old process goes; the new one is adopted.
    retire_old(&set, cand)?;
    Ok(SwapOutcome {
        from_policy_id: old_id,
        to_policy_id: new_id,
        switch_over_ns,
        judged_after_ns,
        missed_ticks,
        overrun_ticks,
    })
}

/// Asks control, through its operator socket in `run_dir` (`control::operator_socket`: the
/// only way a swap request reaches it), to follow `policy_id`; when the request went out,
/// monotonic ns.
fn request_swap(run_dir: &Path, policy_id: u32, from_policy_id: u32) -> anyhow::Result<u64> {
    use control::{
        OperatorReply as Reply, OperatorRequest as Request, OperatorVerdict as Verdict,
        operator_socket_path as socket_path,
    };
    let req = Request::Swap {
        policy_id,
        from_policy_id,
    };
    match crate::operator::ask(&socket_path(run_dir), req, Duration::from_secs(2))? {
        Reply::Answer {
            verdict: Verdict::Sent,
            issued_ns,
            ..
        } => Ok(issued_ns),
        Reply::Answer { verdict, .. } => {
            bail!("control answered the swap request with {verdict:?}")
        }
        Reply::Refused(why) => Err(refuse(format!("control refused the request: {why}"))),
    }
}

/// The CPUs the candidate may use: `--cpu` if given, else those of the old process (its main
/// thread, the pinned policy loop). `None` (no restriction) if they cannot be read.
fn candidate_cpus(old_pid: i32, cpu: Option<usize>) -> Option<CpuSet> {
    match cpu {
        Some(c) => {
            let mut set = CpuSet::new();
            set.set(c).ok()?;
            Some(set)
        }
        None => sched_getaffinity(Pid::from_raw(old_pid)).ok(),
    }
}

fn cpu_list(set: &CpuSet) -> Vec<usize> {
    (0..CpuSet::count())
        .filter(|c| set.is_set(*c).unwrap_or(false))
        .collect()
}

fn wait_status(
    sub: &shm_types::Subscriber<ControlStatus>,
    within: Duration,
) -> anyhow::Result<ControlStatus> {
    let deadline = Instant::now() + within;
    loop {
        if let Some(s) = sub.latest()? {
            return Ok(s);
        }
        if Instant::now() > deadline {
            bail!("no control status within {within:?}");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn flag_names(flags: u32) -> String {
    use shm_types::action_flags as f;
    let mut names = Vec::new();
    if flags & f::VALID == 0 {
        names.push("not VALID");
    }
    if flags & f::NON_FINITE != 0 {
        names.push("NON_FINITE");
    }
    if flags & f::OUT_OF_RANGE != 0 {
        names.push("OUT_OF_RANGE");
    }
    names.join(", ")
}

/// Refuses (with the tail of its log) if the candidate exited before it was judged.
fn check_running(cand: &mut Candidate) -> anyhow::Result<()> {
    if let Some(status) = cand
        .child
        .as_mut()
        .and_then(|c| c.try_wait().ok().flatten())
    {
        let tail = log_tail(&cand.log, 8);
        cand.child = None;
        cand.stop();
        return Err(refuse(format!(
            "the candidate exited ({status}) before it was judged; its log {}:\n{tail}",
            cand.log.display()
        )));
    }
    Ok(())
}

/// Counts the candidate's new actions (publisher `id`, policy `new_id`) into `in_a_row`;
/// stops it and refuses on an invalid one.
fn count_valid_actions(
    actions: &shm_types::Subscriber<PolicyAction>,
    (id, new_id): (PublisherId, u32),
    in_a_row: &mut u32,
    cand: &mut Candidate,
) -> anyhow::Result<()> {
    while let Ok(Some(a)) = actions.recv() {
        if a.header.publisher != id || a.policy_id != new_id {
            continue;
        }
        if !a.is_valid() {
            cand.stop();
            return Err(refuse(format!(
                "candidate action #{} is invalid ({}) after {} valid ones",
                a.header.seq,
                flag_names(a.flags),
                in_a_row
            )));
        }
        *in_a_row += 1;
    }
    Ok(())
}

/// Watches the candidate until it earns the swap or is refused.
fn judge(
    args: &SwapArgs,
    inference_budget_ms: f64,
    cand: &mut Candidate,
    (instance, new_id): (u16, u32),
    (actions, latency): (
        &shm_types::Subscriber<PolicyAction>,
        &shm_types::Subscriber<LatencySnapshot>,
    ),
    started: Instant,
) -> anyhow::Result<()> {
    let id = PublisherId::INFERENCE.instance(instance);
    let budget_ns = (inference_budget_ms * 1e6) as u64;
    let deadline = started + Duration::from_secs_f64(args.timeout_s);
    let mut in_a_row = 0u32;
    let mut lat: Option<LatencySnapshot> = None;
    loop {
        check_running(cand)?;
        count_valid_actions(actions, (id, new_id), &mut in_a_row, cand)?;
        while let Ok(Some(s)) = latency.recv() {
            if s.header.publisher == id && shm_types::str_from_fixed(&s.stage) == "inference" {
                lat = Some(s);
            }
        }
        if in_a_row >= args.valid_actions
            && let Some(s) = lat
            && s.count >= u64::from(args.valid_actions)
        {
            if s.p99_ns > budget_ns {
                cand.stop();
                return Err(refuse(format!(
                    "candidate inference p99 {:.3} ms is over the {:.3} ms budget ({} samples)",
                    s.p99_ns as f64 / 1e6,
                    inference_budget_ms,
                    s.count
                )));
            }
            eprintln!(
                "swap-policy: candidate passed: {in_a_row} valid shadow actions in a row, \
                 inference p99 {:.3} ms (budget {:.3} ms)",
                s.p99_ns as f64 / 1e6,
                inference_budget_ms
            );
            return Ok(());
        }
        if Instant::now() > deadline {
            cand.stop();
            return Err(refuse(format!(
                "no verdict within {} s: {in_a_row} valid shadow actions of {} needed, latency \
                 snapshot {}",
                args.timeout_s,
                args.valid_actions,
                lat.map_or("none".to_string(), |s| format!("with {} samples", s.count))
            )));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}
