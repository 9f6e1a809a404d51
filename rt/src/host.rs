//! The machine a figure was measured on, and how contended it was while it was measured.
//!
//! A latency measured on a shared virtual machine means little without its conditions: the
//! same build gave control-jitter p99 24 µs on a quiet host and 2.7 ms while a neighbour was
//! busy. Every report and benchmark therefore records, over its own window:
//!
//! - **steal**: CPU time the hypervisor gave to someone else while this machine wanted it
//!   (`/proc/stat`'s `steal` column);
//! - **outside CPU**: CPU time used on this machine by processes that are not the measured
//!   ones: the growth of every task's CPU time (`/proc/<pid>/stat`, with the children each has
//!   reaped, so a process that ran and exited inside the window still counts) minus the
//!   measured process tree's own;
//! - **unattributed**: the machine's busy time (`/proc/stat`) that no task's CPU time accounts
//!   for. On a virtual machine each wake-up from idle costs the guest time it sees as busy but
//!   charges to no task; a set of processes waking at 500 Hz makes this 15–20 % of a 2-core
//!   guest here while nothing else runs. It is reported, never judged: it is mostly the
//!   measured set's own wake-ups, not a neighbour;
//!
//! all as percentages of the machine's capacity over the window (all cores), and marks the
//! result [`Contention::contended`] when steal or outside CPU passes its threshold
//! ([`STEAL_CONTENDED_PCT`], [`OUTSIDE_CONTENDED_PCT`]). Where the task table cannot be read,
//! outside CPU falls back to busy time minus the measured tree's own (which then holds the
//! unattributed share too).
//!
//! The figures come from the kernel's tick accounting (`USER_HZ`, 10 ms on Linux), so a
//! window of a few seconds has a resolution of a few tenths of a percent.
//!
//! ```no_run
//! let meter = rt::host::ContentionMeter::start().unwrap();
//! // ... the measured work, in this process and its children ...
//! let c = meter.finish().unwrap();
//! // "steal 0.1 %, outside CPU 0.8 % (unattributed busy 2.0 %) of 2 cores over 10.0 s (quiet)"
//! println!("{c}");
//! ```

use serde::{Deserialize, Serialize};
use std::fmt;
use std::io;
use std::time::Instant;

/// Steal time (percent of the machine's capacity) from which a run counts as contended.
pub const STEAL_CONTENDED_PCT: f64 = 2.0;
/// CPU time used outside the measured processes (percent of the machine's capacity) from
/// which a run counts as contended. A quiet machine's daemons and kernel threads stay well
/// below it; one busy loop on a 2-core machine is 50 %.
pub const OUTSIDE_CONTENDED_PCT: f64 = 5.0;

/// The machine-wide CPU time counters of `/proc/stat`'s first line, in clock ticks.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CpuTimes {
    /// Time in user mode (includes guest time).
    pub user: u64,
    /// Time in user mode at low priority.
    pub nice: u64,
    /// Time in kernel mode.
    pub system: u64,
    /// Idle time.
    pub idle: u64,
    /// Idle while waiting for I/O.
    pub iowait: u64,
    /// Servicing interrupts.
    pub irq: u64,
    /// Servicing soft interrupts.
    pub softirq: u64,
    /// Stolen by the hypervisor.
    pub steal: u64,
}

impl CpuTimes {
    /// Reads `/proc/stat`.
    pub fn read() -> io::Result<CpuTimes> {
        let text = std::fs::read_to_string("/proc/stat")?;
        CpuTimes::parse(&text).ok_or_else(|| {
            io::Error::new(io::ErrorKind::InvalidData, "/proc/stat has no `cpu` line")
        })
    }

    /// Parses the aggregate `cpu` line of `/proc/stat` text (missing trailing columns, as on
    /// old kernels, read as 0).
    pub fn parse(text: &str) -> Option<CpuTimes> {
        let line = text.lines().find(|l| l.starts_with("cpu "))?;
        let mut f = line.split_whitespace().skip(1).map(|v| v.parse::<u64>());
        let mut next = || f.next().unwrap_or(Ok(0)).ok();
        Some(CpuTimes {
            user: next()?,
            nice: next()?,
            system: next()?,
            idle: next()?,
            iowait: next()?,
            irq: next()?,
            softirq: next()?,
            steal: next()?,
        })
    }

