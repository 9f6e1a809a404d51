//! Finding a running set and looking at it from outside: the run registry, per-process CPU and
//! memory from `/proc`, `apf status` and `apf down`.
//!
//! `apf up` writes `<run_dir>/run.json` (bus, its own pid, manifest copy, start time),
//! `<run_dir>/manifest.toml` (the manifest it runs, so watchers judge the same budgets),
//! `<run_dir>/processes.json` (pid and restarts per process, refreshed ~1 Hz) and the registry
//! entry `<runtime>/runs/<bus>.json` (`/run/apf/runs` as root, see
//! [`shm_types::place::runtime_dir`]; a copy of `run.json` naming the run folder), so `apf
//! monitor`, `apf status` and `apf down` find a set by its bus name alone.
//!
//! These tools only read and signal: they never touch a child directly (the supervisor owns
//! them) and never publish on the bus.

use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// `run.json` and the registry entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// Bus root.
    pub bus: String,
    /// Pid of the `apf up` process.
    pub pid: u32,
    /// The run folder.
    pub run_dir: PathBuf,
    /// Copy of the manifest it runs.
    pub manifest: PathBuf,
    /// Where the manifest came from.
    pub manifest_origin: String,
    /// Start time, seconds since the Unix epoch.
    pub started: f64,
}

/// One process of the set as the supervisor sees it (`processes.json`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProcessInfo {
    /// Name.
    pub name: String,
    /// Pid while running.
    pub pid: Option<u32>,
    /// Restarts so far.
    pub restarts: u32,
}

/// Registry entry path for `bus`.
pub fn registry_path(bus: &str) -> PathBuf {
    registry_dir().join(format!("{bus}.json"))
}

/// The registry folder: `runs/` in this user's private runtime folder.
pub fn registry_dir() -> PathBuf {
    shm_types::place::runtime_dir().join("runs")
}

fn write_atomic(path: &Path, text: &str) -> anyhow::Result<()> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, text).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))
}

/// Creates `apf up`'s run folder fresh and private (mode 0700). An existing path is taken
/// only when it is an empty directory of this user (not a symlink): a folder someone else
/// prepared, or one with files in it, could hand the set's logs, pid files and e-stop latch
/// to another user or mix two runs.
pub fn create_run_dir(dir: &Path) -> anyhow::Result<()> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
    let refuse = |why: String| anyhow::anyhow!("run folder {}: {why}", dir.display());
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
    }
    match std::fs::DirBuilder::new().mode(0o700).create(dir) {
        Ok(()) => return Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(refuse(format!("cannot create it: {e}"))),
    }
    let meta = std::fs::symlink_metadata(dir).map_err(|e| refuse(e.to_string()))?;
    if meta.file_type().is_symlink() {
        return Err(refuse("is a symbolic link; give a new folder".into()));
    }
    if !meta.is_dir() {
        return Err(refuse("exists and is not a folder".into()));
    }
    // SAFETY: geteuid has no preconditions.
    let me = unsafe { libc::geteuid() };
    if meta.uid() != me {
        return Err(refuse(format!(
            "belongs to uid {}, not to this user (uid {me}); give a new folder",
            meta.uid()
        )));
    }
    let mut entries = std::fs::read_dir(dir).map_err(|e| refuse(e.to_string()))?;
    if let Some(first) = entries.next() {
        let name = first.map_or_else(
            |_| "?".into(),
            |e| e.file_name().to_string_lossy().into_owned(),
        );
        return Err(refuse(format!(
            "exists and is not empty (holds {name:?}); give a new folder, or remove it"
        )));
    }
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))
        .map_err(|e| refuse(format!("cannot make it private: {e}")))
}

