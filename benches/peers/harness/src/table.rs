//! The markdown table of every row under a results folder.

use crate::launch::Row;
use peers_common::record::Summary;
use std::fmt::Write;
use std::path::Path;

const ORDER: [&str; 5] = ["ours", "bare", "dora", "copper", "copper-mp"];

fn us(ns: u64) -> String {
    let v = ns as f64 / 1000.0;
    if v >= 100.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.1}")
    }
}

fn hist(row: &Row, stage: &str, name: &str) -> Option<Summary> {
    row.stages
        .get(stage)?
        .hists
        .get(name)
        .copied()
        .filter(|s| s.count > 0)
}

fn counter(row: &Row, stage: &str, name: &str) -> u64 {
    row.stages
        .get(stage)
        .and_then(|f| f.counters.get(name).copied())
        .unwrap_or(0)
}

fn quad(s: Option<Summary>) -> String {
    s.map_or("–".into(), |s| {
        format!(
            "{} / {} / {} / {}",
            us(s.p50),
            us(s.p99),
            us(s.p999),
            us(s.max)
        )
    })
}

fn p99max(s: Option<Summary>) -> String {
    s.map_or("–".into(), |s| format!("{} / {}", us(s.p99), us(s.max)))
}

fn p99(s: Option<Summary>) -> String {
    s.map_or("–".into(), |s| us(s.p99))
}

fn procs(row: &Row) -> String {
    let mut v: Vec<_> = row.procs.iter().filter(|p| p.rss_kib > 0).collect();
    v.sort_by(|a, b| a.name.cmp(&b.name));
    v.iter()
        .map(|p| {
            format!(
                "{} {:.1} % {:.1} MiB",
                p.name,
                p.cpu_pct,
                p.rss_kib as f64 / 1024.0
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}

fn line(row: &Row) -> String {
    if let Some(e) = &row.error
        && row.stages.is_empty()
    {
        return format!(
            "| {} | {} | not run: {} |||||||||\n",
            row.name,
            row.load,
            e.replace('\n', " ").replace('|', "/")
        );
    }
    let hops = format!(
        "{} / {} / {} / {}",
        p99(hist(row, "control", "sensor_to_control")),
        p99(hist(row, "policy", "sensor_to_policy")),
        p99(hist(row, "control", "policy_to_control")),
        p99(hist(row, "sink", "control_to_sink")),
    );
    let missed = format!(
        "{} / {} / {}",
        counter(row, "sensor", "missed_ticks"),
        counter(row, "control", "missed_samples"),
        counter(row, "sink", "missed_commands"),
    );
    let startup = counter(row, "sink", "startup_ns") as f64 / 1e6;
    let note = row
        .error
        .as_deref()
        .map_or(String::new(), |e| format!(" ({e})"));
    format!(
        "| {} | {} | {} | {} | {} | {} | {} | {} | {:.0} | {:.2} | {}{} |\n",
        row.name,
        row.load,
        quad(hist(row, "control", "end_to_end")),
        p99(hist(row, "sink", "end_to_end_at_sink")),
        p99max(hist(row, "control", "output_jitter")),
        p99max(hist(row, "sensor", "wake_lateness")),
        hops,
        missed,
        startup,
        row.steal_pct,
        procs(row),
        note,
    )
}

/// The table of `dir/<load>/<impl>/row.json`, quiet rows first.
pub fn render(dir: &Path) -> anyhow::Result<String> {
    let mut out = String::new();
    out.push_str("| impl | load | end-to-end sensor stamp → control output p50 / p99 / p99.9 / max (µs) | e2e at sink p99 | 500 Hz output jitter p99 / max | sensor wake lateness p99 / max | hop p99: sensor→control / sensor→policy / policy→control / control→sink | missed: sensor ticks / control samples / sink commands | start-up (ms) | steal % | per process: CPU % of a core, peak RSS |\n");
    out.push_str("|---|---|---|---|---|---|---|---|---|---|---|\n");
    for load in ["quiet", "hog"] {
        for name in ORDER {
            let path = dir.join(load).join(name).join("row.json");
            let Ok(text) = std::fs::read_to_string(&path) else {
                continue;
            };
            let row: Row = serde_json::from_str(&text)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            let _ = write!(out, "{}", line(&row));
        }
    }
    Ok(out)
}
