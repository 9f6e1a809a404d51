//! The logger under `apf up`, with real processes: everything the set publishes lands in MCAP
//! at the rate it was published, the Python `mcap` package (an independent reader) agrees with
//! `apf log check`, and a `kill -9` of the logger is followed by a restart into a new file
//! while the robot keeps running and the killed file stays readable.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `.venv/bin/python` with `mcap`, or None with a printed reason.
fn python_mcap() -> Option<PathBuf> {
    let py = repo().join(".venv/bin/python");
    let ok = py.is_file()
        && Command::new(&py)
            .args(["-c", "import mcap"])
            .output()
            .is_ok_and(|o| o.status.success());
    if !ok {
        println!(
            "SKIPPED the Python reader checks: no {} with the mcap package (run tools/scripts/setup.sh)",
            py.display()
        );
    }
    ok.then_some(py)
}

fn within_1_percent(got: f64, expected: f64) -> bool {
    (got - expected).abs() <= (expected * 0.01).max(1.0)
}

#[test]
fn the_set_is_recorded_at_full_rate_and_a_killed_logger_restarts_into_a_new_file() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let report = dir.path().join("report.json");
    let mut child = Command::new(APF)
        .args(["up", "--duration", "11", "--report"])
        .arg(&report)
        .arg("--run-dir")
        .arg(&run_dir)
        .args(["--bus", &format!("apf-logging-{}", std::process::id())])
        .spawn()
        .unwrap();
    let pid_file = run_dir.join("pids/logger.pid");
    let started = Instant::now();
    let pid: i32 = loop {
        if let Some(p) = std::fs::read_to_string(&pid_file)
            .ok()
            .and_then(|s| s.trim().parse().ok())
        {
            break p;
        }
        assert!(started.elapsed() < Duration::from_secs(60), "no logger pid");
        std::thread::sleep(Duration::from_millis(20));
    };
    std::thread::sleep(Duration::from_secs(4));
    // SAFETY: kill(2) on a pid our child wrote for its own child.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(started.elapsed() < Duration::from_secs(180), "apf up hung");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(
        matches!(status.code(), Some(0) | Some(3)),
        "apf up: {status}"
    );
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();

    // The logger was restarted once; control never noticed (it does not depend on it).
    let logger = r["processes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == "logger")
        .expect("logger in the report");
    assert_eq!(logger["restarts"], 1, "{logger}");
    let faults: Vec<&Value> = r["states"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["state"] == "damping" && s["reason"] != "shutdown")
        .collect();
    assert!(faults.is_empty(), "control damped: {faults:?}");

    let mut files: Vec<PathBuf> = std::fs::read_dir(run_dir.join("log"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort_by_key(|p| std::fs::metadata(p).unwrap().modified().unwrap());
    assert_eq!(files.len(), 2, "one file per logger life: {files:?}");
    let (killed, after) = (&files[0], &files[1]);

    // The file of the restarted logger is complete; its counts match the publishers' rates
    // over the time it covers.
    let out = Command::new(APF)
        .args(["log", "check", "--json"])
        .arg(after)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let check: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(check["complete"], true, "{check}");
    let channel = |topic: &str| -> Value {
        check["channels"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["topic"] == topic)
            .cloned()
            .unwrap_or_else(|| panic!("{topic} not recorded: {check}"))
    };
    let missed = r["counters"]["missed_ticks"].as_f64().unwrap();
    for (topic, period_ms) in [
        ("/apf/joint_command", 2.0),
        ("/apf/joint_state", 2.0),
        ("/apf/imu", 2.0),
        ("/apf/policy_action", 20.0),
    ] {
        let c = channel(topic);
        let span_ms = (c["last_ns"].as_f64().unwrap() - c["first_ns"].as_f64().unwrap()) / 1e6;
        let expected = span_ms / period_ms + 1.0;
        let got = c["count"].as_f64().unwrap();
        let got = if topic == "/apf/joint_command" {
            got + missed
        } else {
            got
        };
        assert!(
            within_1_percent(got, expected),
            "{topic}: {got} messages over {span_ms:.0} ms, expected {expected:.0} (±1 %)"
        );
    }
    for topic in ["/apf/control_status", "/apf/latency", "/apf/heartbeat"] {
        assert!(channel(topic)["count"].as_u64().unwrap() > 0, "{topic}");
    }
    // Every bus topic is subscribed, the policy swap requests too (none are sent in this run;
    // `tests/swap.rs` finds the one it sends in the log): the logger's own statistics count
    // each topic it records.
    let recorded = check["last_stats"]["topics"].as_object().unwrap();
    for topic in [
        "imu",
        "joystick",
        "joint_state",
        "joint_command",
        "policy_action",
        "control_status",
        "latency",
        "heartbeat",
        "swap_request",
    ] {
        assert!(
            recorded.contains_key(topic),
            "{topic} not recorded: {recorded:?}"
        );
    }

    // `apf log check` says the killed file is incomplete, yet it reads up to its last chunk.
    let out = Command::new(APF)
        .args(["log", "check", "--json"])
        .arg(killed)
        .output()
        .unwrap();
    assert!(
        !out.status.success(),
        "a killed logger's file passed as complete"
    );

    // The independent reader agrees with ours on the complete file, and reads the killed one.
    if let Some(py) = python_mcap() {
        let script = repo().join("services/logger/tests/read_mcap.py");
        let out = Command::new(py)
            .arg(script)
            .arg(after)
            .arg(killed)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        let py_after = &v["files"][0];
        assert!(py_after["error"].is_null(), "{py_after}");
        assert_eq!(py_after["time_mismatches"], 0, "{py_after}");
        for c in check["channels"].as_array().unwrap() {
            let topic = c["topic"].as_str().unwrap();
            assert_eq!(
                py_after["counts"][topic], c["count"],
                "{topic}: python vs apf log check"
            );
        }
        let py_killed = &v["files"][1];
        let n = py_killed["counts"]["/apf/joint_command"]
            .as_u64()
            .unwrap_or(0);
        assert!(
            n > 500,
            "killed file: only {n} joint commands readable: {py_killed}"
        );
    }
}
