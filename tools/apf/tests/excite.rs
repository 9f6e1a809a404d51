//! The sim-to-real loop, end to end with real processes: `apf gap excite` writes a knee
//! excitation, `apf up` plays it through control's excitation mode on the simulated hung robot
//! while the logger records, `apf log export` turns the recording into the gap tool's CSV, and
//! `apf gap diagnose` reads it and reports on the knee.

mod common;

use serde_json::Value;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

const APF: &str = env!("CARGO_BIN_EXE_apf");

/// A plant for the six joints with the simulator's nominal actuator and the stand pose as
/// home (the diagnosis only needs it to be close, not exact).
const PLANT: &str = r#"
[control]
kp = 30.0
kd = 1.5
rate_hz = 500.0

[joints.l_hip_abad]
inertia = 0.1
damping = 0.1
friction = 0.02
gravity = 0.0
torque_limit = 90.0
velocity_limit = 15.0
q_min = -0.4
q_max = 0.4
q_home = 0.0

[joints.l_hip_pitch]
inertia = 0.1
damping = 0.1
friction = 0.02
gravity = 0.5
torque_limit = 90.0
velocity_limit = 15.0
q_min = 0.4
q_max = 1.2
q_home = 0.8

[joints.l_knee]
inertia = 0.08
damping = 0.1
friction = 0.02
gravity = 0.2
torque_limit = 90.0
velocity_limit = 15.0
q_min = 1.2
q_max = 2.0
q_home = 1.6

[joints.r_hip_abad]
inertia = 0.1
damping = 0.1
friction = 0.02
gravity = 0.0
torque_limit = 90.0
velocity_limit = 15.0
q_min = -0.4
q_max = 0.4
q_home = 0.0

[joints.r_hip_pitch]
inertia = 0.1
damping = 0.1
friction = 0.02
gravity = 0.5
torque_limit = 90.0
velocity_limit = 15.0
q_min = 0.4
q_max = 1.2
q_home = 0.8

[joints.r_knee]
inertia = 0.08
damping = 0.1
friction = 0.02
gravity = 0.2
torque_limit = 90.0
velocity_limit = 15.0
q_min = 1.2
q_max = 2.0
q_home = 1.6
"#;

fn run(cmd: &mut Command, what: &str) -> std::process::Output {
    let out = cmd.output().unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(
        out.status.success(),
        "{what} failed: {}\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn manifest(dir: &Path, traj: &Path) -> std::path::PathBuf {
    let text = include_str!("../manifests/sim.toml");
    // No inference: the trajectory stands in for the policy.
    let start = text.find("[[process]]\nname = \"inference\"").unwrap();
    let end = start + text[start..].find("\n\n").unwrap();
    let mut text = format!("{}{}", &text[..start], &text[end..]);
    let needle = r#""--board", "{devices.board}"]"#;
    assert!(text.contains(needle), "control's args line moved");
    text = text.replace(
        needle,
        &format!(
            r#""--board", "{{devices.board}}", "--excite", "{}", "--excite-ramp-s", "1.0"]"#,
            traj.display()
        ),
    );
    let path = dir.join("excite.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn an_excitation_is_played_logged_exported_and_diagnosed() {
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let plant = d.join("plant.toml");
    std::fs::write(&plant, PLANT).unwrap();
    let traj = d.join("traj.csv");
    run(
        Command::new(APF)
            .args(["gap", "excite", "--plant"])
            .arg(&plant)
            .arg("--out")
            .arg(&traj)
            .args([
                "--joints",
                "l_knee",
                "--amplitude",
                "0.25",
                "--duration",
                "8",
            ]),
        "apf gap excite",
    );

    let run_dir = d.join("run");
    let report = d.join("report.json");
    let started = Instant::now();
    let status = Command::new(APF)
        .arg("up")
        .arg(manifest(d, &traj))
        .args(["--duration", "13"])
        .arg("--report")
        .arg(&report)
        .arg("--run-dir")
        .arg(&run_dir)
        .args(["--bus", &format!("apf-excite-{}", std::process::id())])
        .status()
        .unwrap();
    assert!(started.elapsed() < Duration::from_secs(300), "watchdog");
    assert!(
        matches!(status.code(), Some(0) | Some(3)),
        "apf up: {status}"
    );
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let states = common::state_names(&r);
    assert!(states.contains(&"policy"), "never played: {states:?}");
    // Only a starved input (then recovered through stand-up) may have interrupted it.
    let damped: Vec<&Value> = r["states"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["state"] == "damping" && s["reason"] != "shutdown")
        .collect();
    assert!(
        damped
            .iter()
            .all(|s| s["reason"] == "stale_imu" || s["reason"] == "stale_joint_state"),
        "a watchdog fired: {damped:?}"
    );

    let mcap = std::fs::read_dir(run_dir.join("log"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .expect("the logger wrote an MCAP file");
    run(
        Command::new(APF).args(["log", "check"]).arg(&mcap),
        "apf log check",
    );
    let csv = d.join("data.csv");
    run(
        Command::new(APF)
            .args(["log", "export"])
            .arg(&mcap)
            .arg("--out")
            .arg(&csv),
        "apf log export",
    );
    let header = std::fs::read_to_string(&csv)
        .unwrap()
        .lines()
        .next()
        .unwrap()
        .to_string();
    for col in ["t", "l_knee.q_des", "l_knee.q"] {
        assert!(header.split(',').any(|h| h == col), "{col} not in {header}");
    }

    let json = d.join("gap.json");
    run(
        Command::new(APF)
            .args(["gap", "diagnose", "--plant"])
            .arg(&plant)
            .arg("--data")
            .arg(&csv)
            .arg("--json")
            .arg(&json),
        "apf gap diagnose",
    );
    let g: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let knee = &g["joints"]["l_knee"];
    let rms = knee["rms_nominal"].as_f64().unwrap();
    assert!(rms.is_finite() && rms > 0.0, "{knee}");
    // The knee moved: the recording's q_des spans the excitation, and the gantry sim follows
    // the nominal plant to within a fraction of the 0.25 rad amplitude.
    if damped.is_empty() {
        assert!(
            rms < 0.1,
            "nominal model off by {rms} rad on the knee: {knee}"
        );
    }
    assert!(
        knee["where"].as_str().is_some_and(|w| !w.is_empty()),
        "{knee}"
    );
}
