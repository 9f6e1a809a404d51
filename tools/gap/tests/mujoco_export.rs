//! What `apf gap diagnose` finds, exported by `apf gap export`, holds in
//! MuJoCo. The "real" joints are MuJoCo's own (a hung rig of pendulum hinges with a heavier
//! rotor and a 12 ms delay the nominal lacks); the gap tool diagnoses them against its nominal
//! plant, the export writes its findings into the nominal MJCF and sim config, and the
//! exported pair, replayed in MuJoCo on the held-out blocks, must score within 10 % of what the
//! tool reported for its corrected model (and the nominal pair within 10 % of its nominal).
//!
//! The rig integrates with RK4: MuJoCo's default semi-implicit Euler at 0.2 ms put its angle
//! about half a step behind the exact solution (0.2 mrad RMS between the tool's plant and
//! MuJoCo at the same parameters, as large as the sensor noise). It has no Coulomb friction:
//! MuJoCo's `frictionloss` is a dry-friction constraint where the gap plant's friction is
//! tanh-smoothed over 0.05 rad/s, and 0.02 N·m of it made the two differ by 12 % of the
//! corrected figure (0.228 against 0.260 mrad). Measured with this test, 2026-12-24: with
//! neither, they agree to 0.01 % (corrected 0.21355 against 0.21353 mrad).
#![cfg(feature = "mujoco")]

use std::path::Path;
use std::process::Command;

use gap::data::{JointSeries, Recording};
use gap::excite::{ExciteConfig, JointRange, excitation};

const JOINTS: [&str; 2] = ["l_hip_abad", "l_hip_pitch"];
/// Pendulum bob mass, kg, and arm, m: gravity amplitude m·g·l, inertia m·l² + armature.
const BOB_KG: f64 = 0.5;
const ARM_M: f64 = 0.1;
const NOMINAL_INERTIA: f64 = 0.1;
const TRUE_INERTIA: f64 = 0.11;
const TRUE_DELAY_S: f64 = 0.012;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_apf-gap"))
}

/// Six hinges on a fixed base, each a pendulum (rotor inertia `armature`), one motor each.
fn rig(armature: f64) -> String {
    let mut bodies = String::new();
    for (i, name) in robots::agile_pf_joint_names().iter().enumerate() {
        bodies.push_str(&format!(
            "    <body name=\"b{i}\" pos=\"{i} 0 0\">\n      <joint name=\"{name}\"/>\n      \
             <inertial pos=\"0 0 -{ARM_M}\" mass=\"{BOB_KG}\" diaginertia=\"1e-9 1e-9 1e-9\"/>\n    \
             </body>\n"
        ));
    }
    let motors: String = robots::agile_pf_joint_names()
        .iter()
        .map(|n| format!("    <motor name=\"{n}\" joint=\"{n}\"/>\n"))
        .collect();
    format!(
        "<mujoco model=\"rig\">\n  <option timestep=\"0.0005\" integrator=\"RK4\"/>\n  <default>\n    <joint \
         type=\"hinge\" axis=\"0 1 0\" armature=\"{armature}\" damping=\"0.1\" \
         frictionloss=\"0\"/>\n  </default>\n  <worldbody>\n{bodies}    <site name=\"imu\"/>\n  \
         </worldbody>\n  <actuator>\n{motors}  </actuator>\n  <sensor>\n    <gyro name=\"imu_gyro\" \
         site=\"imu\"/>\n    <accelerometer name=\"imu_accel\" site=\"imu\"/>\n    <framequat \
         name=\"imu_quat\" objtype=\"site\" objname=\"imu\"/>\n  </sensor>\n</mujoco>\n"
    )
}

/// The simulators' config of the nominal: the shipped one without its torque-speed falloff
/// and command delay (the plant file states neither).
fn base_config() -> String {
    let text = sim::config::SHIPPED_TOML
        .replace("no_load_speed_rad_s = 15.0", "no_load_speed_rad_s = inf")
        .replace("delay_s = 0.001 ", "delay_s = 0.0 ")
        .replace("friction_nm = 0.02", "friction_nm = 0.0");
    assert_ne!(text, sim::config::SHIPPED_TOML);
    text
}

