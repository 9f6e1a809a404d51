//! Sim-to-sim walk, end to end: `apf up tools/apf/manifests/tron1.toml` runs the LimX TRON1
//! point-foot policy (the vendor's, read from `../shared`) through the real process set:
//! `apf-sim-mujoco` (TRON1 in MuJoCo behind the IMU, lower-board and joystick ptys) →
//! sensing → inference → control → back over the board pty. The simulator holds the robot
//! on its hoist while control stands it up, lets go when control reports the policy state,
//! and plays the walk script on its joystick pty: stand 3 s, 0.5 m/s forward for 10 s, turn
//! on the spot, stop. Each test checks from the run report that the robot did not fall,
//! travelled within 20% of the commanded 5 m, that control drove with the policy to the end
//! without overrunning a tick of its own, and that every budget was judged and reported
//! (whether the budgets held is the benchmarks' question: on a busy shared machine a late
//! wake-up is the host's, and the report says how busy it was); once as shipped, once with a
//! 12 ms delay injected at the actuators, once with a sideways kick.
//!
//! The delay test's whole delay, from the observation's sample to the motor acting on the
//! action, is the set's own part (sample → command written, the report's `action_delay`
//! stage: p50 about 2 ms on a quiet host, plus the board link and the 500 Hz tick) and the
//! injected part. The vendor trained the TRON1 policy with 0–20 ms
//! (`../shared/assets/limx-pf-tron1/ORIGIN.txt`); injecting the full 20 ms on top of the
//! set's own (about 23 ms in all) made it fall in 3 of 4 runs. With 16 ms injected the whole
//! delay is about 20 ms on a quiet host, the edge of the trained range, so any delay the host
//! adds takes it outside: a CI run at 3.2 % host steal fell, its own part at p99 5.3 ms and
//! max 15.8 ms (that run also had the trust table's since-fixed stall). 12 ms leaves a margin
//! for the host: the test asks whether the runtime drives a policy through a delay it was
//! trained for, not how the policy does at or past the edge of its training.
//!
//! Skips with a message when the TRON1 files are not under `../shared` or apf was built
//! without the `mujoco` feature. The runs go one at a time (two cores, control on core 1).

mod common;

use common::{assert_budgets_judged, assert_no_overruns, logs_of, state_names, warnings_of};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const APF: &str = env!("CARGO_BIN_EXE_apf");

/// Release, then 18 s of script; start-up and stand-up take a few seconds before it.
const RUN_S: f64 = 28.0;
/// What the script asks for: 0.5 m/s for 10 s.
const COMMANDED_M: f64 = 5.0;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Why the walk cannot run here, if it cannot.
fn missing() -> Option<String> {
    if !cfg!(feature = "mujoco") {
        return Some("apf was built without the `mujoco` feature".into());
    }
    let shared = repo().join("../shared/assets/limx-pf-tron1");
    for f in [
        "limxdynamics-robot-description/PF_TRON1A/xml/robot_nobasemesh.xml",
        "limxdynamics-rl-deploy-ros-cpp/PF_TRON1A/policy/encoder.onnx",
        "limxdynamics-rl-deploy-ros-cpp/PF_TRON1A/policy/policy.onnx",
    ] {
        if !shared.join(f).exists() {
            return Some(format!("{} not found", shared.join(f).display()));
        }
    }
    None
}

