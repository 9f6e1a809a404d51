//! The gap tool on real actuator data: the DFKI simple pendulum's swing-ups (BSD 3-Clause,
//! `data/dfki-simple-pendulum/`), an AK80-6 in MIT mode tracking a trajectory with
//! feed-forward torque. Fit on the DDP run, held out the direct-collocation run (another day's
//! gains, another rate), as `tools/gap/README.md` shows it.

use std::path::{Path, PathBuf};

mod common;
use common::{assert_reproduces, bin};

fn data(file: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data/dfki-simple-pendulum")
        .join(file)
}

fn f(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn real_pendulum_gap_is_found_where_it_is_and_the_report_reproduces() {
    let dir = tempfile::tempdir().unwrap();
    let p = |f: &str| dir.path().join(f);
    let out = bin()
        .args(["diagnose", "--plant"])
        .arg(data("ddp.plant.toml"))
        .arg(data("dircol.plant.toml"))
        .arg("--data")
        .arg(data("ddp.csv"))
        .arg("--heldout")
        .arg(data("dircol.csv"))
        .arg("--json")
        .arg(p("out.json"))
        .arg("--html")
        .arg(p("out.html"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("out.json")).unwrap()).unwrap();
    let h = &json["heldout"];
    let (nominal, aligned, corrected) = (
        f(&h["rms_nominal"]),
        f(&h["rms_aligned"]),
        f(&h["rms_corrected"]),
    );
    // The lab's parameter file is far from its pendulum (1.3 N·m of Coulomb friction): the
    // held-out run, which the fit never saw, is followed several times better once the gap
    // tool's findings are in.
    assert!(
        corrected < aligned && aligned < nominal && corrected < 0.25 * nominal,
        "held-out rms nominal {nominal}, aligned {aligned}, corrected {corrected}"
    );
    let joint = &json["joints"]["pendulum"];
    assert_eq!(joint["no_meaningful_gap"], false);
    let effects = json["effects"].as_array().unwrap();
    let friction = effects
        .iter()
        .find(|e| e["name"] == "friction")
        .unwrap_or_else(|| panic!("friction not named: {}", json["summary"]));
    assert!(f(&friction["params"]["friction"]) < 1.17, "{friction}");
    for e in effects {
        // The keep rule on data the fit never saw, and an interval that holds the value.
        assert!(
            f(&e["heldout_rms_after"]) < f(&e["heldout_rms_before"]),
            "{e}"
        );
        let key = e["params"].as_object().unwrap().values().next().unwrap();
        let ci = e["interval95"].as_array().unwrap();
        assert!(f(&ci[0]) <= f(key) && f(key) <= f(&ci[1]), "{e}");
        // Friction and damping cannot be negative: the interval stops at zero (a symmetric
        // one reached −0.119 N·m here).
        assert!(f(&ci[0]) >= 0.0 && f(&ci[1]).is_finite(), "{e}");
    }
    // The damping range is cornered at its lower bound: the headline says the alignment is
    // not to be trusted and names what could stand in for it.
    let summary = json["summary"].as_str().unwrap();
    assert!(
        summary.starts_with("Alignment at its bound: widen the range or add the effect"),
        "{summary}"
    );
    assert!(summary.contains("damping on pendulum at its lower bound 0.1 (effects that could be standing in for it: damping"), "{summary}");
    assert!(summary.contains("What remains"), "{summary}");
    // The report's trajectories, with the recorded feed-forward and desired velocity, give its
    // held-out figures back.
    let out = bin()
        .args(["simulate", "--plant"])
        .arg(data("ddp.plant.toml"))
        .arg(data("dircol.plant.toml"))
        .arg("--report")
        .arg(p("out.json"))
        .arg("--data")
        .arg(data("ddp.csv"))
        .arg("--heldout")
        .arg(data("dircol.csv"))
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
