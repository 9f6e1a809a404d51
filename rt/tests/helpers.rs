//! Helper threads keep off the real-time cores without being told which: a stage pinned by
//! the harness records its core, and a helper spawned afterwards, from any thread, runs on
//! the others at normal priority. Its own process (an integration test binary), so the
//! process-wide record of real-time cores holds only what this test pinned.

use rt::clock::{Clock, MonotonicClock};
use rt::stage::{Driver, Flow, Stage, Tick};
use rt::thread::{RtSetup, allowed_cpus, current_scheduling, real_time_cpus, spawn_helper};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;

/// A stage that, once, spawns a helper from its own (pinned, maybe FIFO) thread and hands
/// back what the helper saw: its cores and its scheduling policy.
struct SpawnsAHelper {
    seen: mpsc::Sender<(Vec<usize>, libc::c_int)>,
    spawned: bool,
}

impl<C: Clock> Stage<C> for SpawnsAHelper {
    fn process(&mut self, tick: &Tick<'_, C>) -> Flow {
        if !self.spawned {
            self.spawned = true;
            let seen = self.seen.clone();
            spawn_helper("from-the-stage", move || {
                let _ = seen.send((allowed_cpus(), current_scheduling().0));
            })
            .unwrap()
            .join()
            .unwrap();
        }
        if tick.stop_requested {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }
}

#[test]
fn a_helper_spawned_after_a_real_time_pin_is_not_on_that_core() {
    let cpus = allowed_cpus();
    assert!(!cpus.is_empty(), "sched_getaffinity answered");
    let rt_cpu = *cpus.last().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let (tx, rx) = mpsc::channel();
    let stage = rt::node::spawn_stage(
        "pinned-stage",
        RtSetup::loop_thread(Some(rt_cpu), Some(10)),
        Driver::periodic(rt::periodic::PeriodicLoop::new(MonotonicClock, 1_000_000)),
        stop.clone(),
        move || {
            Ok(SpawnsAHelper {
                seen: tx,
                spawned: false,
            })
        },
    )
    .unwrap();
    let (from_stage, policy) = rx.recv().unwrap();
    let from_main = spawn_helper("from-main", allowed_cpus)
        .unwrap()
        .join()
        .unwrap();
    let pinned = stage.outcome().pinned_cpu;
    let fifo = stage.outcome().fifo_priority;
    stop.store(true, Ordering::Relaxed);
    let report = stage.join().unwrap();
    assert!(report.ticks >= 1);
    // Whatever the OS granted, a helper is never real-time.
    assert_eq!(
        policy,
        libc::SCHED_OTHER,
        "FIFO granted to the stage: {fifo:?}"
    );
    if pinned.is_none() {
        eprintln!("SKIPPED: pinning refused here; helpers stay where they were");
        assert!(real_time_cpus().is_empty());
        assert_eq!(from_main, cpus);
        return;
    }
    assert_eq!(real_time_cpus(), [rt_cpu], "the pin was recorded");
    if cpus.len() == 1 {
        eprintln!("SKIPPED: one CPU only; the helper shares it");
        assert_eq!((from_stage, from_main), (cpus.clone(), cpus));
        return;
    }
    let others: Vec<usize> = cpus.iter().copied().filter(|c| *c != rt_cpu).collect();
    assert_eq!(from_main, others, "spawned from the main thread");
    assert_eq!(
        from_stage, others,
        "spawned from the pinned thread itself, whose own affinity is the real-time core"
    );
    // The spawning threads keep their own affinity.
    assert_eq!(allowed_cpus(), cpus);
}

#[test]
fn a_stage_that_cannot_be_built_is_an_error_naming_its_thread() {
    struct Never;
    impl Stage<MonotonicClock> for Never {
        fn process(&mut self, _: &Tick<'_, MonotonicClock>) -> Flow {
            unreachable!("never built")
        }
    }
    let e = rt::node::spawn_stage(
        "doomed",
        RtSetup::default(),
        Driver::free_running(MonotonicClock),
        Arc::new(AtomicBool::new(false)),
        || -> anyhow::Result<Never> { anyhow::bail!("no device") },
    )
    .unwrap_err();
    assert_eq!(
        format!("{e:#}"),
        "the doomed thread could not start: no device"
    );
}
