//! ROS 2 sees the robot: `apf up --bridge --bridge-ros2` with the simulated set, and a laptop
//! on rmw_zenoh's keys played by the Zenoh Python client (`eclipse-zenoh`), checked with ROS 2's
//! own message code (`rosbags`), not ours: `services/bridge/tests/ros2_zenoh.py` collects the
//! data keys and the liveliness graph during the run, then checks each type hash against
//! rosbags' computation (an unknown type or another hash fails), the node and publisher tokens,
//! the attachments (sequence numbers from 1, the GID as XXH3-128 of the token), decodes every
//! payload with rosbags' CDR deserialiser and compares it with the MCAP log's sample.
#![cfg(feature = "bridge")]

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `.venv/bin/python` with rosbags, eclipse-zenoh, mcap and xxhash (tools/scripts/setup.sh).
fn python() -> PathBuf {
    let py = repo().join(".venv/bin/python");
    let ok = Command::new(&py)
        .args(["-c", "import rosbags, zenoh, mcap, xxhash"])
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        ok,
        "{} lacks rosbags, eclipse-zenoh, mcap or xxhash: run tools/scripts/setup.sh",
        py.display()
    );
    py
}

#[test]
fn a_ros2_laptop_on_rmw_zenoh_decodes_every_topic_as_the_log_has_it() {
    let py = python();
    let script = repo().join("services/bridge/tests/ros2_zenoh.py");
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let bus = format!("apf-ros2-{}", std::process::id());
    let run_dir = dir.path().join("run");
    let domain = "7";
    let mut up = Command::new(APF)
        .args(["up", "--duration", "12", "--bus", &bus])
        .args(["--bridge", &endpoint, "--bridge-ros2", domain])
        .arg("--run-dir")
        .arg(&run_dir)
        .current_dir(repo())
        .spawn()
        .unwrap();
    let dump = dir.path().join("ros2.json");
    let collected = Command::new(&py)
        .arg(&script)
        .args(["collect", &endpoint, domain, "8"])
        .arg(&dump)
        .output()
        .unwrap();
    let status = up.wait().unwrap();
    assert!(
        status.success() && collected.status.success(),
        "apf up: {status}, collector: {}\n{}\n{}",
        collected.status,
        String::from_utf8_lossy(&collected.stderr),
        common::logs_of(&run_dir)
    );
    let mcap = std::fs::read_dir(run_dir.join("log"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .expect("the logger's MCAP file");
    let checked = Command::new(&py)
        .arg(&script)
        .arg("check")
        .arg(&dump)
        .arg(&mcap)
        .args([domain, "agile_pf"])
        .output()
        .unwrap();
    let report = String::from_utf8_lossy(&checked.stdout);
    println!("{report}");
    assert!(
        checked.status.success(),
        "{report}\n{}",
        String::from_utf8_lossy(&checked.stderr)
    );
    let summary: serde_json::Value = serde_json::from_str(&report).unwrap();
    // The default allow-list, every topic with a ROS 2 type, each seen and matched in the log.
    for topic in [
        "joint_state",
        "joint_command",
        "imu",
        "policy_action",
        "control_status",
        "latency",
        "heartbeat",
    ] {
        let t = &summary["topics"][format!("agile_pf/{topic}")];
        assert!(
            t["matched_in_log"].as_u64().unwrap_or(0) > 0,
            "{topic}: {t}\n{report}"
        );
    }
}
