//! `apf doctor` says what this machine grants (pinning, SCHED_FIFO, mlockall) and which
//! inference engines it can run, and names the fix when one cannot.

use std::process::Command;

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn doctor(env: &[(&str, &str)]) -> String {
    let mut cmd = Command::new(APF);
    cmd.arg("doctor").env_remove("APF_MLP_KERNEL");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "apf doctor failed: {stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn line<'a>(report: &'a str, prefix: &str) -> &'a str {
    report
        .lines()
        .find(|l| l.starts_with(prefix))
        .unwrap_or_else(|| panic!("no '{prefix}' line in:\n{report}"))
}

#[test]
fn doctor_reports_the_real_time_grants_and_every_inference_engine() {
    let r = doctor(&[]);
    for prefix in ["cores: ", "pin to CPU 0: ", "SCHED_FIFO: ", "mlockall: "] {
        let l = line(&r, prefix);
        assert!(
            l.ends_with("granted") || l.contains("refused") || prefix == "cores: ",
            "{l}"
        );
    }
    let tract = line(&r, "inference tract: ");
    if cfg!(feature = "tract") {
        assert_eq!(tract, "inference tract: built in");
    } else {
        assert!(
            tract.contains("not in this build") && tract.contains("--features tract"),
            "{tract}"
        );
    }
    let mlp = line(&r, "inference mlp: ");
    assert!(
        mlp.contains("avx2 kernel") || mlp.contains("portable kernel"),
        "{mlp}"
    );

    // A runtime that is not there: named, with the way out.
    let r = doctor(&[("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")]);
    let ort = line(&r, "inference ort: ");
    assert!(
        ort.contains("not available") && ort.contains("/nonexistent/libonnxruntime.so"),
        "{ort}"
    );

    // The kernel override: honoured, and a bad value named.
    let r = doctor(&[("APF_MLP_KERNEL", "portable")]);
    assert!(
        line(&r, "inference mlp: ").contains("portable kernel"),
        "{r}"
    );
    let r = doctor(&[("APF_MLP_KERNEL", "sse9")]);
    let mlp = line(&r, "inference mlp: ");
    assert!(
        mlp.contains("APF_MLP_KERNEL") && mlp.contains("sse9"),
        "{mlp}"
    );
}

/// `apf doctor --manifest`: exit status and output.
fn doctor_manifest(manifest: &std::path::Path, env: &[(&str, &str)]) -> (bool, String) {
    let mut cmd = Command::new(APF);
    cmd.arg("doctor").arg("--manifest").arg(manifest);
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().unwrap();
    (
        out.status.success(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

#[test]
fn with_a_manifest_doctor_checks_each_file_policy_device_and_core_of_the_set() {
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let robot = repo.join("tools/apf/manifests/agile_pf_rdkx5.toml");
    let (ok, r) = doctor_manifest(&robot, &[]);
    assert!(ok, "{r}");
    for l in [
        "manifest ",
        "  inference check: ok: policy 'agile-pf-reference'",
        "  control config: ok",
        "  control device /dev/ttyACM0: ",
        "  sensing device /dev/ttyUSB0: ",
        "  control cpu 6: ",
        "manifest: ok",
    ] {
        line(&r, l);
    }

    // The policy's engine, forced to ONNX Runtime, fails to load (none there): the service's
    // own check says so and the doctor fails with it. (Unforced, the built-in engine is
    // checked against tract instead where apf has the `tract` feature.)
    let forced = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(&robot).unwrap();
    let with_ort = text.replace(
        r#""--schedule", "locked"]"#,
        r#""--schedule", "locked", "--backend", "ort"]"#,
    );
    assert_ne!(
        text, with_ort,
        "the robot manifest's inference arguments moved"
    );
    let robot_ort = forced.path().join("agile_pf_rdkx5.toml");
    std::fs::write(&robot_ort, with_ort).unwrap();
    let (ok, r) = doctor_manifest(&robot_ort, &[("ORT_DYLIB_PATH", "/nonexistent/libort.so")]);
    assert!(!ok, "{r}");
    assert!(
        line(&r, "  inference check: FAILED").contains("libort.so"),
        "{r}"
    );
    line(&r, "manifest: FAILED");

    // A model that is not there: named with its config key.
    let dir = tempfile::tempdir().unwrap();
    let cfg = std::fs::read_to_string(repo.join("services/inference/policies/agile_pf.toml"))
        .unwrap()
        .replace(
            "../fixtures/agile_pf_encoder.onnx",
            &repo
                .join("services/inference/fixtures/agile_pf_encoder.onnx")
                .display()
                .to_string(),
        )
        .replace("../fixtures/agile_pf_actor.onnx", "/nonexistent/actor.onnx");
    std::fs::write(dir.path().join("p.toml"), cfg).unwrap();
    let m = std::fs::read_to_string(&robot).unwrap().replace(
        "{repo}/services/inference/policies/agile_pf.toml",
        "{manifest_dir}/p.toml",
    );
    std::fs::write(dir.path().join("m.toml"), m).unwrap();
    let (ok, r) = doctor_manifest(&dir.path().join("m.toml"), &[]);
    assert!(!ok, "{r}");
    let l = line(&r, "manifest files: FAILED");
    assert!(
        l.contains("process[2] (inference)")
            && l.contains("models[1].file")
            && l.contains("/nonexistent/actor.onnx"),
        "{l}"
    );
}

#[test]
fn doctor_measures_each_cores_wake_up_floor_and_refuses_a_bad_duration() {
    let out = Command::new(APF)
        .args(["doctor", "--wakeup", "0.2"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    let header = line(&stdout, "wake-up floor:");
    assert!(header.contains("sleeping to a 1000 µs grid"), "{header}");
    let cores = std::thread::available_parallelism().unwrap().get();
    for cpu in 0..cores {
        let l = line(&stdout, &format!("  core {cpu} ("));
        // 200 deadlines at 1 kHz (a stall skips some, counted with it).
        assert!(
            l.contains("wake-ups late p50") && l.contains("stalls >= 1 ms"),
            "{l}"
        );
    }
    assert!(
        stdout.lines().any(|l| l.starts_with("  steal ")),
        "{stdout}"
    );

    let bad = Command::new(APF)
        .args(["doctor", "--wakeup", "0"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("--wakeup 0: give the seconds"), "{err}");
}
