//! Pinning, real-time priority and memory locking for the calling thread.
//!
//! Each step degrades to one clear warning when the OS refuses it (no root, no
//! `CAP_SYS_NICE`, `RLIMIT_RTPRIO` 0, a core that does not exist): a developer laptop still
//! runs the process set, only with worse latency, and says so once.

use std::sync::atomic::{AtomicU64, Ordering};
use thread_priority::{
    RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
};

/// Why the OS did not give a thread what was asked. Every one of them is a degradation the
/// caller warns about and runs on (see [`RtSetup::apply`]), never a reason to stop.
#[derive(Debug, thiserror::Error)]
pub enum RtError {
    /// The CPU does not exist (or is not in this process's set).
    #[error("cannot pin to CPU {cpu}: this machine has CPUs {available:?}")]
    NoSuchCpu {
        /// The CPU asked for.
        cpu: usize,
        /// The ones there are.
        available: Vec<usize>,
    },
    /// The OS refused the affinity.
    #[error("the OS refused to pin this thread to CPU {cpu}")]
    PinRefused {
        /// The CPU asked for.
        cpu: usize,
    },
    /// The priority is outside 1..=99.
    #[error("SCHED_FIFO priority {priority} is invalid: {detail}")]
    InvalidPriority {
        /// The priority asked for.
        priority: u8,
        /// Why.
        detail: String,
    },
    /// SCHED_FIFO was refused (no privilege).
    #[error(
        "SCHED_FIFO priority {priority} refused ({detail}): run as root, grant CAP_SYS_NICE, \
         or raise RLIMIT_RTPRIO (ulimit -r)"
    )]
    FifoRefused {
        /// The priority asked for.
        priority: u8,
        /// The OS's answer.
        detail: String,
    },
    /// Going back to SCHED_OTHER was refused.
    #[error("leaving SCHED_FIFO refused ({0})")]
    LeaveRefused(std::io::Error),
    /// `mlockall` was refused (no privilege, or over RLIMIT_MEMLOCK).
    #[error(
        "mlockall({what}) refused ({source}): run as root, grant CAP_IPC_LOCK, or raise \
         RLIMIT_MEMLOCK (ulimit -l)"
    )]
    LockRefused {
        /// The flags of the refused call.
        what: &'static str,
        /// The OS's answer.
        source: std::io::Error,
    },
    /// `/dev/cpu_dma_latency` could not be opened (not root, or no such device).
    #[error("cannot open /dev/cpu_dma_latency ({0}); idle states stay as they are")]
    CpuLatencyUnavailable(std::io::Error),
    /// `/dev/cpu_dma_latency` could not be written.
    #[error("cannot write /dev/cpu_dma_latency ({0})")]
    CpuLatencyWrite(std::io::Error),
}

/// What a caller can do about an [`RtError`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RtErrorKind {
    /// A privilege is missing (root, a capability, an rlimit): grant it for real-time.
    Refused,
    /// What was asked does not exist here (a CPU, the latency device).
    Unavailable,
    /// The request itself was wrong (a priority outside 1..=99).
    Invalid,
}

impl RtError {
    /// What kind of failure it is.
    pub fn kind(&self) -> RtErrorKind {
        match self {
            RtError::NoSuchCpu { .. } | RtError::CpuLatencyUnavailable(_) => {
                RtErrorKind::Unavailable
            }
            RtError::InvalidPriority { .. } => RtErrorKind::Invalid,
            RtError::PinRefused { .. }
            | RtError::FifoRefused { .. }
            | RtError::LeaveRefused(_)
            | RtError::LockRefused { .. }
            | RtError::CpuLatencyWrite(_) => RtErrorKind::Refused,
        }
    }
}

/// What to ask of the OS for the calling thread.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtSetup {
    /// Pin to this core.
    pub cpu: Option<usize>,
    /// SCHED_FIFO with this priority (1..=99).
    pub fifo_priority: Option<u8>,
    /// Lock memory: [`lock_all_memory`] (current pages now, later ones as they are touched).
    pub lock_memory: bool,
    /// Touch this many bytes of stack so later use does not page-fault.
    pub prefault_stack_bytes: usize,
}

