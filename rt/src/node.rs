//! The node harness: what every process of the set does the same way, written once.
//!
//! - [`main`]: a service binary's whole `main` (logging set up, the service's entry point
//!   called with the command line, its result turned into an exit status: clap's own for
//!   `--help` and usage errors, an [`Exit`]'s code, 1 for any other error, printed once with
//!   the program's name).
//! - [`CommonArgs`]: the flags every real-time service takes (`--cpu`, `--priority`,
//!   `--duration`), flattened into its clap arguments.
//! - [`stop_flag`]: SIGINT and SIGTERM turned into a flag the service's loop polls, so every
//!   stop is an orderly one (control damps first).
//! - [`RealTime`]: a [`RtSetup`] applied to the calling thread that leaves SCHED_FIFO again
//!   when dropped, so teardown (and an error's early return) never runs at real-time priority.
//! - [`spawn_stage`]: a [`Stage`] on a thread of its own under the flags' [`RtSetup`]
//!   ([`CommonArgs::loop_thread`]), ticked by a [`Driver`]; helper threads come from
//!   [`crate::thread::spawn_helper`], which keeps them off the cores such threads took.
//! - [`exit_on_panic`] (installed by [`main`]): a panic in any thread of the process, a helper
//!   thread's included, ends the whole process with [`PANIC_EXIT_CODE`] after running the
//!   actions registered with [`on_panic`] (control's: the damping frame to the board) and
//!   saying which thread panicked where, so a supervisor (`apf up`, systemd) sees the failure
//!   and restarts the process instead of it living on without the thread.
//!
//! ```no_run
//! fn entry(args: Vec<String>) -> anyhow::Result<()> {
//!     # let _ = args;
//!     let stop = rt::node::stop_flag()?;
//!     while !stop.load(std::sync::atomic::Ordering::Relaxed) { /* the service */ }
//!     Ok(())
//! }
//! fn main() -> std::process::ExitCode {
//!     rt::node::main("apf-example", entry)
//! }
//! ```

use crate::clock::Clock;
use crate::stage::{Driver, Stage, StageReport};
use crate::thread::{RtOutcome, RtSetup, leave_real_time};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock, TryLockError};
use std::time::Duration;

/// An error that ends the process with its own exit status (e.g. inference's failed budget
/// gate, 2), printed as `PROGRAM: MESSAGE`.
#[derive(Debug, thiserror::Error)]
#[error("{message}")]
pub struct Exit {
    /// The process's exit status.
    pub code: u8,
    /// What is printed.
    pub message: String,
}

impl Exit {
    /// An exit with `code` saying `message`.
    pub fn new(code: u8, message: impl Into<String>) -> Exit {
        Exit {
            code,
            message: message.into(),
        }
    }
}

/// Logging to stderr, filtered by `RUST_LOG` (default `info`). Does nothing when the process
/// already has a logger (a service run inside `apf service NAME` shares apf's).
pub fn init_logging() {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                // Zenoh (the bridge, the remote tools) says a line per session at info.
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn")),
        )
        .with_writer(std::io::stderr)
        .try_init();
}

/// The exit status for a service's `result`, having said why on stderr: success; clap's own
/// status for `--help` or a usage error (clap prints them); an [`Exit`]'s code; else 1.
pub fn exit_status(program: &str, result: anyhow::Result<()>) -> ExitCode {
    let e = match result {
        Ok(()) => return ExitCode::SUCCESS,
        Err(e) => e,
    };
    if let Some(c) = e.downcast_ref::<clap::Error>() {
        // Prints to stdout (help) or stderr (usage) and ends the process with clap's code.
        c.exit();
    }
    if let Some(x) = e.downcast_ref::<Exit>() {
        eprintln!("{program}: {x}");
        return ExitCode::from(x.code);
    }
    eprintln!("{program}: error: {e:#}");
    ExitCode::FAILURE
}

/// A service binary's `main`: [`init_logging`], [`exit_on_panic`], then `entry` with the
/// command line (program name first, as `std::env::args`), then [`exit_status`].
pub fn main(program: &str, entry: impl FnOnce(Vec<String>) -> anyhow::Result<()>) -> ExitCode {
    init_logging();
    exit_on_panic(program);
    exit_status(program, entry(std::env::args().collect()))
}

/// The exit status of a process that panicked under [`exit_on_panic`] (Rust's own for a
/// panicking `main`).
pub const PANIC_EXIT_CODE: i32 = 101;

type PanicFn = Arc<dyn Fn() + Send + Sync>;

