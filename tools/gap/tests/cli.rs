//! End to end through the `apf-gap` binary: generated data with a hidden effect is written to
//! files, `diagnose` reads them and writes the JSON and HTML reports, which are checked
//! against the contract and the hidden answer.

use std::path::Path;

use gap::effects::Effect;
use gap::selftest::{SelftestConfig, make_case};

mod common;
use common::{assert_reproduces, bin};

fn write_case(dir: &Path, effect: Effect, seed: u64) -> gap::selftest::Case {
    let cfg = SelftestConfig {
        duration_s: 24.0,
        joints: 2,
        rate_hz: 200.0,
    };
    let case = make_case(Some(effect), seed, &cfg);
    std::fs::write(
        dir.join("plant.toml"),
        case.plant.to_toml_string(case.control.0, case.control.1),
    )
    .unwrap();
    std::fs::write(dir.join("fit.csv"), case.fit.to_csv()).unwrap();
    case
}

#[test]
fn diagnose_writes_the_contract_json_and_html() {
    let dir = tempfile::tempdir().unwrap();
    let case = write_case(dir.path(), Effect::Delay, 11);
    let out = bin()
        .args(["diagnose", "--plant"])
        .arg(dir.path().join("plant.toml"))
        .arg("--data")
        .arg(dir.path().join("fit.csv"))
        .arg("--json")
        .arg(dir.path().join("out.json"))
        .arg("--html")
        .arg(dir.path().join("out.html"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("out.json")).unwrap())
            .unwrap();
    let mut top: Vec<&str> = json
        .as_object()
        .unwrap()
        .keys()
        .map(|k| k.as_str())
        .collect();
    top.sort();
    assert_eq!(
        top,
        [
            "aligned",
            "alignment",
            "effects",
            "heldout",
            "input",
            "joints",
            "models",
            "progression",
            "remaining",
            "summary"
        ]
    );
    assert_eq!(json["input"], "position");
    // What remains is named, and the progression runs nominal → aligned → each effect, its
    // last row the corrected model.
    assert!(
        json["summary"]
            .as_str()
            .unwrap()
            .starts_with("What remains after alignment and effects"),
        "{}",
        json["summary"]
    );
    let remaining = &json["remaining"];
    let worst = remaining["joint"].as_str().unwrap();
    for (_, j) in json["joints"].as_object().unwrap() {
        assert!(j["rms_corrected"].as_f64() <= json["joints"][worst]["rms_corrected"].as_f64());
    }
    let stages = json["progression"].as_array().unwrap();
    let models: Vec<&str> = stages
        .iter()
        .map(|s| s["model"].as_str().unwrap())
        .collect();
    assert_eq!(models[..2], ["nominal", "aligned"]);
    // The ranged parameters as the effects' refit left them, when that differs.
    let refit = usize::from(models[2] == "aligned (refit)");
    assert_eq!(
        models.len(),
        2 + refit + json["effects"].as_array().unwrap().len()
    );
    assert!(
        models[2 + refit..].iter().all(|m| *m == "+ delay"),
        "{models:?}"
    );
    // Each row names the model it scores on each joint, and the report lists it.
    for st in stages {
        for (j, m) in st["models"].as_object().unwrap() {
            assert!(
                json["models"][j][m.as_str().unwrap()].is_object(),
                "{j}: {m}"
            );
        }
    }
    let last = stages.last().unwrap();
    let close = |a: &serde_json::Value, b: &serde_json::Value| {
        (a.as_f64().unwrap() - b.as_f64().unwrap()).abs() < 1e-12
    };
    assert!(close(
        &last["heldout_rms"],
        &json["heldout"]["rms_corrected"]
    ));
    assert!(close(
        &last["heldout_rms_free_run"],
        &json["heldout"]["rms_corrected_free_run"]
    ));
    assert!(close(
        &stages[0]["heldout_rms"],
        &json["heldout"]["rms_nominal"]
    ));
    // A free run drifts where a block restarts from the recording: never better nominally.
    assert!(
        json["heldout"]["rms_nominal_free_run"].as_f64().unwrap()
            >= 0.5 * json["heldout"]["rms_nominal"].as_f64().unwrap()
    );
    for (name, j) in json["joints"].as_object().unwrap() {
        assert!(case.fit.joint(name).is_some());
        let keys: Vec<&str> = j.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        assert_eq!(keys.len(), 10, "{keys:?}");
        // A hidden delay acts everywhere: nothing the held-out data cannot test.
        assert_eq!(j["unexercised"], serde_json::json!([]), "{name}");
        assert!(j["noise_rad"].as_f64().unwrap() > 0.0);
        assert_eq!(j["no_meaningful_gap"], false, "a hidden delay is a gap");
        assert!(j["rms_nominal"].as_f64().unwrap() > 0.0);
        assert!(j["rms_corrected"].as_f64().unwrap() > 0.0);
        assert!(!j["where"].as_str().unwrap().is_empty());
    }
    assert_eq!(json["heldout"]["source"], "split");
    assert!(
        json["heldout"]["rms_corrected"].as_f64().unwrap()
            < 0.5 * json["heldout"]["rms_nominal"].as_f64().unwrap()
    );
    let effects = json["effects"].as_array().unwrap();
    assert!(!effects.is_empty());
    let mut named = Vec::new();
    for e in effects {
        assert_eq!(e["name"], "delay");
        let keys: Vec<&str> = e.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        for k in [
            "name",
            "joints",
            "params",
            "fit_rms_before",
            "fit_rms_after",
            "heldout_rms_before",
            "heldout_rms_after",
            "interval95",
            "tolerance",
            "heldout_gap_share",
            "why",
            "alternatives",
            "model_before",
            "model_after",
        ] {
            assert!(keys.contains(&k), "{k} missing");
        }
        assert_eq!(keys.len(), 14);
        let d = e["params"]["delay"].as_f64().unwrap();
        let ci = e["interval95"].as_array().unwrap();
        let (lo, hi) = (ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap());
        assert!(lo < d && d < hi, "{d} outside its interval {lo}..{hi}");
        let tol = e["tolerance"]["interval"].as_array().unwrap();
        assert!(d > tol[1].as_f64().unwrap(), "named inside its tolerance");
        assert!(e["heldout_gap_share"].as_f64().unwrap() >= 0.3);
        for j in e["joints"].as_array().unwrap() {
            let name = j.as_str().unwrap().to_string();
            let idx = case.fit.joints.iter().position(|s| s.name == name).unwrap();
            let truth = case.truth[idx].delay_s;
            assert!((d - truth).abs() <= 0.25 * truth, "{d} vs {truth}");
            // The interval holds the hidden value, and no negative delay.
            assert!(lo <= truth && truth <= hi, "{truth} outside {lo}..{hi}");
            assert!(lo >= 0.0, "{lo}");
            named.push(name);
        }
        assert!(e["heldout_rms_after"].as_f64() < e["heldout_rms_before"].as_f64());
    }
    named.sort();
    let mut want = case.hidden_joints.clone();
    want.sort();
    assert_eq!(named, want);
    let html = std::fs::read_to_string(dir.path().join("out.html")).unwrap();
    assert!(html.contains("<svg") && html.contains("time overlay") && html.contains("per band"));
    assert!(html.contains("by regime"));
}

