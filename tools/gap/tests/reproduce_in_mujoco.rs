//! Every figure of a report is the score of a model the report lists, and a third party gets
//! it back with its own simulator.
//!
//! The "real" recordings are made outside the tool: `tests/mujoco_plant.py` writes the plant's
//! equations again (the README's table) as forces on MuJoCo hinges, integrates them with RK4
//! at 0.5 ms, PD at 1 kHz, and samples at 300 Hz with 0.3 mrad noise. `apf gap diagnose`
//! diagnoses them; the same script then re-simulates every model in the report's `models`
//! over the report's blocks (from `apf gap simulate`'s CSV: its `block` and `heldout`
//! columns), each block from its first recorded sample, and the test compares every figure:
//! per joint nominal, aligned and corrected, block-wise and free-run; `heldout`; each
//! effect's fit and held-out RMS before and after (the models `model_before` and
//! `model_after` name); each `progression` row (the models its `models` name). All must agree
//! within 2 %.
//!
//! Two cases. The knee pair of a real recording whose report did not reproduce: inertia
//! 0.2356 kg·m², damping 9.11 N·m·s/rad, friction 1.04 N·m, gravity 2.41 N·m, kp 150, kd 1, a
//! 0.1–8 Hz chirp, 4 s blocks, every physical parameter given as a range. And three joints
//! with what the alignment alone cannot explain: a 10 ms delay, a 0.03 rad offset (whose
//! first alignment leans on the gravity range), and a torque limit of 12 N·m that the chirp
//! drives into, with friction and gravity on all three.
//!
//! Skipped, saying so, when `.venv/bin/python` (or `$APF_PYTHON`) cannot import `mujoco`.
#![cfg(feature = "mujoco")]

use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_apf-gap"))
}

const TOLERANCE: f64 = 0.02;

fn python() -> Option<PathBuf> {
    let p = std::env::var_os("APF_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python"));
    let ok = Command::new(&p)
        .args(["-c", "import mujoco, numpy"])
        .output()
        .is_ok_and(|o| o.status.success());
    ok.then_some(p)
}

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/mujoco_plant.py")
}