/// The actions [`on_panic`] registered, by id.
static PANIC_ACTIONS: Mutex<Vec<(u64, PanicFn)>> = Mutex::new(Vec::new());
static NEXT_PANIC_ACTION: AtomicU64 = AtomicU64::new(0);
static PANIC_PROGRAM: OnceLock<String> = OnceLock::new();

/// Installs the process's panic hook (once; later calls do nothing): whichever thread panics,
/// the hook runs the [`on_panic`] actions first (and once more just before the exit), then
/// writes `PROGRAM: thread 'NAME' panicked
/// at FILE:LINE:COL: MESSAGE` (and the backtrace when `RUST_BACKTRACE` asks for one) straight
/// to stderr, then ends the process at once with [`PANIC_EXIT_CODE`] (`_exit`: no unwinding,
/// no destructors or `atexit` handlers of other threads' libraries run in a half-dead
/// process). A helper thread's panic would otherwise end only that thread, unnoticed until
/// its join, if ever.
///
/// For services only: a process that relies on unwinding (`apf up` stops its children in
/// order while a panic unwinds) does not install it.
pub fn exit_on_panic(program: &str) {
    if PANIC_PROGRAM.set(program.to_string()).is_err() {
        return;
    }
    std::panic::set_hook(Box::new(|info| {
        run_panic_actions();
        let program = PANIC_PROGRAM.get().map_or("apf", String::as_str);
        let thread = std::thread::current();
        let name = thread.name().unwrap_or("<unnamed>");
        let location = info
            .location()
            .map_or_else(|| "an unknown place".to_string(), ToString::to_string);
        let message = info.payload_as_str().unwrap_or("(no message)");
        let backtrace = std::backtrace::Backtrace::capture();
        let backtrace = match backtrace.status() {
            std::backtrace::BacktraceStatus::Captured => format!("\n{backtrace}"),
            _ => String::new(),
        };
        write_stderr_unlocked(&format!(
            "{program}: thread '{name}' panicked at {location}: {message}; the process ends \
             (exit {PANIC_EXIT_CODE}){backtrace}\n"
        ));
        // Once more: another thread may have acted (control's tick: written a command) while
        // the message was made.
        run_panic_actions();
        // SAFETY: `_exit` ends the process without running anything else; always sound.
        unsafe { libc::_exit(PANIC_EXIT_CODE) }
    }));
}

/// Writes `text` to file descriptor 2 without `std::io::stderr`'s lock, which a thread
/// stopped in the middle of a log line may hold.
fn write_stderr_unlocked(text: &str) {
    let mut rest = text.as_bytes();
    while !rest.is_empty() {
        // SAFETY: `rest` is valid for `rest.len()` bytes of reads for the whole call.
        let n = unsafe { libc::write(2, rest.as_ptr().cast(), rest.len()) };
        if n <= 0 {
            return;
        }
        rest = &rest[n as usize..];
    }
}

/// Runs every registered action. Never waits for long on the registry's lock: a thread can
/// only hold it while (un)registering, which does not panic; after a bounded number of tries
/// the actions are skipped rather than the process hung.
fn run_panic_actions() {
    for _ in 0..1_000 {
        let actions = match PANIC_ACTIONS.try_lock() {
            Ok(g) => g,
            Err(TryLockError::Poisoned(p)) => p.into_inner(),
            Err(TryLockError::WouldBlock) => {
                std::thread::yield_now();
                continue;
            }
        };
        for (_, action) in actions.iter() {
            action();
        }
        return;
    }
}

/// An action of [`on_panic`]'s; dropping it unregisters the action.
#[must_use = "dropping it at once unregisters the action"]
pub struct PanicAction {
    id: u64,
}

impl core::fmt::Debug for PanicAction {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("PanicAction").field("id", &self.id).finish()
    }
}

impl Drop for PanicAction {
    fn drop(&mut self) {
        let mut actions = PANIC_ACTIONS
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        actions.retain(|(id, _)| *id != self.id);
    }
}

/// Registers `action` to run first when any thread of the process panics (under
/// [`exit_on_panic`]), and again just before the process ends, until the returned guard is
/// dropped. It runs inside the panic hook,
/// possibly on a thread stopped anywhere: it must not panic, take a lock another thread may
/// hold, or block; what it needs is prepared beforehand (control writes a pre-encoded
/// damping frame with one system call).
pub fn on_panic(action: impl Fn() + Send + Sync + 'static) -> PanicAction {
    let id = NEXT_PANIC_ACTION.fetch_add(1, Ordering::Relaxed);
    PANIC_ACTIONS
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .push((id, Arc::new(action)));
    PanicAction { id }
}