    /// Time spent running something (user, nice, system, interrupts).
    pub fn busy(&self) -> u64 {
        self.user + self.nice + self.system + self.irq + self.softirq
    }

    /// All time accounted, stolen and idle included.
    pub fn total(&self) -> u64 {
        self.busy() + self.idle + self.iowait + self.steal
    }

    /// Stolen time as a percentage of all time accounted (0 when nothing was).
    pub fn steal_pct(&self) -> f64 {
        100.0 * self.steal as f64 / self.total().max(1) as f64
    }

    /// Counters accumulated since `earlier` (saturating: a counter never goes backwards, but a
    /// hot-plugged CPU can make the sum dip).
    pub fn since(&self, earlier: &CpuTimes) -> CpuTimes {
        CpuTimes {
            user: self.user.saturating_sub(earlier.user),
            nice: self.nice.saturating_sub(earlier.nice),
            system: self.system.saturating_sub(earlier.system),
            idle: self.idle.saturating_sub(earlier.idle),
            iowait: self.iowait.saturating_sub(earlier.iowait),
            irq: self.irq.saturating_sub(earlier.irq),
            softirq: self.softirq.saturating_sub(earlier.softirq),
            steal: self.steal.saturating_sub(earlier.steal),
        }
    }
}

/// CPU time, in clock ticks, of a process: its own user and system time, plus (with
/// `with_children`) that of its children it has waited for (`/proc/<pid>/stat` fields 14–17).
/// `None` for this process.
///
/// This process's own figures come from `getrusage` rather than `/proc/self/stat`: the same
/// counters, but user-mode emulators (`qemu-aarch64`, where the aarch64 build is tried)
/// answer reads of their own `/proc/self/stat` with a file of their making whose times are 0.
pub fn process_cpu_ticks(pid: Option<u32>, with_children: bool) -> io::Result<u64> {
    let pid = match pid {
        Some(p) if p != std::process::id() => p,
        _ => return own_cpu_ticks(with_children),
    };
    let path = format!("/proc/{pid}/stat");
    let text = std::fs::read_to_string(&path)?;
    parse_stat_cpu_ticks(&text, with_children)
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidData, format!("{path}: unreadable")))
}

/// This process's user and system time (and its waited-for children's), in clock ticks.
fn own_cpu_ticks(with_children: bool) -> io::Result<u64> {
    let usage = |who| {
        // SAFETY: getrusage writes one rusage through the pointer, which outlives the call.
        let mut r: libc::rusage = unsafe { std::mem::zeroed() };
        if unsafe { libc::getrusage(who, &mut r) } != 0 {
            return Err(io::Error::last_os_error());
        }
        let us = |t: libc::timeval| t.tv_sec as u64 * 1_000_000 + t.tv_usec as u64;
        Ok(us(r.ru_utime) + us(r.ru_stime))
    };
    let mut us = usage(libc::RUSAGE_SELF)?;
    if with_children {
        us += usage(libc::RUSAGE_CHILDREN)?;
    }
    Ok(us * clock_ticks_per_s() / 1_000_000)
}

/// Fields 14–17 (utime, stime, cutime, cstime) of a `/proc/<pid>/stat` line. The command
/// name (field 2) may hold spaces and parentheses, so fields are counted from its last `)`.
pub fn parse_stat_cpu_ticks(text: &str, with_children: bool) -> Option<u64> {
    let rest = &text[text.rfind(')')? + 1..];
    // After ")": field 3 (state) is the first.
    let f: Vec<&str> = rest.split_whitespace().collect();
    let field = |n: usize| f.get(n - 3)?.parse::<i64>().ok();
    let own = field(14)? + field(15)?;
    let children = if with_children {
        field(16)? + field(17)?
    } else {
        0
    };
    u64::try_from(own + children).ok()
}

/// CPU time, in clock ticks, of every task on the machine: the sum over `/proc/<pid>/stat` of
/// each process's own time and that of the children it has reaped. Between two readings the
/// growth is the CPU time processes used in between, including those that started and ended
/// inside it (their time moves to the parent that reaps them). Processes that vanish between
/// listing `/proc` and reading their file are skipped.
pub fn all_tasks_cpu_ticks() -> io::Result<u64> {
    let mut sum = 0u64;
    for entry in std::fs::read_dir("/proc")? {
        let Ok(entry) = entry else { continue };
        let name = entry.file_name();
        let Some(pid) = name.to_str().and_then(|n| n.parse::<u32>().ok()) else {
            continue;
        };
        if let Ok(t) = process_cpu_ticks(Some(pid), true) {
            sum += t;
        }
    }
    Ok(sum)
}

