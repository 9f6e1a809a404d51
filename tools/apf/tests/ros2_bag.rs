//! Recordings ROS 2 can open, checked with ROS 2's own message code: a short `apf up` of the
//! simulated set is recorded by the logger (JSON MCAP), `apf log export --ros2` turns it into
//! a rosbag2 bag, and the PyPI package `rosbags` (rosbag2 reader, CDR deserialiser, RIHS01
//! hashes) opens it (tools/apf/tests/ros2_bag_check.py): every type hash equals rosbags' own,
//! every message deserialises, and counts, values and stamps equal the JSON recording's. The
//! same bag with one wrong type hash in its metadata.yaml fails that check.
//!
//! Skipped, with a message, where `.venv/bin/python` lacks `rosbags` or `mcap` (run
//! tools/scripts/setup.sh).
#![cfg(feature = "bridge")]

mod common;

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `.venv/bin/python` with `rosbags` and `mcap`, or None with a printed reason.
fn python() -> Option<PathBuf> {
    let py = repo().join(".venv/bin/python");
    let ok = py.is_file()
        && Command::new(&py)
            .args(["-c", "import rosbags, mcap, numpy"])
            .output()
            .is_ok_and(|o| o.status.success());
    if !ok {
        println!(
            "SKIPPED: no {} with rosbags, mcap and numpy (run tools/scripts/setup.sh)",
            py.display()
        );
    }
    ok.then_some(py)
}

fn check(py: &Path, bag: &Path, recording: &Path) -> Output {
    let names: Vec<&str> = robots::agile_pf_joint_names().to_vec();
    Command::new(py)
        .arg(repo().join("tools/apf/tests/ros2_bag_check.py"))
        .arg(bag)
        .arg(recording)
        .arg(repo().join("services/bridge/msg/apf_msgs/msg"))
        .arg(serde_json::to_string(&names).unwrap())
        .output()
        .unwrap()
}

fn said(o: &Output) -> String {
    format!(
        "{}\n{}{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn export(recording: &Path, bag: &Path) -> Output {
    Command::new(APF)
        .args(["log", "export"])
        .arg(recording)
        .arg("--ros2")
        .arg(bag)
        .output()
        .unwrap()
}

#[test]
fn an_exported_recording_opens_in_rosbags_with_rosbags_own_type_hashes() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    {
        let _one = common::one_set_at_a_time();
        let status = Command::new(APF)
            .args(["up", "--duration", "6"])
            .arg("--run-dir")
            .arg(&run_dir)
            .args(["--bus", &format!("apf-ros2bag-{}", std::process::id())])
            .current_dir(repo())
            .status()
            .unwrap();
        assert!(
            matches!(status.code(), Some(0) | Some(3)),
            "apf up: {status}\n{}",
            common::logs_of(&run_dir)
        );
    }
    let recording = std::fs::read_dir(run_dir.join("log"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .expect("a recording in the run's log folder");

    let bag = dir.path().join("bag");
    let out = export(&recording, &bag);
    assert!(out.status.success(), "export: {}", said(&out));
    assert!(bag.join("bag_0.mcap").is_file() && bag.join("metadata.yaml").is_file());
    // An existing bag is never overwritten.
    let again = export(&recording, &bag);
    assert!(!again.status.success(), "{}", said(&again));
    assert!(
        String::from_utf8_lossy(&again.stderr).contains("not an empty folder"),
        "{}",
        said(&again)
    );

    let out = check(&py, &bag, &recording);
    assert!(out.status.success(), "rosbags check: {}", said(&out));
    let seen: Value = serde_json::from_slice(&out.stdout).unwrap();
    println!("{seen}");
    let topics = seen["topics"].as_object().unwrap();
    for (topic, ty) in [
        ("/apf/joint_state", "sensor_msgs/msg/JointState"),
        ("/apf/imu", "sensor_msgs/msg/Imu"),
        ("/apf/control_status", "apf_msgs/msg/ControlStatus"),
        ("/apf/policy_action", "apf_msgs/msg/PolicyAction"),
        ("/apf/latency", "apf_msgs/msg/LatencySnapshot"),
        ("/apf/joint_command", "apf_msgs/msg/JointCommand"),
        ("/apf/heartbeat", "apf_msgs/msg/Heartbeat"),
    ] {
        assert_eq!(topics[topic]["type"], ty, "{topic}: {seen}");
        // A few seconds of the set: far more than a handful of each.
        assert!(
            topics[topic]["messages"].as_u64().unwrap() > 5,
            "{topic}: {seen}"
        );
    }
    // The bag's own description agrees with what rosbags counted.
    let total: u64 = topics
        .values()
        .map(|t| t["messages"].as_u64().unwrap())
        .sum();
    assert_eq!(seen["message_count"], total, "{seen}");

    // One wrong type hash in metadata.yaml (the joint state's, its last hex digit changed):
    // the check fails, naming the topic.
    let bad = dir.path().join("bad");
    std::fs::create_dir(&bad).unwrap();
    std::fs::copy(bag.join("bag_0.mcap"), bad.join("bag_0.mcap")).unwrap();
    let yaml = std::fs::read_to_string(bag.join("metadata.yaml")).unwrap();
    let hash = bridge::std_types::JOINT_STATE.hash;
    assert!(yaml.contains(hash), "{yaml}");
    let last = hash.chars().last().unwrap();
    let wrong = format!(
        "{}{}",
        &hash[..hash.len() - 1],
        if last == '0' { '1' } else { '0' }
    );
    std::fs::write(bad.join("metadata.yaml"), yaml.replace(hash, &wrong)).unwrap();
    let out = check(&py, &bad, &recording);
    assert!(!out.status.success(), "a wrong hash passed: {}", said(&out));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("/apf/joint_state") && err.contains(&wrong),
        "{}",
        said(&out)
    );
}
