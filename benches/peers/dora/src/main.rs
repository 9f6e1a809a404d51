//! The peer loop as a dora dataflow: `peers-dora <stage>` is one node (the harness writes the
//! dataflow file). The sensor ticks on dora's own 2 ms timer (the daemon's tokio interval); its
//! wake lateness is taken against that timer's grid of deadlines as the node sees the ticks
//! arrive ([`Grid`]). Messages go as raw bytes of the same `#[repr(C)]` layouts
//! (`send_output_bytes`), the origin stamp inside the payload.

use dora_node_api::{DoraNode, Event, MetadataParameters, dora_core::config::DataId};
use peers_common::pod::{as_bytes, from_bytes};
use peers_common::stages::{ControlStage, PolicyStage, SensorStage, SinkStage};
use peers_common::timing::{Grid, monotonic_ns};
use peers_common::{
    ImuSample, JointCommand, PolicyAction, SENSOR_PERIOD_NS, StageKind, Window, rtprio,
};

fn send<T: peers_common::pod::Pod>(node: &mut DoraNode, id: &str, msg: &T) -> anyhow::Result<()> {
    let bytes = as_bytes(msg);
    node.send_output_bytes(
        DataId::from(id.to_owned()),
        MetadataParameters::default(),
        bytes.len(),
        bytes,
    )
    .map_err(|e| anyhow::anyhow!("send {id}: {e}"))
}

fn payload<T: peers_common::pod::Pod>(data: &dora_node_api::DoraArray) -> Option<T> {
    <&[u8]>::try_from(data).ok().and_then(from_bytes::<T>)
}

fn run(kind: StageKind, window: Window) -> anyhow::Result<()> {
    let (mut node, mut events) =
        DoraNode::init_from_env().map_err(|e| anyhow::anyhow!("dora node: {e}"))?;
    let warnings = rtprio::apply(kind.settings());
    let mut sensor = SensorStage::new(window);
    let mut policy = match kind {
        StageKind::Policy => Some(PolicyStage::new(window)?),
        _ => None,
    };
    let mut control = ControlStage::new(window);
    let mut sink = SinkStage::new(window);
    let mut grid = Grid::default();
    while let Some(event) = events.recv() {
        let Event::Input { id, data, .. } = event else {
            match event {
                Event::Stop(_) => break,
                _ => continue,
            }
        };
        let now = monotonic_ns();
        match (kind, id.as_str()) {
            (StageKind::Sensor, _) => {
                if let Some(late) = grid.tick(now, SENSOR_PERIOD_NS) {
                    sensor.woke(late);
                }
                let Some(imu) = sensor.sample() else { break };
                send(&mut node, "imu", &imu)?;
                if SensorStage::for_policy(&imu) {
                    send(&mut node, "imu_policy", &imu)?;
                }
            }
            (StageKind::Policy, _) => {
                let (Some(p), Some(imu)) = (policy.as_mut(), payload::<ImuSample>(&data)) else {
                    continue;
                };
                let a = p.step(&imu, now);
                send(&mut node, "action", &a)?;
                if p.done {
                    break;
                }
            }
            (StageKind::Control, "action") => {
                if let Some(a) = payload::<PolicyAction>(&data) {
                    control.on_action(a, now)
                }
            }
            (StageKind::Control, _) => {
                let Some(imu) = payload::<ImuSample>(&data) else {
                    control.lost();
                    continue;
                };
                let cmd = control.on_imu(&imu, now);
                send(&mut node, "command", &cmd)?;
                control.emitted(&cmd);
                if control.done {
                    break;
                }
            }
            (StageKind::Sink, _) => {
                let Some(cmd) = payload::<JointCommand>(&data) else {
                    continue;
                };
                sink.on_command(&cmd, now);
                if sink.done {
                    break;
                }
            }
        }
    }
    sensor.results.set("missed_ticks", grid.missed);
    let results = match kind {
        StageKind::Sensor => &mut sensor.results,
        StageKind::Policy => &mut policy.as_mut().expect("policy stage").results,
        StageKind::Control => &mut control.results,
        StageKind::Sink => &mut sink.results,
    };
    results.warn(warnings);
    results.write()?;
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let arg = std::env::args().nth(1).unwrap_or_default();
    let kind: StageKind = arg.parse().map_err(|e: String| anyhow::anyhow!(e))?;
    run(kind, Window::from_env()?)
}
