//! `apf log check FILE`: reads an MCAP file linearly, independent of its summary, and says
//! what is in it (channels, counts, time range, drops from `/apf/logger_stats`) and whether it
//! is complete (finished with summary and footer) or ends in a truncated tail (a killed
//! logger: readable up to its last complete chunk).

use crate::topics::STATS_TOPIC;
use anyhow::Context as _;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One channel.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ChannelReport {
    /// Topic.
    pub topic: String,
    /// Schema name.
    pub schema: String,
    /// Message encoding.
    pub encoding: String,
    /// Messages read.
    pub count: u64,
    /// First log time, ns.
    pub first_ns: u64,
    /// Last log time, ns.
    pub last_ns: u64,
}

/// What a file holds.
#[derive(Debug, Clone, Serialize)]
pub struct CheckReport {
    /// The file.
    pub file: PathBuf,
    /// Its size.
    pub bytes: u64,
    /// Finished cleanly: summary and footer present, every record readable, and the summary's
    /// message count equals what was read.
    pub complete: bool,
    /// Why reading stopped early (a truncated tail), if it did.
    pub truncated: Option<String>,
    /// Message count in the summary's statistics (absent when the file was not finished).
    pub summary_messages: Option<u64>,
    /// Messages read (every channel, stats included).
    pub messages: u64,
    /// Per channel, by topic.
    pub channels: Vec<ChannelReport>,
    /// First log time over every channel, ns.
    pub start_ns: Option<u64>,
    /// Last log time, ns.
    pub end_ns: Option<u64>,
    /// Drops (gaps + queue drops) in the last `/apf/logger_stats` record, if any.
    pub drops: Option<u64>,
    /// The last `/apf/logger_stats` record.
    pub last_stats: Option<serde_json::Value>,
    /// Messages whose payload is not valid JSON (0 for files this logger wrote).
    pub undecodable: u64,
}

impl CheckReport {
    /// Duration covered, seconds.
    pub fn duration_s(&self) -> f64 {
        match (self.start_ns, self.end_ns) {
            (Some(a), Some(b)) => (b - a) as f64 / 1e9,
            _ => 0.0,
        }
    }

    /// Count of one topic (0 when absent).
    pub fn count(&self, topic: &str) -> u64 {
        self.channels
            .iter()
            .find(|c| c.topic == topic)
            .map_or(0, |c| c.count)
    }
}

/// Reads and checks `path`.
pub fn check(path: &Path) -> anyhow::Result<CheckReport> {
    let buf = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    check_bytes(path, &buf)
}

/// Like [`check`] on bytes already read.
pub fn check_bytes(path: &Path, buf: &[u8]) -> anyhow::Result<CheckReport> {
    let summary = mcap::Summary::read(buf).ok().flatten();
    let stream =
        mcap::MessageStream::new_with_options(buf, mcap::read::Options::IgnoreEndMagic.into())
            .with_context(|| format!("{} is not an MCAP file", path.display()))?;
    let mut channels: BTreeMap<u16, ChannelReport> = BTreeMap::new();
    let mut truncated = None;
    let mut messages = 0u64;
    let mut last_stats = None;
    let mut undecodable = 0u64;
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                truncated = Some(format!("reading stopped after {messages} messages: {e}"));
                break;
            }
        };
        messages += 1;
        let c = channels
            .entry(m.channel.id)
            .or_insert_with(|| ChannelReport {
                topic: m.channel.topic.clone(),
                schema: m
                    .channel
                    .schema
                    .as_ref()
                    .map_or(String::new(), |s| s.name.clone()),
                encoding: m.channel.message_encoding.clone(),
                count: 0,
                first_ns: m.log_time,
                last_ns: m.log_time,
            });
        c.count += 1;
        c.first_ns = c.first_ns.min(m.log_time);
        c.last_ns = c.last_ns.max(m.log_time);
        if m.channel.message_encoding == "json" {
            match serde_json::from_slice::<serde_json::Value>(&m.data) {
                Ok(v) if m.channel.topic == STATS_TOPIC => last_stats = Some(v),
                Ok(_) => {}
                Err(_) => undecodable += 1,
            }
        }
    }
    if truncated.is_none() && summary.is_none() {
        truncated = Some(format!(
            "no summary or footer after {messages} messages: the logger did not finish this \
             file (killed?); it is readable up to its last complete chunk"
        ));
    }
    let summary_messages = summary
        .as_ref()
        .and_then(|s| s.stats.as_ref())
        .map(|s| s.message_count);
    let complete = truncated.is_none() && summary_messages == Some(messages);
    let channels: Vec<ChannelReport> = channels.into_values().collect();
    let start_ns = channels.iter().map(|c| c.first_ns).min();
    let end_ns = channels.iter().map(|c| c.last_ns).max();
    Ok(CheckReport {
        file: path.to_path_buf(),
        bytes: buf.len() as u64,
        complete,
        truncated,
        summary_messages,
        messages,
        channels,
        start_ns,
        end_ns,
        drops: last_stats
            .as_ref()
            .and_then(|s: &serde_json::Value| s["drops"].as_u64()),
        last_stats,
        undecodable,
    })
}

/// Prints a report for a person.
pub fn print(r: &CheckReport) {
    println!(
        "{}: {} bytes, {} messages over {:.3} s, {}",
        r.file.display(),
        r.bytes,
        r.messages,
        r.duration_s(),
        if r.complete {
            "complete (summary and footer present)".to_string()
        } else {
            format!(
                "INCOMPLETE: {}",
                r.truncated
                    .as_deref()
                    .unwrap_or("summary disagrees with the data")
            )
        }
    );
    if let Some(n) = r.summary_messages
        && n != r.messages
    {
        println!("  summary says {n} messages, {} were read", r.messages);
    }
    println!(
        "  {:<26} {:<22} {:>9} {:>9}",
        "channel", "schema", "messages", "rate Hz"
    );
    for c in &r.channels {
        let span = (c.last_ns - c.first_ns) as f64 / 1e9;
        let rate = if span > 0.0 && c.count > 1 {
            format!("{:.1}", (c.count - 1) as f64 / span)
        } else {
            "-".into()
        };
        println!(
            "  {:<26} {:<22} {:>9} {:>9}",
            c.topic, c.schema, c.count, rate
        );
    }
    match r.drops {
        Some(0) => println!("  drops: none"),
        Some(d) => println!("  drops: {d} (see {STATS_TOPIC} for per-topic counts)"),
        None => println!("  drops: unknown (no {STATS_TOPIC} record)"),
    }
    if r.undecodable > 0 {
        println!("  {} JSON messages could not be decoded", r.undecodable);
    }
}
