//! The supervisor's safety guarantees with real processes: a bad argument or value is refused before
//! any child starts (exit 2, naming the key), a supervisor that panics still stops the set in
//! order with control damping first, and restart budgets count within their window.

mod common;

use serde_json::Value;
use shm_types::{Bus, SafetyState, StateReason};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The built-in manifest with `from` replaced by `to` (which must be there).
fn sim_manifest_with(dir: &Path, name: &str, from: &str, to: &str) -> PathBuf {
    let text = include_str!("../manifests/sim.toml");
    assert!(text.contains(from), "the manifest no longer has {from:?}");
    let path = dir.join(name);
    std::fs::write(&path, text.replace(from, to)).unwrap();
    path
}

/// The set's control config with `from` replaced by `to`, and a manifest using it.
fn manifest_with_control_config(dir: &Path, name: &str, from: &str, to: &str) -> PathBuf {
    let text = std::fs::read_to_string(repo().join("services/control/control.toml")).unwrap();
    assert!(text.contains(from), "control.toml no longer has {from:?}");
    let cfg = dir.join(format!("{name}.control.toml"));
    std::fs::write(&cfg, text.replace(from, to)).unwrap();
    sim_manifest_with(
        dir,
        name,
        "{repo}/services/control/control.toml",
        &cfg.display().to_string(),
    )
}

/// A robot profile over the set's with `overrides` (TOML), and a manifest using it.
fn manifest_with_profile(dir: &Path, name: &str, overrides: &str) -> PathBuf {
    let profile = dir.join(format!("{name}.profile.toml"));
    let base = repo().join("rt/robots/agile_pf_sim.toml");
    std::fs::write(
        &profile,
        format!("base = \"{}\"\n{overrides}", base.display()),
    )
    .unwrap();
    sim_manifest_with(
        dir,
        name,
        "{repo}/rt/robots/agile_pf_sim.toml",
        &profile.display().to_string(),
    )
}

#[test]
fn bad_arguments_and_values_are_refused_before_any_child_starts() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cases: Vec<(&str, Vec<String>, &str)> = vec![
        (
            "a negative duration",
            // (`--duration -1` is refused by the argument parser itself, also with 2.)
            vec!["--duration=-1".into()],
            "--duration -1",
        ),
        (
            "a negative ready timeout",
            vec![
                sim_manifest_with(
                    d,
                    "ready.toml",
                    "ready_timeout_s = 20.0",
                    "ready_timeout_s = -5.0",
                )
                .display()
                .to_string(),
            ],
            "run.ready_timeout_s",
        ),
        (
            "a stale limit of 40 s",
            vec![
                manifest_with_profile(d, "stale.toml", "[stale]\njoint_state_ms = 40000.0\n")
                    .display()
                    .to_string(),
            ],
            "stale.joint_state_ms",
        ),
        (
            "a stand pose in degrees",
            vec![
                manifest_with_profile(
                    d,
                    "degrees.toml",
                    "[robot]\nstand_pose_rad = [0.0, 45.0, 92.0, 0.0, 45.0, 92.0]\n",
                )
                .display()
                .to_string(),
            ],
            "looks like degrees",
        ),
        (
            "a robot fact in control's config too",
            vec![
                manifest_with_control_config(
                    d,
                    "twice.toml",
                    "damping_kd = 2.0",
                    "damping_kd = 2.0\nkp = 30.0",
                )
                .display()
                .to_string(),
            ],
            "`kp` is a robot fact",
        ),
        (
            "a policy the robot refuses",
            vec![
                manifest_with_profile(d, "gains.toml", "[gains]\nkd = 3.5\n")
                    .display()
                    .to_string(),
            ],
            "kd: policy [1.5",
        ),
    ];
    for (what, args, says) in cases {
        let run_dir = d.join(format!("run-{}", what.replace(' ', "-")));
        let out = Command::new(APF)
            .arg("up")
            .args(&args)
            .arg("--run-dir")
            .arg(&run_dir)
            .args(["--bus", &format!("apf-refused-{}", std::process::id())])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{what}: {}\n{err}", out.status);
        assert!(
            err.contains(says),
            "{what}: the error does not name {says:?}:\n{err}"
        );
        assert!(
            !run_dir.join("logs").exists(),
            "{what}: children were started ({} exists)",
            run_dir.join("logs").display()
        );
    }
}

