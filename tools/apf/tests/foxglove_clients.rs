//! Every Foxglove-protocol client joins the bridge's live view, not only the newest: the
//! published client library `@foxglove/ws-protocol` 0.8 (npm, run by node from
//! tools/scripts/foxglove-client/), which offers the subprotocol `foxglove.websocket.v1` as
//! Lichtblick and PlotJuggler's Foxglove-bridge plugin do, connects to the simulated set's
//! bridge, gets every allow-listed topic advertised with its JSON schema, subscribes, and every
//! message it receives decodes as JSON and validates against that schema. The same library
//! offering the SDK's name `foxglove.sdk.v1` gets the same, and one offering any other
//! subprotocol is refused with HTTP 400.
//!
//! Skipped, with a message, only where node is not installed; the npm packages are installed
//! from tools/scripts/foxglove-client/package-lock.json when missing (tools/scripts/setup.sh
//! does it too).
#![cfg(feature = "bridge")]

mod common;

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn client_dir() -> PathBuf {
    repo().join("tools/scripts/foxglove-client")
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// node, and the client's npm packages installed; `None` (skip) when node is missing.
fn node_client() -> Option<()> {
    if Command::new("node").arg("--version").output().is_err() {
        println!("SKIPPED: node is not installed (the Foxglove npm client runs on node 18+)");
        return None;
    }
    let dir = client_dir();
    if !dir.join("node_modules/@foxglove/ws-protocol").is_dir() {
        let out = Command::new("npm")
            .args(["ci", "--no-audit", "--no-fund"])
            .current_dir(&dir)
            .output()
            .expect("npm (node is installed, npm is not)");
        assert!(
            out.status.success(),
            "npm ci in {} failed (is the npm registry reachable?): {}",
            dir.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Some(())
}

/// Runs the npm client against the live view for `seconds`, offering `subprotocol`.
fn join(port: u16, seconds: u32, subprotocol: &str) -> Value {
    let out = Command::new("node")
        .arg(client_dir().join("check.mjs"))
        .arg(format!("ws://127.0.0.1:{port}"))
        .arg(seconds.to_string())
        .arg(subprotocol)
        .current_dir(client_dir())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "the npm client failed: {}\n{stdout}{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("the npm client printed no JSON ({e}): {stdout}"))
}

/// What a client offering `offered` must have seen: the bridge's default topics advertised as
/// the logger's JSON channels, each with messages, none failing its schema.
fn check_joined(seen: &Value, offered: &str) {
    assert_eq!(seen["protocol"], offered, "{seen}");
    assert!(seen["errors"].as_array().unwrap().is_empty(), "{seen}");
    assert!(
        seen["serverName"]
            .as_str()
            .is_some_and(|n| n.starts_with("apf bridge")),
        "{seen}"
    );
    let mut topics: Vec<String> = seen["channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            assert_eq!(c["encoding"], "json", "{c}");
            assert_eq!(c["schemaEncoding"], "jsonschema", "{c}");
            c["topic"].as_str().unwrap().to_string()
        })
        .collect();
    topics.sort();
    let mut expected: Vec<String> = bridge::default_topics()
        .iter()
        .map(|t| format!("/apf/{}", t.split('=').next().unwrap()))
        .collect();
    expected.sort();
    assert_eq!(topics, expected, "advertised channels");
    for t in &expected {
        let n = seen["counts"][t].as_u64().unwrap_or(0);
        assert!(n > 0, "{offered}: no message on {t}: {seen}");
        assert_eq!(seen["invalid"][t], 0, "{offered}: {t}: {seen}");
    }
    // Decoded values, not only counts: the statuses say what control is doing.
    let status = &seen["examples"]["/apf/control_status"];
    assert!(status["ticks"].as_u64().unwrap() > 0, "{status}");
    assert!(status["state_name"].is_string(), "{status}");
    let joints = &seen["examples"]["/apf/joint_state"]["joints"];
    assert_eq!(joints.as_array().unwrap().len(), shm_types::JOINT_COUNT);
}

#[test]
fn the_published_npm_client_joins_with_either_subprotocol_name() {
    if node_client().is_none() {
        return;
    }
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let zenoh_port = free_port();
    let manifest = dir.path().join("bridge.toml");
    std::fs::write(
        &manifest,
        format!(
            "{}\n[[process]]\nname = \"bridge\"\ncommand = \"apf:bridge\"\nargs = [\"--listen\", \
             \"tcp/127.0.0.1:{zenoh_port}\", \"--foxglove\", \"127.0.0.1:{port}\"]\ncpu = 0\n",
            include_str!("../manifests/sim.toml")
        ),
    )
    .unwrap();
    let run_dir = dir.path().join("run");
    let bus = format!("apf-foxclients-{}", std::process::id());
    let mut child = Command::new(APF)
        .arg("up")
        .arg(&manifest)
        .args(["--duration", "60", "--bus", &bus])
        .arg("--run-dir")
        .arg(&run_dir)
        .current_dir(repo())
        .spawn()
        .unwrap();
    // The live view is up when its port accepts (watchdog 30 s).
    let started = std::time::Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the live view never listened\n{}",
            common::logs_of(&run_dir)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // Into the policy state first, so every topic flows.
    std::thread::sleep(Duration::from_secs(3));
    let legacy = join(port, 4, "foxglove.websocket.v1");
    let sdk = join(port, 3, "foxglove.sdk.v1");
    let other = join(port, 2, "some.other.protocol");
    common::interrupt_set(&mut child, &run_dir, Duration::from_secs(30));

    check_joined(&legacy, "foxglove.websocket.v1");
    check_joined(&sdk, "foxglove.sdk.v1");
    // Control status goes out at its full rate (500 Hz); over 4 s, far more than the 50 Hz
    // topics.
    let counts = &legacy["counts"];
    assert!(
        counts["/apf/control_status"].as_u64().unwrap() > 5 * counts["/apf/imu"].as_u64().unwrap(),
        "{counts}"
    );
    assert_eq!(other["refused"], 400, "{other}");
    assert!(other["channels"].as_array().unwrap().is_empty(), "{other}");
}