fn plant_toml() -> String {
    let mut s = String::from("[control]\nkp = 30.0\nkd = 1.5\nrate_hz = 500.0\n");
    let g = BOB_KG * 9.81 * ARM_M;
    for name in JOINTS {
        s.push_str(&format!(
            "[joints.{name}]\ninertia = [{}, {}]\ndamping = 0.1\nfriction = 0.0\ngravity = {g}\n\
             torque_limit = 90\nvelocity_limit = 15.0\n",
            0.85 * NOMINAL_INERTIA,
            1.15 * NOMINAL_INERTIA
        ));
    }
    s
}

/// The "real" recording: the rig with the true rotor and delay, run freely from rest over the
/// excitation, with 0.2 mrad noise and a 16-bit encoder's steps.
fn recording(dir: &Path) -> Recording {
    let xml = dir.join("truth.xml");
    std::fs::write(&xml, rig(TRUE_INERTIA - BOB_KG * ARM_M * ARM_M)).unwrap();
    let mut robot =
        sim_mujoco::MjRobot::from_xml_file(&xml, &sim_mujoco::ModelNames::default()).unwrap();
    let truth = sim::config::SimConfig::from_toml(&base_config(), "base").unwrap();
    let mut params = std::array::from_fn(|i| truth.actuator_of(i));
    for p in &mut params {
        p.delay_s = TRUE_DELAY_S;
    }
    let setup = sim_mujoco::ReplaySetup {
        params,
        offsets_rad: [0.0; 6],
        rate_hz: 500.0,
    };
    let cfg = ExciteConfig {
        rate_hz: 200.0,
        ..ExciteConfig::short(24.0)
    };
    let ranges = [0.2, -0.2].map(|home| JointRange {
        home_rad: home,
        lo_rad: home - 0.6,
        hi_rad: home + 0.6,
        velocity_limit_rad_s: 15.0,
    });
    let (t, cols) = excitation(&cfg, &ranges).unwrap();
    let zero = vec![0.0; t.len()];
    let joints: Vec<sim_mujoco::ReplayJoint<'_>> = cols
        .iter()
        .enumerate()
        .map(|(k, q_des)| sim_mujoco::ReplayJoint {
            index: k,
            q_des_rad: q_des,
            q_rad: q_des,
            dq_rad_s: &zero,
            kp_nm_per_rad: 30.0,
            kd_nms_per_rad: 1.5,
        })
        .collect();
    let clean = sim_mujoco::replay_block(&mut robot, &setup, &t, &joints, 0..t.len());
    let mut rng = gap::rng::Rng::new(7);
    let step = std::f64::consts::TAU / 65536.0;
    Recording {
        joints: JOINTS
            .iter()
            .zip(cols)
            .zip(clean)
            .map(|((name, q_des), q)| JointSeries {
                name: name.to_string(),
                q_des_rad: q_des,
                q_rad: q
                    .iter()
                    .map(|v| ((v + 0.0002 * rng.normal()) / step).round() * step)
                    .collect(),
                dq_rad_s: None,
                tau_nm: None,
                dq_des_rad_s: None,
                tau_ff_nm: None,
            })
            .collect(),
        t_s: t,
    }
}

fn run(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{err}");
    err
}

