//! The gap tool's torque input on real data: the DFKI double pendulum's system-identification
//! runs (BSD 3-Clause, `data/dfki-double-pendulum/`), two AK80-6 drives commanded in torque.
//! Fit on one run, held out the other, as `tools/gap/README.md` shows it. The gap plant has
//! no coupling between joints: what it reports on a coupled arm is checked as the README
//! states it, shortfall included.

use std::path::{Path, PathBuf};

mod common;
use common::{assert_reproduces, bin};

fn data(file: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data/dfki-double-pendulum")
        .join(file)
}

fn f(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn double_pendulum_diagnosed_from_its_commanded_torque_as_the_readme_states() {
    let dir = tempfile::tempdir().unwrap();
    let p = |f: &str| dir.path().join(f);
    let args = |cmd: &str| {
        let mut c = bin();
        c.args([cmd, "--plant"])
            .arg(data("plant.toml"))
            .arg("--data")
            .arg(data("sysid00.csv"))
            .arg("--heldout")
            .arg(data("sysid01.csv"));
        c
    };
    let out = args("diagnose")
        .arg("--json")
        .arg(p("out.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("out.json")).unwrap()).unwrap();
    assert_eq!(json["input"], "torque");
    let h = &json["heldout"];
    let (nominal, corrected) = (f(&h["rms_nominal"]), f(&h["rms_corrected"]));
    // What the README states. Each joint alone, with the other straight and still, is not
    // this arm: both joints stay hundreds of times their noise away from the held-out run.
    for name in ["shoulder", "elbow"] {
        let j = &json["joints"][name];
        assert!(
            f(&j["rms_corrected"]) > 100.0 * f(&j["noise_rad"]),
            "{name}: {j}"
        );
        assert!(f(&j["rms_nominal"]) > 0.2, "{name}: {j}");
    }
    // The effects found stand in for the coupling: they buy less than a tenth of the held-out
    // error, and none is found on the shoulder.
    assert!(
        corrected <= nominal && corrected > 0.9 * nominal,
        "{nominal} -> {corrected}"
    );
    let effects = json["effects"].as_array().unwrap();
    assert!(
        effects
            .iter()
            .all(|e| e["joints"] == serde_json::json!(["elbow"])),
        "{}",
        json["summary"]
    );
    // The report's held-out figures come back from `apf gap simulate`'s trajectories, driven
    // by the logged torque.
    let out = args("simulate")
        .arg("--report")
        .arg(p("out.json"))
        .arg("--out")
        .arg(p("sim.csv"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_reproduces(&json, &p("sim.csv"), "");
}
