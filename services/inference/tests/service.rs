//! The real `apf-inference` process over real shared memory: this test publishes IMU and joint
//! state, then a stretch of NaN joint state, and checks what comes out on the bus (actions and
//! their stamps, NaN actions flagged, the latency snapshots) and in the run report (the 12 ms
//! inference budget verdict).

mod common;

use common::*;
use shm_types::{
    Bus, ImuSample, JointState, LatencySnapshot, PolicyAction, PublisherId, action_flags,
    monotonic_ns,
};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn unique_root() -> String {
    format!("apf-test-inference-{}", std::process::id())
}

#[test]
fn the_service_publishes_stamped_actions_flags_nan_and_reports_the_budget_gate() {
    let root = unique_root();
    let dir = tempfile::tempdir().unwrap();
    let report_path = dir.path().join("report.json");
    let bus = Bus::new(&root, "inference-test").unwrap();
    let mut imu_pub = bus
        .imu()
        .unwrap()
        .publisher(PublisherId::TOOL.instance(1))
        .unwrap();
    let mut joint_pub = bus
        .joint_state()
        .unwrap()
        .publisher(PublisherId::TOOL.instance(2))
        .unwrap();
    let actions = bus.policy_action().unwrap().subscriber(512).unwrap();
    let latency = bus.latency().unwrap().subscriber(512).unwrap();

    // tract where it is built in (it needs no ONNX Runtime library), else ONNX Runtime (from
    // setup.sh): a forced engine, so the run does not wait on the engine check.
    let backend = if cfg!(feature = "tract") {
        "tract"
    } else {
        "ort"
    };
    // No --duration: the phases below are counted in actions, not time (a slow start, as
    // under qemu, must not eat the sane phase), and the test stops the child with SIGTERM.
    let mut child = Command::new(env!("CARGO_BIN_EXE_apf-inference"))
        .args(["--backend", backend, "--config"])
        .arg(policies().join("agile_pf.toml"))
        .arg("--profile")
        .arg(crate_dir().join("../../rt/robots/agile_pf_sim.toml"))
        .arg("--report")
        .arg(&report_path)
        .env("APF_BUS", &root)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();

    // Sensors at 500 Hz until the child exits: sane until 20 valid actions came back, then
    // NaN joint angles until 10 actions flagged NON_FINITE did; then SIGTERM.
    let mut nan_phase = false;
    let mut terminated = false;
    let mut received: Vec<PolicyAction> = Vec::new();
    let mut snapshots: Vec<LatencySnapshot> = Vec::new();
    let watchdog = Instant::now() + Duration::from_secs(60);
    let status = loop {
        let now = monotonic_ns();
        imu_pub
            .publish(
                ImuSample {
                    quat_wxyz: [1.0, 0.0, 0.0, 0.0],
                    ..Default::default()
                },
                now,
            )
            .unwrap();
        let mut js = JointState::default();
        let q = if nan_phase { f32::NAN } else { 0.3 };
        for j in &mut js.joints {
            j.q_rad = q;
        }
        joint_pub.publish(js, now).unwrap();
        while let Some(a) = actions.recv().unwrap() {
            received.push(a);
        }
        while let Some(s) = latency.recv().unwrap() {
            snapshots.push(s);
        }
        nan_phase |= received.iter().filter(|a| a.is_valid()).count() >= 20;
        let flagged = received
            .iter()
            .filter(|a| a.flags & action_flags::NON_FINITE != 0)
            .count();
        if flagged >= 10 && !terminated {
            // SAFETY: kill with a pid of our own child and a valid signal number.
            assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
            terminated = true;
        }
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        assert!(Instant::now() < watchdog, "apf-inference did not exit");
        std::thread::sleep(Duration::from_millis(2));
    };
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(status.success(), "stdout: {stdout}\nstderr: {stderr}");

    // Actions: stamped, from the inference role, valid while the inputs were sane, flagged
    // NON_FINITE (never valid) once they were NaN.
    let valid = received.iter().filter(|a| a.is_valid()).count();
    let nan = received
        .iter()
        .filter(|a| a.flags & action_flags::NON_FINITE != 0)
        .count();
    assert!(terminated, "stopped only by SIGTERM after both phases");
    assert!(valid >= 20, "{valid} valid actions of {}", received.len());
    assert!(nan >= 10, "{nan} NaN-flagged actions of {}", received.len());
    for a in &received {
        assert_eq!(a.header.publisher.role(), PublisherId::INFERENCE.role());
        assert!(a.policy_id != 0);
        if a.flags & action_flags::NON_FINITE != 0 {
            assert!(!a.is_valid());
        } else {
            assert!(a.header.sample_time_ns <= a.obs_built_ns);
            assert!(a.inference_start_ns <= a.inference_end_ns);
            assert!(a.inference_end_ns <= a.header.publish_time_ns);
        }
    }
    let seqs: Vec<u64> = received.iter().map(|a| a.header.seq).collect();
    assert!(seqs.windows(2).all(|w| w[1] > w[0]), "sequence increases");

    // The inference stage's latency histogram is published.
    assert!(
        snapshots
            .iter()
            .any(|s| s.stage_name() == "inference" && s.count > 0),
        "an 'inference' latency snapshot was published"
    );

    // The report holds the profile's 12 ms gate's verdict (at p99), and the run printed it.
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report_path).unwrap()).unwrap();
    let gate = &report["budgets"][0];
    assert_eq!(gate["name"], "inference", "{report}");
    assert_eq!(gate["limit_ns"], 12_000_000);
    assert!(gate["samples"].as_u64().unwrap() >= 10, "{report}");
    assert!(gate["ok"].is_boolean() && report["passed"].is_boolean());
    assert!(
        report["steps"]["non_finite"].as_u64().unwrap() >= 5,
        "{report}"
    );
    assert!(
        stdout.contains("budget inference p99 <= 12.000 ms"),
        "{stdout}"
    );
}
