//! The peer loop on bare iceoryx2, one process per stage: `peers-bare <stage>`.
//!
//! Samples go by publish/subscribe (history 1, the control and policy subscribers keep only
//! the newest sample, the sink a few); each consumer is woken by an iceoryx2 event that the
//! producer raises after its send. Pinning and priority: [`peers_common::rtprio`].

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use peers_common::stages::{ControlStage, PolicyStage, SensorStage, SinkStage};
use peers_common::timing::{Ticker, monotonic_ns};
use peers_common::{ImuSample, JointCommand, PolicyAction, SENSOR_PERIOD_NS, StageKind, Window};
use std::time::Duration;

/// Prefix of every service name: `$PEERS_TAG` keeps parallel runs apart.
fn service(name: &str) -> anyhow::Result<ServiceName> {
    let tag = std::env::var("PEERS_TAG").unwrap_or_else(|_| "peers".into());
    ServiceName::new(&format!("{tag}-bare/{name}")).map_err(|e| anyhow::anyhow!("{name}: {e:?}"))
}

type Topic<T> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>;

fn topic<T: ZeroCopySend + std::fmt::Debug + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
) -> anyhow::Result<Topic<T>> {
    node.service_builder(&service(name)?)
        .publish_subscribe::<T>()
        .history_size(1)
        .subscriber_max_buffer_size(16)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("topic {name}: {e:?}"))
}

type Event = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

fn event(node: &Node<ipc::Service>, name: &str) -> anyhow::Result<Event> {
    node.service_builder(&service(name)?)
        .event()
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("event {name}: {e:?}"))
}

fn notifier(node: &Node<ipc::Service>, name: &str) -> anyhow::Result<Notifier<ipc::Service>> {
    event(node, name)?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("notifier {name}: {e:?}"))
}

fn listener(node: &Node<ipc::Service>, name: &str) -> anyhow::Result<Listener<ipc::Service>> {
    event(node, name)?
        .listener_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("listener {name}: {e:?}"))
}

fn subscriber<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
    buffer: usize,
) -> anyhow::Result<Subscriber<ipc::Service, T, ()>> {
    topic::<T>(node, name)?
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .map_err(|e| anyhow::anyhow!("subscriber {name}: {e:?}"))
}

fn newest<T: ZeroCopySend + std::fmt::Debug + Copy>(
    sub: &Subscriber<ipc::Service, T, ()>,
) -> anyhow::Result<Option<T>> {
    let mut out = None;
    while let Some(s) = sub
        .receive()
        .map_err(|e| anyhow::anyhow!("receive: {e:?}"))?
    {
        out = Some(*s.payload());
    }
    Ok(out)
}

/// Waits for a wake-up; false once nothing came for 2 s after the first sample (the producer
/// has stopped), or for 60 s before any. A wait that returns without a notification (a
/// spurious wake-up) waits again for the rest of the time.
struct Idle {
    seen: bool,
}

impl Idle {
    fn wait(&mut self, l: &Listener<ipc::Service>) -> anyhow::Result<bool> {
        let limit = if self.seen {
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
                self.seen = true;
                return Ok(true);
            }
        }
        Ok(false)
    }
}

fn sensor(node: &Node<ipc::Service>, window: Window) -> anyhow::Result<()> {
    let publisher = topic::<ImuSample>(node, "imu")?
        .publisher_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("publisher imu: {e:?}"))?;
    let to_control = notifier(node, "control_wake")?;
    let to_policy = notifier(node, "policy_wake")?;
    let mut stage = SensorStage::new(window);
    stage
        .results
        .warn(peers_common::rtprio::apply(StageKind::Sensor.settings()));
    let mut ticker = Ticker::new(SENSOR_PERIOD_NS);
    loop {
        let late = ticker.wait();
        stage.woke(late);
        let Some(imu) = stage.sample() else { break };
        let sample = publisher
            .loan_uninit()
            .map_err(|e| anyhow::anyhow!("loan: {e:?}"))?;
        sample
            .write_payload(imu)
            .send()
            .map_err(|e| anyhow::anyhow!("send: {e:?}"))?;
        to_control
            .notify()
            .map_err(|e| anyhow::anyhow!("notify: {e:?}"))?;
        if SensorStage::for_policy(&imu) {
            to_policy
                .notify()
                .map_err(|e| anyhow::anyhow!("notify: {e:?}"))?;
        }
    }
    stage.results.set("missed_ticks", ticker.missed);
    stage.results.write()?;
    Ok(())
}