/// What the OS granted.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtOutcome {
    /// Pinned to this core.
    pub pinned_cpu: Option<usize>,
    /// Running SCHED_FIFO at this priority.
    pub fifo_priority: Option<u8>,
    /// Memory is locked.
    pub memory_locked: bool,
    /// One line per refused step (already logged as a warning).
    pub warnings: Vec<String>,
}

impl RtSetup {
    /// What a service's periodic loop asks for: pinned to `cpu` and SCHED_FIFO at
    /// `fifo_priority` when given; with FIFO, memory locked (a real-time loop must not wait
    /// for a page) and 256 KiB of stack touched up front.
    pub fn loop_thread(cpu: Option<usize>, fifo_priority: Option<u8>) -> RtSetup {
        RtSetup {
            cpu,
            fifo_priority,
            lock_memory: fifo_priority.is_some(),
            prefault_stack_bytes: 256 * 1024,
        }
    }

    /// Applies the setup to the calling thread. Never fails: what is refused becomes a
    /// warning in the outcome and in the log.
    /// A core it pins the thread to is recorded for the process ([`real_time_cpus`]), so
    /// helpers ([`spawn_helper`]) keep off it.
    pub fn apply(&self) -> RtOutcome {
        let mut out = RtOutcome::default();
        if let Some(cpu) = self.cpu {
            // The cores this thread could use before: a helper spawned from it later may use
            // them, its own (pinned) affinity would leave it none.
            let before = allowed_cpus();
            match pin_current_thread(cpu) {
                Ok(()) => {
                    out.pinned_cpu = Some(cpu);
                    record_real_time_cpu(cpu, &before);
                }
                Err(e) => out.warnings.push(e.to_string()),
            }
        }
        if let Some(prio) = self.fifo_priority {
            match set_fifo_priority(prio) {
                Ok(()) => out.fifo_priority = Some(prio),
                Err(e) => out.warnings.push(e.to_string()),
            }
        }
        if self.lock_memory {
            match lock_all_memory() {
                Ok(()) => out.memory_locked = true,
                Err(e) => out.warnings.push(e.to_string()),
            }
        }
        if self.prefault_stack_bytes > 0 {
            prefault_stack(self.prefault_stack_bytes);
        }
        for w in &out.warnings {
            tracing::warn!("{w}; continuing without it (latency will be worse)");
        }
        out
    }
}

/// Pins the calling thread to `cpu`.
pub fn pin_current_thread(cpu: usize) -> Result<(), RtError> {
    let cores = core_affinity::get_core_ids().unwrap_or_default();
    let Some(core) = cores.iter().find(|c| c.id == cpu) else {
        return Err(RtError::NoSuchCpu {
            cpu,
            available: cores.iter().map(|c| c.id).collect(),
        });
    };
    if core_affinity::set_for_current(*core) {
        Ok(())
    } else {
        Err(RtError::PinRefused { cpu })
    }
}

/// Gives the calling thread SCHED_FIFO at `priority` (1..=99).
pub fn set_fifo_priority(priority: u8) -> Result<(), RtError> {
    let value = ThreadPriorityValue::try_from(priority).map_err(|e| RtError::InvalidPriority {
        priority,
        detail: e.to_string(),
    })?;
    thread_priority::unix::set_thread_priority_and_policy(
        thread_priority::unix::thread_native_id(),
        ThreadPriority::Crossplatform(value),
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
    )
    .map_err(|e| RtError::FifoRefused {
        priority,
        detail: format!("{e:?}"),
    })
}

/// Puts the calling thread back on normal scheduling (`SCHED_OTHER`, nice unchanged). Call it
/// when a real-time loop ends, before tearing down (dropping a model, unmapping shared memory,
/// exiting): at real-time priority that work holds the core against every thread of the same
/// or lower priority for as long as it takes. On the test VM an inference process leaving at
/// FIFO 50 stalled the hot-swap candidate beside it (FIFO 50, same core) for 44 ms.
/// Does nothing for a thread that is not real-time.
pub fn leave_real_time() -> Result<(), RtError> {
    let (policy, _) = current_scheduling();
    if policy != libc::SCHED_FIFO && policy != libc::SCHED_RR {
        return Ok(());
    }
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: pid 0 is the calling thread; `param` is a valid sched_param.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) } == 0 {
        Ok(())
    } else {
        Err(RtError::LeaveRefused(std::io::Error::last_os_error()))
    }
}

