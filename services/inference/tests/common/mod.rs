//! Shared by the integration tests: fixture paths, the TRON1 configs, reference files.
#![allow(dead_code)]

use inference::observation::SensorFrame;
use serde_json::Value;
use std::path::{Path, PathBuf};

pub fn crate_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn policies() -> PathBuf {
    crate_dir().join("policies")
}

pub fn fixtures() -> PathBuf {
    crate_dir().join("fixtures")
}

/// The vendor policy folder in `../shared`, or None (with a printed reason) when absent.
pub fn vendor_policy_dir(test: &str) -> Option<PathBuf> {
    let dir = crate_dir().join(
        "../../../shared/assets/limx-pf-tron1/limxdynamics-rl-deploy-ros-cpp/PF_TRON1A/policy",
    );
    if dir.join("encoder.onnx").is_file() && dir.join("policy.onnx").is_file() {
        Some(dir)
    } else {
        println!(
            "SKIPPED {test}: the vendor TRON1 policy is not at {} (the shared folder beside the \
             repository is absent)",
            dir.display()
        );
        None
    }
}

/// `policies/tron1.toml` with its two model files replaced: writes the config into `dir`.
pub fn tron1_with_models(dir: &Path, encoder: &Path, policy: &Path) -> PathBuf {
    let text = std::fs::read_to_string(policies().join("tron1.toml")).unwrap();
    let vendor =
        "../../../../shared/assets/limx-pf-tron1/limxdynamics-rl-deploy-ros-cpp/PF_TRON1A/policy/";
    let enc = format!("{vendor}encoder.onnx");
    let pol = format!("{vendor}policy.onnx");
    assert!(
        text.contains(&enc) && text.contains(&pol),
        "tron1.toml names the vendor files"
    );
    let text = text
        .replace(&enc, &encoder.display().to_string())
        .replace(&pol, &policy.display().to_string());
    let path = dir.join("tron1_layout.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// The TRON1 layout with the untrained stand-in models from the fixtures.
pub fn tron1_layout_config(dir: &Path) -> PathBuf {
    tron1_with_models(
        dir,
        &fixtures().join("tron1_layout_encoder.onnx"),
        &fixtures().join("tron1_layout_policy.onnx"),
    )
}

pub fn load_reference(name: &str) -> Value {
    let path = fixtures().join(name);
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

pub fn floats(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap_or_else(|| panic!("not an array: {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn arr<const N: usize>(v: &Value) -> [f32; N] {
    let f = floats(v);
    let mut out = [0.0; N];
    out.copy_from_slice(&f);
    out
}

pub fn frame_of(v: &Value) -> SensorFrame {
    SensorFrame {
        quat_wxyz: arr(&v["quat_wxyz"]),
        gyro_rad_s: arr(&v["gyro_rad_s"]),
        q_rad: arr(&v["q_rad"]),
        dq_rad_s: arr(&v["dq_rad_s"]),
        command: arr(&v["command"]),
    }
}

/// Asserts |a - e| <= abs + rel·|e| element-wise, naming what differs.
pub fn assert_close(what: &str, actual: &[f32], expected: &[f32], abs: f32, rel: f32) {
    assert_eq!(
        actual.len(),
        expected.len(),
        "{what}: {} elements, reference has {}",
        actual.len(),
        expected.len()
    );
    for (i, (a, e)) in actual.iter().zip(expected).enumerate() {
        assert!(
            (a - e).abs() <= abs + rel * e.abs(),
            "{what}[{i}]: got {a}, reference {e}\n  got:       {actual:?}\n  reference: {expected:?}"
        );
    }
}

/// The robot profile `rt/robots/<name>.toml`.
pub fn robot(name: &str) -> robots::RobotProfile {
    let path = crate_dir().join(format!("../../rt/robots/{name}.toml"));
    robots::RobotProfile::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// `config` loaded as it runs on robot `name`: its torque-aware clamp takes the profile's
/// limits where the config states none, as inference started with `--profile` does.
pub fn load_on(config: &Path, name: &str) -> inference::config::LoadedConfig {
    inference::PolicyConfig::load(config)
        .and_then(|l| l.for_robot(Some(&robot(name))))
        .unwrap_or_else(|e| panic!("{}: {e}", config.display()))
}
