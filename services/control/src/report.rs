//! What the control tick reports off its own thread: each missed tick with its cause and
//! where the previous tick's time went ([`MissReport`], `TickPhases`), handed over through
//! a wait-free ring, and the reporter thread ([`spawn_reporter`]) that logs them and publishes
//! the latency snapshots, off the control CPU.

use rt::latency::LatencyAggregator;
use shm_types::*;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Now, on the project's clock (a tick's marks and the injected busy wait).
pub(crate) fn clock_now() -> u64 {
    monotonic_ns()
}

/// One missed-tick event, from the tick to the reporter thread (plain `Copy` data).
#[derive(Debug, Clone, Copy)]
pub struct MissReport {
    /// Deadlines skipped.
    pub(crate) missed: u64,
    /// The tick that ran after them.
    pub(crate) index: u64,
    /// Its wake-up, since the loop started.
    pub(crate) since_start_ns: u64,
    /// Whose fault.
    pub(crate) cause: rt::periodic::MissCause,
    /// What the previous tick's work cost.
    pub(crate) last_work: rt::periodic::WorkCost,
    /// Where the previous tick's time went.
    pub(crate) last_phases: TickPhases,
    /// How late this wake-up came.
    pub(crate) lateness_ns: u64,
}

impl core::fmt::Display for MissReport {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "missed {} tick(s) before tick {} ({:.3} s after start), {}: the previous tick's \
             work took {} µs wall, {} µs CPU{} ({}), this wake-up came {} µs after its deadline",
            self.missed,
            self.index,
            self.since_start_ns as f64 / 1e9,
            match self.cause {
                rt::periodic::MissCause::Overrun => "an overrun (the tick's own work)",
                rt::periodic::MissCause::LateWakeup =>
                    "a late wake-up (the tick's work was inside its budget)",
            },
            self.last_work.wall_ns / 1_000,
            self.last_work.cpu_ns / 1_000,
            if self.last_work.blocked {
                ", blocked"
            } else {
                ""
            },
            self.last_phases,
            self.lateness_ns / 1_000
        )
    }
}

/// The parts of a tick, in order, each ending where the next begins.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Phase {
    /// Reading the actuators' feedback (the board link).
    Feedback,
    /// The newest IMU sample and joystick state.
    Sensors,
    /// Swap requests and policy actions.
    Actions,
    /// Safety machine step and command build.
    Decide,
    /// Writing the command to the actuators.
    Send,
    /// Publishing the control status.
    Status,
}

impl Phase {
    const ALL: [Phase; 6] = [
        Phase::Feedback,
        Phase::Sensors,
        Phase::Actions,
        Phase::Decide,
        Phase::Send,
        Phase::Status,
    ];
    fn name(self) -> &'static str {
        match self {
            Phase::Feedback => "feedback",
            Phase::Sensors => "sensors",
            Phase::Actions => "actions",
            Phase::Decide => "decide",
            Phase::Send => "send",
            Phase::Status => "status",
        }
    }
}

/// How long each [`Phase`] of one tick took: a clock read per phase on the hot path, printed
/// only when a tick is missed, so the warning names the slow part.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct TickPhases {
    pub(crate) last_ns: u64,
    pub(crate) took_ns: [u64; Phase::ALL.len()],
}

impl TickPhases {
    pub(crate) fn start(&mut self, now_ns: u64) {
        self.last_ns = now_ns;
        self.took_ns = [0; Phase::ALL.len()];
    }
    pub(crate) fn mark(&mut self, phase: Phase) {
        let now = clock_now();
        self.took_ns[phase as usize] = now.saturating_sub(self.last_ns);
        self.last_ns = now;
    }
}

impl core::fmt::Display for TickPhases {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        for (i, phase) in Phase::ALL.iter().enumerate() {
            if i > 0 {
                f.write_str(", ")?;
            }
            write!(f, "{} {} µs", phase.name(), self.took_ns[i] / 1_000)?;
        }
        Ok(())
    }
}

/// Publishes the latency snapshots and logs the missed-tick reports every 100 ms (and once
/// more at exit) from its own helper thread ([`rt::thread::spawn_helper`]: off the tick's core,
/// spawned after it was pinned), with its own bus node.
pub fn spawn_reporter(
    mut agg: LatencyAggregator,
    mut misses: rtrb::Consumer<MissReport>,
    stop: Arc<AtomicBool>,
    root: String,
) -> anyhow::Result<std::thread::JoinHandle<()>> {
    // The thread says when its node and publisher exist: their set-up maps memory, and done
    // beside the first ticks it could hold the process's memory map lock while the other
    // CPU's real-time services starve it, blocking the control thread's own first mappings.
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<()>();
    let handle = rt::thread::spawn_helper("latency-reporter", move || {
        let bus = match Bus::new(&root, "control-reporter") {
            Ok(b) => b,
            Err(e) => {
                tracing::error!("latency reporter cannot open the bus: {e}");
                return;
            }
        };
        let Ok(mut publisher) = bus
            .latency()
            .and_then(|s| s.publisher(PublisherId::CONTROL.instance(1)))
        else {
            tracing::error!("latency reporter cannot open the latency service");
            return;
        };
        let _ = ready_tx.send(());
        loop {
            let done = stop.load(Ordering::Relaxed);
            while let Ok(m) = misses.pop() {
                tracing::warn!("{m}");
            }
            let now = monotonic_ns();
            for s in agg.snapshots(now) {
                let _ = publisher.publish(s, now);
            }
            if done {
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    })?;
    // An error was logged by the thread; control runs on without latency snapshots.
    let _ = ready_rx.recv();
    Ok(handle)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_phases_name_each_part_with_the_time_since_the_previous_mark() {
        let mut p = TickPhases::default();
        let t0 = clock_now();
        p.start(t0);
        p.mark(Phase::Feedback);
        std::thread::sleep(std::time::Duration::from_millis(3));
        p.mark(Phase::Sensors);
        for phase in &Phase::ALL[2..] {
            p.mark(*phase);
        }
        let total: u64 = p.took_ns.iter().sum();
        assert!(total <= clock_now() - t0);
        assert!(p.took_ns[Phase::Sensors as usize] >= 3_000_000, "{p}");
        let text = p.to_string();
        assert!(text.starts_with("feedback "), "{text}");
        for name in ["sensors", "actions", "decide", "send", "status"] {
            assert!(text.contains(&format!(", {name} ")), "{text}");
        }
        // A new tick starts from zero.
        p.start(clock_now());
        assert_eq!(p.took_ns, [0; 6]);
    }
}