#[test]
fn heldout_file_is_used_and_bad_input_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let case = write_case(dir.path(), Effect::Offset, 3);
    // The fit file's second half serves as a held-out file.
    let csv = case.fit.to_csv();
    let lines: Vec<&str> = csv.lines().collect();
    let held = format!("{}\n{}\n", lines[0], lines[lines.len() / 2..].join("\n"));
    std::fs::write(dir.path().join("held.csv"), held).unwrap();
    let out = bin()
        .args(["diagnose", "--plant"])
        .arg(dir.path().join("plant.toml"))
        .arg("--data")
        .arg(dir.path().join("fit.csv"))
        .arg("--heldout")
        .arg(dir.path().join("held.csv"))
        .arg("--json")
        .arg(dir.path().join("out.json"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("out.json")).unwrap())
            .unwrap();
    assert_eq!(json["heldout"]["source"], "file");
    assert_eq!(json["effects"][0]["name"], "offset");
    // The report's free-run figures come back from `simulate --free-run` over both files.
    let sim = dir.path().join("sim.csv");
    let out = bin()
        .args(["simulate", "--free-run", "--plant"])
        .arg(dir.path().join("plant.toml"))
        .arg("--report")
        .arg(dir.path().join("out.json"))
        .arg("--data")
        .arg(dir.path().join("fit.csv"))
        .arg("--heldout")
        .arg(dir.path().join("held.csv"))
        .arg("--out")
        .arg(&sim)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_reproduces(&json, &sim, "_free_run");

    std::fs::write(
        dir.path().join("bad.csv"),
        "t,x.q_des,x.q\n0,1,1\n0.005,1,oops\n",
    )
    .unwrap();
    let out = bin()
        .args(["diagnose", "--plant"])
        .arg(dir.path().join("plant.toml"))
        .arg("--data")
        .arg(dir.path().join("bad.csv"))
        .arg("--json")
        .arg(dir.path().join("o.json"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("bad.csv") && err.contains("line 3") && err.contains("x.q"),
        "{err}"
    );
}

