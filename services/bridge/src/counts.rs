//! What the bridge names and counts: its key expressions and the summary of a run, shared by
//! the process's set-up (`service`) and its forward (`forward`).

use crate::commands::CommandCount;
use std::collections::BTreeMap;

/// `apf/<robot>/<bus>/<topic>`.
pub fn key_expr(robot: &str, bus: &str, topic: &str) -> String {
    format!("apf/{robot}/{bus}/{topic}")
}

/// Per topic: what the bridge did with its samples.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct TopicCount {
    /// Put on Zenoh.
    pub published: u64,
    /// Replaced by a newer sample before their turn (decimation).
    pub decimated: u64,
    /// Refused by Zenoh (a put that failed).
    pub failed: u64,
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct BridgeSummary {
    /// Per allow-listed topic.
    pub topics: BTreeMap<String, TopicCount>,
    /// Samples lost before the bridge read them (sequence gaps) or for lack of queue room.
    pub bus_drops: u64,
    /// JSON bytes put on Zenoh.
    pub bytes: u64,
    /// CDR bytes put on Zenoh for ROS 2 (`--ros2`).
    pub ros2_bytes: u64,
    /// Remote command requests.
    pub commands: CommandCount,
}

/// What a `get` on `apf/<robot>/<bus>/bridge` answers (and the bridge puts there each
/// second): who it is and what it did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BridgeInfo<'a> {
    /// `--robot`.
    pub robot: &'a str,
    /// The bus root.
    pub bus: &'a str,
    /// Seconds since the bridge started.
    pub uptime_s: f64,
    /// The allow-listed topics and their rates (`null`: every sample).
    pub rates: BTreeMap<&'static str, Option<f64>>,
    /// The remote commands it forwards (empty: read-only).
    pub remote_commands: Vec<&'static str>,
    /// Its counters.
    #[serde(flatten)]
    pub summary: BridgeSummary,
}
