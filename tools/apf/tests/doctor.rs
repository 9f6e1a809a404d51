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
    assert_eq!(line(&r, "inference tract: "), "inference tract: built in");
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
