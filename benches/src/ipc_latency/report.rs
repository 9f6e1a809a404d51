//! The machine description, the results table and the JSON file.

use super::transport::{PayloadKind, Transport};
use crate::contention;
use serde::{Deserialize, Serialize};

/// The machine the run happened on (the description every report and benchmark shares).
pub use rt::host::Machine;

/// What the kernel granted one process of a case.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Grant {
    /// Core the measured thread runs on, if pinning was granted.
    pub pinned_cpu: Option<usize>,
    /// SCHED_FIFO priority, if asked for and granted.
    pub fifo_priority: Option<u8>,
    /// Whether SCHED_FIFO was asked for this process in this case.
    pub fifo_requested: bool,
    /// `mlockall` granted.
    pub memory_locked: bool,
    /// What the OS refused.
    pub warnings: Vec<String>,
}

impl Grant {
    /// From the outcome of `rt::thread::RtSetup::apply`.
    pub fn from_outcome(out: &rt::thread::RtOutcome, fifo_requested: bool) -> Grant {
        Grant {
            pinned_cpu: out.pinned_cpu,
            fifo_priority: out.fifo_priority,
            fifo_requested,
            memory_locked: out.memory_locked,
            warnings: out.warnings.clone(),
        }
    }

    fn short(&self) -> String {
        let cpu = self.pinned_cpu.map_or("-".to_string(), |c| c.to_string());
        let sched = match (self.fifo_requested, self.fifo_priority) {
            (_, Some(p)) => format!("FIFO{p}"),
            (true, None) => "OTHER(refused)".to_string(),
            (false, None) => "OTHER".to_string(),
        };
        format!("cpu{cpu} {sched}")
    }
}

/// What the sending process reports on its stdout (one JSON line).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PeerReport {
    /// Its real-time grant.
    pub grant: Grant,
    /// Messages sent (warm-up included).
    pub sent: u64,
    /// Sends that failed.
    pub send_errors: u64,
    /// Periods the send loop missed (it woke too late for a whole period).
    pub overruns: u64,
    /// With a spin window: measured sends whose early sleep woke after the deadline already,
    /// so nothing was spun (the window was shorter than that wake-up's latency).
    pub spin_late: u64,
    /// Duration of the send call (stamp, copy, send, notify) over the measured messages,
    /// median, ns: the sender's share of the latency.
    pub send_call_p50_ns: u64,
    /// The same, 99th percentile, ns.
    pub send_call_p99_ns: u64,
}

/// One case's result.
#[derive(Debug, Clone, Serialize)]
pub struct CaseResult {
    /// Transport.
    pub transport: Transport,
    /// Payload.
    pub payload: PayloadKind,
    /// Payload size, bytes.
    pub payload_bytes: usize,
    /// The sender's spin window before each deadline, µs (`None`: it only sleeps).
    pub sender_spin_us: Option<u32>,
    /// Measured samples expected.
    pub expected: u64,
    /// Measured samples received.
    pub count: u64,
    /// Measured samples that never arrived.
    pub lost: u64,
    /// Samples that arrived with a sequence number not above an earlier one.
    pub out_of_order: u64,
    /// Failed receives.
    pub receive_errors: u64,
    /// Latency percentiles, nanoseconds (0 when nothing arrived).
    pub min_ns: u64,
    /// Median.
    pub p50_ns: u64,
    /// 99th percentile.
    pub p99_ns: u64,
    /// 99.9th percentile.
    pub p999_ns: u64,
    /// Largest.
    pub max_ns: u64,
    /// Mean.
    pub mean_ns: f64,
    /// p99 of this case divided by p99 of iox2-poll for the same payload and sender mode.
    pub p99_vs_iox2_poll: Option<f64>,
    /// Receiving process (this one).
    pub receiver: Grant,
    /// Sending process.
    pub sender: PeerReport,
    /// Why the case did not complete, if it did not.
    pub error: Option<String>,
    /// How contended the machine was while this case ran (receiver, sender and everything
    /// between them are the measured work); `None` when `/proc` could not be read.
    pub contention: Option<rt::host::Contention>,
}