fn run(cmd: &mut Command) {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{cmd:?}: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Makes the recording, diagnoses it, re-simulates the report in MuJoCo and compares every
/// figure. Returns the report.
fn reproduce(py: &Path, name: &str, config: &str, plant: &str) -> serde_json::Value {
    let dir = tempfile::tempdir().unwrap();
    let p = |f: &str| dir.path().join(format!("{name}.{f}"));
    std::fs::write(p("json"), config).unwrap();
    std::fs::write(p("plant.toml"), plant).unwrap();
    run(Command::new(py)
        .arg(script())
        .arg("generate")
        .args([p("json"), p("csv")]));
    run(bin()
        .arg("diagnose")
        .arg("--plant")
        .arg(p("plant.toml"))
        .arg("--data")
        .arg(p("csv"))
        .arg("--json")
        .arg(p("report.json")));
    run(bin()
        .arg("simulate")
        .arg("--plant")
        .arg(p("plant.toml"))
        .arg("--report")
        .arg(p("report.json"))
        .arg("--data")
        .arg(p("csv"))
        .arg("--out")
        .arg(p("sim.csv")));
    run(Command::new(py)
        .arg(script())
        .arg("check")
        .args([p("report.json"), p("sim.csv"), p("check.json")])
        .arg("--data")
        .arg(p("csv"))
        .args(["--rate-hz", "1000"]));
    let report = json(&p("report.json"));
    let check = json(&p("check.json"));
    let mut failures = Vec::new();
    let mut compared = 0usize;
    let mut cmp = |what: String, reported: &serde_json::Value, resimulated: f64| {
        let r = reported.as_f64().unwrap_or(f64::NAN);
        let rel = (r - resimulated).abs() / resimulated.max(1e-12);
        compared += 1;
        eprintln!(
            "{what:<58} report {r:.7} MuJoCo {resimulated:.7} ({:.3} %)",
            100.0 * rel
        );
        if rel.is_nan() || rel > TOLERANCE {
            failures.push(format!("{what}: report {r}, MuJoCo {resimulated}"));
        }
    };
    // The RMS over the joints given (joint → model name) of one figure of the check; every
    // joint has the same held-out and fit samples, so it is the mean square.
    let over = |models: &serde_json::Value, figure: &str| -> f64 {
        let m = models.as_object().expect("a joint → model table");
        assert!(!m.is_empty());
        let ss: f64 = m
            .iter()
            .map(|(j, name)| {
                let name = name.as_str().unwrap();
                let v = check[j][name][figure].as_f64();
                v.unwrap_or_else(|| panic!("{j}: model `{name}` is not in the report's models"))
                    .powi(2)
            })
            .sum();
        (ss / m.len() as f64).sqrt()
    };
    let joints = report["joints"].as_object().unwrap();
    let all = |model: &str| {
        serde_json::Value::Object(
            joints
                .keys()
                .map(|j| (j.clone(), serde_json::Value::from(model)))
                .collect(),
        )
    };
    for (j, v) in joints {
        for m in ["nominal", "aligned", "corrected"] {
            for (suffix, figure) in [("", "heldout"), ("_free_run", "heldout_free_run")] {
                let field = format!("rms_{m}{suffix}");
                cmp(
                    format!("{name}: joints.{j}.{field}"),
                    &v[&field],
                    check[j][m][figure].as_f64().unwrap(),
                );
            }
        }
    }
    for m in ["nominal", "aligned", "corrected"] {
        for (suffix, figure) in [("", "heldout"), ("_free_run", "heldout_free_run")] {
            let field = format!("rms_{m}{suffix}");
            cmp(
                format!("{name}: heldout.{field}"),
                &report["heldout"][&field],
                over(&all(m), figure),
            );
        }
    }
    for e in report["effects"].as_array().unwrap() {
        let n = e["name"].as_str().unwrap();
        for (side, model) in [("before", "model_before"), ("after", "model_after")] {
            for (set, figure) in [("heldout", "heldout"), ("fit", "fit")] {
                let field = format!("{set}_rms_{side}");
                cmp(
                    format!("{name}: effect {n} {field}"),
                    &e[&field],
                    over(&e[model], figure),
                );
            }
        }
    }
    for st in report["progression"].as_array().unwrap() {
        let label = st["model"].as_str().unwrap();
        for (field, figure) in [
            ("heldout_rms", "heldout"),
            ("heldout_rms_free_run", "heldout_free_run"),
        ] {
            cmp(
                format!("{name}: progression `{label}` {field}"),
                &st[field],
                over(&st["models"], figure),
            );
        }
    }
    // The aligned values the report states are the model `aligned` it scores.
    for a in report["alignment"].as_array().unwrap() {
        let (j, k) = (a["joint"].as_str().unwrap(), a["param"].as_str().unwrap());
        assert_eq!(a["value"], report["models"][j]["aligned"][k], "{j}.{k}");
        assert_eq!(report["aligned"][j][k], a["value"], "{j}.{k}");
        assert_eq!(
            a["value_corrected"], report["models"][j]["corrected"][k],
            "{j}.{k}"
        );
    }
    assert!(
        compared >= 6 * joints.len() + 10,
        "{compared} figures compared"
    );
    assert!(
        failures.is_empty(),
        "{name}: figures MuJoCo does not reproduce within {} %:\n{}",
        100.0 * TOLERANCE,
        failures.join("\n")
    );
    report
}

const CONTROL: &str = "[control]\nkp = 150.0\nkd = 1.0\nrate_hz = 1000.0\n";

#[test]
fn a_friction_gravity_heavy_damping_knee_pair_reproduces_in_mujoco() {
    let Some(py) = python() else {
        eprintln!(
            "skipped: no Python with mujoco and numpy at .venv/bin/python or $APF_PYTHON \
             (tools/scripts/setup.sh makes the venv)"
        );
        return;
    };
    let joint = |bias: f64, amp: f64| {
        format!(
            r#"{{"inertia": 0.2356, "damping": 9.11, "friction": 1.04, "gravity": 2.41,
                "torque_limit": 200, "velocity_limit": 30, "kp": 150, "kd": 1,
                "command": {{"f0_hz": 0.1, "f1_hz": 8, "amplitude_rad": {amp}, "bias_rad": {bias}}}}}"#
        )
    };
    let config = format!(
        r#"{{"seed": 3, "sample_hz": 300, "duration_s": 40, "rate_hz": 1000, "noise_rad": 0.0003,
            "joints": {{"l_knee": {}, "r_knee": {}}}}}"#,
        joint(0.0, 0.3),
        joint(0.3, 0.2)
    );
    let mut plant = CONTROL.to_string();
    for j in ["l_knee", "r_knee"] {
        plant.push_str(&format!(
            "[joints.{j}]\ninertia = [0.15, 0.3]\ndamping = [5.0, 12.0]\nfriction = [0.5, 1.5]\n\
             gravity = [1.5, 3.0]\ntorque_limit = 200.0\nvelocity_limit = 30.0\n"
        ));
    }
    let report = reproduce(&py, "knees", &config, &plant);
    // The alignment finds the truth, and the tool names nothing on top of it.
    assert!(report["effects"].as_array().unwrap().is_empty(), "{report}");
    for j in ["l_knee", "r_knee"] {
        let a = &report["aligned"][j];
        for (k, truth) in [
            ("inertia", 0.2356),
            ("damping", 9.11),
            ("friction", 1.04),
            ("gravity", 2.41),
        ] {
            let v = a[k].as_f64().unwrap();
            assert!((v - truth).abs() < 0.02 * truth, "{j}.{k} = {v}");
        }
    }
}

