//! The peer loop on this project's pieces, one process per stage: `peers-ours <stage>`.
//!
//! Topics are shm_types' (`Bus`, `Publisher`/`Subscriber` with their header stamping, layout
//! and sequence checks, QoS of the project's topics); the sensor ticks on `rt`'s
//! `PeriodicLoop`; every thread is set up by `rt::thread::RtSetup::loop_thread` as the services
//! are under `apf up`. shm_types has no wake-up of its own, so each consumer waits on an
//! iceoryx2 event of the bus's node, raised by the producer after its publish.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use peers_common::stages::{ControlStage, PolicyStage, SensorStage, SinkStage};
use peers_common::timing::monotonic_ns;
use peers_common::{SENSOR_PERIOD_NS, StageKind, Window};
use rt::clock::MonotonicClock;
use rt::periodic::PeriodicLoop;
use rt::thread::RtSetup;
use shm_types::{Bus, PublisherId};
use std::time::Duration;

fn event(
    bus: &Bus,
    name: &str,
) -> anyhow::Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>> {
    let full = bus.service_name(name);
    let sn = ServiceName::new(&full).map_err(|e| anyhow::anyhow!("{full}: {e:?}"))?;
    bus.node()
        .service_builder(&sn)
        .event()
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("event {full}: {e:?}"))
}

fn notifier(bus: &Bus, name: &str) -> anyhow::Result<Notifier<ipc::Service>> {
    event(bus, name)?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("notifier {name}: {e:?}"))
}

fn listener(bus: &Bus, name: &str) -> anyhow::Result<Listener<ipc::Service>> {
    event(bus, name)?
        .listener_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("listener {name}: {e:?}"))
}

fn setup(kind: StageKind) -> Vec<String> {
    let s = kind.settings();
    RtSetup::loop_thread(Some(s.cpu), Some(s.fifo_priority))
        .apply()
        .warnings
}

/// Waits for a wake-up; false once nothing came for 2 s after the first (the producer stopped),
/// or for 60 s before any. A wait that returns without a notification (a spurious wake-up)
/// waits again for the rest of the time.
fn wake(l: &Listener<ipc::Service>, seen: &mut bool) -> anyhow::Result<bool> {
    let limit = if *seen {
        Duration::from_secs(2)
    } else {
        Duration::from_secs(60)
    };
    let start = std::time::Instant::now();
    while let Some(left) = limit.checked_sub(start.elapsed()) {
        let n = l
            .timed_wait(|_| {}, left)
            .map_err(|e| anyhow::anyhow!("wait: {e:?}"))?;
        if n > 0 {
            *seen = true;
            return Ok(true);
        }
    }
    Ok(false)
}

fn sensor(bus: &Bus, window: Window) -> anyhow::Result<()> {
    let mut publisher = bus.imu()?.publisher(PublisherId::SENSING)?;
    let to_control = notifier(bus, "control_wake")?;
    let to_policy = notifier(bus, "policy_wake")?;
    let mut stage = SensorStage::new(window);
    stage.results.warn(setup(StageKind::Sensor));
    let mut lp = PeriodicLoop::new(MonotonicClock, SENSOR_PERIOD_NS);
    loop {
        let tick = lp.wait_next();
        stage.woke(tick.lateness_ns);
        let Some(imu) = stage.sample() else { break };
        publisher.publish(imu, imu.header.sample_time_ns)?;
        to_control
            .notify()
            .map_err(|e| anyhow::anyhow!("notify: {e:?}"))?;
        if SensorStage::for_policy(&imu) {
            to_policy
                .notify()
                .map_err(|e| anyhow::anyhow!("notify: {e:?}"))?;
        }
    }
    stage.results.set("missed_ticks", lp.missed());
    stage.results.write()?;
    Ok(())
}

fn policy(bus: &Bus, window: Window) -> anyhow::Result<()> {
    let imu = bus.imu()?.subscriber(1)?;
    let wake_up = listener(bus, "policy_wake")?;
    let mut publisher = bus.policy_action()?.publisher(PublisherId::INFERENCE)?;
    let to_control = notifier(bus, "control_wake")?;
    let mut stage = PolicyStage::new(window)?;
    stage.results.warn(setup(StageKind::Policy));
    let mut seen = false;
    while !stage.done && wake(&wake_up, &mut seen)? {
        let now = monotonic_ns();
        if let Some(sample) = imu.latest()? {
            let a = stage.step(&sample, now);
            publisher.publish(a, a.header.sample_time_ns)?;
            to_control
                .notify()
                .map_err(|e| anyhow::anyhow!("notify: {e:?}"))?;
        }
    }
    stage.results.write()?;
    Ok(())
}

fn control(bus: &Bus, window: Window) -> anyhow::Result<()> {
    let imu = bus.imu()?.subscriber(1)?;
    let action = bus.policy_action()?.subscriber(1)?;
    let wake_up = listener(bus, "control_wake")?;
    let mut publisher = bus.joint_command()?.publisher(PublisherId::CONTROL)?;
    let to_sink = notifier(bus, "sink_wake")?;
    let mut stage = ControlStage::new(window);
    stage.results.warn(setup(StageKind::Control));
    let mut seen = false;
    while !stage.done && wake(&wake_up, &mut seen)? {
        let now = monotonic_ns();
        if let Some(a) = action.latest()? {
            stage.on_action(a, now);
        }
        if let Some(sample) = imu.latest()? {
            let mut cmd = stage.on_imu(&sample, now);
            match publisher.publish(cmd, cmd.header.sample_time_ns) {
                Ok(h) => cmd.header = h,
                Err(_) => stage.lost(),
            }
            if to_sink.notify().is_err() {
                stage.lost();
            }
            stage.emitted(&cmd);
        }
    }
    stage.results.write()?;
    Ok(())
}

fn sink(bus: &Bus, window: Window) -> anyhow::Result<()> {
    let cmds = bus.joint_command()?.subscriber(16)?;
    let wake_up = listener(bus, "sink_wake")?;
    let mut stage = SinkStage::new(window);
    stage.results.warn(setup(StageKind::Sink));
    let mut seen = false;
    while !stage.done && wake(&wake_up, &mut seen)? {
        let now = monotonic_ns();
        while let Some(cmd) = cmds.recv()? {
            stage.on_command(&cmd, now);
        }
    }
    stage.results.write()?;
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let arg = std::env::args().nth(1).unwrap_or_default();
    let kind: StageKind = arg.parse().map_err(|e: String| anyhow::anyhow!(e))?;
    let window = Window::from_env()?;
    let root = std::env::var("PEERS_TAG").unwrap_or_else(|_| "peers".into()) + "-ours";
    let bus = Bus::new(&root, kind.name())?;
    match kind {
        StageKind::Sensor => sensor(&bus, window),
        StageKind::Policy => policy(&bus, window),
        StageKind::Control => control(&bus, window),
        StageKind::Sink => sink(&bus, window),
    }
}
