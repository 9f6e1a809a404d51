//! A robot never stands up without an operator, as shipped: the robot's manifest with control
//! asked to enable or recover by itself (`--auto-enable`, `--auto-recover`, or `auto_enable` /
//! `auto_recover` in its config) is refused by `apf up`, `apf systemd` and `apf bundle` before
//! anything starts or is written, each naming the file or flag, the key and the profile.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// The robot manifest with `from` replaced by `to`, written into `dir`.
fn robot_manifest_with(dir: &Path, name: &str, from: &str, to: &str) -> PathBuf {
    let text = include_str!("../manifests/agile_pf_rdkx5.toml");
    assert!(
        text.contains(from),
        "the robot manifest no longer has {from:?}"
    );
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text.replace(from, to)).unwrap();
    path
}

/// Each way of asking a robot's control to stand up by itself, and the key the refusal names.
fn variants(dir: &Path) -> Vec<(PathBuf, &'static str)> {
    let estop = r#""--estop-file""#;
    let config = dir.join("control_auto_recover.toml");
    let shipped = std::fs::read_to_string(repo().join("services/control/control.toml")).unwrap();
    assert!(
        !shipped.contains("\nauto_recover"),
        "the robot's control.toml recovers by itself"
    );
    std::fs::write(&config, format!("{shipped}auto_recover = true\n")).unwrap();
    vec![
        (
            robot_manifest_with(
                dir,
                "flag_enable",
                estop,
                &format!(r#""--auto-enable", {estop}"#),
            ),
            "--auto-enable",
        ),
        (
            robot_manifest_with(
                dir,
                "flag_recover",
                estop,
                &format!(r#""--auto-recover", {estop}"#),
            ),
            "--auto-recover",
        ),
        (
            robot_manifest_with(
                dir,
                "config_recover",
                "{repo}/services/control/control.toml",
                &config.display().to_string(),
            ),
            "auto_recover",
        ),
    ]
}

fn assert_refused(what: &str, out: &Output, key: &str) {
    let t = text(out);
    assert!(
        !out.status.success(),
        "{what} accepted a robot that stands up by itself:\n{t}"
    );
    assert!(
        t.contains(&format!("`{key}`"))
            && t.contains("without an operator")
            && t.contains("robots/agile_pf.toml")
            && t.contains("control"),
        "{what}: the refusal names the key, the profile and the process:\n{t}"
    );
}

#[test]
fn apf_up_refuses_a_robot_that_would_stand_up_by_itself_before_any_child_starts() {
    let dir = tempfile::tempdir().unwrap();
    for (manifest, key) in variants(dir.path()) {
        let run_dir = dir.path().join(format!("run-{key}"));
        let out = Command::new(APF)
            .arg("up")
            .arg(&manifest)
            .args([
                "--duration",
                "5",
                "--bus",
                &format!("rule{}", std::process::id()),
            ])
            .arg("--run-dir")
            .arg(&run_dir)
            .output()
            .unwrap();
        assert_refused("apf up", &out, key);
        assert_eq!(out.status.code(), Some(2), "a usage error:\n{}", text(&out));
        assert!(
            !run_dir.join("logs").exists(),
            "a child started: {}",
            run_dir.display()
        );
    }
}

#[test]
fn apf_systemd_refuses_it_and_writes_no_unit() {
    let dir = tempfile::tempdir().unwrap();
    for (manifest, key) in variants(dir.path()) {
        let out_dir = dir.path().join(format!("units-{key}"));
        std::fs::create_dir_all(&out_dir).unwrap();
        let out = Command::new(APF)
            .arg("systemd")
            .arg(&manifest)
            .arg("--out")
            .arg(&out_dir)
            .output()
            .unwrap();
        assert_refused("apf systemd", &out, key);
        let written: Vec<_> = std::fs::read_dir(&out_dir).unwrap().collect();
        assert!(written.is_empty(), "units written: {written:?}");
    }
    // The robot's manifest as shipped is accepted.
    let out_dir = dir.path().join("units-shipped");
    std::fs::create_dir_all(&out_dir).unwrap();
    let out = Command::new(APF)
        .arg("systemd")
        .arg(repo().join("tools/apf/manifests/agile_pf_rdkx5.toml"))
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
}

#[test]
fn apf_bundle_refuses_it_even_when_auto_enable_is_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let target = format!("{}-unknown-linux-gnu", std::env::consts::ARCH);
    for (manifest, key) in variants(dir.path()) {
        let archive = dir
            .path()
            .join(format!("bundle-{}.tar.gz", key.trim_start_matches('-')));
        let out = Command::new(APF)
            .arg("bundle")
            .arg("--manifest")
            .arg(&manifest)
            .arg("--out")
            .arg(&archive)
            .args(["--target", &target, "--apf", APF, "--allow-auto-enable"])
            .output()
            .unwrap();
        assert_refused("apf bundle", &out, key);
        assert!(
            !archive.exists(),
            "a refused bundle left {}",
            archive.display()
        );
    }
}
