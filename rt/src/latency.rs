//! Latency recording that never blocks the real-time thread.
//!
//! The real-time side holds a [`StageRecorder`] and calls [`StageRecorder::record`]: one push
//! into a pre-allocated wait-free single-producer ring ([`rtrb`]), no allocation, no lock, no
//! syscall. A non-real-time thread owns the [`LatencyAggregator`], drains the rings into HDR
//! histograms and turns them into [`LatencySnapshot`]s for the bus. If the ring is full (the
//! aggregator fell behind) the sample is dropped and counted, never waited for.

use hdrhistogram::Histogram;
use shm_types::{LatencySnapshot, fixed_str};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

/// Largest value a histogram tracks: 60 s. Larger values are clamped (and still counted).
pub const MAX_TRACKABLE_NS: u64 = 60_000_000_000;

/// A new histogram with the project's range and precision (1 ns .. 60 s, 3 significant digits).
pub fn new_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, MAX_TRACKABLE_NS, 3).expect("static histogram bounds are valid")
}

/// Records `value_ns` into `h`, clamping into the trackable range.
pub fn record_clamped(h: &mut Histogram<u64>, value_ns: u64) {
    let v = value_ns.clamp(1, MAX_TRACKABLE_NS);
    // Cannot fail: v is inside the histogram's bounds.
    let _ = h.record(v);
}

/// Real-time side of one stage: push samples, never block.
#[derive(Debug)]
pub struct StageRecorder {
    producer: rtrb::Producer<u64>,
    dropped: Arc<AtomicU64>,
}

impl StageRecorder {
    /// Records one latency sample. Wait-free; drops (and counts) if the ring is full.
    #[inline]
    pub fn record(&mut self, value_ns: u64) {
        if self.producer.push(value_ns).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

struct Stage {
    name: String,
    consumer: rtrb::Consumer<u64>,
    dropped: Arc<AtomicU64>,
    histogram: Histogram<u64>,
    interval_count: u64,
    last_snapshot_ns: u64,
}

/// Non-real-time side: owns one histogram per stage.
pub struct LatencyAggregator {
    stages: Vec<Stage>,
}

impl core::fmt::Debug for LatencyAggregator {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("LatencyAggregator")
            .field(
                "stages",
                &self.stages.iter().map(|s| &s.name).collect::<Vec<_>>(),
            )
            .finish()
    }
}

impl Default for LatencyAggregator {
    fn default() -> Self {
        Self::new()
    }
}

impl LatencyAggregator {
    /// No stages yet.
    pub fn new() -> LatencyAggregator {
        LatencyAggregator { stages: Vec::new() }
    }

    /// Adds a stage whose real-time side can buffer `capacity` samples between drains, and
    /// returns that side. Call at start-up, not on the real-time path.
    pub fn stage(&mut self, name: &str, capacity: usize) -> StageRecorder {
        let (producer, consumer) = rtrb::RingBuffer::new(capacity.max(1));
        let dropped = Arc::new(AtomicU64::new(0));
        self.stages.push(Stage {
            name: name.to_string(),
            consumer,
            dropped: dropped.clone(),
            histogram: new_histogram(),
            interval_count: 0,
            last_snapshot_ns: 0,
        });
        StageRecorder { producer, dropped }
    }

    /// Moves all pending samples into the histograms.
    pub fn drain(&mut self) {
        for s in &mut self.stages {
            while let Ok(v) = s.consumer.pop() {
                record_clamped(&mut s.histogram, v);
                s.interval_count += 1;
            }
        }
    }

    /// Stage names, in registration order.
    pub fn stage_names(&self) -> impl Iterator<Item = &str> {
        self.stages.iter().map(|s| s.name.as_str())
    }

    /// The histogram of a stage (after [`LatencyAggregator::drain`]).
    pub fn histogram(&self, name: &str) -> Option<&Histogram<u64>> {
        self.stages
            .iter()
            .find(|s| s.name == name)
            .map(|s| &s.histogram)
    }

    /// Samples dropped because a stage's ring was full.
    pub fn dropped(&self, name: &str) -> u64 {
        self.stages
            .iter()
            .find(|s| s.name == name)
            .map_or(0, |s| s.dropped.load(Ordering::Relaxed))
    }

