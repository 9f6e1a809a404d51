//! Real-time kit shared by every service: the same pinning, scheduling, memory locking,
//! periodic loop, clock, latency recording and budget gate everywhere.
//!
//! What it is for:
//! - [`thread::RtSetup`]: pin the calling thread to a core, give it SCHED_FIFO priority, lock
//!   memory and pre-fault the stack. Each step that the OS refuses degrades to a single clear
//!   warning and the process keeps running (a laptop without privileges still works).
//! - [`node`]: the harness every service binary's `main` is: logging, the common flags,
//!   signals to a stop flag, real-time set-up left on drop, exit statuses.
//! - [`stage`]: a service's loop as its steps. A [`stage::Stage`] is `start`, `process(tick)`,
//!   `stop`; a [`stage::Driver`] ticks it on absolute deadlines or back to back, on any
//!   [`clock::Clock`] (a test drives it with a [`clock::MockClock`], no thread needed);
//!   [`node::spawn_stage`] runs it on its own thread under the `--cpu` / `--priority` flags.
//!   Helper threads come from [`thread::spawn_helper`]: normal priority, off every core a
//!   real-time thread of the process was pinned to (the [`thread::RtSetup`] that pinned it
//!   recorded the core), so no caller passes a CPU number.
//! - [`periodic::PeriodicLoop`]: wake-ups on absolute deadlines (`clock_nanosleep` with
//!   `TIMER_ABSTIME`), counting missed deadlines by cause (overrun or late wake-up) and
//!   measuring wake-up jitter.
//! - [`clock::Clock`]: the monotonic clock, or [`clock::MockClock`] in tests.
//! - [`latency`]: HDR histograms fed from the real-time thread through a wait-free ring, turned
//!   into [`shm_types::LatencySnapshot`]s on another thread.
//! - [`budget`]: a latency budget (stage, percentile, limit) and the gate that judges it.
//! - [`budget::of_profile`]: a robot's budgets, from its profile (the `robots` crate: every
//!   fact about one robot, once, and the policy contract checked against it).
//! - [`outbox`]: publishing from a real-time loop while another thread pays for new
//!   subscribers' connections.
//! - [`host`]: the machine a figure was measured on and how contended it was (steal, CPU
//!   time outside the measured processes).
//! - [`floor`]: the machine's own wake-up floor per core (a thread that only sleeps to a
//!   grid), the tail no loop on that core can beat.
//!
//! What it must never do: allocate, lock or log on the real-time path after start-up.
//!
//! ```
//! use rt::clock::MockClock;
//! use rt::periodic::PeriodicLoop;
//!
//! let clock = MockClock::new(0);
//! let mut lp = PeriodicLoop::new(clock.clone(), 2_000_000); // 500 Hz
//! let tick = lp.wait_next();
//! assert_eq!(tick.deadline_ns, 2_000_000);
//! assert_eq!(lp.missed(), 0);
//! ```

pub mod budget;
pub mod clock;
pub mod floor;
pub mod host;
pub mod latency;
pub mod node;
pub mod outbox;
pub mod periodic;
pub mod stage;
pub mod thread;