/// When process `pid` started, as wall-clock time: `/proc/<pid>/stat` field 22 (clock ticks
/// after boot) on the boot time that `CLOCK_BOOTTIME` and the wall clock imply now. Good to
/// a clock tick (10 ms at the usual 100 Hz).
pub fn process_started_at(pid: u32) -> io::Result<std::time::SystemTime> {
    let path = format!("/proc/{pid}/stat");
    let text = std::fs::read_to_string(&path)?;
    let ticks = parse_stat_start_ticks(&text)
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidData, format!("{path}: unreadable")))?;
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec.
    if unsafe { libc::clock_gettime(libc::CLOCK_BOOTTIME, &mut ts) } != 0 {
        return Err(io::Error::last_os_error());
    }
    let since_boot = std::time::Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32);
    let boot = std::time::SystemTime::now()
        .checked_sub(since_boot)
        .ok_or_else(|| io::Error::other("boot time before the epoch"))?;
    let hz = clock_ticks_per_s();
    Ok(boot + std::time::Duration::from_nanos(ticks.saturating_mul(1_000_000_000) / hz))
}

/// Field 22 (starttime, clock ticks after boot) of a `/proc/<pid>/stat` line
/// ([`shm_types::trust::stat_start_ticks`], which the set's registry checks with).
pub fn parse_stat_start_ticks(text: &str) -> Option<u64> {
    shm_types::trust::stat_start_ticks(text)
}

/// Clock ticks per second of the `/proc` CPU counters (`sysconf(_SC_CLK_TCK)`).
pub fn clock_ticks_per_s() -> u64 {
    // SAFETY: sysconf has no preconditions.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 { t as u64 } else { 100 }
}

/// CPUs online on the machine (`sysconf(_SC_NPROCESSORS_ONLN)`), which `/proc/stat`'s sums
/// cover; not the calling thread's affinity, which a pinned thread would report as 1.
pub fn online_cpus() -> u32 {
    // SAFETY: sysconf has no preconditions.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    if n > 0 { n as u32 } else { 1 }
}

/// How contended the machine was over a window.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Contention {
    /// The window's length.
    pub window_s: f64,
    /// CPUs the percentages are shares of.
    pub cores: u32,
    /// Time stolen by the hypervisor, percent of the machine's capacity.
    pub steal_pct: f64,
    /// CPU time used outside the measured processes, percent of the machine's capacity.
    pub outside_cpu_pct: f64,
    /// CPU time the measured processes used, percent of the machine's capacity.
    pub own_cpu_pct: f64,
    /// Busy time no task's CPU time accounts for (idle exits, interrupt entry on a virtual
    /// machine), percent of the machine's capacity; reported, not judged. Zero where the task
    /// table could not be read (then it is inside `outside_cpu_pct`).
    #[serde(default)]
    pub unattributed_pct: f64,
    /// Steal or outside CPU passed its threshold: read the figures measured in this window
    /// as taken on a busy machine.
    pub contended: bool,
}

impl Contention {
    /// The contention between two `/proc/stat` readings, `own_ticks` of whose busy time was
    /// the measured processes'.
    /// Outside CPU is the busy time minus the own (the fallback without a task table).
    pub fn between(before: &CpuTimes, after: &CpuTimes, own_ticks: u64, window_s: f64) -> Self {
        Self::judge(before, after, own_ticks, None, window_s)
    }

    /// The contention between two `/proc/stat` readings over which every task on the machine
    /// used `tasks_ticks` of CPU time ([`all_tasks_cpu_ticks`]' growth), `own_ticks` of it the
    /// measured processes'.
    pub fn between_tasks(
        before: &CpuTimes,
        after: &CpuTimes,
        own_ticks: u64,
        tasks_ticks: u64,
        window_s: f64,
    ) -> Self {
        Self::judge(before, after, own_ticks, Some(tasks_ticks), window_s)
    }