    /// Drains, then snapshots every stage at `now_ns` (cumulative percentiles plus the count
    /// since the previous snapshot, for rates).
    pub fn snapshots(&mut self, now_ns: u64) -> Vec<LatencySnapshot> {
        self.drain();
        self.stages
            .iter_mut()
            .map(|s| {
                let mut snap = snapshot_of(&s.name, &s.histogram);
                snap.interval_count = s.interval_count;
                snap.interval_ns = if s.last_snapshot_ns == 0 {
                    0
                } else {
                    now_ns.saturating_sub(s.last_snapshot_ns)
                };
                s.interval_count = 0;
                s.last_snapshot_ns = now_ns;
                snap
            })
            .collect()
    }
}

/// Summarises a histogram as a bus message (header left for the publisher to stamp).
pub fn snapshot_of(stage: &str, h: &Histogram<u64>) -> LatencySnapshot {
    let empty = h.is_empty();
    let q = |p: f64| if empty { 0 } else { h.value_at_quantile(p) };
    LatencySnapshot {
        stage: fixed_str(stage),
        count: h.len(),
        min_ns: if empty { 0 } else { h.min() },
        p50_ns: q(0.50),
        p90_ns: q(0.90),
        p99_ns: q(0.99),
        p999_ns: q(0.999),
        max_ns: if empty { 0 } else { h.max() },
        mean_ns: if empty { 0 } else { h.mean() as u64 },
        ..Default::default()
    }
}

/// What a run report keeps of one stage's [`LatencySnapshot`] (inference's and `apf up`'s
/// reports), ns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct StageStats {
    /// Samples.
    pub count: u64,
    /// Minimum (reports before it was kept read 0).
    #[serde(default)]
    pub min_ns: u64,
    /// Median.
    pub p50_ns: u64,
    /// 99th percentile.
    pub p99_ns: u64,
    /// 99.9th percentile.
    pub p999_ns: u64,
    /// Maximum.
    pub max_ns: u64,
    /// Mean (reports before it was kept read 0).
    #[serde(default)]
    pub mean_ns: u64,
}

impl From<&LatencySnapshot> for StageStats {
    fn from(s: &LatencySnapshot) -> StageStats {
        StageStats {
            count: s.count,
            min_ns: s.min_ns,
            p50_ns: s.p50_ns,
            p99_ns: s.p99_ns,
            p999_ns: s.p999_ns,
            max_ns: s.max_ns,
            mean_ns: s.mean_ns,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_flow_from_the_recorder_into_percentiles() {
        let mut agg = LatencyAggregator::new();
        let mut rec = agg.stage("inference", 1024);
        for v in 1..=1000u64 {
            rec.record(v * 1_000);
        }
        let snaps = agg.snapshots(5);
        assert_eq!(snaps.len(), 1);
        let s = &snaps[0];
        assert_eq!(s.stage_name(), "inference");
        assert_eq!(s.count, 1000);
        assert_eq!(s.interval_count, 1000);
        // 3 significant digits: within 0.1 %.
        assert!((s.p50_ns as i64 - 500_000).abs() <= 500, "{}", s.p50_ns);
        assert!((s.p99_ns as i64 - 990_000).abs() <= 1_000, "{}", s.p99_ns);
        assert!((s.max_ns as i64 - 1_000_000).abs() <= 1_000, "{}", s.max_ns);
        assert_eq!(s.min_ns, 1_000);
        // The next snapshot's interval count restarts, the cumulative count does not.
        rec.record(7);
        let s = agg.snapshots(10)[0];
        assert_eq!(s.count, 1001);
        assert_eq!(s.interval_count, 1);
        assert_eq!(s.interval_ns, 5);
    }

    #[test]
    fn a_full_ring_drops_and_counts_instead_of_blocking() {
        let mut agg = LatencyAggregator::new();
        let mut rec = agg.stage("x", 4);
        for v in 0..10 {
            rec.record(v + 1);
        }
        assert_eq!(agg.dropped("x"), 6);
        agg.drain();
        assert_eq!(agg.histogram("x").map(|h| h.len()), Some(4));
    }

    #[test]
    fn out_of_range_values_are_clamped_not_lost() {
        let mut h = new_histogram();
        record_clamped(&mut h, 0);
        record_clamped(&mut h, u64::MAX);
        assert_eq!(h.len(), 2);
        assert!(h.max() >= MAX_TRACKABLE_NS);
    }

    #[test]
    fn an_empty_stage_snapshots_as_zeros() {
        let h = new_histogram();
        let s = snapshot_of("none", &h);
        assert_eq!((s.count, s.p99_ns, s.max_ns), (0, 0, 0));
    }
}