/// Called by `apf up`: writes the manifest copy, `run.json` and the registry entry. Refuses a
/// bus another live `apf up` runs on (two sets on one bus would drive each other's topics).
pub fn register(
    run_dir: &Path,
    bus: &str,
    manifest_text: &str,
    manifest_origin: &str,
) -> anyhow::Result<RunInfo> {
    if let Ok(other) = read_json::<RunInfo>(&registry_path(bus))
        && other.pid != std::process::id()
        && is_apf_up(other.pid)
    {
        bail!(
            "bus '{bus}' is in use by another set (apf up pid {}, run folder {}): stop it with `apf down --bus {bus}` or pick another --bus",
            other.pid,
            other.run_dir.display()
        );
    }
    let manifest = run_dir.join("manifest.toml");
    std::fs::write(&manifest, manifest_text)
        .with_context(|| format!("cannot write {}", manifest.display()))?;
    let info = RunInfo {
        bus: bus.to_string(),
        pid: std::process::id(),
        run_dir: run_dir
            .canonicalize()
            .unwrap_or_else(|_| run_dir.to_path_buf()),
        manifest,
        manifest_origin: manifest_origin.to_string(),
        started: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64()),
    };
    let json = serde_json::to_string_pretty(&info)?;
    write_atomic(&run_dir.join("run.json"), &json)?;
    let uid = shm_types::place::euid();
    let runtime = shm_types::place::runtime_dir();
    shm_types::place::private_dir(&runtime, uid)?;
    shm_types::place::private_dir(&registry_dir(), uid)?;
    write_atomic(&registry_path(bus), &json)?;
    Ok(info)
}

/// Called by `apf up` at the end: removes the registry entry if it is still ours.
pub fn unregister(bus: &str) {
    let path = registry_path(bus);
    if let Ok(info) = read_json::<RunInfo>(&path)
        && info.pid == std::process::id()
    {
        let _ = std::fs::remove_file(path);
    }
}

/// Called by `apf up` while it runs: the supervisor's view of its children.
pub fn write_processes(run_dir: &Path, procs: &[ProcessInfo]) -> anyhow::Result<()> {
    write_atomic(
        &run_dir.join("processes.json"),
        &serde_json::to_string_pretty(procs)?,
    )
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> anyhow::Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not valid", path.display()))
}

/// Finds the running set on `bus` (its registry entry, checked against a live `apf up`).
pub fn find_run(bus: &str) -> anyhow::Result<RunInfo> {
    let path = registry_path(bus);
    if !path.exists() {
        bail!(
            "no set is running on bus '{bus}' (no registry entry {}); start one with `apf up --bus {bus}`",
            path.display()
        );
    }
    let info: RunInfo = read_json(&path)?;
    if !is_apf_up(info.pid) {
        bail!(
            "the set on bus '{bus}' is gone: `apf up` (pid {}) is not running; stale registry entry {} (its run folder: {})",
            info.pid,
            path.display(),
            info.run_dir.display()
        );
    }
    Ok(info)
}

/// The processes of a run: from `processes.json`, else from the pid files. A process the
/// supervisor no longer runs whose pid file names a live process is the one a policy swap
/// promoted (`apf swap-policy` writes its pid there; the supervisor adopted it, it is not its
/// child): that pid is shown.
pub fn processes(run_dir: &Path) -> Vec<ProcessInfo> {
    if let Ok(mut p) = read_json::<Vec<ProcessInfo>>(&run_dir.join("processes.json")) {
        for info in p.iter_mut().filter(|i| i.pid.is_none()) {
            let file = run_dir.join("pids").join(format!("{}.pid", info.name));
            let pid = std::fs::read_to_string(&file)
                .ok()
                .and_then(|t| shm_types::trust::pid_in_file(&t))
                .and_then(|p| i32::try_from(p).ok());
            if let Some(pid) = pid
                && crate::pidfile::check(pid, &file).is_ok()
            {
                info.pid = u32::try_from(pid).ok();
            }
        }
        return p;
    }
    let mut out: Vec<ProcessInfo> = std::fs::read_dir(run_dir.join("pids"))
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e
                .file_name()
                .to_string_lossy()
                .strip_suffix(".pid")?
                .to_string();
            let pid = shm_types::trust::pid_in_file(&std::fs::read_to_string(e.path()).ok()?);
            Some(ProcessInfo {
                name,
                pid,
                restarts: 0,
            })
        })
        .collect();
    out.sort_by(|a, b| a.name.cmp(&b.name));
    out
}

/// Whether `pid` is a live (not zombie) process.
pub fn pid_alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(s) => parse_stat(&s).is_some_and(|st| st.state != 'Z' && st.state != 'X'),
        Err(_) => false,
    }
}

/// Whether `pid` is a live `apf up` (not another process that reused a dead one's pid).
pub fn is_apf_up(pid: u32) -> bool {
    pid_alive(pid)
        && std::fs::read(format!("/proc/{pid}/cmdline"))
            .is_ok_and(|c| c.split(|&b| b == 0).any(|arg| arg == b"up"))
}