    fn judge(
        before: &CpuTimes,
        after: &CpuTimes,
        own_ticks: u64,
        tasks_ticks: Option<u64>,
        window_s: f64,
    ) -> Self {
        let d = after.since(before);
        let total = d.total().max(1) as f64;
        let pct = |t: u64| 100.0 * t as f64 / total;
        let busy = d.busy();
        let steal_pct = d.steal_pct();
        let own = own_ticks.min(busy);
        let (outside, unattributed) = match tasks_ticks {
            // Tick rounding can put the tasks' sum a little above the machine's busy time.
            Some(tasks) => {
                let tasks = tasks.clamp(own, busy.max(own));
                (tasks - own, busy.saturating_sub(tasks))
            }
            None => (busy - own, 0),
        };
        let outside_cpu_pct = pct(outside);
        Contention {
            window_s,
            cores: online_cpus(),
            steal_pct,
            outside_cpu_pct,
            own_cpu_pct: pct(own),
            unattributed_pct: pct(unattributed),
            contended: steal_pct >= STEAL_CONTENDED_PCT || outside_cpu_pct >= OUTSIDE_CONTENDED_PCT,
        }
    }

    /// `quiet` or `CONTENDED`.
    pub fn verdict(&self) -> &'static str {
        if self.contended { "CONTENDED" } else { "quiet" }
    }
}

impl fmt::Display for Contention {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "steal {:.1} %, outside CPU {:.1} % (unattributed busy {:.1} %) of {} cores over \
             {:.1} s ({})",
            self.steal_pct,
            self.outside_cpu_pct,
            self.unattributed_pct,
            self.cores,
            self.window_s,
            self.verdict()
        )
    }
}

/// Measures [`Contention`] over a window, counting this process and the children it waits
/// for as the measured work.
#[derive(Debug, Clone)]
pub struct ContentionMeter {
    host: CpuTimes,
    own_ticks: u64,
    tasks_ticks: Option<u64>,
    started: Instant,
}

impl ContentionMeter {
    /// Starts the window now.
    pub fn start() -> io::Result<ContentionMeter> {
        Ok(ContentionMeter {
            host: CpuTimes::read()?,
            own_ticks: process_cpu_ticks(None, true)?,
            tasks_ticks: all_tasks_cpu_ticks().ok(),
            started: Instant::now(),
        })
    }

    /// Ends the window: the measured work is this process plus the children it has waited
    /// for (reap them first) plus `extra_own_ticks` (live processes of the measured set that
    /// are not waited-for children, e.g. adopted ones).
    pub fn finish_with(&self, extra_own_ticks: u64) -> io::Result<Contention> {
        let host = CpuTimes::read()?;
        let own = process_cpu_ticks(None, true)?.saturating_sub(self.own_ticks) + extra_own_ticks;
        let tasks = match (self.tasks_ticks, all_tasks_cpu_ticks()) {
            (Some(a), Ok(b)) => Some(b.saturating_sub(a)),
            _ => None,
        };
        Ok(Contention::judge(
            &self.host,
            &host,
            own,
            tasks,
            self.started.elapsed().as_secs_f64(),
        ))
    }

    /// Ends the window: [`ContentionMeter::finish_with`] with nothing extra.
    pub fn finish(&self) -> io::Result<Contention> {
        self.finish_with(0)
    }
}

/// The line a report prints after its results when any was measured on a contended machine.
pub const CONTENDED_NOTE: &str = "note: measured on a CONTENDED machine (steal or outside CPU \
                                  above threshold): compare against the baseline of the same \
                                  run only";

/// Starts a window over this process and the children it will wait for; `None` (after a
/// warning naming `what`) when `/proc` cannot be read, so a benchmark never stops over it.
pub fn start_meter(what: &str) -> Option<ContentionMeter> {
    ContentionMeter::start()
        .map_err(|e| eprintln!("warning: {what}: no contention figures ({e})"))
        .ok()
}

/// Ends a window of [`start_meter`] (reap the measured children first); `None` when it never
/// started or `/proc` cannot be read at the end.
pub fn finish_meter(meter: Option<ContentionMeter>, what: &str) -> Option<Contention> {
    meter?
        .finish()
        .map_err(|e| eprintln!("warning: {what}: no contention figures ({e})"))
        .ok()
}

/// Runs `f` inside a contention window over this process and the children it reaps
/// ([`start_meter`] .. [`finish_meter`]); the figures are `None`, after a warning naming
/// `what`, when `/proc` cannot be read.
pub fn measured<T>(what: &str, f: impl FnOnce() -> T) -> (T, Option<Contention>) {
    let meter = start_meter(what);
    let out = f();
    (out, finish_meter(meter, what))
}

