//! Helpers the `apf` end-to-end tests share: what a failed run's logs said, and the safety
//! states of a run report. Each test binary uses some of them.
#![allow(dead_code)]

use serde_json::Value;
use std::path::Path;

/// The last 15 lines of every process log of the run in `run_dir`, for a failure message.
pub fn logs_of(run_dir: &Path) -> String {
    let mut out = String::new();
    if let Ok(rd) = std::fs::read_dir(run_dir.join("logs")) {
        for e in rd.flatten() {
            let text = std::fs::read_to_string(e.path()).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(15).collect();
            out.push_str(&format!("--- {}\n", e.path().display()));
            for l in tail.into_iter().rev() {
                out.push_str(l);
                out.push('\n');
            }
        }
    }
    out
}

/// The safety states a run report lists, in order.
pub fn state_names(r: &Value) -> Vec<&str> {
    r["states"]
        .as_array()
        .map(|a| a.iter().filter_map(|s| s["state"].as_str()).collect())
        .unwrap_or_default()
}