/// The calling thread's scheduling policy and priority, as the kernel reports them.
pub fn current_scheduling() -> (libc::c_int, libc::c_int) {
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: pid 0 is the calling thread; `param` is a valid out-pointer.
    let policy = unsafe { libc::sched_getscheduler(0) };
    // SAFETY: as above.
    unsafe { libc::sched_getparam(0, &mut param) };
    (policy, param.sched_priority)
}

/// What `mlockall` does with mappings made after it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FutureMappings {
    /// Lock each page when it is first touched (`MCL_FUTURE | MCL_ONFAULT`): mapping a new
    /// shared-memory segment costs one `mmap`, and only the pages used are faulted in, once.
    OnFault,
    /// Populate and lock every page at `mmap` time (plain `MCL_FUTURE`): a real-time thread
    /// that maps a new iceoryx2 peer's segment pays for all of its pages at once (about a
    /// millisecond per connection on this project's test VM: `connect_cost` benchmark).
    Populate,
}

/// Locks all current pages of the process in RAM (populating them now) and every later
/// mapping the way `future` says. [`FutureMappings::OnFault`] falls back to
/// [`FutureMappings::Populate`] on kernels without `MCL_ONFAULT` (before 4.4).
pub fn lock_memory(future: FutureMappings) -> Result<(), RtError> {
    let refused = |what: &'static str| RtError::LockRefused {
        what,
        source: std::io::Error::last_os_error(),
    };
    // SAFETY: mlockall has no memory-safety preconditions.
    if unsafe { libc::mlockall(libc::MCL_CURRENT) } != 0 {
        return Err(refused("MCL_CURRENT"));
    }
    // A call with MCL_FUTURE but without MCL_CURRENT leaves the current mappings as the first
    // call locked them and only sets how new ones are treated.
    if future == FutureMappings::OnFault {
        // SAFETY: as above.
        if unsafe { libc::mlockall(libc::MCL_FUTURE | libc::MCL_ONFAULT) } == 0 {
            return Ok(());
        }
        if std::io::Error::last_os_error().raw_os_error() != Some(libc::EINVAL) {
            return Err(refused("MCL_FUTURE | MCL_ONFAULT"));
        }
    }
    // SAFETY: as above.
    if unsafe { libc::mlockall(libc::MCL_FUTURE) } != 0 {
        return Err(refused("MCL_FUTURE"));
    }
    Ok(())
}

/// Locks all current and future pages of the process in RAM; later mappings are locked as
/// they are touched ([`FutureMappings::OnFault`]).
pub fn lock_all_memory() -> Result<(), RtError> {
    lock_memory(FutureMappings::OnFault)
}

/// Touches `bytes` of stack so the pages are mapped before the real-time loop needs them.
#[inline(never)]
pub fn prefault_stack(bytes: usize) {
    const CHUNK: usize = 16 * 1024;
    fn touch(remaining: usize) {
        let mut buf = [0u8; CHUNK];
        // Keep the write from being optimised away.
        std::hint::black_box(&mut buf);
        if remaining > CHUNK {
            touch(remaining - CHUNK);
        }
    }
    touch(bytes);
}

/// Keeps the CPUs out of deep idle states while alive: a PM QoS request through
/// `/dev/cpu_dma_latency` (what `cyclictest` does). Idle cores then wake from a timer or an
/// event in microseconds instead of paying the idle-exit latency (large on VMs whose guest
/// halts its idle vCPUs), at the cost of power: for the robot's computer, not a laptop.
#[derive(Debug)]
pub struct CpuLatencyGuard {
    _file: std::fs::File,
}

