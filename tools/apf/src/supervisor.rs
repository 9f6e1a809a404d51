//! Starts, watches, restarts and stops the process set.
//!
//! Each child's stdout and stderr go to `{run_dir}/logs/<name>.log` (appended across
//! restarts, so a crashed process's last words stay readable). A child that exits on its own
//! with a failure (non-zero status or a signal) is restarted after its backoff, doubling each
//! time, until its restart budget is spent (`restart.max` restarts within `restart.window_s`:
//! a crash long ago does not count against one now); one that exits with status 0 was asked
//! to (the old inference after `apf swap-policy`) and is not restarted.
//! Stopping sends SIGTERM in reverse start order and SIGKILL to whatever is still alive after
//! the stop timeout. Processes another tool started for this run and listed in
//! `{run_dir}/adopted/*.pid` (the inference promoted by a swap) are stopped first, the same
//! way; they are not restarted.
//!
//! A supervisor dropped with children alive (an early error, a panic unwinding out of the
//! run) stops them the same orderly way: control, last started, is asked first and given the
//! stop timeout to damp before anything else goes.

use crate::manifest::{Origin, ProcessSpec, substitute};
use anyhow::{Context, bail};
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Something that happened to a child.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Event {
    /// Started with this pid.
    Started { name: String, pid: u32 },
    /// Exited by itself with this status text.
    Exited { name: String, status: String },
    /// Restarted (n-th time).
    Restarted { name: String, pid: u32, n: u32 },
    /// Gave up restarting.
    GaveUp { name: String },
}

struct Managed {
    spec: ProcessSpec,
    child: Option<Child>,
    restarts: u32,
    /// When the restarts inside the current window happened.
    recent_restarts: std::collections::VecDeque<Instant>,
    restart_at: Option<Instant>,
    log: PathBuf,
}

impl Managed {
    /// Restarts within the window ending `now` (older ones are forgotten).
    fn restarts_in_window(&mut self, now: Instant) -> u32 {
        let window = Duration::from_secs_f64(self.spec.restart.window_s);
        while self
            .recent_restarts
            .front()
            .is_some_and(|t| now.duration_since(*t) > window)
        {
            self.recent_restarts.pop_front();
        }
        self.recent_restarts.len() as u32
    }
}

/// The supervisor of one run.
pub struct Supervisor {
    run_dir: PathBuf,
    origin: Origin,
    bus: String,
    children: Vec<Managed>,
    events: Vec<(Instant, Event)>,
    /// How long each process is given between SIGTERM and SIGKILL when the supervisor is
    /// dropped with children alive.
    stop_timeout: Duration,
}

impl core::fmt::Debug for Supervisor {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Supervisor")
            .field("run_dir", &self.run_dir)
            .field("bus", &self.bus)
            .field("children", &self.children.len())
            .finish()
    }
}

impl Supervisor {
    /// A supervisor for `specs`, writing logs under `run_dir`, children on bus `bus`.
    pub fn new(
        run_dir: &Path,
        origin: Origin,
        bus: &str,
        specs: &[ProcessSpec],
    ) -> anyhow::Result<Supervisor> {
        let logs = run_dir.join("logs");
        std::fs::create_dir_all(&logs)
            .with_context(|| format!("cannot create log folder {}", logs.display()))?;
        Ok(Supervisor {
            run_dir: run_dir.to_path_buf(),
            origin,
            bus: bus.to_string(),
            children: specs
                .iter()
                .map(|s| Managed {
                    log: logs.join(format!("{}.log", s.name)),
                    spec: s.clone(),
                    child: None,
                    restarts: 0,
                    recent_restarts: Default::default(),
                    restart_at: None,
                })
                .collect(),
            events: Vec::new(),
            stop_timeout: Duration::from_secs(3),
        })
    }

    /// The stop timeout used when the supervisor is dropped with children alive.
    pub fn with_stop_timeout(mut self, timeout: Duration) -> Supervisor {
        self.stop_timeout = timeout;
        self
    }

    /// Log file of a process.
    pub fn log_path(&self, name: &str) -> Option<&Path> {
        self.children
            .iter()
            .find(|c| c.spec.name == name)
            .map(|c| c.log.as_path())
    }

