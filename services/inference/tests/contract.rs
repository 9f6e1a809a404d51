//! The policy contract at start: given a robot profile (`--profile`), a policy whose contract
//! differs from it in any key is refused before it runs, naming the key and both values; a
//! difference the policy config allows on purpose passes and is reported.

mod common;

use common::*;
use std::path::{Path, PathBuf};

fn robots() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt/robots")
}

/// The shipped Agile-PF config, edited by `edit`, written into `dir` with absolute model paths.
fn agile_pf_edited(dir: &Path, edit: impl Fn(String) -> String) -> PathBuf {
    let text = std::fs::read_to_string(policies().join("agile_pf.toml")).unwrap();
    let text = text.replace("../fixtures", &fixtures().display().to_string());
    let path = dir.join("policy.toml");
    std::fs::write(&path, edit(text)).unwrap();
    path
}

/// `apf-inference --check` with the mlp engine (no ONNX Runtime needed) against `profile`.
fn check(config: &Path, profile: &Path) -> anyhow::Result<()> {
    inference::main_from_args(
        [
            "apf-inference",
            "--config",
            &config.display().to_string(),
            "--profile",
            &profile.display().to_string(),
            "--backend",
            "mlp",
            "--check",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect(),
    )
}

fn replace(from: &'static str, to: &'static str) -> impl Fn(String) -> String {
    move |t: String| {
        assert!(t.contains(from), "agile_pf.toml has no '{from}'");
        t.replacen(from, to, 1)
    }
}

#[test]
fn the_shipped_policies_pass_their_robots_profiles() {
    let dir = tempfile::tempdir().unwrap();
    let config = agile_pf_edited(dir.path(), |t| t);
    for robot in ["agile_pf.toml", "agile_pf_sim.toml"] {
        check(&config, &robots().join(robot)).unwrap_or_else(|e| panic!("{robot}: {e:#}"));
    }
    // The TRON1 policy reads the vendor's models from ../shared; its contract alone is checked
    // here (the walk test runs it).
    let tron1 = inference::PolicyConfig::from_toml(
        &std::fs::read_to_string(policies().join("tron1.toml")).unwrap(),
    )
    .unwrap();
    let profile = robots::RobotProfile::load(&robots().join("tron1.toml")).unwrap();
    let verdict = robots::check(&tron1.contract(), &profile);
    assert!(verdict.passed(), "{}", verdict.refusal());
    assert_eq!(
        verdict.allowed().map(|d| d.key).collect::<Vec<_>>(),
        ["action_delay_ms"]
    );
}

#[test]
fn a_policy_that_differs_from_the_robot_in_any_key_does_not_start() {
    // (edit of agile_pf.toml, the key named, a value shown)
    type Edit = Box<dyn Fn(String) -> String>;
    let cases: Vec<(Edit, &str, &str)> = vec![
        (
            Box::new(replace(
                r#"joints = ["l_hip_abad", "l_hip_pitch", "l_knee", "r_hip_abad", "r_hip_pitch", "r_knee"]"#,
                r#"joints = ["r_hip_abad", "r_hip_pitch", "r_knee", "l_hip_abad", "l_hip_pitch", "l_knee"]"#,
            )),
            "joints",
            "another order",
        ),
        (
            // The allowed difference gone: the placeholder pose is refused.
            Box::new(replace(
                "key = \"default_joint_pos_rad\"",
                "key = \"action_clip\"",
            )),
            "default_joint_pos_rad",
            "0.35",
        ),
        (
            Box::new(replace("scale = 0.25\nclip", "scale = 0.5\nclip")),
            "action_scale",
            "0.5",
        ),
        (
            Box::new(replace("kp_nm_rad = 30.0", "kp_nm_rad = 42.0")),
            "kp",
            "42",
        ),
        (
            Box::new(replace("kd_nm_s_rad = 1.5", "kd_nm_s_rad = 3.5")),
            "kd",
            "3.5",
        ),
        (
            Box::new(replace("rate_hz = 50.0", "rate_hz = 100.0")),
            "policy_rate_hz",
            "100 Hz",
        ),
        (
            Box::new(replace(
                "trained_action_delay_ms = [0.0, 20.0]",
                "trained_action_delay_ms = [0.0, 10.0]",
            )),
            "action_delay_ms",
            "[0, 10] ms",
        ),
    ];
    let profile = robots().join("agile_pf_sim.toml");
    for (edit, key, shows) in cases {
        let dir = tempfile::tempdir().unwrap();
        let config = agile_pf_edited(dir.path(), edit);
        let e = format!(
            "{:#}",
            check(&config, &profile).expect_err(&format!("{key}: the policy was accepted"))
        );
        assert!(
            e.contains("agile_pf_sim")
                && e.contains(&format!("{key}: policy"))
                && e.contains(shows)
                && e.contains("robot"),
            "{key}: {e}"
        );
    }
}

#[test]
fn an_allowed_difference_passes_and_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    let config = agile_pf_edited(dir.path(), |t| {
        replace("kp_nm_rad = 30.0", "kp_nm_rad = 42.0")(t)
            + "\n[[allowed_difference]]\nkey = \"kp\"\nreason = \"retuned on purpose\"\n"
    });
    let loaded = inference::PolicyConfig::load(&config).unwrap();
    let profile = robots::RobotProfile::load(&robots().join("agile_pf_sim.toml")).unwrap();
    let verdict = inference::service::check_contract(&loaded.config, &profile).unwrap();
    let allowed: Vec<String> = verdict.allowed().map(|d| d.to_string()).collect();
    assert_eq!(allowed.len(), 2, "{allowed:?}");
    assert!(
        allowed
            .iter()
            .any(|d| d.starts_with("kp: policy [42") && d.contains("retuned on purpose")),
        "{allowed:?}"
    );
    check(&config, &robots().join("agile_pf_sim.toml")).unwrap();
}