fn policy(node: &Node<ipc::Service>, window: Window) -> anyhow::Result<()> {
    let imu = subscriber::<ImuSample>(node, "imu", 1)?;
    let wake = listener(node, "policy_wake")?;
    let publisher = topic::<PolicyAction>(node, "action")?
        .publisher_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("publisher action: {e:?}"))?;
    let to_control = notifier(node, "control_wake")?;
    let mut stage = PolicyStage::new(window)?;
    stage
        .results
        .warn(peers_common::rtprio::apply(StageKind::Policy.settings()));
    let mut idle = Idle { seen: false };
    while !stage.done && idle.wait(&wake)? {
        let now = monotonic_ns();
        if let Some(sample) = newest(&imu)? {
            let a = stage.step(&sample, now);
            let s = publisher
                .loan_uninit()
                .map_err(|e| anyhow::anyhow!("loan: {e:?}"))?;
            s.write_payload(a)
                .send()
                .map_err(|e| anyhow::anyhow!("send: {e:?}"))?;
            to_control
                .notify()
                .map_err(|e| anyhow::anyhow!("notify: {e:?}"))?;
        }
    }
    stage.results.write()?;
    Ok(())
}

fn control(node: &Node<ipc::Service>, window: Window) -> anyhow::Result<()> {
    let imu = subscriber::<ImuSample>(node, "imu", 1)?;
    let action = subscriber::<PolicyAction>(node, "action", 1)?;
    let wake = listener(node, "control_wake")?;
    let publisher = topic::<JointCommand>(node, "command")?
        .publisher_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("publisher command: {e:?}"))?;
    let to_sink = notifier(node, "sink_wake")?;
    let mut stage = ControlStage::new(window);
    stage
        .results
        .warn(peers_common::rtprio::apply(StageKind::Control.settings()));
    let mut idle = Idle { seen: false };
    while !stage.done && idle.wait(&wake)? {
        let now = monotonic_ns();
        if let Some(a) = newest(&action)? {
            stage.on_action(a, now);
        }
        if let Some(sample) = newest(&imu)? {
            let cmd = stage.on_imu(&sample, now);
            let s = publisher
                .loan_uninit()
                .map_err(|e| anyhow::anyhow!("loan: {e:?}"))?;
            if s.write_payload(cmd).send().is_err() || to_sink.notify().is_err() {
                stage.lost();
            }
            stage.emitted(&cmd);
        }
    }
    stage.results.write()?;
    Ok(())
}

fn sink(node: &Node<ipc::Service>, window: Window) -> anyhow::Result<()> {
    let cmds = subscriber::<JointCommand>(node, "command", 16)?;
    let wake = listener(node, "sink_wake")?;
    let mut stage = SinkStage::new(window);
    stage
        .results
        .warn(peers_common::rtprio::apply(StageKind::Sink.settings()));
    let mut idle = Idle { seen: false };
    while !stage.done && idle.wait(&wake)? {
        let now = monotonic_ns();
        while let Some(s) = cmds
            .receive()
            .map_err(|e| anyhow::anyhow!("receive: {e:?}"))?
        {
            stage.on_command(s.payload(), now);
        }
    }
    stage.results.write()?;
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let arg = std::env::args().nth(1).unwrap_or_default();
    let kind: StageKind = arg.parse().map_err(|e: String| anyhow::anyhow!(e))?;
    let window = Window::from_env()?;
    set_log_level(LogLevel::Error);
    let node = NodeBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("node: {e:?}"))?;
    match kind {
        StageKind::Sensor => sensor(&node, window),
        StageKind::Policy => policy(&node, window),
        StageKind::Control => control(&node, window),
        StageKind::Sink => sink(&node, window),
    }
}