    /// What happened so far, with seconds since `t0`.
    pub fn events_since(&self, t0: Instant) -> Vec<(f64, Event)> {
        self.events
            .iter()
            .map(|(t, e)| (t.saturating_duration_since(t0).as_secs_f64(), e.clone()))
            .collect()
    }

    /// Restarts so far per process.
    pub fn restarts(&self) -> Vec<(String, u32)> {
        self.children
            .iter()
            .map(|c| (c.spec.name.clone(), c.restarts))
            .collect()
    }

    /// Pid of a running process.
    pub fn pid(&self, name: &str) -> Option<u32> {
        self.children
            .iter()
            .find(|c| c.spec.name == name)
            .and_then(|c| c.child.as_ref().map(Child::id))
    }

    fn command_for(&self, spec: &ProcessSpec) -> anyhow::Result<Command> {
        let args: Vec<String> = spec
            .args
            .iter()
            .map(|a| substitute(a, &self.run_dir, &self.origin))
            .collect();
        let mut cmd = if let Some(service) = spec.command.strip_prefix("apf:") {
            let exe = std::env::current_exe().context("cannot find the apf binary itself")?;
            let mut c = Command::new(exe);
            c.arg("service").arg(service);
            c
        } else {
            Command::new(substitute(&spec.command, &self.run_dir, &self.origin))
        };
        cmd.args(args);
        if let Some(cpu) = spec.cpu {
            cmd.arg("--cpu").arg(cpu.to_string());
        }
        if let Some(p) = spec.priority {
            cmd.arg("--priority").arg(p.to_string());
        }
        cmd.env("APF_BUS", &self.bus);
        cmd.env("APF_RUN_DIR", &self.run_dir);
        cmd.env("APF_PROCESS", &spec.name);
        Ok(cmd)
    }

    /// `<run_dir>/pids/<name>.pid` of child `i`.
    fn pid_file(&self, i: usize) -> PathBuf {
        self.run_dir
            .join("pids")
            .join(format!("{}.pid", self.children[i].spec.name))
    }

    /// Takes an exited child's entry out of the registry, unless someone rewrote it since (a
    /// swap names its promoted process there).
    fn unregister(&self, i: usize, pid: u32) {
        shm_types::trust::remove_pid_file_of(&self.pid_file(i), pid);
    }

