//! The machine's own wake-up floor: how late a thread that does nothing but sleep to a fixed
//! grid (SCHED_FIFO, pinned, `clock_nanosleep` on absolute deadlines, exactly as the
//! services' loops sleep) wakes up, on each core at once.
//!
//! Every stage of the set wakes up at least once per step (sensing on the IMU's bytes,
//! inference on the sample, control on its tick), so each inherits this lateness: a chain of
//! three wake-ups cannot have a tail below the floor's. On a virtual machine the floor
//! includes what the hypervisor takes without reporting it as steal time (a vCPU held for a
//! millisecond or more): [`CoreFloor::stalls`] counts those wake-ups, one at least
//! [`STALL_NS`] late. `apf doctor --wakeup S` prints it; the control-latency bench measures
//! it before its cases so the cases' tails can be read against it.

use crate::clock::MonotonicClock;
use crate::latency::{new_histogram, record_clamped};
use crate::periodic::PeriodicLoop;
use crate::thread::RtSetup;
use hdrhistogram::Histogram;
use std::time::Duration;

/// A wake-up at least this late is a stall (1 ms: half a control period).
pub const STALL_NS: u64 = 1_000_000;

/// What to measure.
#[derive(Debug, Clone, PartialEq)]
pub struct FloorOptions {
    /// One sleeper per core, all at once.
    pub cpus: Vec<usize>,
    /// SCHED_FIFO priority of the sleepers (`None`: normal scheduling).
    pub fifo_priority: Option<u8>,
    /// The grid's period.
    pub period_ns: u64,
    /// How long each sleeper runs.
    pub duration: Duration,
}

impl FloorOptions {
    /// Every core of this machine, SCHED_FIFO 80 (control's priority), a 1 kHz grid.
    pub fn all_cores(duration: Duration) -> FloorOptions {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        FloorOptions {
            cpus: (0..cores).collect(),
            fifo_priority: Some(80),
            period_ns: 1_000_000,
            duration,
        }
    }
}

/// One core's floor.
#[derive(Debug, Clone)]
pub struct CoreFloor {
    /// The core asked for.
    pub cpu: usize,
    /// Whether the sleeper was pinned there and ran SCHED_FIFO (either may be refused).
    pub pinned: bool,
    /// Whether it ran SCHED_FIFO.
    pub fifo: bool,
    /// Wake-ups measured.
    pub ticks: u64,
    /// Wake-up lateness (woke − deadline), ns.
    pub lateness: Histogram<u64>,
    /// Wake-ups at least [`STALL_NS`] late.
    pub stalls: u64,
}

impl CoreFloor {
    /// Stalls per second of the run.
    pub fn stalls_per_s(&self, duration: Duration) -> f64 {
        self.stalls as f64 / duration.as_secs_f64().max(1e-9)
    }

    /// One line: `core 0 (pinned, FIFO): wake-up late p50 .. p99 .. p99.9 .. max .. µs;
    /// N stalls ≥ 1 ms (R /s)`.
    pub fn line(&self, duration: Duration) -> String {
        let us = |q: f64| self.lateness.value_at_quantile(q) as f64 / 1e3;
        format!(
            "core {} ({}, {}): {} wake-ups late p50 {:.1} p99 {:.1} p99.9 {:.1} max {:.1} µs; \
             {} stalls >= {} ms ({:.2} /s)",
            self.cpu,
            if self.pinned { "pinned" } else { "NOT pinned" },
            if self.fifo { "SCHED_FIFO" } else { "normal" },
            self.ticks,
            us(0.5),
            us(0.99),
            us(0.999),
            self.lateness.max() as f64 / 1e3,
            self.stalls,
            STALL_NS / 1_000_000,
            self.stalls_per_s(duration),
        )
    }
}

/// Runs one sleeper per core in `opts.cpus` at once for `opts.duration` and returns their
/// floors in the same order. Each sleeper is pinned and prioritised as far as the OS allows
/// (refusals are warned about, as for any service, and shown in [`CoreFloor::line`]).
pub fn measure(opts: &FloorOptions) -> Vec<CoreFloor> {
    let sleepers: Vec<_> = opts
        .cpus
        .iter()
        .map(|&cpu| {
            let (priority, period_ns, duration) =
                (opts.fifo_priority, opts.period_ns, opts.duration);
            std::thread::Builder::new()
                .name(format!("wake-floor-{cpu}"))
                .spawn(move || sleep_to_grid(cpu, priority, period_ns, duration))
                .expect("spawn a wake-floor thread")
        })
        .collect();
    sleepers
        .into_iter()
        .map(|h| h.join().expect("a wake-floor thread panicked"))
        .collect()
}

fn sleep_to_grid(
    cpu: usize,
    priority: Option<u8>,
    period_ns: u64,
    duration: Duration,
) -> CoreFloor {
    let outcome = RtSetup {
        cpu: Some(cpu),
        fifo_priority: priority,
        lock_memory: false,
        prefault_stack_bytes: 64 * 1024,
    }
    .apply();
    let ticks_wanted = (duration.as_nanos() / u128::from(period_ns.max(1))) as u64;
    let mut lp = PeriodicLoop::new(MonotonicClock, period_ns.max(1));
    let mut floor = CoreFloor {
        cpu,
        pinned: outcome.pinned_cpu == Some(cpu),
        fifo: outcome.fifo_priority.is_some(),
        ticks: 0,
        lateness: new_histogram(),
        stalls: 0,
    };
    while floor.ticks < ticks_wanted {
        let tick = lp.wait_next();
        record_clamped(&mut floor.lateness, tick.lateness_ns);
        floor.stalls += u64::from(tick.lateness_ns >= STALL_NS);
        // A stall skips the deadlines it slept through: count them as measured time too.
        floor.ticks += 1 + tick.missed;
    }
    floor
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_core_asked_for_gets_its_own_sleeper_and_every_wake_up_is_recorded() {
        let opts = FloorOptions {
            cpus: vec![0, 0],
            fifo_priority: None,
            period_ns: 2_000_000,
            duration: Duration::from_millis(60),
        };
        let floors = measure(&opts);
        assert_eq!(floors.len(), 2);
        for f in &floors {
            assert_eq!(f.cpu, 0);
            assert!(!f.fifo, "no priority was asked for");
            // 30 deadlines; a stall may skip some, each skipped one counted with it.
            assert!(f.ticks >= 30, "{f:?}");
            assert!(!f.lateness.is_empty() && f.lateness.len() <= f.ticks);
            assert!(f.stalls <= f.lateness.len());
            let line = f.line(opts.duration);
            assert!(
                line.starts_with("core 0 (") && line.contains("wake-ups late p50"),
                "{line}"
            );
        }
    }

    #[test]
    fn a_stall_is_a_wake_up_a_millisecond_late_or_more() {
        let mut f = CoreFloor {
            cpu: 1,
            pinned: true,
            fifo: true,
            ticks: 4,
            lateness: new_histogram(),
            stalls: 2,
        };
        for v in [10_000, 20_000, STALL_NS, 3 * STALL_NS] {
            record_clamped(&mut f.lateness, v);
        }
        assert!((f.stalls_per_s(Duration::from_secs(4)) - 0.5).abs() < 1e-12);
        let line = f.line(Duration::from_secs(4));
        assert!(line.contains("2 stalls >= 1 ms (0.50 /s)"), "{line}");
    }
}
