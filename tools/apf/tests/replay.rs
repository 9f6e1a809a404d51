//! `apf replay` on a real recording: the real `apf up` runs the built-in set with its logger,
//! then the recorded policy, run offline on the recorded inputs, must reproduce every recorded
//! action (ONNX Runtime, as it ran, and the mlp engine), and candidates are compared with it.

mod common;

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `apf up` of the built-in set for 8 s; its run folder and recording.
fn record(dir: &Path) -> (PathBuf, PathBuf) {
    let run_dir = dir.join("run");
    let out = Command::new(APF)
        .args(["up", "--duration", "8"])
        .arg("--run-dir")
        .arg(&run_dir)
        .args(["--bus", &format!("apf-replay-{}", std::process::id())])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    // Exit 3 is a budget the host's load missed (as every set test here judges it): the
    // recording is what this test needs.
    assert!(
        matches!(out.status.code(), Some(0) | Some(3)),
        "apf up: {}\n{err}",
        out.status
    );
    let mcap = std::fs::read_dir(run_dir.join("log"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .expect("the logger wrote a recording");
    (run_dir, mcap)
}

fn replay(mcap: &Path, extra: &[&str], json: &Path) -> (i32, String, Value) {
    let out = Command::new(APF)
        .arg("replay")
        .arg(mcap)
        .args(extra)
        .arg("--json")
        .arg(json)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr);
    let report = std::fs::read_to_string(json)
        .map(|t| serde_json::from_str(&t).unwrap())
        .unwrap_or_else(|_| panic!("no report; {stdout}\n{stderr}"));
    (out.status.code().unwrap_or(-1), stdout, report)
}

/// The shipped policy with `from` replaced by `to` (model paths made absolute).
fn altered(dir: &Path, name: &str, from: &str, to: &str) -> PathBuf {
    let text =
        std::fs::read_to_string(repo().join("services/inference/policies/agile_pf.toml")).unwrap();
    let fixtures = repo().join("services/inference/fixtures");
    let text = text.replace("\"../fixtures/", &format!("\"{}/", fixtures.display()));
    assert!(text.contains(from), "agile_pf.toml has no {from:?}");
    let path = dir.join(name);
    std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
    path
}

#[test]
fn a_recorded_run_replays_to_the_same_actions_and_a_candidate_is_compared_with_it() {
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let (_run_dir, mcap) = record(dir.path());
    let json = dir.path().join("replay.json");

    // The recorded policy, found from the run folder, on both engines.
    for backend in ["ort", "mlp"] {
        let (code, stdout, r) = replay(&mcap, &["--backend", backend], &json);
        println!("{stdout}");
        assert_eq!(code, 0, "{backend}: {stdout}");
        assert_eq!(r["mode"], "reproduce", "{backend}");
        assert_eq!(r["mismatch_count"], 0, "{backend}: {r}");
        let replayed = r["replayed"].as_u64().unwrap();
        // 8 s at 50 Hz, a few hundred after the set came up; none skipped.
        assert!(replayed > 200, "{backend}: {r}");
        assert_eq!(r["skipped"], 0, "{backend}: {r}");
        assert_eq!(replayed, r["recorded_actions"].as_u64().unwrap());
        assert!(r["max_difference_rad"].as_f64().unwrap() <= 1e-5, "{r}");
        assert!(stdout.contains("REPRODUCED"), "{stdout}");
    }

    // A candidate whose actor output is scaled differently in the observation (a scale of
    // the gyro term), contract intact: compared, and it passes the limits.
    let candidate = altered(
        dir.path(),
        "gyro.toml",
        "kind = \"base_ang_vel\"\nscale = 0.25",
        "kind = \"base_ang_vel\"\nscale = 0.5",
    );
    let page = dir.path().join("replay.html");
    let (code, stdout, r) = replay(
        &mcap,
        &[
            "--policy",
            candidate.to_str().unwrap(),
            "--html",
            page.to_str().unwrap(),
        ],
        &json,
    );
    println!("{stdout}");
    assert_eq!(r["mode"], "candidate");
    let html = std::fs::read_to_string(&page).unwrap();
    assert!(
        html.contains("<svg") && html.contains("l_knee target") && html.contains("PASS"),
        "the page has the verdict and the plot"
    );
    assert_eq!(code, 0, "{stdout}");
    let joints = r["joints"].as_array().unwrap();
    assert_eq!(joints.len(), 6);
    assert!(
        joints.iter().any(|j| j["rms_rad"].as_f64().unwrap() > 0.0),
        "the candidate differs from the recorded policy: {r}"
    );
    assert!(
        stdout.contains("PASS") && stdout.contains("differs most on"),
        "{stdout}"
    );

    // A candidate whose contract the robot refuses fails the replay, naming the key.
    let scaled = altered(
        dir.path(),
        "scaled.toml",
        "scale = 0.25\nclip",
        "scale = 0.5\nclip",
    );
    let (code, stdout, r) = replay(&mcap, &["--policy", scaled.to_str().unwrap()], &json);
    assert_eq!(code, 3, "{stdout}");
    assert!(!r["passed"].as_bool().unwrap());
    assert!(
        r["verdict"]
            .as_str()
            .unwrap()
            .contains("action_scale: policy 0.5"),
        "{r}"
    );

    // A candidate whose actions go beyond its clip (allowed to differ from the robot's, so
    // only its actions judge it) fails on its invalid actions.
    let clipped = altered(
        dir.path(),
        "clipped.toml",
        "clip = 100.0\nlast_action",
        "clip = 0.001\nlast_action",
    );
    let mut text = std::fs::read_to_string(&clipped).unwrap();
    text.push_str("\n[[allowed_difference]]\nkey = \"action_clip\"\nreason = \"a test\"\n");
    std::fs::write(&clipped, text).unwrap();
    let (code, stdout, r) = replay(&mcap, &["--policy", clipped.to_str().unwrap()], &json);
    println!("{stdout}");
    assert_eq!(code, 3, "{stdout}");
    assert!(r["invalid"].as_u64().unwrap() > 0, "{r}");
    assert!(
        r["verdict"].as_str().unwrap().contains("invalid actions"),
        "{r}"
    );
}