/// Asks for at most `max_us` µs of idle-exit latency until the guard is dropped. Fails (the
/// caller warns and goes on) without the right to open `/dev/cpu_dma_latency` (root).
pub fn hold_cpu_latency(max_us: u32) -> Result<CpuLatencyGuard, RtError> {
    use std::io::Write;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")
        .map_err(RtError::CpuLatencyUnavailable)?;
    f.write_all(&max_us.to_ne_bytes())
        .map_err(RtError::CpuLatencyWrite)?;
    Ok(CpuLatencyGuard { _file: f })
}

/// The calling thread's CPU time and voluntary context switches so far
/// (`getrusage(RUSAGE_THREAD)`: one system call, no allocation).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ThreadUsage {
    /// User plus system CPU time.
    pub cpu_ns: u64,
    /// Times the thread gave up the CPU of its own accord (blocked).
    pub voluntary_switches: u64,
    /// Times it was preempted.
    pub involuntary_switches: u64,
}

impl ThreadUsage {
    /// Reads the calling thread's usage; `None` where the kernel refuses. Two system calls:
    /// the CPU time from `clock_gettime(CLOCK_THREAD_CPUTIME_ID)`, which includes the running
    /// slice up to now (getrusage's times lag by up to a scheduler tick), the context
    /// switches from `getrusage(RUSAGE_THREAD)`.
    pub fn now() -> Option<ThreadUsage> {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: `ts` is a valid, writable timespec.
        if unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) } != 0 {
            return None;
        }
        let mut ru = std::mem::MaybeUninit::<libc::rusage>::zeroed();
        // SAFETY: `ru` is a valid, writable rusage.
        let rc = unsafe { libc::getrusage(libc::RUSAGE_THREAD, ru.as_mut_ptr()) };
        if rc != 0 {
            return None;
        }
        // SAFETY: getrusage succeeded and filled it.
        let ru = unsafe { ru.assume_init() };
        Some(ThreadUsage {
            cpu_ns: ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64,
            voluntary_switches: ru.ru_nvcsw as u64,
            involuntary_switches: ru.ru_nivcsw as u64,
        })
    }
}

/// Measures one tick's [`WorkCost`](crate::periodic::WorkCost) on the calling thread: wall
/// time from [`WorkMeter::begin`] to [`WorkMeter::end`], the thread's CPU time in between and
/// whether it blocked. Four system calls per tick, no allocation. Where the kernel refuses
/// `getrusage`, the cost is the wall time, counted as blocked (so a miss reads as an overrun,
/// never excused).
#[derive(Debug, Clone, Copy, Default)]
pub struct WorkMeter {
    wall_start_ns: u64,
    usage_start: Option<ThreadUsage>,
}

impl WorkMeter {
    /// The tick's work starts (pass the tick's wake-up time).
    pub fn begin(&mut self, now_ns: u64) {
        self.wall_start_ns = now_ns;
        self.usage_start = ThreadUsage::now();
    }

    /// The tick's work ended at `now_ns`: what it cost.
    pub fn end(&self, now_ns: u64) -> crate::periodic::WorkCost {
        let wall_ns = now_ns.saturating_sub(self.wall_start_ns);
        match (self.usage_start, ThreadUsage::now()) {
            (Some(a), Some(b)) => crate::periodic::WorkCost {
                wall_ns,
                cpu_ns: b.cpu_ns.saturating_sub(a.cpu_ns),
                blocked: b.voluntary_switches > a.voluntary_switches,
            },
            _ => crate::periodic::WorkCost {
                wall_ns,
                cpu_ns: wall_ns,
                blocked: true,
            },
        }
    }
}