/// A flag set by SIGINT or SIGTERM (registered now; every later signal sets it again).
pub fn stop_flag() -> anyhow::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop))
            .map_err(|e| anyhow::anyhow!("cannot install the handler for signal {sig}: {e}"))?;
    }
    Ok(stop)
}

/// The flags every real-time service takes. Flatten it into the service's arguments
/// (`#[command(flatten)] common: CommonArgs`).
#[derive(Debug, Clone, Default, PartialEq, clap::Args)]
pub struct CommonArgs {
    /// CPU to pin the service's real-time thread to.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority (1-99) of the service's real-time thread.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=99))]
    pub priority: Option<u8>,
    /// Stop after this many seconds (default: run until SIGINT / SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
}

impl CommonArgs {
    /// `--duration` as a duration, refused unless finite and > 0.
    pub fn duration(&self) -> anyhow::Result<Option<Duration>> {
        match self.duration {
            None => Ok(None),
            Some(s) if s.is_finite() && s > 0.0 && s <= 1e9 => Ok(Some(Duration::from_secs_f64(s))),
            Some(s) => anyhow::bail!("--duration must be > 0 seconds (got {s})"),
        }
    }

    /// What the service's periodic loop thread asks of the OS ([`RtSetup::loop_thread`]).
    pub fn loop_thread(&self) -> RtSetup {
        RtSetup::loop_thread(self.cpu, self.priority)
    }
}

/// The calling thread under a [`RtSetup`]: pinned and SCHED_FIFO as far as the OS allowed.
/// Dropping it puts the thread back to SCHED_OTHER (it stays pinned), so whatever runs after
/// (teardown, writing a report, an error's way out) cannot starve the machine. Drop it where
/// the real-time work ends; a guard kept to the end of a function leaves at its end.
#[derive(Debug)]
#[must_use = "dropping it at once leaves real-time priority again"]
pub struct RealTime {
    outcome: RtOutcome,
}

impl RealTime {
    /// Applies `setup` to the calling thread (see [`RtSetup::apply`]: what the OS refuses is
    /// one warning, never an error).
    pub fn enter(setup: &RtSetup) -> RealTime {
        RealTime {
            outcome: setup.apply(),
        }
    }

    /// What the OS granted.
    pub fn outcome(&self) -> &RtOutcome {
        &self.outcome
    }
}

impl Drop for RealTime {
    fn drop(&mut self) {
        if self.outcome.fifo_priority.is_some() {
            let _ = leave_real_time();
        }
    }
}

/// A stage running on a thread of its own ([`spawn_stage`]).
#[derive(Debug)]
pub struct StageThread {
    name: String,
    outcome: RtOutcome,
    handle: std::thread::JoinHandle<StageReport>,
}

impl StageThread {
    /// What the OS granted the stage's thread.
    pub fn outcome(&self) -> &RtOutcome {
        &self.outcome
    }

    /// The stage has ended (answered [`crate::stage::Flow::Stop`]).
    pub fn is_finished(&self) -> bool {
        self.handle.is_finished()
    }

    /// Waits for the stage to end: what its driver counted.
    pub fn join(self) -> anyhow::Result<StageReport> {
        self.handle
            .join()
            .map_err(|_| anyhow::anyhow!("the {} thread panicked", self.name))
    }
}