/// What `/proc/<pid>/stat` says that we use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProcStat {
    /// State letter (R, S, D, Z, ...).
    pub state: char,
    /// User + system CPU time, clock ticks.
    pub cpu_ticks: u64,
}

/// Parses `/proc/<pid>/stat` (the command name may hold spaces and parentheses).
pub fn parse_stat(text: &str) -> Option<ProcStat> {
    let rest = &text[text.rfind(')')? + 1..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // After the name: state is field 3 of the file, utime 14, stime 15.
    let state = f.first()?.chars().next()?;
    let utime: u64 = f.get(11)?.parse().ok()?;
    let stime: u64 = f.get(12)?.parse().ok()?;
    Some(ProcStat {
        state,
        cpu_ticks: utime + stime,
    })
}

fn rss_bytes(pid: u32) -> Option<u64> {
    let statm = std::fs::read_to_string(format!("/proc/{pid}/statm")).ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    Some(pages * page.max(1) as u64)
}

fn clock_ticks() -> f64 {
    // SAFETY: sysconf has no preconditions.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 { t as f64 } else { 100.0 }
}

/// One process's resource use, measured over an interval.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcessRow {
    /// Name.
    pub name: String,
    /// Pid (when known).
    pub pid: Option<u32>,
    /// Alive now.
    pub alive: bool,
    /// Restarts so far.
    pub restarts: u32,
    /// CPU use over the last interval, percent of one core.
    pub cpu_percent: f64,
    /// Resident memory, bytes.
    pub rss_bytes: u64,
    /// Kernel state letter (R running, S sleeping, Z zombie, - gone).
    pub state: String,
}

/// Samples `/proc` of a set of processes; CPU% is from the ticks between two readings at
/// least [`ProcSampler::MIN_INTERVAL`] apart (more often, it repeats the last figure).
#[derive(Debug, Default)]
pub struct ProcSampler {
    /// Per pid: ticks and time of the base reading, CPU% last computed.
    last: std::collections::HashMap<u32, (u64, Instant, f64)>,
}

impl ProcSampler {
    /// Shortest interval CPU% is computed over.
    pub const MIN_INTERVAL: Duration = Duration::from_millis(500);

    /// Measures every process (the first call per pid reads 0% CPU).
    pub fn sample(&mut self, procs: &[ProcessInfo]) -> Vec<ProcessRow> {
        let now = Instant::now();
        let hz = clock_ticks();
        procs
            .iter()
            .map(|p| {
                let stat = p.pid.and_then(|pid| {
                    parse_stat(&std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?)
                });
                let alive = stat.is_some_and(|s| s.state != 'Z' && s.state != 'X');
                let mut cpu = 0.0;
                if let (Some(pid), Some(s)) = (p.pid, stat) {
                    let base = self.last.entry(pid).or_insert((s.cpu_ticks, now, 0.0));
                    let dt = now.duration_since(base.1);
                    if dt >= Self::MIN_INTERVAL {
                        base.2 = s.cpu_ticks.saturating_sub(base.0) as f64 / hz / dt.as_secs_f64()
                            * 100.0;
                        base.0 = s.cpu_ticks;
                        base.1 = now;
                    }
                    cpu = base.2;
                }
                ProcessRow {
                    name: p.name.clone(),
                    pid: p.pid,
                    alive,
                    restarts: p.restarts,
                    cpu_percent: cpu,
                    rss_bytes: if alive {
                        p.pid.and_then(rss_bytes).unwrap_or(0)
                    } else {
                        0
                    },
                    state: stat.map_or("-".to_string(), |s| s.state.to_string()),
                }
            })
            .collect()
    }
}

