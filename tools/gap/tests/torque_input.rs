//! Torque input (`[control] input = "torque"`): the joint is driven by the torque the log
//! commanded (`<joint>.tau`), not by a PD on a desired angle. "Real" data from the tool's own
//! plant driven by a torque chirp with a hidden Coulomb friction, read from a CSV without any
//! desired angle, diagnosed through the command line.

use gap::data::{JointSeries, Recording};
use gap::plant::{DEFAULT_MAX_STEP_S, InitialState, Plant, Setpoints, simulate};

mod common;
use common::{assert_reproduces, bin};

const PLANT: &str = "[control]\ninput = \"torque\"\nrate_hz = 1000.0\n\n[joints.arm]\n\
    inertia = 0.05\ndamping = 0.02\nfriction = 0.05\ngravity = 1.2\ntorque_limit = 8.0\n\
    velocity_limit = 30.0\n";

/// A torque chirp 0.2 → 4 Hz of ±0.9 N·m (three quarters of the gravity torque: the arm swings, with
/// reversals) on the truth model, sampled at 500 Hz with 0.2 mrad noise.
fn recording(truth: &gap::plant::JointModel, seconds: f64, phase: f64) -> Recording {
    let n = (seconds * 500.0) as usize;
    let t: Vec<f64> = (0..n).map(|i| i as f64 / 500.0).collect();
    let (f0, f1): (f64, f64) = (0.2, 4.0);
    let k = (f1 / f0).ln() / seconds;
    let tau: Vec<f64> = t
        .iter()
        .map(|&t| 0.9 * (phase + 2.0 * std::f64::consts::PI * f0 * ((k * t).exp() - 1.0) / k).sin())
        .collect();
    let mut q = vec![0.0; n];
    let setpoints = Setpoints {
        q_des_rad: &vec![0.0; n],
        dq_des_rad_s: None,
        tau_ff_nm: Some(&tau),
    };
    let init = InitialState {
        recorded_q_rad: 0.0,
        dq_rad_s: 0.0,
        direction: 0.0,
    };
    simulate(
        truth,
        1000.0,
        DEFAULT_MAX_STEP_S * 0.1,
        &t,
        setpoints,
        0..n,
        init,
        &mut q,
        None,
    );
    // Deterministic noise, σ ≈ 0.2 mrad.
    let mut s = 12345u64;
    for x in &mut q {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        *x += 0.2e-3 * 3f64.sqrt() * (2.0 * ((s >> 11) as f64 / (1u64 << 53) as f64) - 1.0);
    }
    Recording {
        t_s: t,
        joints: vec![JointSeries {
            name: "arm".into(),
            q_des_rad: q.clone(),
            q_rad: q,
            dq_rad_s: None,
            tau_nm: Some(tau),
            dq_des_rad_s: None,
            tau_ff_nm: None,
        }],
    }
}

/// The recording as a CSV with no desired angle: `t,arm.q,arm.tau`.
fn torque_csv(r: &Recording) -> String {
    let j = &r.joints[0];
    let tau = j.tau_nm.as_ref().unwrap();
    let mut s = String::from("t,arm.q,arm.tau\n");
    for i in 0..r.t_s.len() {
        s.push_str(&format!(
            "{:.6},{:.7},{:.5}\n",
            r.t_s[i], j.q_rad[i], tau[i]
        ));
    }
    s
}

#[test]
fn a_torque_driven_joint_is_diagnosed_from_its_logged_torque() {
    let plant = Plant::from_toml_str(PLANT).unwrap();
    assert_eq!(plant.input, gap::plant::Input::Torque);
    let truth = plant.joints[0]
        .nominal_model()
        .with(gap::plant::ParamKey::Friction, 0.35);
    let dir = tempfile::tempdir().unwrap();
    let p = |f: &str| dir.path().join(f);
    std::fs::write(p("plant.toml"), PLANT).unwrap();
    std::fs::write(p("fit.csv"), torque_csv(&recording(&truth, 40.0, 0.0))).unwrap();
    std::fs::write(p("held.csv"), torque_csv(&recording(&truth, 20.0, 1.0))).unwrap();
    let out = bin()
        .args(["diagnose", "--plant"])
        .arg(p("plant.toml"))
        .arg("--data")
        .arg(p("fit.csv"))
        .arg("--heldout")
        .arg(p("held.csv"))
        .arg("--json")
        .arg(p("out.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("out.json")).unwrap()).unwrap();
    assert_eq!(json["input"], "torque", "{json}");
    let effects = json["effects"].as_array().unwrap();
    let friction = effects
        .iter()
        .find(|e| e["name"] == "friction")
        .unwrap_or_else(|| panic!("friction not named: {err}"));
    let v = friction["params"]["friction"].as_f64().unwrap();
    assert!((v - 0.35).abs() < 0.25 * 0.35, "friction {v}: {err}");
    let h = &json["heldout"];
    let (nominal, corrected) = (
        h["rms_nominal"].as_f64().unwrap(),
        h["rms_corrected"].as_f64().unwrap(),
    );
    assert!(corrected < 0.2 * nominal, "{nominal} -> {corrected}: {err}");
    // `simulate` drives the same plant with the logged torque and gives the figures back.
    let out = bin()
        .args(["simulate", "--plant"])
        .arg(p("plant.toml"))
        .arg("--report")
        .arg(p("out.json"))
        .arg("--data")
        .arg(p("fit.csv"))
        .arg("--heldout")
        .arg(p("held.csv"))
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
    // Under position input the same file has no joint (no `q_des`), and a torque plant
    // refuses a PD.
    let pos = PLANT.replace("input = \"torque\"\n", "kp = 30.0\nkd = 1.0\n");
    std::fs::write(p("pos.toml"), pos).unwrap();
    let out = bin()
        .args(["diagnose", "--plant"])
        .arg(p("pos.toml"))
        .arg("--data")
        .arg(p("fit.csv"))
        .arg("--json")
        .arg(p("x.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("q_des"), "{err}");
    let e = Plant::from_toml_str(&PLANT.replace("rate_hz", "kp = 5.0\nrate_hz")).unwrap_err();
    assert!(
        e.to_string().contains("control.kp") && e.to_string().contains("no PD"),
        "{e}"
    );
}

#[test]
fn without_the_logged_torque_a_torque_plant_is_refused_naming_the_joint() {
    let plant = Plant::from_toml_str(PLANT).unwrap();
    let truth = plant.joints[0].nominal_model();
    let mut r = recording(&truth, 20.0, 0.0);
    r.joints[0].tau_nm = None;
    let e = gap::diagnose::diagnose(
        &plant,
        &r,
        None,
        &gap::diagnose::DiagnoseOptions::default(),
        &|_, _| {},
    )
    .unwrap_err();
    assert!(e.to_string().contains("`arm.tau`"), "{e}");
}