impl CaseResult {
    /// A result from a finished receive loop.
    pub fn from_histogram(
        transport: Transport,
        payload: PayloadKind,
        expected: u64,
        h: &hdrhistogram::Histogram<u64>,
    ) -> CaseResult {
        let empty = h.is_empty();
        let q = |p: f64| if empty { 0 } else { h.value_at_quantile(p) };
        CaseResult {
            transport,
            payload,
            payload_bytes: payload.bytes(),
            sender_spin_us: None,
            expected,
            count: h.len(),
            lost: expected.saturating_sub(h.len()),
            out_of_order: 0,
            receive_errors: 0,
            min_ns: if empty { 0 } else { h.min() },
            p50_ns: q(0.50),
            p99_ns: q(0.99),
            p999_ns: q(0.999),
            max_ns: if empty { 0 } else { h.max() },
            mean_ns: if empty { 0.0 } else { h.mean() },
            p99_vs_iox2_poll: None,
            receiver: Grant::default(),
            sender: PeerReport::default(),
            error: None,
            contention: None,
        }
    }

    /// A case that could not run.
    pub fn failed(
        transport: Transport,
        payload: PayloadKind,
        expected: u64,
        error: String,
    ) -> Self {
        let mut r =
            CaseResult::from_histogram(transport, payload, expected, &rt::latency::new_histogram());
        r.error = Some(error);
        r
    }
}

/// A case's name in tables: the transport, plus `+spinN` when the sender spun N µs.
pub fn case_name(transport: Transport, sender_spin_us: Option<u32>) -> String {
    match sender_spin_us {
        None => transport.name().to_string(),
        Some(us) => format!("{}+spin{us}", transport.name()),
    }
}

/// Fills `p99_vs_iox2_poll` of every case from the iox2-poll case of the same payload and
/// the same sender mode (a spinning sender is never compared with a sleeping one).
pub fn fill_ratios(results: &mut [CaseResult]) {
    let base: Vec<(PayloadKind, Option<u32>, u64)> = results
        .iter()
        .filter(|r| r.transport == Transport::Iox2Poll && r.count > 0 && r.p99_ns > 0)
        .map(|r| (r.payload, r.sender_spin_us, r.p99_ns))
        .collect();
    for r in results.iter_mut() {
        r.p99_vs_iox2_poll = base
            .iter()
            .find(|(p, spin, _)| *p == r.payload && *spin == r.sender_spin_us)
            .filter(|_| r.count > 0)
            .map(|(_, _, b)| r.p99_ns as f64 / *b as f64);
    }
}

/// Settings of the run, for the JSON file.
#[derive(Debug, Clone, Serialize)]
pub struct Settings {
    /// Measured samples per case.
    pub count: u64,
    /// Warm-up samples per case (sent, not measured).
    pub warmup: u64,
    /// Send rate, Hz.
    pub rate_hz: f64,
    /// Core of the sending process.
    pub cpu_pub: Option<usize>,
    /// Core of the receiving thread.
    pub cpu_sub: Option<usize>,
    /// SCHED_FIFO priority asked for.
    pub priority: Option<u8>,
    /// Whether the spinning receiver was allowed SCHED_FIFO too.
    pub fifo_poll: bool,
    /// Whether `mlockall` was asked for.
    pub mlock: bool,
    /// The sender's spin window of the `+spin` cases, µs (`None`: none were run).
    pub spin_us: Option<u32>,
    /// The command line.
    pub command: String,
}

/// The JSON file.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Machine.
    pub machine: Machine,
    /// Settings.
    pub settings: Settings,
    /// One entry per case, in run order.
    pub cases: Vec<CaseResult>,
}

fn us(ns: u64) -> String {
    format!("{:.2}", ns as f64 / 1000.0)
}