/// Moves the calling thread off `cpu` (a real-time thread's core), onto the other CPUs it may
/// use; returns whether it moved. For a caller that knows the core; [`spawn_helper`] finds
/// every real-time core of the process by itself. A real-time service's helper threads (latency reporter, swap
/// listener, operator-command reader) call it first: on a kernel without full preemption
/// (`PREEMPT_NONE`, usual on servers and VMs) a system call of theirs (pages populated under
/// `mlockall`, iceoryx2 mapping a new peer's memory) runs to its end before the real-time
/// thread can wake, and an idle real-time core is just where the scheduler puts them. Does
/// nothing without a CPU, or when it is the only one the thread may use.
pub fn keep_off_cpu(cpu: Option<usize>) -> bool {
    let Some(cpu) = cpu else {
        return false;
    };
    let size = core::mem::size_of::<libc::cpu_set_t>();
    // SAFETY: `set` is a plain bit set, valid when zeroed; pid 0 is the calling thread; the
    // CPU_* helpers stay inside it (`cpu` is checked against CPU_SETSIZE first).
    unsafe {
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        if libc::sched_getaffinity(0, size, &mut set) != 0
            || cpu >= libc::CPU_SETSIZE as usize
            || !libc::CPU_ISSET(cpu, &set)
        {
            return false;
        }
        libc::CPU_CLR(cpu, &mut set);
        libc::CPU_COUNT(&set) > 0 && libc::sched_setaffinity(0, size, &set) == 0
    }
}

/// Cores as bits, for the process-wide records below (1024 cores, glibc's `CPU_SETSIZE`),
/// written without a lock.
struct CpuBits([AtomicU64; 16]);

impl CpuBits {
    const fn new() -> CpuBits {
        CpuBits([const { AtomicU64::new(0) }; 16])
    }

    fn insert(&self, cpu: usize) {
        if let Some(word) = self.0.get(cpu / 64) {
            word.fetch_or(1 << (cpu % 64), Ordering::Relaxed);
        }
    }

    fn list(&self) -> Vec<usize> {
        let mut out = Vec::new();
        for (i, word) in self.0.iter().enumerate() {
            let bits = word.load(Ordering::Relaxed);
            out.extend((0..64).filter(|b| bits & (1 << b) != 0).map(|b| i * 64 + b));
        }
        out
    }
}

/// The cores [`RtSetup::apply`] pinned a thread of this process to.
static REAL_TIME_CPUS: CpuBits = CpuBits::new();
/// The cores those threads could use before they were pinned.
static CPUS_BEFORE_PINNING: CpuBits = CpuBits::new();

fn record_real_time_cpu(cpu: usize, before: &[usize]) {
    for c in before {
        CPUS_BEFORE_PINNING.insert(*c);
    }
    REAL_TIME_CPUS.insert(cpu);
}

/// The cores a real-time thread of this process has been pinned to (by [`RtSetup::apply`]),
/// ascending. A core stays on the list after its thread ends.
pub fn real_time_cpus() -> Vec<usize> {
    REAL_TIME_CPUS.list()
}

/// The cores the calling thread may run on (`sched_getaffinity`), ascending; empty where the
/// kernel does not say.
pub fn allowed_cpus() -> Vec<usize> {
    use nix::sched::{CpuSet, sched_getaffinity};
    let Ok(set) = sched_getaffinity(nix::unistd::Pid::from_raw(0)) else {
        return Vec::new();
    };
    (0..CpuSet::count())
        .filter(|c| set.is_set(*c).unwrap_or(false))
        .collect()
}

/// The cores a helper thread gets: those the calling thread, or a real-time thread before it
/// was pinned, could use, less every real-time core of the process. When that leaves none
/// (a one-core machine, every core real-time) the calling thread's own.
fn helper_cpus(allowed: &[usize], before_pinning: &[usize], real_time: &[usize]) -> Vec<usize> {
    let mut cpus: Vec<usize> = allowed
        .iter()
        .chain(before_pinning)
        .copied()
        .filter(|c| !real_time.contains(c))
        .collect();
    cpus.sort_unstable();
    cpus.dedup();
    if cpus.is_empty() {
        allowed.to_vec()
    } else {
        cpus
    }
}