/// `contention: ...` for a result's report, `contention: unknown ...` without figures.
pub fn contention_line(c: Option<&Contention>) -> String {
    match c {
        Some(c) => format!("contention: {c}"),
        None => "contention: unknown (/proc/stat unreadable)".to_string(),
    }
}

/// Headers of [`contention_cells`].
pub const CELL_HEADERS: [&str; 3] = ["steal%", "outside%", "machine"];

/// Table cells: steal %, outside CPU %, `quiet` / `CONTENDED` (`-`, `-`, `unknown` without
/// figures).
pub fn contention_cells(c: Option<&Contention>) -> [String; 3] {
    match c {
        Some(c) => [
            format!("{:.1}", c.steal_pct),
            format!("{:.1}", c.outside_cpu_pct),
            c.verdict().to_string(),
        ],
        None => ["-".to_string(), "-".to_string(), "unknown".to_string()],
    }
}

/// [`contention_cells`] as right-aligned columns under `steal%  outside%  machine`.
pub fn contention_columns(c: Option<&Contention>) -> String {
    let [steal, outside, verdict] = contention_cells(c);
    format!("{steal:>6} {outside:>8}  {verdict}")
}

/// Whether any of the results was measured on a contended machine.
pub fn any_contended<'a>(cs: impl IntoIterator<Item = Option<&'a Contention>>) -> bool {
    cs.into_iter().flatten().any(|c| c.contended)
}

/// The machine a figure was measured on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Machine {
    /// `model name` from /proc/cpuinfo.
    pub cpu_model: String,
    /// Logical CPUs online.
    pub logical_cpus: usize,
    /// Kernel release.
    pub kernel: String,
    /// Current clocksource (tsc is read in user space; others may need a syscall).
    pub clocksource: String,
    /// `/proc/sys/kernel/sched_rt_runtime_us` (950000 = RT throttling at 95 %).
    pub sched_rt_runtime_us: String,
    /// `/proc/loadavg` when the run started (other work on the machine shows here).
    pub loadavg_at_start: String,
}

fn read_trim(path: &str) -> String {
    std::fs::read_to_string(path)
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| "unknown".to_string())
}

impl Machine {
    /// Reads /proc and /sys.
    pub fn describe() -> Machine {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let cpu_model = cpuinfo
            .lines()
            .find_map(|l| {
                let (k, v) = l.split_once(':')?;
                (k.trim() == "model name").then(|| v.trim().to_string())
            })
            .unwrap_or_else(|| "unknown".to_string());
        Machine {
            cpu_model,
            logical_cpus: std::thread::available_parallelism().map_or(0, |n| n.get()),
            kernel: read_trim("/proc/sys/kernel/osrelease"),
            clocksource: read_trim(
                "/sys/devices/system/clocksource/clocksource0/current_clocksource",
            ),
            sched_rt_runtime_us: read_trim("/proc/sys/kernel/sched_rt_runtime_us"),
            loadavg_at_start: read_trim("/proc/loadavg"),
        }
    }
}

