//! The peer loop as a copper-rs graph split into two processes over copper's own iceoryx2
//! bridge (`cu-iceoryx2-bridge`): `peers-copper-mp front` runs the sensor and the policy
//! (`front.ron`, copper's 500 Hz loop, pinned as the sensor: core 0, `SCHED_FIFO` 60), and
//! `peers-copper-mp back` runs control and the sink (`back.ron`, a 10 kHz loop that polls the
//! bridge, pinned as control: core 1, `SCHED_FIFO` 80). The tasks are the one-process graph's
//! (`peers_copper::tasks`); only the graph and the transport differ.
//!
//! Two processes, not four: a copper process runs all its tasks in order on one loop thread,
//! and each process that receives must poll the bridge on a loop of its own. One process per
//! stage would add two more polling loops (policy and sink) and two more hops, each waiting for
//! its poll; the split in two puts the process boundary where the other rows have their
//! cross-core hop (sensor → control, policy → control), with control alone on core 1.
//!
//! Per hop the bridge encodes the whole `CuMsg` (payload and copper's metadata) with bincode
//! into a new buffer, copies it into a loaned iceoryx2 slice and sends it; the receiver takes
//! one sample per channel per CopperList and decodes it back. Each process writes its own
//! unified log (`copper-front.copper`, `copper-back.copper` in the results folder).
//!
//! `$PEERS_COPPER_MP_POLL_HZ` sets the back loop's rate (its poll of the bridge) for a run, to
//! see what the poll costs and buys; the service names take `$PEERS_TAG` as the other rows'.

use cu29::config::{BridgeChannelConfigRepresentation, CuConfig};
use peers_common::{StageKind, rtprio};
use peers_copper::tasks;

/// The bridge's channels: the same set names both directions, the graphs pick Tx or Rx; each
/// channel's route (its iceoryx2 service) is set at start-up (`runtime_config`).
mod bridges {
    use cu_iceoryx2_bridge::Iceoryx2Bridge;
    use cu29::prelude::*;
    use peers_copper::tasks::{Action, Imu};

    tx_channels! {
        pub struct TxChannels : TxId {
            imu => Imu,
            action => Action,
        }
    }

    rx_channels! {
        pub struct RxChannels : RxId {
            imu => Imu,
            action => Action,
        }
    }

    /// Copper's iceoryx2 bridge over these channels.
    pub type Iox = Iceoryx2Bridge<TxChannels, RxChannels>;
}

/// `$PEERS_TAG`, which keeps parallel runs apart (as the other rows' service names).
const TAG_ENV: &str = "PEERS_TAG";
/// The back loop's rate in Hz (its bridge poll), when not the graph's 10 kHz.
const POLL_HZ_ENV: &str = "PEERS_COPPER_MP_POLL_HZ";

/// The graph `ron` (the text of `file`, compiled in) as the process runs it: every bridge
/// channel's route `<tag>-copper-mp/<channel>`, and the loop's rate from `rate_env` when set.
fn runtime_config(ron: &str, file: &str, rate_env: Option<&str>) -> anyhow::Result<CuConfig> {
    let mut config = cu29::config::read_configuration_str(ron.to_string(), None)
        .map_err(|e| anyhow::anyhow!("{file}: {e}"))?;
    let tag = std::env::var(TAG_ENV).unwrap_or_else(|_| "peers".into());
    for bridge in &mut config.bridges {
        for channel in &mut bridge.channels {
            let (BridgeChannelConfigRepresentation::Rx { id, route, .. }
            | BridgeChannelConfigRepresentation::Tx { id, route, .. }) = channel;
            *route = Some(format!("{tag}-copper-mp/{id}"));
        }
    }
    if let Some(name) = rate_env
        && let Ok(text) = std::env::var(name)
    {
        let hz: u64 = text
            .parse()
            .ok()
            .filter(|hz| (1..=1_000_000).contains(hz))
            .ok_or_else(|| anyhow::anyhow!("{name}='{text}' is not a rate in Hz (1-1000000)"))?;
        let runtime = config
            .runtime
            .as_mut()
            .ok_or_else(|| anyhow::anyhow!("{file}: no runtime section to set {name} in"))?;
        runtime.rate_target_hz = Some(hz);
    }
    Ok(config)
}

/// Builds one process's application with its configuration and unified log and runs it until
/// a task stops it.
macro_rules! run_app {
    ($app:ty, $file:literal, $rate_env:expr, $log:expr) => {{
        let config = crate::runtime_config(include_str!(concat!("../", $file)), $file, $rate_env)?;
        let logger = unified_logger($log)?;
        let app = <$app>::builder()
            .with_config(config)
            .with_logger::<memmap::MmapSectionStorage, UnifiedLoggerWrite>(logger.clone())
            .build()
            .map_err(|e| anyhow::anyhow!("copper: cannot build the task graph: {e}"))?;
        app.run_until_shutdown()
            .map_err(|e| anyhow::anyhow!("copper: the loop failed: {}", e.error))?;
        drop(logger);
        Ok(())
    }};
}

// `#[copper_runtime]` takes a plain struct (no visibility, no doc): each application in a
// module of its own, with the function that runs it.
mod front {
    use cu29::prelude::*;
    use peers_copper::unified_logger;

    #[copper_runtime(config = "front.ron")]
    struct Front {}

    /// Sensor and policy.
    pub fn run() -> anyhow::Result<()> {
        run_app!(Front, "front.ron", None, "copper-front.copper")
    }
}

mod back {
    use cu29::prelude::*;
    use peers_copper::unified_logger;

    #[copper_runtime(config = "back.ron")]
    struct Back {}

    /// Control and sink.
    pub fn run() -> anyhow::Result<()> {
        run_app!(
            Back,
            "back.ron",
            Some(crate::POLL_HZ_ENV),
            "copper-back.copper"
        )
    }
}

fn main() -> anyhow::Result<()> {
    let role = std::env::args().nth(1).unwrap_or_default();
    match role.as_str() {
        "front" => {
            tasks::set_warnings(rtprio::apply(StageKind::Sensor.settings()));
            front::run()
        }
        "back" => {
            tasks::set_warnings(rtprio::apply(StageKind::Control.settings()));
            back::run()
        }
        _ => anyhow::bail!("usage: peers-copper-mp front|back (not '{role}')"),
    }
}
