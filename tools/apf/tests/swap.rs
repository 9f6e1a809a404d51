//! Policy hot-swap and crash recovery end to end: the real `apf up` runs the real set on a
//! private bus; this test watches control's status over the same bus, runs the real
//! `apf swap-policy`, sends `kill -9` to real processes, and reads the run report.
//!
//! The runs share two cores and pin control to core 1, so they go one at a time. Every wait
//! is a watchdog (a failure when it expires), never a timing assertion.

mod common;

use common::set::{APF, Set, WATCHDOG};
use serde_json::Value;
use shm_types::{ControlStatus, PolicyAction, SafetyState, StateReason, action_flags};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn fixtures() -> PathBuf {
    repo().join("services/inference/fixtures")
}

/// What the swap tests ask of a set beyond [`Set`]'s.
trait SwapSet {
    fn actions_of(&self, policy_id: u32, after_ns: u64, n: usize) -> Vec<PolicyAction>;
    fn wait_policy(&self) -> ControlStatus;
    fn swap(&self, config: &Path) -> Output;
    fn swap_once(&self, config: &Path) -> Output;
}

impl SwapSet for Set {
    /// Waits (watchdog) for `n` actions of `policy_id` published after `after_ns`; returns them.
    fn actions_of(&self, policy_id: u32, after_ns: u64, n: usize) -> Vec<PolicyAction> {
        let sub = self.node.policy_action().unwrap().subscriber(64).unwrap();
        let started = Instant::now();
        let mut got = Vec::new();
        while got.len() < n {
            while let Ok(Some(a)) = sub.recv() {
                if a.policy_id == policy_id && a.header.publish_time_ns > after_ns {
                    got.push(a);
                }
            }
            if started.elapsed() > WATCHDOG {
                panic!(
                    "watchdog: {} of {n} actions of policy {policy_id:#010x} within {WATCHDOG:?}\n{}",
                    got.len(),
                    self.logs()
                );
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        got
    }

    fn wait_policy(&self) -> ControlStatus {
        self.wait_for("policy state", |s| s.state() == SafetyState::Policy)
    }

    /// `apf swap-policy`, retried (up to 5 times, once control drives again) when refused only
    /// because control was not driving: on a loaded machine a starved input can make control
    /// damp and recover by itself at any time, which a swap rightly refuses to meet.
    fn swap(&self, config: &Path) -> Output {
        for _ in 0..5 {
            self.wait_policy();
            let out = self.swap_once(config);
            let err = String::from_utf8_lossy(&out.stderr);
            if !(err.contains("a swap needs it driving") || err.contains("control changed while")) {
                return out;
            }
            println!("retrying: {}", err.trim());
        }
        panic!(
            "control never stayed in policy long enough to swap\n{}",
            self.logs()
        );
    }

    fn swap_once(&self, config: &Path) -> Output {
        Command::new(APF)
            .arg("swap-policy")
            .arg(config)
            .args(["--bus", &self.bus])
            .arg("--run-dir")
            .arg(&self.run_dir)
            .output()
            .unwrap()
    }
}

/// In policy, or damping because a *sensor* input starved on a loaded machine (the swap does
/// not touch sensing; the set recovers by itself). A damping the swap could cause (stale or
/// invalid actions) fails.
fn assert_driving(s: &ControlStatus, set: &Set) {
    let ok = s.state() == SafetyState::Policy
        || (s.state() != SafetyState::Passive
            && matches!(
                s.reason(),
                StateReason::StaleImu | StateReason::StaleJointState
            ));
    if s.state() != SafetyState::Policy {
        println!(
            "note: {:?} ({:?}) after the swap: the machine starved a sensor input",
            s.state(),
            s.reason()
        );
    }
    assert!(
        ok,
        "after the swap: {:?} ({:?})\n{}",
        s.state(),
        s.reason(),
        set.logs()
    );
}

fn states(r: &Value) -> Vec<(String, String)> {
    r["states"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            (
                s["state"].as_str().unwrap().to_string(),
                s["reason"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

fn restarts(r: &Value, name: &str) -> u64 {
    r["processes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == name)
        .and_then(|p| p["restarts"].as_u64())
        .unwrap_or_else(|| panic!("no process {name} in {}", r["processes"]))
}

/// The shipped policy config, copied with its model paths made absolute and a comment added:
/// the same networks under another policy id (the id hashes the config text).
fn same_policy_other_id(dir: &Path) -> PathBuf {
    let text =
        std::fs::read_to_string(repo().join("services/inference/policies/agile_pf.toml")).unwrap();
    let abs = format!("file = \"{}/", fixtures().display());
    let text = text.replace("file = \"../fixtures/", &abs);
    assert!(text.contains(&abs), "the config's model paths moved");
    let path = dir.join("agile_pf_b.toml");
    std::fs::write(&path, format!("{text}\n# a copy: another policy id\n")).unwrap();
    path
}

/// actions = sqrt(q − q0) on the joint positions, with `extra` observation terms. Its contract
/// is the robot's but for the pose and the action scale, which it allows.
fn sqrt_policy(dir: &Path, name: &str, q0: f32, extra_terms: &str) -> PathBuf {
    let text = format!(
        r#"
[[allowed_difference]]
key = "default_joint_pos_rad"
reason = "a test policy"
[[allowed_difference]]
key = "action_scale"
reason = "a test policy"
[policy]
name = "{name}"
rate_hz = 50.0
[robot]
joints = ["l_hip_abad", "l_hip_pitch", "l_knee", "r_hip_abad", "r_hip_pitch", "r_knee"]
default_joint_pos_rad = [{q0}, {q0}, {q0}, {q0}, {q0}, {q0}]
kp_nm_rad = 30.0
kd_nm_s_rad = 1.5
trained_action_delay_ms = [0.0, 20.0]
[observation]
[[observation.terms]]
kind = "joint_pos"
{extra_terms}
[[models]]
name = "actor"
file = "{}"
[[models.inputs]]
name = "obs"
parts = ["observation"]
[[models.outputs]]
name = "actions"
size = 6
[action]
source = "actor.actions"
scale = 1.0
clip = 100.0
"#,
        fixtures().join("sqrt_actor.onnx").display()
    );
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_hot_swap_switches_policy_at_a_tick_boundary_without_an_overrun() {
    let _one = common::one_set_at_a_time();
    let set = Set::start("swap-ok");
    let config = same_policy_other_id(set.dir());
    let before = set.wait_policy();
    let old_pid = set.pid("inference");
    let out = set.swap(&config);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        out.status.success(),
        "swap failed: {stdout}{stderr}\n{}",
        set.logs()
    );
    let after = set.wait_for("a status after the swap", |s| {
        s.active_policy_id != before.active_policy_id
    });
    println!("{}", stdout.trim());
    println!(
        "missed ticks: {} before the swap, {} after",
        before.missed_ticks, after.missed_ticks
    );
    assert!(stdout.contains("switch-over"), "{stdout}");
    assert_driving(&after, &set);
    assert_eq!(after.policy_swaps, before.policy_swaps + 1);
    // From the request to the switch, control overruns no tick of its own (a late wake-up
    // on a busy host is counted apart and not the swap's doing).
    assert!(
        stdout.contains("missed ticks during the switch:") && stdout.contains("(overrun 0,"),
        "control overran a tick during the switch: {stdout}"
    );
    let want_id = inference::PolicyConfig::load(&config).unwrap().policy_id;
    assert_eq!(after.active_policy_id, want_id);
    // The old process left (status 0, not restarted); the new one is named by the pid file.
    let new_pid = set.pid("inference");
    assert_ne!(new_pid, old_pid);
    assert!(
        !common::alive(old_pid),
        "the old inference is still running"
    );
    assert!(common::alive(new_pid));
    // The promoted process saw control switch to it and publishes as the active policy: no
    // SHADOW flag on its actions once a few policy ticks passed since the switch.
    let promoted = set.actions_of(want_id, after.header.sample_time_ns + 100_000_000, 5);
    for a in &promoted {
        assert_eq!(
            a.flags & action_flags::SHADOW,
            0,
            "the promoted inference still marks its actions SHADOW: action #{} flags {:#x}",
            a.header.seq,
            a.flags
        );
    }
    // It keeps driving: fresh actions of the new policy, no damping.
    std::thread::sleep(Duration::from_millis(500));
    let later = set.wait_for("a later status", |s| s.ticks > after.ticks + 100);
    assert_driving(&later, &set);
    assert_eq!(later.active_policy_id, want_id);
    let run_dir = set.run_dir.clone();
    let (r, _files) = set.finish_keeping_files();
    assert_eq!(r["counters"]["policy_swaps"], 1, "{}", r["counters"]);
    // Over the whole run, the swap included: no tick overrun by control's own work. (A
    // candidate's new ports cost control's thread one connection each; with memory locked on
    // fault that is ~0.1 ms, not the ~1 ms of populating every page: `connect_cost`
    // benchmark.) Late wake-ups are the host's and only reported.
    if r["counters"]["overrun_ticks"] != 0 {
        eprintln!(
            "{}",
            std::fs::read_to_string(run_dir.join("logs/control.log")).unwrap_or_default()
        );
    }
    common::record_run(&r, "a run with a hot swap");
    common::assert_no_overruns(&r, "a run with a hot swap");
    assert_eq!(
        restarts(&r, "inference"),
        0,
        "the replaced inference was restarted"
    );
    // `apf up` stopped the adopted process with the set.
    assert!(
        !common::alive(new_pid),
        "the promoted inference outlived the set"
    );
    assert_eq!(
        std::fs::read_dir(run_dir.join("adopted")).map_or(0, |d| d.count()),
        0,
        "a pid file is left in adopted/"
    );
    println!("report counters: {}", r["counters"]);
    // The logger recorded the swap request (shm_types::SwapRequest on `swap_request`).
    let requested: Vec<f64> = std::fs::read_dir(run_dir.join("log"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .flat_map(|f| {
            let csv = f.with_extension("swap.csv");
            match logger::export(&f, &["swap_request".into()], &csv) {
                Ok(_) => read_column(&csv, "swap_request.policy_id"),
                // A file of a logger life without a request has no rows.
                Err(_) => Vec::new(),
            }
        })
        .collect();
    assert!(
        requested.contains(&f64::from(want_id)),
        "no swap request for {want_id:#010x} in the MCAP log: {requested:?}"
    );
}

/// The values of one column of a CSV written by `apf log export`.
fn read_column(csv: &Path, column: &str) -> Vec<f64> {
    let text = std::fs::read_to_string(csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let i = header
        .iter()
        .position(|c| *c == column)
        .unwrap_or_else(|| panic!("no column {column} in {}: {header:?}", csv.display()));
    lines
        .map(|l| l.split(',').nth(i).unwrap().parse().unwrap())
        .collect()
}

#[test]
fn a_policy_the_robot_profile_refuses_never_drives_whoever_checks_it() {
    let _one = common::one_set_at_a_time();
    let set = Set::start("swap-contract");
    let dir = set.dir().to_path_buf();
    // The shipped policy with other gains: another id, and a contract the robot refuses.
    let text = std::fs::read_to_string(same_policy_other_id(&dir)).unwrap();
    let retuned = dir.join("retuned.toml");
    std::fs::write(
        &retuned,
        text.replace("kp_nm_rad = 30.0", "kp_nm_rad = 42.0"),
    )
    .unwrap();
    let before = set.wait_policy();
    let old_pid = set.pid("inference");
    // 1. The tool checks it against the driving process's profile and starts nothing.
    let out = set.swap(&retuned);
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    println!("{}", stderr.trim());
    assert!(!out.status.success(), "accepted: {stderr}");
    assert!(
        stderr.contains("swap refused")
            && stderr.contains("agile_pf_sim")
            && stderr.contains("kp: policy [42")
            && stderr.contains("robot [30"),
        "{stderr}"
    );
    assert!(
        !stderr.contains("candidate"),
        "a candidate was started: {stderr}"
    );
    // 2. Told a profile that fits the candidate, the tool and the candidate accept it, and
    //    control, which checks the contract against its own profile, refuses the switch.
    let loose = dir.join("loose.toml");
    std::fs::write(
        &loose,
        format!(
            "base = \"{}\"\n[robot]\nname = \"loose\"\n[gains]\nkp = 42.0\n",
            repo().join("rt/robots/agile_pf_sim.toml").display()
        ),
    )
    .unwrap();
    let out = Command::new(APF)
        .arg("swap-policy")
        .arg(&retuned)
        .args(["--bus", &set.bus])
        .arg("--run-dir")
        .arg(&set.run_dir)
        .arg("--profile")
        .arg(&loose)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    println!("{}", stderr.trim());
    assert!(!out.status.success(), "accepted: {stderr}");
    assert!(
        stderr.contains("swap refused") && stderr.contains("control refused"),
        "{stderr}"
    );
    let s = set.wait_for("a status after the refusal", |s| s.ticks > before.ticks);
    assert_driving(&s, &set);
    assert_eq!(s.active_policy_id, before.active_policy_id);
    assert_eq!(s.policy_swaps, before.policy_swaps);
    assert!(s.rejected_commands > before.rejected_commands, "{s:?}");
    assert_eq!(set.pid("inference"), old_pid);
    let logs = set.logs();
    assert!(
        logs.contains("is not followed") && logs.contains("kp: policy [42"),
        "control's log names the refusal:\n{logs}"
    );
    let r = set.finish();
    assert_eq!(r["counters"]["policy_swaps"], 0, "{}", r["counters"]);
}

#[test]
fn a_broken_policy_is_refused_with_the_reason_and_the_old_one_keeps_driving() {
    let _one = common::one_set_at_a_time();
    let set = Set::start("swap-broken");
    let dir = set.dir().to_path_buf();
    // q0 = 5 rad: q − q0 < 0 on every joint, so sqrt gives NaN every step.
    let nan = sqrt_policy(&dir, "nan", 5.0, "");
    // 12 observation values into a 6-input model.
    let wrong_size = sqrt_policy(
        &dir,
        "wrong_size",
        0.0,
        "[[observation.terms]]\nkind = \"joint_vel\"\n",
    );
    let before = set.wait_policy();
    let old_pid = set.pid("inference");
    for (config, why) in [(&nan, "NON_FINITE"), (&wrong_size, "exited")] {
        let out = set.swap(config);
        let stderr = String::from_utf8_lossy(&out.stderr).to_string();
        println!("{}: {}", config.display(), stderr.trim());
        assert!(!out.status.success(), "{config:?} was accepted: {stderr}");
        assert!(
            stderr.contains("swap refused") && stderr.contains(why),
            "{config:?}: {stderr}"
        );
        let s = set.wait_for("a status after the refusal", |s| s.ticks > before.ticks);
        assert_driving(&s, &set);
        assert_eq!(s.active_policy_id, before.active_policy_id);
        assert_eq!(s.policy_swaps, before.policy_swaps);
        assert_eq!(set.pid("inference"), old_pid);
        assert!(common::alive(old_pid));
    }
    // With --replay, the NaN policy is refused on the set's own recording before anything
    // starts.
    let recording: Vec<PathBuf> = std::fs::read_dir(set.run_dir.join("log"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    assert!(!recording.is_empty(), "the set records");
    set.wait_policy();
    let out = Command::new(APF)
        .arg("swap-policy")
        .arg(&nan)
        .args(["--bus", &set.bus])
        .arg("--run-dir")
        .arg(&set.run_dir)
        .args(
            recording
                .iter()
                .flat_map(|r| [PathBuf::from("--replay"), r.clone()]),
        )
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    println!("{stdout}{stderr}");
    assert!(!out.status.success(), "accepted: {stderr}");
    assert!(
        stderr.contains("swap refused: the replay") && stderr.contains("invalid actions"),
        "{stderr}"
    );
    assert!(
        !stderr.contains("candidate inference-"),
        "a candidate was started: {stderr}"
    );
    // No candidate left behind.
    assert!(
        std::fs::read_dir(set.run_dir.join("adopted"))
            .map(|d| d.count() == 0)
            .unwrap_or(true)
    );
    // The same policy as the driving one is refused too.
    let out = set.swap(&repo().join("services/inference/policies/agile_pf.toml"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("already driving"),
        "{stderr}"
    );
    let r = set.finish();
    assert_eq!(r["counters"]["policy_swaps"], 0, "{}", r["counters"]);
    assert_eq!(r["counters"]["invalid_actions"], 0, "{}", r["counters"]);
}

#[test]
fn killed_inference_then_sensing_damp_restart_and_return_to_policy() {
    let _one = common::one_set_at_a_time();
    let set = Set::start("swap-kill");
    let mut seen = Vec::new();
    for (name, reason) in [
        ("inference", StateReason::StaleAction),
        ("sensing", StateReason::StaleImu),
    ] {
        set.wait_policy();
        let pid = set.pid(name);
        // SAFETY: kill(2) with a pid from the set's own pid file.
        assert_eq!(
            unsafe { libc::kill(pid, libc::SIGKILL) },
            0,
            "kill -9 {pid}"
        );
        let damped = set.wait_for("damping", |s| s.state() == SafetyState::Damping);
        assert!(
            damped.reason() == reason
                || matches!(
                    damped.reason(),
                    StateReason::StaleImu | StateReason::StaleJointState | StateReason::StaleAction
                ),
            "after kill -9 {name}: {:?}",
            damped.reason()
        );
        seen.push(damped.reason().name());
        let back = set.wait_policy();
        println!(
            "kill -9 {name}: damping ({:?}), back in policy {:.2} s later",
            damped.reason(),
            back.header
                .sample_time_ns
                .saturating_sub(damped.state_since_ns) as f64
                / 1e9
        );
        assert_ne!(set.pid(name), pid, "{name} was not restarted");
    }
    let r = set.finish();
    let s = states(&r);
    for reason in seen {
        let i = s
            .iter()
            .position(|(st, re)| st == "damping" && re == reason)
            .unwrap_or_else(|| panic!("no damping ({reason}): {s:?}"));
        // Back through stand-up, never straight from damping to policy.
        let rest = &s[i + 1..];
        let up = rest
            .iter()
            .position(|(st, _)| st == "stand_up")
            .unwrap_or_else(|| panic!("no stand-up after damping ({reason}): {s:?}"));
        assert!(
            rest[..up].iter().all(|(st, _)| st == "damping"),
            "{reason}: {s:?}"
        );
        assert!(
            rest[up..].iter().any(|(st, _)| st == "policy"),
            "{reason}: no policy again: {s:?}"
        );
    }
    assert!(restarts(&r, "inference") >= 1 && restarts(&r, "sensing") >= 1);
}