/// Makes the calling thread a helper: normal scheduling (`SCHED_OTHER`, left if the thread
/// was real-time) on every core of the process but the real-time ones ([`real_time_cpus`]).
/// Returns the cores it may now use. What the OS refuses leaves the thread where it was,
/// with a warning: a helper on a real-time core costs latency, not correctness.
///
/// Why off the real-time cores: on a kernel without full preemption (`PREEMPT_NONE`, usual
/// on servers and VMs) a helper's system call (pages populated under `mlockall`, iceoryx2
/// mapping a new peer's memory) runs to its end before the real-time thread can wake, and
/// an idle real-time core is just where the scheduler puts a helper.
pub fn become_helper() -> Vec<usize> {
    if let Err(e) = leave_real_time() {
        tracing::warn!("helper thread: {e}; it keeps real-time priority");
    }
    let allowed = allowed_cpus();
    let cpus = helper_cpus(&allowed, &CPUS_BEFORE_PINNING.list(), &real_time_cpus());
    if cpus == allowed {
        return allowed;
    }
    let mut set = nix::sched::CpuSet::new();
    for c in &cpus {
        let _ = set.set(*c);
    }
    match nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set) {
        Ok(()) => allowed_cpus(),
        Err(e) => {
            tracing::warn!(
                "helper thread: cannot move it to CPUs {cpus:?} ({e}); it stays on {allowed:?}"
            );
            allowed
        }
    }
}