/// The results as an aligned text table.
pub fn table(results: &[CaseResult]) -> String {
    let header = [
        "case",
        "payload",
        "count",
        "lost",
        "p50_us",
        "p99_us",
        "p99.9_us",
        "max_us",
        "p99/poll",
        "send_p50/p99_us",
        "sender",
        "receiver",
        contention::HEADERS[0],
        contention::HEADERS[1],
        contention::HEADERS[2],
    ];
    let rows: Vec<[String; 15]> = results
        .iter()
        .map(|r| {
            let [steal, outside, verdict] = contention::cells(r.contention.as_ref());
            [
                case_name(r.transport, r.sender_spin_us),
                format!("{}({}B)", r.payload.name(), r.payload_bytes),
                r.count.to_string(),
                r.lost.to_string(),
                us(r.p50_ns),
                us(r.p99_ns),
                us(r.p999_ns),
                us(r.max_ns),
                r.p99_vs_iox2_poll
                    .map_or("-".to_string(), |x| format!("{x:.1}x")),
                format!(
                    "{}/{}",
                    us(r.sender.send_call_p50_ns),
                    us(r.sender.send_call_p99_ns)
                ),
                r.sender.grant.short(),
                r.receiver.short(),
                steal,
                outside,
                verdict,
            ]
        })
        .collect();
    let mut widths = header.map(str::len);
    for row in &rows {
        for (w, c) in widths.iter_mut().zip(row) {
            *w = (*w).max(c.len());
        }
    }
    let mut out = String::new();
    let line = |cells: &[&str], out: &mut String| {
        for (i, (c, w)) in cells.iter().zip(widths).enumerate() {
            // Text columns left-aligned, numbers right-aligned.
            if !(2..10).contains(&i) && !(12..14).contains(&i) {
                out.push_str(&format!("{c:<w$}"));
            } else {
                out.push_str(&format!("{c:>w$}"));
            }
            out.push_str(if i + 1 < cells.len() { "  " } else { "\n" });
        }
    };
    line(&header, &mut out);
    for row in &rows {
        let cells: Vec<&str> = row.iter().map(String::as_str).collect();
        line(&cells, &mut out);
    }
    for r in results {
        if let Some(e) = &r.error {
            out.push_str(&format!(
                "  {} {}: FAILED: {e}\n",
                case_name(r.transport, r.sender_spin_us),
                r.payload.name()
            ));
        }
    }
    out
}

/// The goal, judged on this run for each sender mode that ran: iox2-poll p99 <= 5 µs
/// for the joint state, and a p99 at least 10x lower than the Unix socket's with the same
/// sender mode.
pub fn goal_lines(results: &[CaseResult]) -> Vec<String> {
    let mut modes: Vec<Option<u32>> = Vec::new();
    for r in results {
        if !modes.contains(&r.sender_spin_us) {
            modes.push(r.sender_spin_us);
        }
    }
    let mut lines = Vec::new();
    for mode in modes {
        let find = |t: Transport| {
            results.iter().find(|r| {
                r.transport == t
                    && r.sender_spin_us == mode
                    && r.payload == PayloadKind::JointState
                    && r.count > 0
            })
        };
        let sender = match mode {
            None => "sender sleeps".to_string(),
            Some(us) => format!("sender spins {us} us"),
        };
        if let Some(poll) = find(Transport::Iox2Poll) {
            let p99_us = poll.p99_ns as f64 / 1000.0;
            lines.push(format!(
                "goal ({sender}): iox2-poll joint_state p99 <= 5 us: {p99_us:.2} us -> {}",
                if poll.p99_ns <= 5_000 {
                    "MET"
                } else {
                    "NOT MET"
                }
            ));
            if let Some(uds) = find(Transport::Uds) {
                let ratio = uds.p99_ns as f64 / poll.p99_ns.max(1) as f64;
                lines.push(format!(
                    "goal ({sender}): uds p99 / iox2-poll p99 >= 10 for joint_state: \
                     {ratio:.1}x -> {}",
                    if ratio >= 10.0 { "MET" } else { "NOT MET" }
                ));
            }
        }
    }
    lines
}

#[cfg(test)]
mod tests {
    use super::*;

    fn case(t: Transport, p: PayloadKind, values_ns: &[u64]) -> CaseResult {
        let mut h = rt::latency::new_histogram();
        for v in values_ns {
            rt::latency::record_clamped(&mut h, *v);
        }
        CaseResult::from_histogram(t, p, values_ns.len() as u64, &h)
    }