/// Pids of the set's processes once each has written one.
fn wait_for_pids(run_dir: &Path) -> Vec<i32> {
    let names = ["logger", "sim", "sensing", "inference", "control"];
    let started = Instant::now();
    loop {
        let pids: Vec<i32> = names
            .iter()
            .filter_map(|n| std::fs::read_to_string(run_dir.join(format!("pids/{n}.pid"))).ok())
            .filter_map(|s| shm_types::trust::pid_in_file(&s).map(|p| p as _))
            .collect();
        if pids.len() == names.len() {
            return pids;
        }
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "set never started"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_supervisor_that_panics_stops_the_set_in_order_with_control_damping_first() {
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let bus = format!("apf-panic-{}", std::process::id());
    let node = Bus::new(&bus, "panic-test").unwrap();
    let status = node.control_status().unwrap().subscriber(64).unwrap();
    let mut child = Command::new(APF)
        .args(["up", "--duration", "60", "--inject-panic-after-s", "5"])
        .arg("--run-dir")
        .arg(&run_dir)
        .args(["--bus", &bus])
        .spawn()
        .unwrap();
    let pids = wait_for_pids(&run_dir);
    let started = Instant::now();
    let mut seen: Vec<(SafetyState, StateReason)> = Vec::new();
    let exit = loop {
        while let Ok(Some(s)) = status.recv() {
            let now = (s.state(), s.reason());
            if seen.last() != Some(&now) {
                seen.push(now);
            }
        }
        if let Some(e) = child.try_wait().unwrap() {
            break e;
        }
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "apf up neither panicked nor stopped"
        );
        std::thread::sleep(Duration::from_millis(1));
    };
    while let Ok(Some(s)) = status.recv() {
        let now = (s.state(), s.reason());
        if seen.last() != Some(&now) {
            seen.push(now);
        }
    }
    assert_eq!(exit.code(), Some(101), "a panic exits 101: {exit}");
    // Control ran, and its last word was the orderly stop's damping.
    assert!(
        seen.iter().any(|(s, _)| *s != SafetyState::Passive),
        "control never left passive: {seen:?}\n{}",
        common::logs_of(&run_dir)
    );
    assert_eq!(
        seen.last(),
        Some(&(SafetyState::Damping, StateReason::Shutdown)),
        "control was not stopped through damping: {seen:?}\n{}",
        common::logs_of(&run_dir)
    );
    let log = std::fs::read_to_string(run_dir.join("logs/control.log")).unwrap();
    assert!(
        !log.contains("signal: 9"),
        "control was killed, not stopped"
    );
    let started = Instant::now();
    while pids.iter().any(|&p| common::alive(p)) {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "children outlived the panicking supervisor"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Under `apf up` control runs as `apf service control`: a helper thread's panic there must
/// end the process too (exit 101, saying where), and the supervisor restarts it, passive.
#[test]
fn a_control_whose_helper_thread_panics_under_apf_up_exits_101_and_comes_back_passive() {
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let estop = r#""--estop-file""#;
    let manifest = sim_manifest_with(
        dir.path(),
        "helper-panic.toml",
        estop,
        &format!(r#""--inject-panic", "helper:6000", {estop}"#),
    );
    let run_dir = dir.path().join("run");
    let bus = format!("apf-helper-panic-{}", std::process::id());
    let node = Bus::new(&bus, "helper-panic-test").unwrap();
    let status = node.control_status().unwrap().subscriber(64).unwrap();
    let child = Command::new(APF)
        .arg("up")
        .arg(&manifest)
        .args(["--duration", "10", "--bus", &bus])
        .arg("--run-dir")
        .arg(&run_dir)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut seen: Vec<(u64, SafetyState)> = Vec::new();
    let started = Instant::now();
    let mut child = child;
    loop {
        while let Ok(Some(s)) = status.recv() {
            if seen
                .last()
                .is_none_or(|l| l.1 != s.state() || s.ticks < l.0)
            {
                seen.push((s.ticks, s.state()));
            }
        }
        if child.try_wait().unwrap().is_some() {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "apf up did not stop"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    let log = std::fs::read_to_string(run_dir.join("logs/control.log")).unwrap();
    assert!(
        log.contains("panicked at") && log.contains("--inject-panic"),
        "control's log does not say which thread panicked where:\n{log}"
    );
    assert!(
        err.contains(r#"Exited { name: "control", status: "exit status: 101" }"#)
            && err.contains(r#"Restarted { name: "control""#),
        "the supervisor did not see control exit 101 and restart it:\n{err}"
    );
    // The first life reached the policy; a restarted control never stands up by itself.
    let restart = seen
        .windows(2)
        .position(|w| w[1].0 < w[0].0)
        .unwrap_or_else(|| panic!("no restarted control on the bus: {seen:?}\n{err}"));
    assert!(
        seen[..=restart]
            .iter()
            .any(|(_, s)| *s == SafetyState::Policy),
        "{seen:?}"
    );
    assert!(
        seen[restart + 1..]
            .iter()
            .all(|(_, s)| matches!(s, SafetyState::Passive | SafetyState::Damping)),
        "a restarted control left passive by itself: {seen:?}"
    );
}

/// Runs a one-process manifest (a program that fails after `life_s`) for `run_s`; the
/// report's restart count of it.
fn restarts_of_a_failing_process(dir: &Path, window_s: f64, run_s: f64) -> u64 {
    let manifest = dir.join(format!("fail-{window_s}.toml"));
    std::fs::write(
        &manifest,
        format!(
            r#"[[process]]
name = "failing"
command = "sh"
args = ["-c", "sleep 0.3; exit 1"]
restart = {{ max = 1, backoff_ms = 10, window_s = {window_s} }}
"#
        ),
    )
    .unwrap();
    let report = dir.join(format!("report-{window_s}.json"));
    let out = Command::new(APF)
        .arg("up")
        .arg(&manifest)
        .args(["--duration", &run_s.to_string()])
        .arg("--report")
        .arg(&report)
        .arg("--run-dir")
        .arg(dir.join(format!("run-{window_s}")))
        .args(["--bus", &format!("apf-restart-{}", std::process::id())])
        .output()
        .unwrap();
    assert!(
        matches!(out.status.code(), Some(0) | Some(3)),
        "{}: {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    r["processes"][0]["restarts"].as_u64().unwrap()
}

#[test]
fn a_restart_budget_counts_within_its_window() {
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    // One restart per 10 minutes: the second failure is the last.
    assert_eq!(restarts_of_a_failing_process(dir.path(), 600.0, 3.0), 1);
    // One restart per 0.2 s, failures 0.3 s apart: each one's window holds no other, so the
    // process is restarted every time (about 3 s / 0.3 s).
    let n = restarts_of_a_failing_process(dir.path(), 0.2, 3.0);
    assert!(n >= 4, "restarted {n} times");
}

/// A run left behind by an `apf up` that died: a registry entry naming a dead `apf up` and a
/// `processes.json` naming `pid` as its "sim", written `age` ago.
fn orphaned_run(dir: &Path, bus: &str, pid: u32, age: Duration) {
    let run_dir = dir.join("run");
    std::fs::create_dir_all(&run_dir).unwrap();
    let listing = run_dir.join("processes.json");
    std::fs::write(
        &listing,
        format!(r#"[{{"name": "sim", "pid": {pid}, "restarts": 0}}]"#),
    )
    .unwrap();
    std::fs::File::options()
        .write(true)
        .open(&listing)
        .unwrap()
        .set_modified(std::time::SystemTime::now() - age)
        .unwrap();
    // A pid that is surely not an `apf up`: a process that has exited.
    let mut gone = Command::new("true").spawn().unwrap();
    let dead = gone.id();
    gone.wait().unwrap();
    let registry = shm_types::place::runtime_dir().join("runs");
    std::fs::create_dir_all(&registry).unwrap();
    let entry = serde_json::json!({
        "bus": bus,
        "pid": dead,
        "run_dir": run_dir,
        "manifest": run_dir.join("manifest.toml"),
        "manifest_origin": "test",
        "started": 0.0,
    });
    std::fs::write(registry.join(format!("{bus}.json")), entry.to_string()).unwrap();
}

#[test]
fn apf_down_never_signals_a_pid_that_was_reused_after_its_file_was_written() {
    let dir = tempfile::tempdir().unwrap();
    let bus = format!("apf-reused-pid-{}", std::process::id());
    // An unrelated process that took the pid of the dead set's "sim" after the set wrote
    // its processes.json (here: the file is a minute older than the process).
    let mut unrelated = Command::new("sleep").arg("60").spawn().unwrap();
    orphaned_run(dir.path(), &bus, unrelated.id(), Duration::from_secs(60));
    let out = Command::new(APF)
        .args(["down", "--bus", &bus])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("left alone"), "{err}");
    assert!(
        unrelated.try_wait().unwrap().is_none(),
        "apf down signalled an unrelated process: {err}"
    );
    let _ = unrelated.kill();
    let _ = unrelated.wait();

    // The set's own leftover (started before the file was written) is stopped.
    let dir = tempfile::tempdir().unwrap();
    let mut leftover = Command::new("sleep").arg("60").spawn().unwrap();
    std::thread::sleep(Duration::from_millis(100));
    orphaned_run(dir.path(), &bus, leftover.id(), Duration::ZERO);
    let out = Command::new(APF)
        .args(["down", "--bus", &bus])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = leftover.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the set's leftover was not stopped: {err}"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(!status.success(), "stopped by a signal: {status}");
}

#[test]
fn a_run_folder_that_exists_with_files_is_a_symlink_or_is_not_ours_is_refused() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("full");
    std::fs::create_dir(&full).unwrap();
    std::fs::write(full.join("estop"), "").unwrap();
    let link = dir.path().join("link");
    std::os::unix::fs::symlink(&full, &link).unwrap();
    for (run_dir, why) in [(&full, "is not empty"), (&link, "symbolic link")] {
        let o = Command::new(APF)
            .args(["up", "--duration", "1"])
            .arg("--run-dir")
            .arg(run_dir)
            .args(["--bus", &format!("apf-rundir-{}", std::process::id())])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(why) && err.contains("run folder"), "{err}");
        assert!(!full.join("logs").exists(), "a child started: {err}");
    }
    // A new one is made private.
    let fresh = dir.path().join("fresh");
    let o = Command::new(APF)
        .args(["up", "--duration", "1"])
        .arg("--run-dir")
        .arg(&fresh)
        .args(["--bus", &format!("apf-rundir-ok-{}", std::process::id())])
        .output()
        .unwrap();
    assert!(
        matches!(o.status.code(), Some(0) | Some(3)),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let mode = std::fs::metadata(&fresh).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o700, "run folder mode {mode:o}");
}

#[test]
fn a_bus_with_a_file_of_another_user_is_refused_naming_it() {
    // Another user (nobody) squats a shared-memory name of the bus before the set starts.
    if shm_types::place::euid() != 0 {
        eprintln!("SKIP: planting a file of another user needs root");
        return;
    }
    let bus = format!("apf-squat-{}", std::process::id());
    let place = shm_types::BusPlace::of(&bus).unwrap();
    let planted = Path::new(shm_types::place::SHM_DIR).join(format!("{}planted", place.prefix));
    std::fs::write(&planted, "").unwrap();
    std::os::unix::fs::chown(&planted, Some(65534), Some(65534)).unwrap();
    struct Remove<'a>(&'a Path);
    impl Drop for Remove<'_> {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(self.0);
        }
    }
    let _remove = Remove(&planted);
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let o = Command::new(APF)
        .args(["up", "--duration", "1", "--bus", &bus])
        .arg("--run-dir")
        .arg(&run_dir)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains(&planted.display().to_string()) && err.contains("uid 65534"),
        "{err}"
    );
    assert!(!run_dir.exists(), "the set started: {err}");
}
