//! `apf policy import` on the LimX TRON1's own `params.yaml` (read from ../shared, skipped
//! when absent): the contract it produces is the TRON1 policy config's, every imported fact
//! matches that config, and the contract passes the TRON1 robot profile; a config that
//! differs is named key by key.

use std::path::{Path, PathBuf};
use std::process::Command;

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn params() -> Option<PathBuf> {
    let p = repo().join(
        "../shared/assets/limx-pf-tron1/limxdynamics-rl-deploy-ros-cpp/PF_TRON1A/params.yaml",
    );
    p.is_file().then_some(p)
}

fn import(config: &Path) -> (i32, String) {
    let p = params().unwrap();
    let out = Command::new(APF)
        .args(["policy", "import"])
        .arg(&p)
        .args(["--sim-dt-s", "0.002", "--config"])
        .arg(config)
        .arg("--profile")
        .arg(repo().join("rt/robots/tron1.toml"))
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    (out.status.code().unwrap_or(-1), text)
}

#[test]
fn the_limx_params_give_the_tron1_policys_contract_and_it_passes_the_tron1_profile() {
    if params().is_none() {
        eprintln!("skipped: ../shared/assets/limx-pf-tron1 is not here");
        return;
    }
    let config = repo().join("services/inference/policies/tron1.toml");
    let (code, text) = import(&config);
    println!("{text}");
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("every imported fact matches"), "{text}");
    assert!(text.contains("the imported contract matches"), "{text}");
    assert!(text.contains("kp_nm_rad = [42.0, 42.0"), "{text}");
    assert!(text.contains("rate_hz = 50.0"), "{text}");

    // A config with other gains and another joint-velocity scale: both named, exit 3.
    let dir = tempfile::tempdir().unwrap();
    let shared_models = "../../../../shared/";
    let text = std::fs::read_to_string(&config).unwrap();
    let abs = format!("{}/", repo().join("..").join("shared").display());
    let text = text
        .replace(shared_models, &abs)
        .replace("kd_nm_s_rad = 3.5", "kd_nm_s_rad = 3.0")
        .replace(
            "kind = \"joint_vel\"\nscale = 0.05",
            "kind = \"joint_vel\"\nscale = 0.1",
        );
    let other = dir.path().join("tron1_other.toml");
    std::fs::write(&other, text).unwrap();
    let (code, text) = import(&other);
    println!("{text}");
    assert_eq!(code, 3, "{text}");
    assert!(text.contains("robot.kd_nm_s_rad: imported [3.5"), "{text}");
    assert!(
        text.contains("observation.terms[joint_vel].scale: imported 0.05"),
        "{text}"
    );
    assert!(text.contains("config [3.0, 3.0"), "{text}");
}
