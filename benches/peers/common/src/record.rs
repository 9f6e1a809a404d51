//! Each stage's figures: hdrhistograms of nanoseconds and counters, written at the end as one
//! JSON file (`$PEERS_OUT/<stage>.json`) that the harness reads.

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Percentiles of one histogram, ns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Values recorded.
    pub count: u64,
    /// Median.
    pub p50: u64,
    /// 99th percentile.
    pub p99: u64,
    /// 99.9th percentile.
    pub p999: u64,
    /// Largest.
    pub max: u64,
}

/// A stage's result file.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StageFile {
    /// Stage name.
    pub stage: String,
    /// Histograms by name.
    pub hists: BTreeMap<String, Summary>,
    /// Counters by name.
    pub counters: BTreeMap<String, u64>,
    /// What pinning or priority the OS refused.
    pub warnings: Vec<String>,
}

/// Collects a stage's figures; recording does not allocate (histograms are made up front).
pub struct Results {
    stage: &'static str,
    hists: Vec<(&'static str, Histogram<u64>)>,
    counters: Vec<(&'static str, u64)>,
    warnings: Vec<String>,
}

impl Results {
    /// Results of `stage` with the named histograms (1 ns .. 100 s, 3 significant digits).
    pub fn new(stage: &'static str, hists: &[&'static str]) -> Results {
        Results {
            stage,
            hists: hists
                .iter()
                .map(|n| {
                    let h = Histogram::new_with_bounds(1, 100_000_000_000, 3)
                        .expect("valid histogram bounds");
                    (*n, h)
                })
                .collect(),
            counters: Vec::new(),
            warnings: Vec::new(),
        }
    }

    /// Records `ns` in histogram `name` (made in [`Results::new`]).
    pub fn record(&mut self, name: &'static str, ns: u64) {
        if let Some((_, h)) = self.hists.iter_mut().find(|(n, _)| *n == name) {
            h.saturating_record(ns.max(1));
        }
    }

    /// Adds `by` to counter `name`.
    pub fn count(&mut self, name: &'static str, by: u64) {
        match self.counters.iter_mut().find(|(n, _)| *n == name) {
            Some((_, v)) => *v += by,
            None => self.counters.push((name, by)),
        }
    }

    /// Sets counter `name`.
    pub fn set(&mut self, name: &'static str, value: u64) {
        match self.counters.iter_mut().find(|(n, _)| *n == name) {
            Some((_, v)) => *v = value,
            None => self.counters.push((name, value)),
        }
    }

    /// Notes what the OS refused.
    pub fn warn(&mut self, warnings: Vec<String>) {
        self.warnings.extend(warnings);
    }

    /// The file's contents.
    pub fn file(&self) -> StageFile {
        let summary = |h: &Histogram<u64>| Summary {
            count: h.len(),
            p50: h.value_at_quantile(0.5),
            p99: h.value_at_quantile(0.99),
            p999: h.value_at_quantile(0.999),
            max: h.max(),
        };
        StageFile {
            stage: self.stage.to_string(),
            hists: self
                .hists
                .iter()
                .map(|(n, h)| (n.to_string(), summary(h)))
                .collect(),
            counters: self
                .counters
                .iter()
                .map(|(n, v)| (n.to_string(), *v))
                .collect(),
            warnings: self.warnings.clone(),
        }
    }

    /// Writes `<$PEERS_OUT>/<stage>.json` (the current folder without `$PEERS_OUT`).
    pub fn write(&self) -> anyhow::Result<PathBuf> {
        let dir =
            std::env::var_os(crate::OUT_ENV).map_or_else(|| PathBuf::from("."), PathBuf::from);
        self.write_to(&dir)
    }

    /// Writes `<dir>/<stage>.json`.
    pub fn write_to(&self, dir: &Path) -> anyhow::Result<PathBuf> {
        let path = dir.join(format!("{}.json", self.stage));
        let text = serde_json::to_string_pretty(&self.file())?;
        std::fs::write(&path, text)
            .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))?;
        Ok(path)
    }
}