    #[test]
    fn ratios_compare_against_the_polled_case_of_the_same_payload() {
        let mut rs = vec![
            case(Transport::Iox2Poll, PayloadKind::JointState, &[2_000; 100]),
            case(Transport::Uds, PayloadKind::JointState, &[30_000; 100]),
            case(Transport::Uds, PayloadKind::Blob4k, &[40_000; 100]),
        ];
        fill_ratios(&mut rs);
        let r0 = rs[0].p99_vs_iox2_poll.unwrap();
        let r1 = rs[1].p99_vs_iox2_poll.unwrap();
        assert!((r0 - 1.0).abs() < 1e-9);
        assert!((r1 - 15.0).abs() < 0.05, "{r1}");
        assert_eq!(
            rs[2].p99_vs_iox2_poll, None,
            "no polled 4 KiB case to compare with"
        );
        let goals = goal_lines(&rs);
        assert!(
            goals[0].ends_with("MET") && !goals[0].contains("NOT"),
            "{goals:?}"
        );
        assert!(goals[1].contains("15.0x -> MET"), "{goals:?}");
        let t = table(&rs);
        assert!(
            t.contains("15.0x") && t.contains("joint_state(192B)"),
            "{t}"
        );
    }

    #[test]
    fn a_slow_polled_case_is_reported_as_not_met() {
        let rs = vec![
            case(Transport::Iox2Poll, PayloadKind::JointState, &[9_000; 100]),
            case(Transport::Uds, PayloadKind::JointState, &[30_000; 100]),
        ];
        let goals = goal_lines(&rs);
        assert!(goals[0].contains("NOT MET"), "{goals:?}");
        assert!(goals[1].contains("NOT MET"), "{goals:?}");
    }

    #[test]
    fn spinning_cases_are_compared_only_with_spinning_cases() {
        let spin = |mut r: CaseResult| {
            r.sender_spin_us = Some(50);
            r
        };
        let mut rs = vec![
            case(Transport::Iox2Poll, PayloadKind::JointState, &[10_000; 100]),
            spin(case(
                Transport::Iox2Poll,
                PayloadKind::JointState,
                &[2_000; 100],
            )),
            case(Transport::Uds, PayloadKind::JointState, &[50_000; 100]),
            spin(case(
                Transport::Uds,
                PayloadKind::JointState,
                &[30_000; 100],
            )),
        ];
        fill_ratios(&mut rs);
        assert!((rs[2].p99_vs_iox2_poll.unwrap() - 5.0).abs() < 0.05);
        assert!((rs[3].p99_vs_iox2_poll.unwrap() - 15.0).abs() < 0.05);
        let goals = goal_lines(&rs);
        assert_eq!(goals.len(), 4, "{goals:?}");
        assert!(
            goals[0].contains("sender sleeps") && goals[0].contains("NOT MET"),
            "{goals:?}"
        );
        assert!(goals[1].contains("5.0x -> NOT MET"), "{goals:?}");
        assert!(
            goals[2].contains("sender spins 50 us") && !goals[2].contains("NOT"),
            "{goals:?}"
        );
        assert!(goals[3].contains("15.0x -> MET"), "{goals:?}");
        let t = table(&rs);
        assert!(
            t.contains("iox2-poll+spin50") && t.contains("uds+spin50"),
            "{t}"
        );
    }

    #[test]
    fn each_row_shows_its_own_contention() {
        let mut rs = vec![
            case(Transport::Iox2Poll, PayloadKind::JointState, &[2_000; 100]),
            case(Transport::Uds, PayloadKind::JointState, &[30_000; 100]),
        ];
        let busy = rt::host::CpuTimes {
            user: 300,
            idle: 670,
            steal: 30,
            ..Default::default()
        };
        rs[1].contention = Some(rt::host::Contention::between(
            &rt::host::CpuTimes::default(),
            &busy,
            100,
            1.0,
        ));
        let t = table(&rs);
        let lines: Vec<&str> = t.lines().collect();
        assert!(
            lines[0].contains("steal%") && lines[0].contains("outside%"),
            "{t}"
        );
        assert!(lines[1].trim_end().ends_with("unknown"), "{t}");
        assert!(lines[2].trim_end().ends_with("CONTENDED"), "{t}");
        assert!(lines[2].contains(" 20.0 "), "{t}");
    }

    #[test]
    fn lost_samples_are_the_shortfall_from_expected() {
        let mut h = rt::latency::new_histogram();
        rt::latency::record_clamped(&mut h, 1_000);
        let r = CaseResult::from_histogram(Transport::Udp, PayloadKind::Blob4k, 3, &h);
        assert_eq!((r.count, r.lost), (1, 2));
    }
}