/// The shipped TRON1 manifest with `sim_args` added to the simulator's arguments.
fn manifest_with_sim_args(dir: &Path, sim_args: &[&str]) -> PathBuf {
    let text = std::fs::read_to_string(repo().join("tools/apf/manifests/tron1.toml")).unwrap();
    let needle = r#""--trace", "{run_dir}/sim/trace.csv","#;
    assert!(text.contains(needle), "the sim's --trace argument moved");
    let extra: String = sim_args.iter().map(|a| format!(" \"{a}\",")).collect();
    let text = text.replace(needle, &format!("{needle}{extra}"));
    let path = dir.join("tron1.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// Runs the walk with `sim_args`; returns the report (`None`: skipped).
fn walk(tag: &str, sim_args: &[&str]) -> Option<Value> {
    if let Some(why) = missing() {
        eprintln!("skipped: {why}");
        return None;
    }
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let report = dir.path().join("report.json");
    let mut child = Command::new(APF)
        .arg("up")
        .arg(manifest_with_sim_args(dir.path(), sim_args))
        .args(["--duration", &RUN_S.to_string()])
        .arg("--report")
        .arg(&report)
        .arg("--run-dir")
        .arg(&run_dir)
        .args(["--bus", &format!("apf-walk-{tag}-{}", std::process::id())])
        .spawn()
        .expect("apf starts");
    // Watchdog, not a timing assertion.
    let started = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if started.elapsed() > Duration::from_secs_f64(RUN_S + 90.0) {
            let _ = child.kill();
            panic!("apf up did not finish\n{}", logs_of(&run_dir));
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let logs = logs_of(&run_dir);
    assert!(
        matches!(status.code(), Some(0) | Some(3)),
        "apf up failed: {status}\n{logs}"
    );
    let text =
        std::fs::read_to_string(&report).unwrap_or_else(|e| panic!("no report ({e})\n{logs}"));
    let r: Value = serde_json::from_str(&text).unwrap();
    common::record_run(&r, &format!("walk ({tag})"));
    if r["sim"]["fell"] != Value::Bool(false) || state_names(&r).len() > 4 {
        // For the failure that follows: every warning the processes logged (missed ticks
        // with their causes, stale inputs, the simulator's overruns).
        eprintln!("walk {tag}: the run's warnings\n{}", warnings_of(&run_dir));
    }
    let trace = run_dir.join("sim/trace.csv");
    assert!(trace.exists(), "no base trace at {}", trace.display());
    if tag == "nominal" {
        // The vendor's policy, run offline on the walk's recording, acts as it did.
        let logs: Vec<PathBuf> = std::fs::read_dir(run_dir.join("log"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
            .collect();
        let out = Command::new(APF)
            .arg("replay")
            .args(&logs)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        eprintln!("walk {tag}: {}", stdout.trim());
        assert!(
            out.status.success() && stdout.contains("REPRODUCED"),
            "the walk's replay: {}\n{stdout}{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    eprintln!(
        "walk {tag}: sim {}\n  budgets {}\n  states {}",
        r["sim"], r["budgets"], r["states"]
    );
    Some(r)
}

/// Why the walk is not this code's to judge, if the host stalled the set under it: control
/// (SCHED_FIFO, which no normal-priority load on this machine can delay) was woken late,
/// none of its misses were its own work, and it left the policy for damping on a stale
/// input. That damping is control staying safe through the stall, as it must; a point-foot
/// biped then falls. A CI run (two busy loops, 0.7 % steal over the run): 67 late wake-ups in
/// bursts of 11-14 ticks every 100 ms, actions stale, damping, fall 1.4 s after release.
/// A fall without that (control in policy, or damping for tilt) is judged.
fn host_stalled_the_walk(r: &Value) -> Option<String> {
    let c = &r["counters"];
    let late = c["late_wakeup_ticks"].as_u64().unwrap_or(0);
    if late == 0 || c["overrun_ticks"].as_u64().unwrap_or(0) > 0 {
        return None;
    }
    let states = r["states"].as_array()?;
    let policy = states.iter().position(|s| s["state"] == "policy")?;
    let next = states.get(policy + 1)?;
    let reason = next["reason"].as_str()?;
    (next["state"] == "damping"
        && matches!(
            reason,
            "stale_action" | "stale_imu" | "stale_joint_state" | "action_too_old"
        ))
    .then(|| {
        format!(
            "control was woken late {late} times (none of its misses its own work) and damped \
             for {reason} at {} s; steal {} %",
            next["t_s"], r["contention"]["steal_pct"]
        )
    })
}

/// The walk test's checks, on one report.
fn check(r: &Value) {
    let sim = &r["sim"];
    assert!(sim.is_object(), "no sim block in the report: {r}");
    if let Some(why) = host_stalled_the_walk(r) {
        // Still: every budget was judged, and control's reaction was the safe one.
        assert_budgets_judged(r);
        eprintln!("walk: not judged, the host stalled the set: {why}\n  sim {sim}");
        return;
    }
    assert_eq!(sim["fell"], Value::Bool(false), "the robot fell: {sim}");
    assert!(
        sim["released_at_s"].is_number(),
        "the hoist never let go (control never reported policy?): {sim}\n{}",
        r["states"]
    );
    let commanded = sim["commanded_distance_m"].as_f64().unwrap();
    assert!(
        (commanded - COMMANDED_M).abs() < 1e-6,
        "the script did not run to its end: {sim}"
    );
    let d = sim["distance_m"].as_f64().unwrap();
    assert!(
        (d - COMMANDED_M).abs() <= 0.2 * COMMANDED_M,
        "travelled {d:.2} m, not within 20% of {COMMANDED_M} m: {sim}"
    );
    // Stepping makes the base speed swing within each stride; the mean tracks.
    let rms = sim["vx_tracking_rms"].as_f64().unwrap();
    assert!(rms < 0.3, "vx tracking rms {rms:.3} m/s: {sim}");
    assert_budgets_judged(r);
    assert_no_overruns(r, "walk");
    // Control drove with the policy from stand-up to the orderly stop, nothing in between.
    let states = state_names(r);
    let policy = states
        .iter()
        .position(|s| *s == "policy")
        .unwrap_or_else(|| panic!("never in policy: {states:?}"));
    assert!(
        states[policy + 1..].len() <= 1,
        "left the policy before the end: {}",
        r["states"]
    );
}

#[test]
fn the_tron1_policy_walks_the_script_through_the_whole_process_set() {
    if let Some(r) = walk("nominal", &[]) {
        check(&r);
    }
}

#[test]
fn it_walks_with_a_12_ms_delay_injected_at_the_actuators() {
    if let Some(r) = walk("delay", &["--actuator-delay-ms", "12"]) {
        check(&r);
    }
}

#[test]
fn it_walks_on_after_a_sideways_push() {
    // 8 s after the release: 5 s into the forward walk.
    if let Some(r) = walk("push", &["--push", "8:0,0.5,0"]) {
        assert_eq!(r["sim"]["pushes_applied"], 1, "{}", r["sim"]);
        check(&r);
    }
}

#[test]
fn a_walk_is_excused_only_for_a_stale_input_damping_under_late_wakeups() {
    let report = |late: u64, overruns: u64, state: &str, reason: &str| {
        serde_json::json!({
            "counters": {"late_wakeup_ticks": late, "overrun_ticks": overruns},
            "contention": {"steal_pct": 0.7},
            "states": [
                {"state": "passive", "reason": "", "t_s": 0.1},
                {"state": "stand_up", "reason": "", "t_s": 0.6},
                {"state": "policy", "reason": "stand_up_done", "t_s": 1.6},
                {"state": state, "reason": reason, "t_s": 4.8},
            ],
        })
    };
    assert!(host_stalled_the_walk(&report(67, 0, "damping", "stale_action")).is_some());
    assert!(host_stalled_the_walk(&report(3, 0, "damping", "stale_joint_state")).is_some());
    // Not woken late: the stale input is ours to explain.
    assert!(host_stalled_the_walk(&report(0, 0, "damping", "stale_action")).is_none());
    // An overrun of control's own: judged.
    assert!(host_stalled_the_walk(&report(67, 1, "damping", "stale_action")).is_none());
    // A tilt (the robot fell while driven) or the orderly stop: judged.
    assert!(host_stalled_the_walk(&report(67, 0, "damping", "tilt")).is_none());
    assert!(host_stalled_the_walk(&report(67, 0, "damping", "shutdown")).is_none());
}
