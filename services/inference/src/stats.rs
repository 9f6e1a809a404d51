//! The statistics thread, a helper of the policy loop ([`rt::thread::spawn_helper`]: normal
//! scheduling, off the real-time cores): every 100 ms it publishes the latency snapshots, the
//! heartbeat and (every [`CONTRACT_EVERY_NS`]) the policy contract, and logs the loop's state
//! changes, so the loop thread never logs or touches a histogram.

use crate::protocol::{CONTRACT_EVERY_NS, heartbeat_state};
use crate::step::Shared;
use rt::latency::LatencyAggregator;
use shm_types::{
    Bus, Heartbeat, LatencySnapshot, PolicyContract, Publisher, PublisherId, fixed_str,
    monotonic_ns,
};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Starts the statistics thread as bus node `node` publishing as `id`; it runs until `stop`
/// is set, publishes once more, and returns the aggregator for the final gate.
pub(crate) fn spawn(
    agg: LatencyAggregator,
    node: String,
    id: PublisherId,
    contract: PolicyContract,
    shared: Arc<Shared>,
    stop: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<LatencyAggregator>> {
    rt::thread::spawn_helper("inference-stats", move || {
        run(agg, &node, id, contract, &shared, &stop)
    })
}

/// The thread's body: see [`spawn`].
fn run(
    agg: LatencyAggregator,
    node: &str,
    id: PublisherId,
    contract: PolicyContract,
    shared: &Shared,
    stop: &AtomicBool,
) -> LatencyAggregator {
    let started = monotonic_ns();
    let bus = match Bus::from_env(node) {
        Ok(b) => b,
        Err(e) => {
            tracing::error!("statistics thread: {e}; no latency snapshots or heartbeats");
            while !stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(100));
            }
            return agg;
        }
    };
    let mut stats = Stats::open(&bus, agg, node, id, contract, started);
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(100));
        stats.publish(shared);
    }
    stats.publish(shared);
    stats.agg
}

/// The statistics thread's ports and what it remembers between two rounds.
struct Stats<'a> {
    agg: LatencyAggregator,
    node: &'a str,
    contract: PolicyContract,
    started_ns: u64,
    lat_pub: Result<Publisher<LatencySnapshot>, shm_types::BusError>,
    hb_pub: Result<Publisher<Heartbeat>, shm_types::BusError>,
    contract_pub: Result<Publisher<PolicyContract>, shm_types::BusError>,
    last_state: u32,
    last_contract_ns: u64,
}

impl<'a> Stats<'a> {
    /// The publishers on `bus`; one that cannot be made is logged and left out.
    fn open(
        bus: &Bus,
        agg: LatencyAggregator,
        node: &'a str,
        id: PublisherId,
        contract: PolicyContract,
        started_ns: u64,
    ) -> Stats<'a> {
        let lat_pub = bus.latency().and_then(|s| s.publisher(id));
        let hb_pub = bus.heartbeat().and_then(|s| s.publisher(id));
        let contract_pub = bus.policy_contract().and_then(|s| s.publisher(id));
        if let Err(e) = lat_pub
            .as_ref()
            .and(hb_pub.as_ref())
            .and(contract_pub.as_ref())
        {
            tracing::error!("statistics thread: {e}");
        }
        Stats {
            agg,
            node,
            contract,
            started_ns,
            lat_pub,
            hb_pub,
            contract_pub,
            last_state: u32::MAX,
            last_contract_ns: 0,
        }
    }

    /// One round: the contract, the latency snapshots, the log of changes, the heartbeat.
    fn publish(&mut self, shared: &Shared) {
        let now = monotonic_ns();
        self.publish_contract(now);
        if let Ok(p) = self.lat_pub.as_mut() {
            for snap in self.agg.snapshots(now) {
                let _ = p.publish(snap, now);
            }
        }
        if shared.promoted.swap(false, Ordering::Relaxed) {
            tracing::info!(
                "promoted: control applies this policy's actions; they are no longer SHADOW"
            );
        }
        let state = shared.state.load(Ordering::Relaxed);
        self.log_state(state);
        if let Ok(p) = self.hb_pub.as_mut() {
            let hb = Heartbeat {
                process: fixed_str(self.node.trim_end_matches("-stats")),
                pid: std::process::id(),
                state,
                started_ns: self.started_ns,
                ..Default::default()
            };
            let _ = p.publish(hb, now);
        }
    }

    /// Kept by the topic for a control that starts later, and sent again every second.
    fn publish_contract(&mut self, now: u64) {
        let Ok(p) = self.contract_pub.as_mut() else {
            return;
        };
        if (self.last_contract_ns == 0
            || now.saturating_sub(self.last_contract_ns) >= CONTRACT_EVERY_NS)
            && p.publish(self.contract, now).is_ok()
        {
            self.last_contract_ns = now;
        } else {
            // A subscriber that came since gets the kept contract now, not at the next
            // publish (iceoryx2 hands history over when the publisher connects).
            let _ = p.connect();
        }
    }

    /// Logs the loop's state when it changed.
    fn log_state(&mut self, state: u32) {
        if state == self.last_state {
            return;
        }
        match state {
            heartbeat_state::RUNNING => {
                tracing::info!("fresh IMU and joint state: publishing actions")
            }
            heartbeat_state::STALE_INPUTS => {
                tracing::warn!("IMU or joint state went stale: not publishing actions")
            }
            _ => {}
        }
        self.last_state = state;
    }
}
