//! `apf board info|hold|zero` against the simulator's board (the firmware's logic behind a
//! pty, simulated MIT motors on its CAN bus): what the bring-up checklist of
//! `services/hardware/lower_board/firmware/README.md` does on a real board.

use serde_json::Value;
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The simulator, stopped on drop.
struct Sim {
    child: Child,
    dir: tempfile::TempDir,
}

impl Sim {
    fn start() -> Sim {
        let dir = tempfile::tempdir().unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_apf"))
            .args(["service", "sim", "--dev-dir"])
            .arg(dir.path())
            .args(["--duration", "60"])
            .stdout(Stdio::null())
            .env("RUST_LOG", "warn")
            .spawn()
            .unwrap();
        let started = Instant::now();
        while !dir.path().join("ready").exists() {
            assert!(
                started.elapsed() < Duration::from_secs(30),
                "sim never ready"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        Sim { child, dir }
    }

    fn board(&self) -> String {
        self.dir.path().join("board").display().to_string()
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn apf(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_apf"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap()
}

fn json(out: &Output) -> Value {
    assert!(
        out.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn joint<'a>(feedback: &'a Value, name: &str) -> &'a Value {
    feedback["joints"]
        .as_array()
        .unwrap()
        .iter()
        .find(|j| j["name"] == name)
        .unwrap()
}

fn has(list: &Value, what: &str) -> bool {
    list.as_array().unwrap().iter().any(|v| v == what)
}

#[test]
fn bring_up_against_the_simulated_board_info_hold_zero_and_the_timeout() {
    let sim = Sim::start();
    let dev = sim.board();
    assert!(Path::new(&dev).exists());

    // Info: protocol 2, the boot timeout (every joint damping), every motor answering.
    let info = json(&apf(&["board", "info", &dev, "--json"]));
    assert_eq!(info["protocol_version"], 2);
    assert_eq!(info["joint_count"], 6);
    assert_eq!(info["command_timeout_ms"], 20);
    let fb = &info["feedback"];
    assert!(has(&fb["status"], "COMMAND_TIMEOUT"), "{fb}");
    for j in fb["joints"].as_array().unwrap() {
        assert_eq!(j["mode"], "damping", "{j}");
        assert!(!has(&j["flags"], "SILENT"), "{j}");
    }

    // Hold one joint softly: the others Disabled, the held one Enabled at where it was.
    let hold = json(&apf(&[
        "board",
        "hold",
        &dev,
        "--joint",
        "l_knee",
        "--kp",
        "5",
        "--kd",
        "1",
        "--seconds",
        "0.6",
        "--json",
    ]));
    let frames = hold["feedback_frames"].as_u64().unwrap();
    assert!(frames > 100, "{hold}");
    assert!(
        hold["answered_frames"].as_u64().unwrap() >= frames - 5,
        "{hold}"
    );
    assert_eq!(hold["silent_frames"], 0);
    assert!(hold["hold_at_rad"].is_number(), "{hold}");
    let last = &hold["last"];
    assert!(!has(&last["status"], "COMMAND_TIMEOUT"), "{last}");
    assert_eq!(joint(last, "l_knee")["mode"], "enabled");
    assert_eq!(joint(last, "r_knee")["mode"], "disabled");

    // When the hold stops sending, the board damps every joint (its 20 ms timeout).
    let info = json(&apf(&["board", "info", &dev, "--json"]));
    let fb = &info["feedback"];
    assert!(has(&fb["status"], "COMMAND_TIMEOUT"), "{fb}");
    assert!(
        fb["joints"]
            .as_array()
            .unwrap()
            .iter()
            .all(|j| j["mode"] == "damping")
    );

    // Zero two joints: confirmed, and they now read near 0 while the others do not move.
    let before: Vec<f64> = fb["joints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["q_rad"].as_f64().unwrap())
        .collect();
    // The simulated hips hang abducted (about ±0.3 rad): the zero has something to move.
    assert!(before[0].abs() > 0.1 && before[3].abs() > 0.1, "{before:?}");
    let zero = json(&apf(&[
        "board",
        "zero",
        &dev,
        "--joints",
        "l_hip_abad,r_hip_abad",
        "--json",
    ]));
    assert_eq!(
        zero["zeroed"],
        serde_json::json!(["l_hip_abad", "r_hip_abad"]),
        "{zero}"
    );
    assert_eq!(zero["not_zeroed"], serde_json::json!([]));
    let after = &zero["after"];
    // Disabled, they swing a little in the 0.3 s after their zero.
    for name in ["l_hip_abad", "r_hip_abad"] {
        let q = joint(after, name)["q_rad"].as_f64().unwrap();
        assert!(q.abs() < 0.05, "{name} reads {q} after its zero");
    }
    let hip = joint(after, "l_hip_pitch")["q_rad"].as_f64().unwrap();
    assert!((hip - before[1]).abs() < 0.05, "{hip} vs {}", before[1]);
}

#[test]
fn bad_arguments_are_refused_before_the_board_is_touched() {
    for (args, needle) in [
        (
            &["board", "hold", "/nonexistent", "--joint", "l_elbow"][..],
            "no joint `l_elbow`",
        ),
        (
            &[
                "board",
                "hold",
                "/nonexistent",
                "--joint",
                "l_knee",
                "--kp",
                "80",
            ][..],
            "--kp 80 must be within [0, 20]",
        ),
        (
            &[
                "board",
                "hold",
                "/nonexistent",
                "--joint",
                "l_knee",
                "--seconds",
                "nan",
            ][..],
            "--seconds NaN must be within",
        ),
        (
            &["board", "zero", "/nonexistent", "--joints", "l_knee,tail"][..],
            "no joint `tail`",
        ),
    ] {
        let out = apf(args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
    // A device that is not there: a plain failure naming it.
    let out = apf(&["board", "info", "/nonexistent/board"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("/nonexistent/board"), "{err}");
}