    fn spawn(&mut self, i: usize) -> anyhow::Result<u32> {
        let spec = self.children[i].spec.clone();
        let log = &self.children[i].log;
        let out = OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .with_context(|| format!("cannot open log {}", log.display()))?;
        let err = out.try_clone()?;
        let mut cmd = self.command_for(&spec)?;
        // How often this process was restarted: a restarted control does not enable itself.
        cmd.env("APF_RESTARTS", self.children[i].restarts.to_string());
        cmd.stdin(Stdio::null()).stdout(out).stderr(err);
        // A child must not outlive its supervisor: if `apf up` dies (even by SIGKILL), the
        // kernel sends the child SIGTERM, and it stops in order (control damps first).
        let parent = std::process::id();
        // SAFETY: between fork and exec only async-signal-safe calls (prctl, getppid) run.
        unsafe {
            std::os::unix::process::CommandExt::pre_exec(&mut cmd, move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The supervisor died before the prctl took effect.
                if libc::getppid() as u32 != parent {
                    return Err(std::io::Error::other("supervisor exited"));
                }
                Ok(())
            });
        }
        let child = cmd
            .spawn()
            .with_context(|| format!("cannot start process `{}` ({})", spec.name, spec.command))?;
        let pid = child.id();
        self.children[i].child = Some(child);
        // `<run_dir>/pids/<name>.pid`: the set's registry (pid and start time, which the
        // other processes check before they believe its samples, shm_types::trust), and what
        // `kill -9` drills and status tools read. The child is not reaped before this, so the
        // pid is still its own.
        let pids = self.run_dir.join("pids");
        if let Err(e) = std::fs::create_dir_all(&pids)
            .and_then(|()| shm_types::trust::write_pid_file(&self.pid_file(i), pid).map(drop))
        {
            tracing::warn!(
                "cannot register `{}` in {}: {e}; the set will not believe its samples",
                spec.name,
                pids.display()
            );
        }
        Ok(pid)
    }

    /// Starts every process in order, waiting for each one's ready file.
    pub fn start_all(&mut self, ready_timeout: Duration) -> anyhow::Result<()> {
        for i in 0..self.children.len() {
            let pid = self.spawn(i)?;
            let name = self.children[i].spec.name.clone();
            self.events.push((
                Instant::now(),
                Event::Started {
                    name: name.clone(),
                    pid,
                },
            ));
            if let Some(ready) = self.children[i].spec.ready_file.clone() {
                let path = PathBuf::from(substitute(&ready, &self.run_dir, &self.origin));
                let deadline = Instant::now() + ready_timeout;
                while !path.exists() {
                    if let Some(status) = self.children[i]
                        .child
                        .as_mut()
                        .and_then(|c| c.try_wait().ok().flatten())
                    {
                        bail!(
                            "process `{name}` exited ({status}) before it was ready; see {}",
                            self.children[i].log.display()
                        );
                    }
                    if Instant::now() > deadline {
                        bail!(
                            "process `{name}` did not create {} within {ready_timeout:?}; see {}",
                            path.display(),
                            self.children[i].log.display()
                        );
                    }
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
        }
        Ok(())
    }

    /// Checks the children: records exits and restarts those whose backoff has passed.
    /// Returns the names of processes that exited in this call.
    pub fn poll(&mut self) -> Vec<String> {
        let mut exited = Vec::new();
        let now = Instant::now();
        for i in 0..self.children.len() {
            let c = &mut self.children[i];
            if let Some(child) = c.child.as_mut()
                && let Ok(Some(status)) = child.try_wait()
            {
                let pid = child.id();
                c.child = None;
                self.unregister(i, pid);
                let c = &mut self.children[i];
                let name = c.spec.name.clone();
                self.events.push((
                    now,
                    Event::Exited {
                        name: name.clone(),
                        status: status.to_string(),
                    },
                ));
                exited.push(name.clone());
                let in_window = c.restarts_in_window(now);
                if status.success() {
                    // Asked to leave (e.g. replaced by a hot-swap): not a failure.
                    c.restart_at = None;
                } else if in_window < c.spec.restart.max {
                    let backoff = c
                        .spec
                        .restart
                        .backoff_ms
                        .saturating_mul(1 << in_window.min(16));
                    c.restart_at = Some(now + Duration::from_millis(backoff));
                } else {
                    self.events.push((now, Event::GaveUp { name }));
                }
            }
            let c = &mut self.children[i];
            if c.child.is_none()
                && let Some(at) = c.restart_at
                && now >= at
            {
                c.restart_at = None;
                c.restarts += 1;
                c.recent_restarts.push_back(now);
                let n = c.restarts;
                let name = c.spec.name.clone();
                match self.spawn(i) {
                    Ok(pid) => self.events.push((now, Event::Restarted { name, pid, n })),
                    Err(e) => {
                        tracing::error!("restart of `{name}` failed: {e:#}");
                        self.events.push((now, Event::GaveUp { name }));
                    }
                }
            }
        }
        exited
    }

    /// Sends SIGTERM to `name` (if running).
    pub fn terminate(&mut self, name: &str) {
        if let Some(pid) = self.pid(name) {
            let _ = kill(Pid::from_raw(pid as i32), Signal::SIGTERM);
        }
    }

    /// Stops everything: SIGTERM in reverse start order, each given up to `timeout` to exit,
    /// then SIGKILL. No process is restarted once stopping began.
    pub fn stop_all(&mut self, timeout: Duration) {
        self.stop_adopted(timeout);
        for i in (0..self.children.len()).rev() {
            let c = &mut self.children[i];
            c.restart_at = None;
            let Some(mut child) = c.child.take() else {
                continue;
            };
            let pid = child.id();
            let _ = kill(Pid::from_raw(pid as i32), Signal::SIGTERM);
            let deadline = Instant::now() + timeout;
            loop {
                match child.try_wait() {
                    Ok(Some(_)) => break,
                    Ok(None) if Instant::now() < deadline => {
                        std::thread::sleep(Duration::from_millis(5))
                    }
                    _ => {
                        tracing::warn!(
                            "`{}` ignored SIGTERM for {timeout:?}: killing it",
                            c.spec.name
                        );
                        let _ = child.kill();
                        reap_or_report(&c.spec.name, &mut child, timeout);
                        break;
                    }
                }
            }
            self.unregister(i, pid);
        }
    }
}

impl Supervisor {
    /// CPU time so far (clock ticks) of the live adopted processes: not our children, so it
    /// would otherwise count as work outside the set ([`rt::host`]).
    pub fn adopted_cpu_ticks(&self) -> u64 {
        self.adopted()
            .into_iter()
            .filter_map(|(_, pid)| u32::try_from(pid).ok())
            .filter_map(|pid| rt::host::process_cpu_ticks(Some(pid), false).ok())
            .sum()
    }

    /// Pids in `{run_dir}/adopted/*.pid`, with their files.
    fn adopted(&self) -> Vec<(PathBuf, i32)> {
        let Ok(rd) = std::fs::read_dir(self.run_dir.join("adopted")) else {
            return Vec::new();
        };
        rd.flatten()
            .filter(|e| e.path().extension().is_some_and(|x| x == "pid"))
            .filter_map(|e| {
                let text = std::fs::read_to_string(e.path()).ok()?;
                let pid = shm_types::trust::pid_in_file(&text)?;
                Some((e.path(), i32::try_from(pid).ok()?))
            })
            .collect()
    }

    /// SIGTERM to each adopted process, SIGKILL after `timeout`; removes their pid files.
    fn stop_adopted(&mut self, timeout: Duration) {
        for (file, pid) in self.adopted() {
            if let Err(why) = crate::pidfile::check(pid, &file) {
                if process_alive(pid) {
                    tracing::warn!("{why}: left alone");
                }
                let _ = std::fs::remove_file(&file);
                continue;
            }
            if process_alive(pid) {
                let _ = kill(Pid::from_raw(pid), Signal::SIGTERM);
                let deadline = Instant::now() + timeout;
                while process_alive(pid) && Instant::now() < deadline {
                    std::thread::sleep(Duration::from_millis(5));
                }
                if process_alive(pid) {
                    tracing::warn!("adopted {} ignored SIGTERM: killing it", file.display());
                    let _ = kill(Pid::from_raw(pid), Signal::SIGKILL);
                }
            }
            let _ = std::fs::remove_file(&file);
        }
    }
}

/// Waits up to `timeout` for a child that was sent SIGKILL. One that still has not exited
/// (a thread stuck in the kernel, state D) is named with its kernel state and wait channel
/// and left to init, so `apf up` never hangs on it (a CI run's `apf up` once never
/// returned after killing an `inference` that ignored SIGTERM on a saturated machine).
fn reap_or_report(name: &str, child: &mut std::process::Child, timeout: Duration) {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        match child.try_wait() {
            Ok(Some(_)) | Err(_) => return,
            Ok(None) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
    let pid = child.id();
    let state = std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| {
            s.rsplit_once(") ")
                .and_then(|(_, rest)| rest.split(' ').next().map(str::to_string))
        })
        .unwrap_or_else(|| "?".into());
    let wchan = std::fs::read_to_string(format!("/proc/{pid}/wchan")).unwrap_or_default();
    tracing::error!(
        "`{name}` (pid {pid}) has not exited {timeout:?} after SIGKILL (state {state}, waiting \
         in {wchan:?}): left behind, the stop goes on"
    );
}

/// Alive and not a zombie (an adopted process is not our child: someone else reaps it).
fn process_alive(pid: i32) -> bool {
    if kill(Pid::from_raw(pid), None).is_err() {
        return false;
    }
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
        s.rsplit_once(") ")
            .is_none_or(|(_, rest)| !rest.starts_with('Z'))
    })
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        // Never leave children behind, even when the caller bailed out early or panicked; and
        // never kill control before it damped: the orderly stop (control first, its stop
        // timeout, then SIGKILL for whatever ignored SIGTERM).
        if self.children.iter().any(|c| c.child.is_some()) || !self.adopted().is_empty() {
            if std::thread::panicking() {
                eprintln!("apf up: stopping the set in order after a panic (control first)");
            }
            self.stop_all(self.stop_timeout);
        }
    }
}
