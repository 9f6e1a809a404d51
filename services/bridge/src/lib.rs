//! The telemetry bridge (`apf service bridge`, `apf-bridge`): an allow-list of bus topics,
//! each decimated to a rate, published on **Zenoh** as the JSON the MCAP logger writes, so a
//! laptop (or a lab of robots) can watch the set without touching its real-time path.
//!
//! - Key expressions: `apf/<robot>/<bus>/<topic>` (`apf/agile_pf/apf-sim/joint_state`), one
//!   JSON object per sample, encoding `application/json`, the logger's field names (`logger`'s
//!   `topics`: a plot path reads like the Rust code). The JSON schema of each topic answers a
//!   Zenoh `get` on `apf/<robot>/<bus>/<topic>/schema`; the bridge's own counters are put on
//!   `apf/<robot>/<bus>/bridge` once a second and answer a `get` there.
//! - Read-only: it subscribes to the bus and publishes nothing on it but its heartbeat.
//! - Never a queue without bound: the bus subscribers hold 512 samples each, the queue between
//!   them and the publisher is fixed, decimation keeps the newest sample of a topic, and Zenoh
//!   publishers drop under congestion (`CongestionControl::Drop`); every drop is counted.
//! - Loopback by default: it listens on `tcp/127.0.0.1:7447` with multicast scouting off. Other
//!   endpoints, TLS and user/password authentication come from `--listen`/`--connect` and a
//!   Zenoh config file (`--zenoh-config`, Zenoh's JSON5 format); an endpoint off loopback
//!   without TLS and authentication is refused, and the bridge writes a deny-by-default access
//!   control itself ([`access`]).
//!
//! What it must never do: forward a sample from a process outside the set (the run folder's
//! registry, as control checks it), publish on the bus anything but its heartbeat, block a real-time
//! loop (it runs at normal priority on a housekeeping core), or forward actions or joint
//! targets.

pub mod access;
pub mod commands;
mod counts;
mod forward;
mod foxglove_front;
pub mod ros2;
pub mod service;

/// The Zenoh the bridge speaks, for clients and tests (one version for both sides).
pub use zenoh;

pub use commands::{
    COMMAND_NAMES, COMMAND_WAIT, CommandCount, DEADMAN_MS, HOLD_KEY, Identity, command_name,
    parse_remote_commands,
};
pub use counts::{BridgeInfo, BridgeSummary, TopicCount, key_expr};
pub use ros2::{
    CDR_LE_HEADER, EncodeError, RosType, WallClock, apf_msgs, encode, ros_type, std_types,
};
pub use service::{Args, Checked, TopicRate, check_args, default_topics, main_from_args, run};