/// Names of the iceoryx2 services of bus `root` that exist now (`<root>/...`).
pub fn bus_services(root: &str) -> anyhow::Result<Vec<String>> {
    use iceoryx2::prelude::*;
    quiet_iceoryx_logs();
    let prefix = format!("{root}/");
    let config = shm_types::BusPlace::of(root)?.config()?;
    let mut names = Vec::new();
    ipc::Service::list(&config, |s| {
        let n = s.static_details.name().as_str();
        if n.starts_with(&prefix) {
            names.push(n.to_string());
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow::anyhow!("cannot list iceoryx2 services: {e:?}"))?;
    names.sort();
    names.dedup();
    Ok(names)
}

/// Removes what dead iceoryx2 nodes of bus `root` left behind.
pub fn clean_dead_nodes(root: &str) -> anyhow::Result<usize> {
    quiet_iceoryx_logs();
    Ok(shm_types::BusPlace::of(root)?.remove_dead_nodes()?)
}

fn quiet_iceoryx_logs() {
    // iceoryx2 warns that no config file was loaded; the defaults are what the set uses too.
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
}

fn mib(b: u64) -> String {
    format!("{:.1} MiB", b as f64 / (1024.0 * 1024.0))
}

/// The lines `apf status` prints.
pub fn status_lines(info: &RunInfo, rows: &[ProcessRow], safety: Option<&str>) -> Vec<String> {
    let mut out = vec![format!(
        "bus '{}'  apf up pid {}  run folder {}  safety {}",
        info.bus,
        info.pid,
        info.run_dir.display(),
        safety.unwrap_or("unknown (no control status)")
    )];
    out.push(format!(
        "{:<12} {:>8} {:>6} {:>9} {:>7} {:>11} {:>6}",
        "process", "pid", "alive", "restarts", "cpu%", "rss", "state"
    ));
    for r in rows {
        out.push(format!(
            "{:<12} {:>8} {:>6} {:>9} {:>7.1} {:>11} {:>6}",
            r.name,
            r.pid.map_or("-".to_string(), |p| p.to_string()),
            if r.alive { "yes" } else { "no" },
            r.restarts,
            r.cpu_percent,
            mib(r.rss_bytes),
            r.state
        ));
    }
    out
}

/// The safety state and reason control published last, if it published within `wait`.
pub fn safety_state(bus: &str, wait: Duration) -> Option<(String, String)> {
    let bus = shm_types::Bus::new(bus, &format!("apf-status-{}", std::process::id())).ok()?;
    let sub = bus.control_status().ok()?.subscriber(16).ok()?;
    let deadline = Instant::now() + wait;
    let mut last = None;
    while Instant::now() < deadline {
        while let Ok(Some(s)) = sub.recv() {
            last = Some(s);
        }
        if last.is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    last.map(|s| (s.state().name().to_string(), s.reason().name().to_string()))
}

/// `apf status`.
pub fn status(bus: &str) -> anyhow::Result<()> {
    let info = find_run(bus)?;
    let procs = processes(&info.run_dir);
    let mut sampler = ProcSampler::default();
    let t0 = Instant::now();
    sampler.sample(&procs);
    let safety = safety_state(bus, Duration::from_millis(500));
    std::thread::sleep((t0 + ProcSampler::MIN_INTERVAL).saturating_duration_since(Instant::now()));
    let rows = sampler.sample(&processes(&info.run_dir));
    let safety = safety.map(|(s, r)| {
        if r.is_empty() {
            s
        } else {
            format!("{s} ({r})")
        }
    });
    for l in status_lines(&info, &rows, safety.as_deref()) {
        println!("{l}");
    }
    Ok(())
}

/// Stops processes `apf up` left behind when it died itself (SIGKILL, crash): SIGTERM in
/// reverse start order, SIGKILL after `timeout`. Returns their names.
fn stop_orphans(run_dir: &Path, timeout: Duration) -> Vec<String> {
    use nix::sys::signal::{Signal, kill};
    let mut stopped = Vec::new();
    let listing = run_dir.join("processes.json");
    for p in processes(run_dir).into_iter().rev() {
        let Some(pid) = p.pid.filter(|&pid| pid_alive(pid)) else {
            continue;
        };
        // Where the pid was read from: a reused pid is another process, never signalled.
        let file = if listing.exists() {
            listing.clone()
        } else {
            run_dir.join("pids").join(format!("{}.pid", p.name))
        };
        if let Err(why) = crate::pidfile::check(pid as i32, &file) {
            eprintln!("apf down: {}: {why}: left alone", p.name);
            continue;
        }
        let target = nix::unistd::Pid::from_raw(pid as i32);
        let _ = kill(target, Signal::SIGTERM);
        let deadline = Instant::now() + timeout;
        while pid_alive(pid) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        if pid_alive(pid) {
            let _ = kill(target, Signal::SIGKILL);
            while pid_alive(pid) && Instant::now() < deadline + Duration::from_secs(5) {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        stopped.push(p.name);
    }
    stopped
}

/// `apf down`: SIGTERM to `apf up` (which stops control first, then the rest in reverse
/// order, logger last), waits for it to exit, then checks that no shared memory of the bus
/// is left. When `apf up` itself died, it stops the processes it left, the same way.
pub fn down(bus: &str, timeout: Duration) -> anyhow::Result<()> {
    use nix::sys::signal::{Signal, kill};
    let path = registry_path(bus);
    if let Ok(info) = read_json::<RunInfo>(&path)
        && !is_apf_up(info.pid)
    {
        let stopped = stop_orphans(&info.run_dir, Duration::from_secs(3));
        let _ = std::fs::remove_file(&path);
        eprintln!(
            "apf down: apf up (pid {}) had died; stopped what it left running: [{}]",
            info.pid,
            stopped.join(", ")
        );
        return check_no_shm_left(bus, &info);
    }
    let info = find_run(bus)?;
    kill(nix::unistd::Pid::from_raw(info.pid as i32), Signal::SIGTERM)
        .with_context(|| format!("cannot signal `apf up` (pid {})", info.pid))?;
    eprintln!(
        "apf down: SIGTERM sent to apf up (pid {}), waiting",
        info.pid
    );
    let deadline = Instant::now() + timeout;
    while pid_alive(info.pid) {
        if Instant::now() > deadline {
            bail!(
                "`apf up` (pid {}) still runs {timeout:?} after SIGTERM; its logs: {}",
                info.pid,
                info.run_dir.join("logs").display()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let left: Vec<ProcessInfo> = processes(&info.run_dir)
        .into_iter()
        .filter(|p| p.pid.is_some_and(pid_alive))
        .collect();
    if !left.is_empty() {
        let names: Vec<String> = left
            .iter()
            .map(|p| format!("{} (pid {})", p.name, p.pid.unwrap_or(0)))
            .collect();
        bail!("still running after apf up stopped: {}", names.join(", "));
    }
    let _ = std::fs::remove_file(registry_path(bus));
    check_no_shm_left(bus, &info)
}

fn check_no_shm_left(bus: &str, info: &RunInfo) -> anyhow::Result<()> {
    let mut services = bus_services(bus)?;
    if !services.is_empty() {
        let n = clean_dead_nodes(bus)?;
        services = bus_services(bus)?;
        eprintln!("apf down: cleaned the resources of {n} dead iceoryx2 node(s)");
    }
    if !services.is_empty() {
        bail!(
            "shared memory of bus '{bus}' is left behind: {}",
            services.join(", ")
        );
    }
    // The bus's folder and node counter, once no node of it is left.
    shm_types::BusPlace::of(bus)?.remove_if_unused();
    println!(
        "apf down: the set on bus '{bus}' stopped; no shared memory of the bus is left (logs in {})",
        info.run_dir.join("logs").display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stat_parses_names_with_spaces_and_parentheses() {
        let s = "1234 (apf (x) y) S 1 2 3 4 5 6 7 8 9 10 150 25 0 0 20 0 1 0 100 0 0";
        let st = parse_stat(s).unwrap();
        assert_eq!(st.state, 'S');
        assert_eq!(st.cpu_ticks, 175);
        assert_eq!(parse_stat("garbage"), None);
    }

    #[test]
    fn a_busy_process_is_alive_and_measured() {
        // Another process, as `apf status` measures the set's (its own /proc/self/stat is made
        // up by qemu-user, with zero times, when these tests run emulated).
        let mut busy = std::process::Command::new("sh")
            .args(["-c", "while :; do :; done"])
            .spawn()
            .unwrap();
        let it = ProcessInfo {
            name: "busy".into(),
            pid: Some(busy.id()),
            restarts: 0,
        };
        let mut s = ProcSampler::default();
        s.sample(std::slice::from_ref(&it));
        std::thread::sleep(ProcSampler::MIN_INTERVAL * 2);
        let rows = s.sample(&[it]);
        busy.kill().unwrap();
        busy.wait().unwrap();
        assert!(rows[0].alive);
        assert!(rows[0].rss_bytes > 0);
        // Busy for the whole interval: above zero (not a timing limit, a sign check).
        assert!(rows[0].cpu_percent > 0.0, "{}", rows[0].cpu_percent);
    }
}