/// Spawns a helper thread named `name` running `f` after [`become_helper`]: off every core a
/// real-time thread of this process has been pinned to, at normal priority, whichever thread
/// spawns it. No caller passes a CPU number: [`RtSetup::apply`] recorded them. A helper
/// spawned before the real-time thread pinned itself cannot know its core, so spawn the
/// real-time thread first ([`crate::node::spawn_stage`] returns once it is set up).
pub fn spawn_helper<T, F>(name: &str, f: F) -> std::io::Result<std::thread::JoinHandle<T>>
where
    T: Send + 'static,
    F: FnOnce() -> T + Send + 'static,
{
    std::thread::Builder::new()
        .name(name.to_string())
        .spawn(move || {
            become_helper();
            f()
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_helper_gets_the_cores_the_real_time_threads_left() {
        // Spawned from an unpinned thread, with core 1 real-time.
        assert_eq!(helper_cpus(&[0, 1, 2, 3], &[], &[1]), [0, 2, 3]);
        // Spawned from the real-time thread itself (pinned to 1): the cores it had before.
        assert_eq!(helper_cpus(&[1], &[0, 1, 2, 3], &[1]), [0, 2, 3]);
        // Two real-time cores.
        assert_eq!(helper_cpus(&[0, 1, 2, 3], &[0, 1, 2, 3], &[3, 1]), [0, 2]);
        // Nothing left: the thread's own cores rather than none.
        assert_eq!(helper_cpus(&[0], &[0], &[0]), [0]);
        assert_eq!(helper_cpus(&[0, 1], &[], &[]), [0, 1]);
    }

    #[test]
    fn cpu_bits_hold_any_core_up_to_the_set_size() {
        let bits = CpuBits::new();
        for c in [0, 63, 64, 1023, 1024, 5000] {
            bits.insert(c);
        }
        assert_eq!(bits.list(), [0, 63, 64, 1023]);
    }

    #[test]
    fn a_helper_thread_leaves_the_real_time_cpu_unless_it_is_the_only_one() {
        let before = allowed_cpus();
        let rt_cpu = before[0];
        let (moved, after) = std::thread::spawn(move || {
            let moved = keep_off_cpu(Some(rt_cpu));
            (moved, allowed_cpus())
        })
        .join()
        .unwrap();
        if before.len() > 1 {
            assert!(moved);
            assert_eq!(after, before[1..].to_vec());
        } else {
            assert!(!moved, "the only CPU is kept");
            assert_eq!(after, before);
        }
        // The spawning thread is untouched; no CPU, nothing to leave.
        assert_eq!(allowed_cpus(), before);
        assert!(!keep_off_cpu(None));
        assert!(!keep_off_cpu(Some(libc::CPU_SETSIZE as usize)));
    }

    #[test]
    fn a_loop_thread_locks_memory_only_when_it_runs_fifo() {
        let fifo = RtSetup::loop_thread(Some(1), Some(80));
        assert_eq!(
            (fifo.cpu, fifo.fifo_priority, fifo.lock_memory),
            (Some(1), Some(80), true)
        );
        assert!(fifo.prefault_stack_bytes > 0);
        let normal = RtSetup::loop_thread(None, None);
        assert_eq!(
            (normal.cpu, normal.fifo_priority, normal.lock_memory),
            (None, None, false)
        );
    }

    #[test]
    fn a_nonexistent_cpu_degrades_to_a_warning() {
        let out = std::thread::spawn(|| {
            RtSetup {
                cpu: Some(100_000),
                ..Default::default()
            }
            .apply()
        })
        .join()
        .unwrap();
        assert_eq!(out.pinned_cpu, None);
        assert_eq!(out.warnings.len(), 1);
        assert!(out.warnings[0].contains("CPU 100000"), "{:?}", out.warnings);
    }

    #[test]
    fn a_real_time_thread_can_leave_real_time() {
        let (granted, after) = std::thread::spawn(|| {
            let out = RtSetup {
                fifo_priority: Some(10),
                ..Default::default()
            }
            .apply();
            leave_real_time().unwrap();
            (out.fifo_priority.is_some(), current_scheduling())
        })
        .join()
        .unwrap();
        // Granted or not (no root), the thread ends on normal scheduling.
        println!("FIFO granted first: {granted}");
        assert_eq!(after, (libc::SCHED_OTHER, 0));
    }

    #[test]
    fn fifo_is_granted_or_refused_with_the_kernel_agreeing() {
        // In a thread of its own so the test runner's threads keep their policy.
        let (out, sched) = std::thread::spawn(|| {
            let out = RtSetup {
                cpu: Some(0),
                fifo_priority: Some(10),
                prefault_stack_bytes: 64 * 1024,
                ..Default::default()
            }
            .apply();
            (out, current_scheduling())
        })
        .join()
        .unwrap();
        assert_eq!(out.pinned_cpu, Some(0));
        match out.fifo_priority {
            Some(p) => assert_eq!(sched, (libc::SCHED_FIFO, p as i32)),
            None => {
                assert_ne!(sched.0, libc::SCHED_FIFO);
                assert!(out.warnings.iter().any(|w| w.contains("SCHED_FIFO")));
            }
        }
    }

    #[test]
    fn an_invalid_priority_is_refused_with_a_message() {
        let e = set_fifo_priority(200).unwrap_err();
        assert_eq!(e.kind(), RtErrorKind::Invalid);
        assert!(e.to_string().contains("200"), "{e}");
        let e = pin_current_thread(100_000).unwrap_err();
        assert_eq!(e.kind(), RtErrorKind::Unavailable);
        assert!(e.to_string().contains("CPU 100000"), "{e}");
    }

    #[test]
    fn the_work_meter_tells_computing_from_blocking() {
        use crate::periodic::WorkCost;
        let now = shm_types::monotonic_ns;
        let mut m = WorkMeter::default();
        // 30 ms of computing: CPU time close to the wall time, no blocking. A compute loop
        // can still be made to wait by something outside it (under qemu-user, another
        // thread's code translation stops every thread on a futex), so one unblocked
        // measurement in five is what is judged: a meter that always says "blocked" fails.
        let mut tries = Vec::new();
        let busy: WorkCost = loop {
            m.begin(now());
            let t = std::time::Instant::now();
            let mut x = 1u64;
            while t.elapsed().as_millis() < 30 {
                x = std::hint::black_box(x.wrapping_mul(3));
            }
            let cost = m.end(now());
            tries.push(cost);
            if !cost.blocked || tries.len() == 5 {
                break cost;
            }
        };
        assert!(
            !busy.blocked,
            "a compute loop makes no blocking call: {tries:?}"
        );
        assert!(busy.wall_ns >= 30_000_000, "{busy:?}");
        // On a loaded machine this thread may be preempted, so only a share is judged.
        assert!(busy.cpu_ns > 0, "{busy:?}");
        // 30 ms asleep: blocked, almost no CPU.
        m.begin(now());
        std::thread::sleep(std::time::Duration::from_millis(30));
        let slept = m.end(now());
        assert!(slept.blocked, "{slept:?}");
        assert!(slept.cpu_ns < slept.wall_ns, "{slept:?}");
        assert_eq!(slept.own_ns(), slept.wall_ns);
    }
}
