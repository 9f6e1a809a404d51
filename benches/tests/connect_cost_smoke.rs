//! Runs the real `connect_cost` binary (a measuring process per mode, real peer processes)
//! with a few peers and checks that every peer was seen and every call was measured.
//! Functional only: no timing is judged here.

use std::process::Command;

const PEERS: u64 = 3;

#[test]
fn every_peer_is_measured_in_every_mode() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("connect_cost.json");
    let out = Command::new(env!("CARGO_BIN_EXE_connect_cost"))
        .args(["--peers", &PEERS.to_string(), "--modes", "unlocked,onfault"])
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");
    assert!(stdout.contains("recv new peer"), "{stdout}");
    assert!(stdout.contains("contention: steal "), "{stdout}");

    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let modes: Vec<&str> = results
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["mode"].as_str().unwrap())
        .collect();
    assert_eq!(modes, ["unlocked", "onfault"]);
    for r in results.as_array().unwrap() {
        let mode = r["mode"].as_str().unwrap();
        assert_eq!(r["peers"], PEERS, "{mode}");
        // The mode's contention figures are there (whether the machine was quiet is not
        // judged).
        let c = &r["contention"];
        for key in ["steal_pct", "outside_cpu_pct", "own_cpu_pct"] {
            let v = c[key].as_f64();
            assert!(
                v.is_some_and(|v| v >= 0.0),
                "{mode}: contention.{key} = {}",
                c[key]
            );
        }
        assert!(c["window_s"].as_f64().unwrap() > 0.0, "{mode}: {c}");
        assert!(c["contended"].is_boolean(), "{mode}: {c}");
        if mode == "unlocked" {
            assert_eq!(r["locked"], false);
        }
        for call in ["recv_connect", "publish_connect"] {
            assert_eq!(r[call]["n"], PEERS, "{mode} {call}: one sample per peer");
        }
        for call in ["recv_steady", "publish_steady"] {
            assert!(r[call]["n"].as_u64().unwrap() > 0, "{mode} {call}");
        }
        // Every tick had one receive and one publish call, each counted once.
        let ticks = r["ticks"].as_u64().unwrap();
        let recv = r["recv_steady"]["n"].as_u64().unwrap() + PEERS;
        assert!(
            recv <= ticks,
            "{mode}: {recv} receive samples for {ticks} ticks"
        );
        for call in [
            "recv_steady",
            "recv_connect",
            "publish_steady",
            "publish_connect",
        ] {
            let (p50, p99, max) = (
                r[call]["p50_us"].as_f64().unwrap(),
                r[call]["p99_us"].as_f64().unwrap(),
                r[call]["max_us"].as_f64().unwrap(),
            );
            assert!(
                0.0 < p50 && p50 <= p99 && p99 <= max,
                "{mode} {call}: {p50} {p99} {max}"
            );
        }
    }
}