impl fmt::Display for Machine {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}, {} CPUs, kernel {}, clocksource {}",
            self.cpu_model, self.logical_cpus, self.kernel, self.clocksource
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const STAT: &str = "cpu  6725 0 1272 31540 133 0 41 6 0 0\n\
                        cpu0 2477 0 407 16925 13 0 22 3 0 0\nintr 1 2 3\n";

    #[test]
    fn the_aggregate_cpu_line_is_parsed() {
        let t = CpuTimes::parse(STAT).unwrap();
        assert_eq!(t.user, 6725);
        assert_eq!(t.system, 1272);
        assert_eq!(t.idle, 31540);
        assert_eq!(t.steal, 6);
        assert_eq!(t.busy(), 6725 + 1272 + 41);
        assert_eq!(t.total(), 6725 + 1272 + 41 + 31540 + 133 + 6);
        // An old kernel without the steal column.
        let old = CpuTimes::parse("cpu 1 2 3 4\n").unwrap();
        assert_eq!((old.idle, old.steal), (4, 0));
        assert!(CpuTimes::parse("intr 1\n").is_none());
        assert!(CpuTimes::parse("cpu x 1 2\n").is_none());
    }

    #[test]
    fn stat_cpu_fields_are_counted_from_the_last_parenthesis() {
        // A command name with spaces and a ')' inside.
        let line = "42 (a b) c) S 1 42 42 0 -1 4194560 100 0 0 0 7 3 5 2 20 0 1 0 99 0 0";
        assert_eq!(parse_stat_cpu_ticks(line, false), Some(10));
        assert_eq!(parse_stat_cpu_ticks(line, true), Some(17));
        assert_eq!(parse_stat_cpu_ticks("42 (x) S 1", false), None);
        // Field 22, the start time, is the 99 above.
        assert_eq!(parse_stat_start_ticks(line), Some(99));
        assert_eq!(parse_stat_start_ticks("42 (x) S 1"), None);
    }

    #[test]
    fn a_process_started_before_now_and_after_boot() {
        let me = process_started_at(std::process::id()).unwrap();
        let now = std::time::SystemTime::now();
        assert!(me <= now, "this process started in the future");
        let child = std::process::Command::new("sleep")
            .arg("5")
            .spawn()
            .unwrap();
        let started = process_started_at(child.id()).unwrap();
        let mut child = child;
        let _ = child.kill();
        let _ = child.wait();
        // The child started after this process, within a clock tick or two of `now`.
        assert!(started + std::time::Duration::from_millis(20) >= me);
        assert!(
            started + std::time::Duration::from_millis(20) >= now,
            "{started:?} vs {now:?}"
        );
    }

    #[test]
    fn steal_and_outside_cpu_are_shares_of_the_machine() {
        let before = CpuTimes::default();
        // 1000 ticks of capacity: 300 busy (100 of them ours), 30 stolen, 670 idle.
        let after = CpuTimes {
            user: 250,
            system: 50,
            idle: 670,
            steal: 30,
            ..Default::default()
        };
        let c = Contention::between(&before, &after, 100, 5.0);
        assert!((c.steal_pct - 3.0).abs() < 1e-9);
        assert!((c.outside_cpu_pct - 20.0).abs() < 1e-9);
        assert!((c.own_cpu_pct - 10.0).abs() < 1e-9);
        assert!(c.contended);
        assert!(c.to_string().contains("CONTENDED"), "{c}");

        // Only our own work and a little noise: quiet.
        let quiet = CpuTimes {
            user: 110,
            idle: 890,
            ..Default::default()
        };
        let c = Contention::between(&before, &quiet, 100, 5.0);
        assert!(!c.contended, "{c}");
        assert!((c.outside_cpu_pct - 1.0).abs() < 1e-9);
        // Own time above the machine's busy time (tick rounding) is clamped, never negative.
        let c = Contention::between(&before, &quiet, 500, 5.0);
        assert_eq!(c.outside_cpu_pct, 0.0);
        assert!((c.own_cpu_pct - 11.0).abs() < 1e-9);
    }

    #[test]
    fn busy_time_no_task_accounts_for_is_unattributed_not_outside() {
        // 1000 ticks: 300 busy; the tasks used 120 of them (100 ours), 180 no task accounts for.
        let after = CpuTimes {
            user: 300,
            idle: 700,
            ..Default::default()
        };
        let c = Contention::between_tasks(&CpuTimes::default(), &after, 100, 120, 5.0);
        assert!((c.outside_cpu_pct - 2.0).abs() < 1e-9, "{c:?}");
        assert!((c.unattributed_pct - 18.0).abs() < 1e-9, "{c:?}");
        assert!(!c.contended, "{c}");
        // Rounding: tasks above busy, or below own, never make a share negative.
        let c = Contention::between_tasks(&CpuTimes::default(), &after, 100, 400, 5.0);
        assert!((c.outside_cpu_pct - 20.0).abs() < 1e-9 && c.unattributed_pct == 0.0);
        let c = Contention::between_tasks(&CpuTimes::default(), &after, 100, 50, 5.0);
        assert!(c.outside_cpu_pct == 0.0 && (c.unattributed_pct - 20.0).abs() < 1e-9);
    }

    #[test]
    fn a_child_that_ran_and_exited_inside_the_window_counts_in_the_task_table() {
        // Our own time is read inside the window the two sums make (other tests run beside
        // this one in this process and add to it), so the sums' growth holds all of it.
        let before = all_tasks_cpu_ticks().unwrap();
        let own_before = process_cpu_ticks(None, true).unwrap();
        // A child that computes for a few hundred ms and is reaped: its time moves to our
        // cutime, and the table's sum keeps it.
        let status = std::process::Command::new("sh")
            .args(["-c", "i=0; while [ $i -lt 300000 ]; do i=$((i+1)); done"])
            .status()
            .unwrap();
        assert!(status.success());
        let child = process_cpu_ticks(None, true).unwrap() - own_before;
        let after = all_tasks_cpu_ticks().unwrap();
        assert!(child >= 5, "the child ran {child} ticks");
        // Other tasks only add to the sum (tick rounding aside).
        assert!(
            after.saturating_sub(before) + 2 >= child,
            "tasks grew {} ticks, the child alone ran {child}",
            after.saturating_sub(before)
        );
    }

    #[test]
    fn cells_and_lines_show_the_figures_or_say_they_are_unknown() {
        let after = CpuTimes {
            user: 300,
            idle: 670,
            steal: 30,
            ..Default::default()
        };
        let c = Contention::between(&CpuTimes::default(), &after, 100, 5.0);
        assert_eq!(contention_cells(Some(&c)), ["3.0", "20.0", "CONTENDED"]);
        assert_eq!(contention_columns(Some(&c)), "   3.0     20.0  CONTENDED");
        assert!(contention_line(Some(&c)).starts_with("contention: steal 3.0 %"));
        assert_eq!(contention_cells(None)[2], "unknown");
        assert!(contention_line(None).contains("unknown"));
        assert!(any_contended([None, Some(&c)]));
        assert!(!any_contended([None]));
    }

    #[test]
    fn cores_are_the_machines_even_on_a_pinned_thread() {
        let all = online_cpus();
        let pinned = std::thread::spawn(|| {
            // SAFETY: plain libc calls on the calling thread with a valid set.
            unsafe {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                libc::CPU_SET(0, &mut set);
                libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
            }
            Contention::between(&CpuTimes::default(), &CpuTimes::default(), 0, 1.0).cores
        })
        .join()
        .unwrap();
        assert_eq!(pinned, all);
        assert!(all >= 1);
    }

    #[test]
    fn this_process_s_time_from_getrusage_is_what_its_proc_stat_says() {
        // 200 ms of this thread's CPU time (not of the wall clock: a busy machine gives less).
        let thread_cpu_ms = || {
            let mut ts = libc::timespec {
                tv_sec: 0,
                tv_nsec: 0,
            };
            // SAFETY: a valid timespec for the call to fill.
            unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
            ts.tv_sec as u64 * 1000 + ts.tv_nsec as u64 / 1_000_000
        };
        let start = thread_cpu_ms();
        let mut x = 0u64;
        while thread_cpu_ms() - start < 200 {
            x = x.wrapping_mul(31).wrapping_add(1);
            std::hint::black_box(x);
        }
        let from_proc = |children| {
            let text = std::fs::read_to_string("/proc/self/stat").unwrap();
            parse_stat_cpu_ticks(&text, children).unwrap()
        };
        for children in [false, true] {
            let before = from_proc(children);
            let ours = process_cpu_ticks(None, children).unwrap();
            let after = from_proc(children);
            assert!(ours >= 10, "200 ms of work read as {ours} ticks");
            if after == 0 {
                // qemu-user makes up its own /proc/self/stat, with zero times: the reason
                // getrusage is read instead.
                eprintln!(
                    "/proc/self/stat reports no CPU time here (an emulator): compared nothing"
                );
                continue;
            }
            // Tick rounding per thread on one side, microseconds on the other.
            assert!(
                ours + 3 >= before && ours <= after + 3,
                "getrusage {ours} ticks, /proc/self/stat {before}..{after}"
            );
        }
    }

    #[test]
    fn a_meter_counts_its_own_busy_loop_as_its_own() {
        let meter = ContentionMeter::start().unwrap();
        let t = Instant::now();
        let mut x = 0u64;
        while t.elapsed().as_millis() < 300 {
            x = x.wrapping_mul(31).wrapping_add(1);
            std::hint::black_box(x);
        }
        let c = meter.finish().unwrap();
        // 300 ms of one core: the own share is positive (tick accounting is coarse, and the
        // test harness runs other tests beside this one, so no upper bound is judged).
        assert!(c.own_cpu_pct > 0.0, "{c:?}");
        assert!(c.window_s >= 0.3);
        assert!(c.steal_pct >= 0.0 && c.outside_cpu_pct >= 0.0);
    }
}