#[test]
fn delay_offset_and_a_binding_torque_limit_reproduce_in_mujoco() {
    let Some(py) = python() else {
        eprintln!(
            "skipped: no Python with mujoco and numpy at .venv/bin/python or $APF_PYTHON \
             (tools/scripts/setup.sh makes the venv)"
        );
        return;
    };
    let config = r#"{"seed": 5, "sample_hz": 300, "duration_s": 40, "rate_hz": 1000, "noise_rad": 0.0003,
 "joints": {
  "l_hip_pitch": {"inertia": 0.12, "damping": 0.8, "friction": 0.5, "gravity": 3.0,
      "torque_limit": 80, "velocity_limit": 30, "delay": 0.010, "kp": 150, "kd": 1,
      "command": {"f0_hz": 0.1, "f1_hz": 6, "amplitude_rad": 0.3}},
  "l_knee": {"inertia": 0.2356, "damping": 9.11, "friction": 1.04, "gravity": 2.41,
      "torque_limit": 200, "velocity_limit": 30, "offset": 0.03, "kp": 150, "kd": 1,
      "command": {"f0_hz": 0.1, "f1_hz": 8, "amplitude_rad": 0.3, "bias_rad": 0.4}},
  "l_ankle_pitch": {"inertia": 0.05, "damping": 0.5, "friction": 0.3, "gravity": 1.0,
      "torque_limit": 12, "velocity_limit": 30, "kp": 150, "kd": 1,
      "command": {"f0_hz": 0.1, "f1_hz": 6, "amplitude_rad": 0.35}}}}"#;
    let plant = format!(
        "{CONTROL}[joints.l_hip_pitch]\ninertia = [0.09, 0.15]\ndamping = 0.8\n\
         friction = [0.2, 0.8]\ngravity = 3.0\ntorque_limit = 80.0\nvelocity_limit = 30.0\n\
         [joints.l_knee]\ninertia = [0.15, 0.3]\ndamping = [5.0, 12.0]\nfriction = [0.5, 1.5]\n\
         gravity = [1.5, 3.0]\ntorque_limit = 200.0\nvelocity_limit = 30.0\n\
         [joints.l_ankle_pitch]\ninertia = 0.05\ndamping = 0.5\nfriction = [0.1, 0.5]\n\
         gravity = 1.0\ntorque_limit = 12.0\nvelocity_limit = 30.0\n"
    );
    let report = reproduce(&py, "effects", config, &plant);
    let names: Vec<&str> = report["effects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["name"].as_str().unwrap())
        .collect();
    assert!(
        names.contains(&"delay") && names.contains(&"offset"),
        "{names:?}"
    );
    // The step the effects' refit of the ranged parameters takes is a row of its own.
    let stages: Vec<&str> = report["progression"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["model"].as_str().unwrap())
        .collect();
    assert_eq!(stages[..3], ["nominal", "aligned", "aligned (refit)"]);
}