#[test]
fn excite_writes_a_trajectory_inside_the_limits() {
    let dir = tempfile::tempdir().unwrap();
    let plant = "[control]\nkp = 30.0\nkd = 1.5\nrate_hz = 500.0\n\
                 [joints.l_knee]\ninertia = 0.08\ndamping = 0.1\nfriction = 0.3\ngravity = 0.6\n\
                 torque_limit = 90.0\nvelocity_limit = 15.0\nq_min = -1.2\nq_max = 0.2\n";
    std::fs::write(dir.path().join("plant.toml"), plant).unwrap();
    let out = bin()
        .args(["excite", "--plant"])
        .arg(dir.path().join("plant.toml"))
        .arg("--out")
        .arg(dir.path().join("traj.csv"))
        .args(["--duration", "30"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(dir.path().join("traj.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("t,l_knee.q_des"));
    let rows: Vec<(f64, f64)> = lines
        .map(|l| {
            let mut f = l.split(',').map(|x| x.parse::<f64>().unwrap());
            (f.next().unwrap(), f.next().unwrap())
        })
        .collect();
    assert!((rows.last().unwrap().0 - 30.0).abs() < 0.01);
    assert!(rows.iter().all(|r| r.1 > -1.2 && r.1 < 0.2));
    // Without limits the excitation is refused, naming the joint.
    std::fs::write(
        dir.path().join("p2.toml"),
        plant.replace("q_min = -1.2\nq_max = 0.2\n", ""),
    )
    .unwrap();
    let out = bin()
        .args(["excite", "--plant"])
        .arg(dir.path().join("p2.toml"))
        .arg("--out")
        .arg(dir.path().join("t2.csv"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("[joints.l_knee] needs q_min"));
}

#[test]
fn selftest_command_scores_cases_and_reports_by_exit_status() {
    let dir = tempfile::tempdir().unwrap();
    let scores = dir.path().join("scores.json");
    let out = bin()
        .args(["selftest", "--effect", "offset,none", "--cases", "1"])
        .args(["--duration", "24", "--joints", "2", "--json"])
        .arg(&scores)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("selftest: 2 passed, 0 failed"), "{stdout}");
    let rows: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&scores).unwrap()).unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0]["hidden"], "offset");
    assert_eq!(rows[1]["hidden"], "none");
    assert!(rows.iter().all(|r| r["passed"] == true));
    assert!(rows[0]["gap_reduction"].as_f64().unwrap() >= 0.6);
    // An unknown effect name is refused, naming it.
    let out = bin()
        .args(["selftest", "--effect", "stiction"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("stiction"));
}

#[test]
fn simulate_reproduces_the_reports_blockwise_figures_and_names_a_bad_report() {
    let dir = tempfile::tempdir().unwrap();
    write_case(dir.path(), Effect::Friction, 4);
    let p = |f: &str| dir.path().join(f);
    let out = bin()
        .args(["diagnose", "--plant"])
        .arg(p("plant.toml"))
        .arg("--data")
        .arg(p("fit.csv"))
        .arg("--json")
        .arg(p("out.json"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(p("out.json")).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(json["heldout"]["source"], "split");
    let simulate = |report: &str, out: &str| {
        bin()
            .args(["simulate", "--plant"])
            .arg(p("plant.toml"))
            .arg("--report")
            .arg(p(report))
            .arg("--data")
            .arg(p("fit.csv"))
            .arg("--out")
            .arg(p(out))
            .output()
            .unwrap()
    };
    let out = simulate("out.json", "sim.csv");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("largest difference from the report"), "{err}");
    assert_reproduces(&json, &p("sim.csv"), "");
    // A report whose models lack a parameter is refused, naming it.
    let joint = json["joints"].as_object().unwrap().keys().next().unwrap();
    let mut bad = json.clone();
    bad["models"][joint]["corrected"]
        .as_object_mut()
        .unwrap()
        .remove("damping");
    std::fs::write(p("bad.json"), bad.to_string()).unwrap();
    let out = simulate("bad.json", "bad.csv");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("bad.json") && err.contains(&format!("models.{joint}.corrected.damping")),
        "{err}"
    );
}

/// Runs `truth` over the desired trajectory of `like` with PD gain `kp`, with a little
/// deterministic noise: a second recording of the same joints, made with other gains.
fn rerun_with_kp(case: &gap::selftest::Case, kp: f64) -> gap::data::Recording {
    let like = &case.fit;
    let mut seed = 12345u64;
    let mut noise = move || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 6e-4
    };
    let joints = like
        .joints
        .iter()
        .zip(&case.truth)
        .map(|(s, m)| {
            let m = m.with(gap::plant::ParamKey::Kp, kp);
            let mut q = vec![0.0; like.t_s.len()];
            let init = gap::plant::InitialState {
                recorded_q_rad: s.q_des_rad[0] + m.offset_rad,
                dq_rad_s: 0.0,
                direction: 0.0,
            };
            gap::plant::simulate(
                &m,
                case.plant.rate_hz,
                1e-4,
                &like.t_s,
                gap::plant::Setpoints::position(&s.q_des_rad),
                0..like.t_s.len(),
                init,
                &mut q,
                None,
            );
            gap::data::JointSeries {
                name: s.name.clone(),
                q_des_rad: s.q_des_rad.clone(),
                q_rad: q.iter().map(|x| x + noise()).collect(),
                dq_rad_s: None,
                tau_nm: None,
                dq_des_rad_s: None,
                tau_ff_nm: None,
            }
        })
        .collect();
    gap::data::Recording {
        t_s: like.t_s.clone(),
        joints,
    }
}

