//! Runs the real `ipc_latency` binary (two processes per case) with tiny counts and checks that
//! every case ran and accounted for every measured sample: received, or counted lost. Loss is
//! only judged on a quiet machine (a polling receiver that shares its core with other work
//! can fall a buffer behind: that is a measurement of the machine, and the case says how
//! contended it was). Functional only: no timing is judged here.

use std::process::Command;

const COUNT: u64 = 200;

#[test]
fn every_case_receives_every_measured_sample() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("ipc_latency.json");
    let out = Command::new(env!("CARGO_BIN_EXE_ipc_latency"))
        .args([
            "--count",
            &COUNT.to_string(),
            "--warmup",
            "20",
            "--rate",
            "2000",
        ])
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");

    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["settings"]["count"], COUNT);
    assert!(report["machine"]["logical_cpus"].as_u64().unwrap() >= 1);
    let cases = report["cases"].as_array().unwrap();
    let mut seen = Vec::new();
    for c in cases {
        let name = format!("{} {}", c["transport"], c["payload"]);
        assert!(c["error"].is_null(), "{name}: {}", c["error"]);
        assert_accounted(c, COUNT, &name);
        assert_eq!(
            c["sender"]["sent"],
            COUNT + 20,
            "{name}: sender report missing or short"
        );
        assert_eq!(c["sender"]["send_errors"], 0, "{name}");
        // Latencies come from real stamps: positive and ordered.
        let p50 = c["p50_ns"].as_u64().unwrap();
        let p99 = c["p99_ns"].as_u64().unwrap();
        let max = c["max_ns"].as_u64().unwrap();
        assert!(
            0 < p50 && p50 <= p99 && p99 <= max,
            "{name}: {p50} {p99} {max}"
        );
        assert_contention(&c["contention"], &name);
        seen.push(name);
    }
    for t in ["iox2-poll", "iox2-event", "uds", "udp"] {
        for p in ["joint_state", "blob_4k"] {
            let want = format!("\"{t}\" \"{p}\"");
            assert!(seen.contains(&want), "case {want} missing from {seen:?}");
        }
    }
    assert_eq!(cases.len(), 8);
    // Every polled case is the reference of its payload's ratios.
    for c in cases.iter().filter(|c| c["transport"] == "iox2-poll") {
        assert_eq!(c["p99_vs_iox2_poll"], 1.0);
    }
    assert!(
        stdout.contains("p99.9_us") && stdout.contains("machine:"),
        "{stdout}"
    );
    assert!(
        stdout.contains("steal%") && stdout.contains("outside%"),
        "{stdout}"
    );
}

/// A case's contention figures are there and are shares (whether the machine was quiet is
/// not judged).
fn assert_contention(c: &serde_json::Value, name: &str) {
    for key in ["steal_pct", "outside_cpu_pct", "own_cpu_pct"] {
        let v = c[key].as_f64();
        assert!(
            v.is_some_and(|v| (0.0..=100.0).contains(&v)),
            "{name}: contention.{key} = {}",
            c[key]
        );
    }
    assert!(c["window_s"].as_f64().unwrap() > 0.0, "{name}: {c}");
    assert!(c["cores"].as_u64().unwrap() >= 1, "{name}: {c}");
    assert!(c["contended"].is_boolean(), "{name}: {c}");
}

#[test]
fn a_spinning_sender_runs_beside_the_sleeping_one() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("ipc_latency.json");
    let out = Command::new(env!("CARGO_BIN_EXE_ipc_latency"))
        .args(["--count", "100", "--warmup", "10", "--rate", "2000"])
        .args(["--spin-us", "50", "--transports", "iox2-poll,uds"])
        .args(["--payloads", "joint_state"])
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");

    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["settings"]["spin_us"], 50);
    let cases: Vec<(String, serde_json::Value)> = report["cases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            assert!(c["error"].is_null(), "{c}");
            assert_accounted(c, 100, &c["transport"].to_string());
            assert_contention(&c["contention"], &c["transport"].to_string());
            (
                c["transport"].as_str().unwrap().to_string(),
                c["sender_spin_us"].clone(),
            )
        })
        .collect();
    // Each spinning case right after its sleeping baseline.
    let want: Vec<(String, serde_json::Value)> = [
        ("iox2-poll", serde_json::Value::Null),
        ("iox2-poll", 50.into()),
        ("uds", serde_json::Value::Null),
        ("uds", 50.into()),
    ]
    .into_iter()
    .map(|(t, s)| (t.to_string(), s))
    .collect();
    assert_eq!(cases, want);
    // Each mode's polled case is its own reference.
    for c in report["cases"].as_array().unwrap() {
        if c["transport"] == "iox2-poll" {
            assert_eq!(c["p99_vs_iox2_poll"], 1.0, "{c}");
        }
    }
    assert!(
        stdout.contains("iox2-poll+spin50") && stdout.contains("goal (sender spins 50 us)"),
        "{stdout}"
    );
}

/// Every measured sample of case `c` was received or counted lost, none out of order or in
/// error, some received; none lost unless the case ran on a contended machine.
fn assert_accounted(c: &serde_json::Value, expected: u64, name: &str) {
    let count = c["count"].as_u64().unwrap();
    let lost = c["lost"].as_u64().unwrap();
    assert_eq!(
        count + lost,
        expected,
        "{name}: {count} received + {lost} lost is not the {expected} measured: {c}"
    );
    assert!(count > 0, "{name}: nothing received: {c}");
    assert_eq!(c["out_of_order"], 0, "{name}");
    assert_eq!(c["receive_errors"], 0, "{name}");
    if c["contention"]["contended"] == serde_json::Value::Bool(false) {
        assert_eq!(lost, 0, "{name}: lost samples on a quiet machine: {c}");
    } else if lost > 0 {
        eprintln!(
            "note: {name}: {lost} of {expected} lost on a contended machine ({})",
            c["contention"]
        );
    }
}