/// Runs a stage on a new thread named `name`: builds it there with `build` (at normal
/// priority: a port that must be made on its own thread is), applies `setup` ([`RealTime`]:
/// pinned and SCHED_FIFO as far as the OS allows, the core recorded so that
/// [`crate::thread::spawn_helper`] keeps helpers off it), calls [`Stage::start`], and ticks
/// it with `driver` until it answers [`crate::stage::Flow::Stop`] (each tick saying whether
/// `stop` is set). Then [`Stage::stop`], back to normal priority, and the stage is dropped.
///
/// Returns once the stage has started, so helpers spawned after it know its core; an error
/// of `build` or `start` is returned here, naming the thread.
pub fn spawn_stage<C, S, B>(
    name: &str,
    setup: RtSetup,
    mut driver: Driver<C>,
    stop: Arc<AtomicBool>,
    build: B,
) -> anyhow::Result<StageThread>
where
    C: Clock + Send + 'static,
    S: Stage<C>,
    B: FnOnce() -> anyhow::Result<S> + Send + 'static,
{
    let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<anyhow::Result<RtOutcome>>(1);
    let thread_name = name.to_string();
    let handle = std::thread::Builder::new()
        .name(name.to_string())
        .spawn(move || {
            let mut stage = match build() {
                Ok(s) => s,
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return StageReport::default();
                }
            };
            let real_time = RealTime::enter(&setup);
            let outcome = real_time.outcome().clone();
            tracing::info!(
                "{thread_name} thread pinned {:?}, FIFO {:?}",
                outcome.pinned_cpu,
                outcome.fifo_priority
            );
            if let Err(e) = stage.start(driver.clock()) {
                let _ = ready_tx.send(Err(e));
                return StageReport::default();
            }
            let _ = ready_tx.send(Ok(outcome));
            let report = driver.run_started(&mut stage, &stop);
            // Teardown at normal priority.
            drop(real_time);
            drop(stage);
            report
        })
        .map_err(|e| anyhow::anyhow!("cannot spawn the {name} thread: {e}"))?;
    let thread = |outcome| StageThread {
        name: name.to_string(),
        outcome,
        handle,
    };
    match ready_rx.recv() {
        Ok(Ok(outcome)) => Ok(thread(outcome)),
        Ok(Err(e)) => {
            let _ = thread(RtOutcome::default()).join();
            Err(e.context(format!("the {name} thread could not start")))
        }
        Err(_) => thread(RtOutcome::default())
            .join()
            .and_then(|_| anyhow::bail!("the {name} thread ended before it started")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Args {
        #[command(flatten)]
        common: CommonArgs,
        #[arg(long)]
        other: bool,
    }

    #[test]
    fn the_common_flags_parse_and_refuse_what_cannot_be_meant() {
        let a = Args::try_parse_from(["x", "--cpu", "1", "--priority", "80", "--duration", "2.5"])
            .unwrap();
        assert_eq!(a.common.cpu, Some(1));
        assert_eq!(a.common.priority, Some(80));
        assert_eq!(
            a.common.duration().unwrap(),
            Some(Duration::from_millis(2500))
        );
        assert_eq!(
            a.common.loop_thread(),
            RtSetup::loop_thread(Some(1), Some(80))
        );
        assert!(!a.other);
        assert_eq!(
            Args::try_parse_from(["x"])
                .unwrap()
                .common
                .duration()
                .unwrap(),
            None
        );
        for bad in ["0", "-1", "nan", "inf"] {
            let a = Args::try_parse_from(["x".to_string(), format!("--duration={bad}")]).unwrap();
            let e = a.common.duration().unwrap_err().to_string();
            assert!(e.contains("--duration"), "{bad}: {e}");
        }
        for bad in ["0", "100", "-5"] {
            assert!(
                Args::try_parse_from(["x", "--priority", bad]).is_err(),
                "{bad}"
            );
        }
    }

    #[test]
    fn errors_become_exit_statuses() {
        assert_eq!(exit_status("t", Ok(())), ExitCode::SUCCESS);
        assert_eq!(
            exit_status("t", Err(Exit::new(2, "budget failed").into())),
            ExitCode::from(2)
        );
        assert_eq!(
            exit_status("t", Err(anyhow::anyhow!("no bus"))),
            ExitCode::FAILURE
        );
    }

    #[test]
    fn panic_actions_run_until_their_guard_is_dropped() {
        let runs = Arc::new(AtomicU64::new(0));
        let guard = {
            let runs = runs.clone();
            on_panic(move || {
                runs.fetch_add(1, Ordering::Relaxed);
            })
        };
        run_panic_actions();
        assert_eq!(runs.load(Ordering::Relaxed), 1);
        drop(guard);
        run_panic_actions();
        assert_eq!(
            runs.load(Ordering::Relaxed),
            1,
            "ran after its guard was dropped"
        );
    }

    #[test]
    fn leaving_the_guard_leaves_real_time_priority() {
        std::thread::spawn(|| {
            let guard = RealTime::enter(&RtSetup {
                fifo_priority: Some(10),
                ..RtSetup::default()
            });
            if guard.outcome().fifo_priority.is_none() {
                eprintln!("SKIPPED: SCHED_FIFO refused here; nothing to leave");
                return;
            }
            assert_eq!(crate::thread::current_scheduling().0, libc::SCHED_FIFO);
            drop(guard);
            assert_eq!(crate::thread::current_scheduling().0, libc::SCHED_OTHER);
        })
        .join()
        .unwrap();
    }
}