/// The logger's MCAP file of a recording: a joint command (the desired angle, the gains)
/// published just before each joint state, every robot joint present.
fn write_mcap(path: &Path, r: &gap::data::Recording, kp: f64, kd: f64) {
    use shm_types::{Header, JointCommand, JointState};
    let mut samples = Vec::new();
    for (i, &t) in r.t_s.iter().enumerate() {
        let ns = 1_000_000_000 + (t * 1e9).round() as u64;
        let header = |seq, publish| Header {
            seq,
            sample_time_ns: ns,
            publish_time_ns: publish,
            ..Header::default()
        };
        let mut c = JointCommand {
            header: header(i as u64 + 1, ns - 1000),
            mode: 2,
            ..JointCommand::default()
        };
        let mut s = JointState {
            header: header(i as u64 + 1, ns),
            ..JointState::default()
        };
        for series in &r.joints {
            let j = robots::agile_pf_joint_names()
                .iter()
                .position(|n| *n == series.name)
                .unwrap();
            c.joints[j].q_des_rad = series.q_des_rad[i] as f32;
            c.joints[j].kp_nm_rad = kp as f32;
            c.joints[j].kd_nm_s_rad = kd as f32;
            s.joints[j].q_rad = series.q_rad[i] as f32;
        }
        samples.push(logger::Sample::JointCommand(c));
        samples.push(logger::Sample::JointState(s));
    }
    logger::write_recording(path, samples).unwrap();
}