/// Per joint, the held-out RMS of the `<joint>.mujoco` column of `apf gap simulate`'s CSV.
fn mujoco_rms(csv: &Path) -> Vec<f64> {
    let text = std::fs::read_to_string(csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<f64>> = lines
        .map(|l| {
            l.split(',')
                .map(|x| x.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .filter(|r: &Vec<f64>| r[3] == 1.0)
        .collect();
    assert!(!rows.is_empty());
    JOINTS
        .iter()
        .map(|j| {
            let (q, m) = (col(&format!("{j}.q")), col(&format!("{j}.mujoco")));
            let sse: f64 = rows.iter().map(|r| (r[m] - r[q]).powi(2)).sum();
            (sse / rows.len() as f64).sqrt()
        })
        .collect()
}

#[test]
fn an_exported_model_scores_in_mujoco_what_the_gap_tool_reported() {
    let dir = tempfile::tempdir().unwrap();
    let p = |f: &str| dir.path().join(f);
    std::fs::write(p("plant.toml"), plant_toml()).unwrap();
    std::fs::write(p("fit.csv"), recording(dir.path()).to_csv()).unwrap();
    std::fs::write(
        p("nominal.xml"),
        rig(NOMINAL_INERTIA - BOB_KG * ARM_M * ARM_M),
    )
    .unwrap();
    std::fs::write(p("base.toml"), base_config()).unwrap();
    run(bin()
        .args(["diagnose", "--plant"])
        .arg(p("plant.toml"))
        .arg("--data")
        .arg(p("fit.csv"))
        .arg("--json")
        .arg(p("out.json")));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("out.json")).unwrap()).unwrap();
    // The diagnosis found the delay and the rotor.
    for j in JOINTS {
        let c = &report["models"][j]["corrected"];
        let delay = c["delay"].as_f64().unwrap();
        let inertia = c["inertia"].as_f64().unwrap();
        assert!(
            (delay - TRUE_DELAY_S).abs() < 0.1 * TRUE_DELAY_S,
            "{j}: delay {delay}"
        );
        assert!(
            (inertia - TRUE_INERTIA).abs() < 0.03 * TRUE_INERTIA,
            "{j}: inertia {inertia}"
        );
    }
    let err = run(bin()
        .args(["export", "--report"])
        .arg(p("out.json"))
        .arg("--mjcf")
        .arg(p("nominal.xml"))
        .arg("--out")
        .arg(p("aligned.xml"))
        .arg("--sim-config")
        .arg(p("base.toml"))
        .arg("--sim-out")
        .arg(p("aligned.toml")));
    assert!(err.contains("l_hip_abad armature"), "{err}");
    let aligned = sim::config::SimConfig::load(&p("aligned.toml")).unwrap();
    assert!((aligned.actuator_of(0).delay_s - TRUE_DELAY_S).abs() < 0.1 * TRUE_DELAY_S);
    assert_eq!(
        aligned.actuator_of(3).delay_s,
        0.0,
        "a joint the report lacks is untouched"
    );
    let simulate = |xml: &str, config: &str, csv: &str| {
        run(bin()
            .args(["simulate", "--plant"])
            .arg(p("plant.toml"))
            .arg("--report")
            .arg(p("out.json"))
            .arg("--data")
            .arg(p("fit.csv"))
            .arg("--out")
            .arg(p(csv))
            .arg("--mjcf")
            .arg(p(xml))
            .arg("--sim-config")
            .arg(p(config)))
    };
    let err = simulate("aligned.xml", "aligned.toml", "aligned.csv");
    assert!(err.contains("in MuJoCo"), "{err}");
    let corrected = mujoco_rms(&p("aligned.csv"));
    simulate("nominal.xml", "base.toml", "nominal.csv");
    let nominal = mujoco_rms(&p("nominal.csv"));
    for (k, j) in JOINTS.iter().enumerate() {
        let rep = &report["joints"][j];
        let (rep_nominal, rep_corrected) = (
            rep["rms_nominal"].as_f64().unwrap(),
            rep["rms_corrected"].as_f64().unwrap(),
        );
        eprintln!(
            "{j}: held-out rms nominal {rep_nominal:.6} (MuJoCo {:.6}), corrected \
             {rep_corrected:.6} (MuJoCo {:.6}) rad",
            nominal[k], corrected[k]
        );
        assert!(
            rep_corrected < 0.2 * rep_nominal,
            "{j}: the gap did not shrink in the tool ({rep_nominal} -> {rep_corrected})"
        );
        assert!(
            (corrected[k] - rep_corrected).abs() <= 0.1 * rep_corrected,
            "{j}: exported model in MuJoCo {} rad, the tool's corrected {rep_corrected} rad",
            corrected[k]
        );
        assert!(
            (nominal[k] - rep_nominal).abs() <= 0.1 * rep_nominal,
            "{j}: nominal model in MuJoCo {} rad, the tool's nominal {rep_nominal} rad",
            nominal[k]
        );
    }
}