#[test]
fn several_recordings_with_their_own_gains_and_a_logger_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = |f: &str| dir.path().join(f);
    let case = write_case(dir.path(), Effect::Friction, 6);
    // A second run of the same joints with kp 45 instead of 30, logged by the logger.
    let kp2 = 45.0;
    let run2 = rerun_with_kp(&case, kp2);
    write_mcap(&p("run2.mcap"), &run2, kp2, case.control.1);
    let mut plant2 = case.plant.clone();
    for j in &mut plant2.joints {
        j.params
            .insert(gap::plant::ParamKey::Kp, gap::plant::Spec::Fixed(kp2));
    }
    std::fs::write(p("plant2.toml"), plant2.to_toml_string(kp2, case.control.1)).unwrap();
    let diagnose = |plants: &[&str], out: &str| {
        let mut c = bin();
        c.arg("diagnose").arg("--plant");
        for f in plants {
            c.arg(p(f));
        }
        c.arg("--data")
            .arg(p("fit.csv"))
            .arg(p("run2.mcap"))
            .arg("--json")
            .arg(p(out));
        let out_ = c.output().unwrap();
        let err = String::from_utf8_lossy(&out_.stderr).to_string();
        assert!(out_.status.success(), "{err}");
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(p(out)).unwrap()).unwrap();
        (json, err)
    };
    let (json, err) = diagnose(&["plant.toml", "plant2.toml"], "out.json");
    // The logger file's other robot joints have no plant table: skipped, said so.
    assert!(err.contains("no [joints.l_knee] table"), "{err}");
    let effects = json["effects"].as_array().unwrap();
    assert!(!effects.is_empty());
    for e in effects {
        assert_eq!(e["name"], "friction", "{e}");
        for j in e["joints"].as_array().unwrap() {
            let idx = case
                .fit
                .joints
                .iter()
                .position(|s| s.name == j.as_str().unwrap())
                .unwrap();
            let truth = case.truth[idx].friction_nm;
            let v = e["params"]["friction"].as_f64().unwrap();
            assert!((v - truth).abs() <= 0.25 * truth, "{v} vs {truth}");
        }
    }
    // Blocks of both recordings are held out, and simulate reproduces them.
    let sim = p("sim.csv");
    let out = bin()
        .args(["simulate", "--plant"])
        .arg(p("plant.toml"))
        .arg(p("plant2.toml"))
        .arg("--report")
        .arg(p("out.json"))
        .arg("--data")
        .arg(p("fit.csv"))
        .arg(p("run2.mcap"))
        .arg("--out")
        .arg(&sim)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_reproduces(&json, &sim, "");
    let text = std::fs::read_to_string(&sim).unwrap();
    for rec in ["0", "1"] {
        assert!(
            text.lines()
                .skip(1)
                .any(|l| l.starts_with(&format!("{rec},")) && l.split(',').nth(3) == Some("1")),
            "recording {rec} has no held-out rows"
        );
    }
    // Read with one plant for both, the second run's PD is wrong: the model fits worse.
    let (one, _) = diagnose(&["plant.toml"], "one.json");
    let rms = |j: &serde_json::Value| j["heldout"]["rms_corrected"].as_f64().unwrap();
    assert!(
        rms(&one) > 1.5 * rms(&json),
        "one plant {} vs a plant per recording {}",
        rms(&one),
        rms(&json)
    );
    // A plant count that fits neither rule is refused.
    let out = bin()
        .args(["diagnose", "--plant"])
        .arg(p("plant.toml"))
        .arg(p("plant2.toml"))
        .arg(p("plant2.toml"))
        .arg("--data")
        .arg(p("fit.csv"))
        .arg(p("run2.mcap"))
        .arg("--json")
        .arg(p("x.json"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("one per recording"));
}

#[test]
fn export_writes_the_findings_and_names_what_it_cannot_use() {
    let dir = tempfile::tempdir().unwrap();
    write_case(dir.path(), Effect::Damping, 2);
    let p = |f: &str| dir.path().join(f);
    let out = bin()
        .args(["diagnose", "--plant"])
        .arg(p("plant.toml"))
        .arg("--data")
        .arg(p("fit.csv"))
        .arg("--json")
        .arg(p("out.json"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let export = |extra: &[&std::ffi::OsStr]| {
        bin()
            .args(["export", "--report"])
            .arg(p("out.json"))
            .args(extra)
            .output()
            .unwrap()
    };
    // Nothing asked for: refused, saying what to give.
    let out = export(&[]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--sim-out"));
    // Into the shipped MJCF and sim config.
    let mjcf = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tools/sim_mujoco/models/agile_pf.xml"
    );
    let (xml, toml) = (p("aligned.xml"), p("aligned.toml"));
    let out = export(&[
        "--mjcf".as_ref(),
        mjcf.as_ref(),
        "--out".as_ref(),
        xml.as_os_str(),
        "--sim-out".as_ref(),
        toml.as_os_str(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("out.json")).unwrap()).unwrap();
    let config = sim::config::SimConfig::load(&toml).unwrap();
    let text = std::fs::read_to_string(&xml).unwrap();
    assert!(text.contains("<!-- apf gap export"), "{text}");
    for (i, name) in gap::selftest::robot_joints().iter().take(2).enumerate() {
        let m = &report["models"][name];
        let delta =
            m["corrected"]["damping"].as_f64().unwrap() - m["nominal"]["damping"].as_f64().unwrap();
        let got = config.actuator_of(i).damping_nms_per_rad - config.actuator.damping_nms_per_rad;
        assert!((got - delta).abs() < 1e-9, "{name}: {got} vs {delta}");
        assert_eq!(
            delta != 0.0,
            err.contains(&format!("{name} damping")),
            "{err}"
        );
    }
    // A file that is not MJCF is named.
    std::fs::write(p("robot.urdf"), "<robot name=\"x\"/>").unwrap();
    let urdf = p("robot.urdf");
    let out = export(&[
        "--mjcf".as_ref(),
        urdf.as_os_str(),
        "--out".as_ref(),
        xml.as_os_str(),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("robot.urdf") && err.contains("not an MJCF"),
        "{err}"
    );
}
