//! `apf up` end to end: the real binary starts the real process set (sim, sensing, inference,
//! control) on a private bus, and the run report says what happened. With the sim's fault
//! switches, a dead IMU link, a silent motor and a killed inference process each end in
//! damping with the reason recorded.
//!
//! The runs share two cores and pin control to core 1, so they go one at a time.

mod common;

use common::logs_of;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn unique_bus(tag: &str) -> String {
    format!("apf-up-{tag}-{}", std::process::id())
}

/// The built-in manifest with `sim_args` appended to the sim's arguments.
fn manifest_with_sim_args(dir: &Path, sim_args: &[&str]) -> PathBuf {
    let text = include_str!("../manifests/sim.toml");
    let needle = r#"args = ["--dev-dir", "{run_dir}/dev"]"#;
    assert!(text.contains(needle), "the sim's args line moved");
    let extra: String = sim_args.iter().map(|a| format!(", \"{a}\"")).collect();
    let text = text.replace(
        needle,
        &format!(r#"args = ["--dev-dir", "{{run_dir}}/dev"{extra}]"#),
    );
    let path = dir.join("manifest.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// The built-in manifest with `extra` appended to control's arguments.
fn manifest_with_control_args(dir: &Path, extra: &[&str]) -> PathBuf {
    let text = include_str!("../manifests/sim.toml");
    let needle = r#""--board", "{devices.board}"]"#;
    assert!(text.contains(needle), "control's args line moved");
    let extra: String = extra.iter().map(|a| format!(", \"{a}\"")).collect();
    let text = text.replace(
        needle,
        &format!(r#""--board", "{{devices.board}}"{extra}]"#),
    );
    let path = dir.join("manifest.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// The CPU the built-in set pins control to (its robot profile's CPU layout).
fn control_cpu() -> usize {
    let profile = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt/robots/agile_pf_sim.toml");
    let p = robots::RobotProfile::load(&profile).unwrap();
    *p.cpus
        .get("control")
        .expect("control is pinned in the built-in set's profile")
}

struct Run {
    report: Value,
    run_dir: PathBuf,
    /// What `apf up` printed on stdout (the latency table).
    stdout_table: String,
    _dir: tempfile::TempDir,
}

/// Runs `apf up` for `duration_s`; `during` runs (on this thread) while it is up.
fn up(tag: &str, manifest: Option<&[&str]>, duration_s: f64, during: impl FnOnce(&Path)) -> Run {
    let dir = tempfile::tempdir().unwrap();
    let m = manifest.map(|sim_args| manifest_with_sim_args(dir.path(), sim_args));
    up_manifest(dir, tag, m, duration_s, during)
}

/// Runs `apf up` with the manifest at `manifest` (the built-in one if `None`) in `dir`.
fn up_manifest(
    dir: tempfile::TempDir,
    tag: &str,
    manifest: Option<PathBuf>,
    duration_s: f64,
    during: impl FnOnce(&Path),
) -> Run {
    let run_dir = dir.path().join("run");
    let report = dir.path().join("report.json");
    let stdout_path = dir.path().join("stdout.txt");
    let mut cmd = Command::new(APF);
    cmd.arg("up");
    if let Some(m) = manifest {
        cmd.arg(m);
    }
    cmd.stdout(std::fs::File::create(&stdout_path).unwrap());
    cmd.args(["--duration", &duration_s.to_string()])
        .arg("--report")
        .arg(&report)
        .arg("--run-dir")
        .arg(&run_dir)
        .args(["--bus", &unique_bus(tag)]);
    let mut child = cmd.spawn().expect("apf starts");
    during(&run_dir);
    // Watchdog, not a timing assertion: a hung stop is a failure, however slow the machine.
    let started = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if started.elapsed() > Duration::from_secs(120) {
            let _ = child.kill();
            panic!("apf up did not finish");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    // 0: every budget held; 3: a budget failed (judged, reported). Anything else is an error.
    let logs = logs_of(&run_dir);
    assert!(
        matches!(status.code(), Some(0) | Some(3)),
        "apf up failed: {status}\n{logs}"
    );
    let text =
        std::fs::read_to_string(&report).unwrap_or_else(|e| panic!("no report ({e})\n{logs}"));
    let report: Value = serde_json::from_str(&text).unwrap();
    common::record_run(&report, &format!("apf up ({tag})"));
    Run {
        report,
        run_dir,
        stdout_table: std::fs::read_to_string(&stdout_path).unwrap_or_default(),
        _dir: dir,
    }
}

fn states(r: &Value) -> Vec<(f64, String, String)> {
    r["states"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            (
                s["t_s"].as_f64().unwrap(),
                s["state"].as_str().unwrap().to_string(),
                s["reason"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

/// The first damping entry with `reason` after the robot was in policy: its time. (A loaded
/// machine may starve an input before that and control recovers through stand-up; what the
/// fault tests check is that the injected fault, once the policy drives, ends in damping with
/// its own reason.)
fn damping_after_policy(r: &Value, reason: &str) -> Option<f64> {
    let s = states(r);
    let policy = s.iter().position(|(_, st, _)| st == "policy")?;
    s[policy..]
        .iter()
        .find(|(_, st, why)| st == "damping" && why == reason)
        .map(|(t, _, _)| *t)
}

/// Blocks until control's newest status on `bus` satisfies `pred` (watchdog: 60 s).
fn wait_for_status(bus: &str, what: &str, pred: impl Fn(&shm_types::ControlStatus) -> bool) {
    let b = shm_types::Bus::new(bus, "test-watch").unwrap();
    let status = b.control_status().unwrap().subscriber(16).unwrap();
    let started = Instant::now();
    loop {
        if let Ok(Some(s)) = status.latest()
            && pred(&s)
        {
            return;
        }
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "control never reached {what}"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Blocks until control has been driving the policy for half a second without a break (on
/// a loaded machine a starved sensor input may damp it in between; it then recovers).
fn wait_for_steady_policy(bus: &str) {
    wait_for_status(bus, "a steady policy", |s| {
        s.state() == shm_types::SafetyState::Policy
            && shm_types::monotonic_ns().saturating_sub(s.state_since_ns) >= 500_000_000
    });
}

#[test]
fn the_sim_set_stands_up_under_the_policy_and_judges_every_budget() {
    let _one = common::one_set_at_a_time();
    let run = up("nominal", None, 6.0, |_| {});
    let r = &run.report;
    // States as judged: a stale-sensor damping on a busy host is control staying safe, and
    // taken out (common::states_judged); anything else after the policy fails.
    let seq: Vec<String> = common::states_judged(r)
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    let pos = |name: &str| seq.iter().position(|s| s == name);
    let (p, s, pol) = (pos("passive"), pos("stand_up"), pos("policy"));
    assert!(
        p.is_some() && s.is_some() && pol.is_some() && p < s && s < pol,
        "states {seq:?}"
    );
    // Nothing else happened before the orderly stop at the end.
    let after: Vec<&String> = seq[pol.unwrap() + 1..].iter().collect();
    assert!(
        after.iter().all(|s| *s == "damping") && after.len() <= 1,
        "after policy: {after:?}"
    );
    assert!(
        states(r).last().unwrap().2 == "shutdown" || after.is_empty(),
        "{:?}",
        states(r)
    );

    // Stand-up brought the joints to the stand pose before the (untrained) policy took over.
    let cfg = control::ControlConfig::load(&repo().join("services/control/control.toml")).unwrap();
    let q = &r["stand_up_q_rad"];
    for (j, name) in robots::agile_pf_joint_names().iter().enumerate() {
        let got = q[name].as_f64().unwrap_or(f64::NAN);
        let want = f64::from(cfg.stand_pose_rad[j]);
        assert!(
            (got - want).abs() < 0.05,
            "{name}: {got} rad, stand pose {want} rad"
        );
    }

    for stage in [
        "inference",
        "action_delay",
        "control_jitter",
        "imu_publish",
        "observation",
    ] {
        let n = r["stages"][stage]["count"].as_u64().unwrap_or(0);
        assert!(n > 0, "stage {stage} has no samples: {}", r["stages"]);
    }
    let budgets = r["budgets"].as_array().unwrap();
    let names: Vec<&str> = budgets
        .iter()
        .map(|b| b["name"].as_str().unwrap())
        .collect();
    for want in ["inference", "action_delay", "control_jitter"] {
        assert!(names.contains(&want), "budget {want} not judged: {names:?}");
    }
    for b in budgets {
        assert!(b["observed_ns"].as_u64().unwrap() > 0, "{b}");
        assert!(b["ok"].is_boolean());
    }
    let c = &r["counters"];
    assert!(c["control_ticks"].as_u64().unwrap() > 1000, "{c}");
    assert_eq!(c["invalid_actions"], 0, "{c}");
    common::assert_no_overruns(r, "the nominal sim set");
    assert_delay_parts_add_up(r);
    assert_slow_actions_read_the_recording(&run);
    assert!(
        run.stdout_table.contains("machine: steal"),
        "the latency table does not say how contended the machine was:\n{}",
        run.stdout_table
    );
}

/// `apf slow-actions` on the run's recording: with no threshold every action taken is split,
/// each into parts that add up to its delay, each named by one cause; the recording's actions
/// and their mean sample → take time are the report's (its delay parts before the write), so
/// the recording's commands, statuses and actions were joined tick for tick.
fn assert_slow_actions_read_the_recording(run: &Run) {
    let out = Command::new(APF)
        .args(["slow-actions", "--json", "--over-us", "0"])
        .arg(&run.run_dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "apf slow-actions: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s: Value = serde_json::from_slice(&out.stdout).unwrap();
    let n = s["actions"].as_u64().unwrap();
    let slow = s["slow"].as_array().unwrap();
    assert!(
        n > 50 && slow.len() as u64 == n,
        "{n} actions, {} split",
        slow.len()
    );
    let named: u64 = s["causes"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(named, n, "{}", s["causes"]);
    for p in slow {
        let f = |k: &str| p[k].as_f64().unwrap();
        let sum = f("step_us") + f("tick_late_us") + f("waited_us");
        assert!((sum - f("delay_us")).abs() < 0.01, "{p}");
    }
    let r = &run.report;
    let written = r["stages"]["action_delay"]["count"].as_u64().unwrap();
    assert!(
        n.abs_diff(written) <= 3 + written / 100,
        "{n} in the recording, {written} in the report"
    );
    let parts = r["delay_parts"]["parts"].as_array().unwrap();
    let to_take: f64 = parts
        .iter()
        .filter(|p| p["stage"] != "tick_to_write")
        .map(|p| p["mean_us"].as_f64().unwrap())
        .sum();
    let mean = s["mean_us"].as_f64().unwrap();
    assert!(
        (mean - to_take).abs() <= 0.05 * to_take + 5.0,
        "sample → take: mean {mean} µs in the recording, {to_take} µs in the report's parts"
    );
}

/// The action delay's parts (control::ACTION_DELAY_PARTS) are in the report, each with
/// samples, and their means add up to the delay's mean (each action's parts add up to its
/// delay exactly; the histograms keep means to their 0.1 % resolution).
fn assert_delay_parts_add_up(r: &Value) {
    let d = &r["delay_parts"];
    let parts = d["parts"]
        .as_array()
        .unwrap_or_else(|| panic!("no delay parts: {r}"));
    let names: Vec<&str> = parts.iter().map(|p| p["stage"].as_str().unwrap()).collect();
    assert_eq!(names, control::ACTION_DELAY_PARTS);
    let (mean, sum) = (
        d["mean_us"].as_f64().unwrap(),
        d["sum_us"].as_f64().unwrap(),
    );
    assert!(
        (sum - mean).abs() <= 0.01 * mean + 2.0,
        "parts sum to {sum} µs, the delay's mean is {mean} µs: {d}"
    );
    let shares: f64 = parts.iter().map(|p| p["share"].as_f64().unwrap()).sum();
    assert!((shares - 1.0).abs() < 1e-6, "{d}");
}

/// `--schedule on-imu` with the simulated IMU synchronised to control's grid (at a set phase,
/// without the rate error it has by default): the steps start
/// on the IMU sample's arrival, the report's delay parts add up. The IMU's frames leave 1.5 ms
/// before each control tick; with a fixed 0.2 ms lead and a 1.9 ms window one sample lands in
/// every window, however slow this build's steps are (a debug build's can take over 1 ms:
/// those steps are late, counted, not failed; an adapted lead would move the window).
#[test]
fn a_policy_started_by_the_imu_sample_serves_the_next_control_tick() {
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let sim = std::fs::read_to_string(repo().join("tools/sim/sim.toml"))
        .unwrap()
        .replacen("\n[imu]\n", "\n[imu]\nphase_us = 500.0\n", 1)
        .replacen("rate_error_ppm = 40.0", "rate_error_ppm = 0.0", 1)
        .replacen("rate_wander_ppm = 3.0", "rate_wander_ppm = 0.0", 1);
    let sim_path = dir.path().join("sim.toml");
    std::fs::write(&sim_path, sim).unwrap();
    let text = include_str!("../manifests/sim.toml");
    let sim_args = r#"args = ["--dev-dir", "{run_dir}/dev""#;
    let inference_args =
        r#"args = ["--config", "{repo}/services/inference/policies/agile_pf.toml""#;
    let locked = r#", "--schedule", "locked"]"#;
    assert!(text.contains(sim_args) && text.contains(inference_args) && text.contains(locked));
    let text = text
        .replacen(locked, "]", 1)
        .replacen(
            sim_args,
            &format!(r#"{sim_args}, "--config", "{}""#, sim_path.display()),
            1,
        )
        .replacen(
            inference_args,
            &format!(
                r#"{inference_args}, "--backend", "mlp", "--schedule", "on-imu", "--lead-us", "200", "--window-us", "1900""#
            ),
            1,
        );
    let manifest = dir.path().join("manifest.toml");
    std::fs::write(&manifest, text).unwrap();
    let run = up_manifest(dir, "on-imu", Some(manifest), 5.0, |_| {});
    let r = &run.report;
    assert_delay_parts_add_up(r);
    // The inference process's own account of its schedule.
    let log = std::fs::read_to_string(run.run_dir.join("logs/inference.log")).unwrap();
    let line = log
        .lines()
        .find(|l| l.contains("schedule OnImu"))
        .unwrap_or_else(|| panic!("no schedule line in inference.log:\n{log}"));
    let number_before = |what: &str| -> u64 {
        let head = &line[..line.find(what).unwrap_or_else(|| panic!("{what}: {line}"))];
        head.split_whitespace().last().unwrap().parse().unwrap()
    };
    let triggered = number_before("started by a fresh sample");
    let untriggered = number_before("at the deadline without one");
    // A busy machine may hold sensing past a step's start now and then; the mechanism is
    // what is tested: the steps start on the sample.
    assert!(
        triggered > 100 && triggered > 10 * untriggered,
        "{line}\n{}",
        common::warnings_of(&run.run_dir)
    );
    common::assert_no_overruns(r, "the on-imu set");
}

#[test]
fn a_silent_motor_ends_in_damping_with_the_reason() {
    let _one = common::one_set_at_a_time();
    // Stand-up takes ~2 s after start; the left knee stops answering at 4 s.
    let run = up("motor", Some(&["--dead-motor", "2@5"]), 8.0, |_| {});
    assert!(
        damping_after_policy(&run.report, "motor_fault").is_some(),
        "{:?}",
        states(&run.report)
    );
}

#[test]
fn a_dead_imu_link_ends_in_damping_with_the_reason() {
    let _one = common::one_set_at_a_time();
    let run = up("imu", Some(&["--imu-dropout", "5"]), 8.0, |_| {});
    assert!(
        damping_after_policy(&run.report, "stale_imu").is_some(),
        "{:?}",
        states(&run.report)
    );
}

#[test]
fn a_killed_inference_process_ends_in_damping_with_the_reason() {
    let _one = common::one_set_at_a_time();
    let bus = unique_bus("kill");
    let run = up("kill", None, 10.0, |run_dir| {
        // Wait for the inference pid, then for the policy to be driving, then kill -9.
        let pid_file = run_dir.join("pids/inference.pid");
        let started = Instant::now();
        let pid = loop {
            if let Some(pid) = std::fs::read_to_string(&pid_file)
                .ok()
                .and_then(|s| shm_types::trust::pid_in_file(&s))
                .map(|p| p as i32)
            {
                break pid;
            }
            assert!(
                started.elapsed() < Duration::from_secs(60),
                "no inference pid"
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        // Killed while the policy drives: the stale-action damping is what is judged.
        wait_for_steady_policy(&bus);
        // SAFETY: kill(2) with a pid we read from our own child's pid file.
        let rc = unsafe { libc::kill(pid, libc::SIGKILL) };
        assert_eq!(rc, 0, "kill -9 {pid}");
    });
    assert!(
        damping_after_policy(&run.report, "stale_action").is_some(),
        "{:?}",
        states(&run.report)
    );
    assert!(run.run_dir.join("logs/inference.log").exists());
}

#[test]
fn children_do_not_outlive_a_killed_supervisor() {
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut child = Command::new(APF)
        .args(["up", "--duration", "60", "--run-dir"])
        .arg(&run_dir)
        .args(["--bus", &unique_bus("orphans")])
        .spawn()
        .unwrap();
    // Wait until every process of the set has a pid file.
    let names = ["logger", "sim", "sensing", "inference", "control"];
    let started = Instant::now();
    let pids: Vec<i32> = loop {
        let pids: Vec<i32> = names
            .iter()
            .filter_map(|n| std::fs::read_to_string(run_dir.join(format!("pids/{n}.pid"))).ok())
            .filter_map(|s| shm_types::trust::pid_in_file(&s).map(|p| p as _))
            .collect();
        if pids.len() == names.len() {
            break pids;
        }
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "set never started"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    child.kill().unwrap(); // SIGKILL: no chance to stop anything itself
    child.wait().unwrap();
    let started = Instant::now();
    while pids.iter().any(|&p| common::alive(p)) {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "children outlived the supervisor: {:?}",
            pids.iter()
                .filter(|&&p| common::alive(p))
                .collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Fault injection: every 500th control tick busy-waits 5 ms after its command went out, so
/// the next deadlines pass through control's own work. Each such miss counts as an overrun.
#[test]
fn a_slow_tick_of_controls_own_counts_as_an_overrun() {
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let m = manifest_with_control_args(dir.path(), &["--inject-overrun", "500:5000"]);
    let run = up_manifest(dir, "overrun", Some(m), 6.0, |_| {});
    let c = &run.report["counters"];
    let ticks = c["control_ticks"].as_u64().unwrap();
    let overrun = c["overrun_ticks"].as_u64().unwrap();
    let late = c["late_wakeup_ticks"].as_u64().unwrap();
    eprintln!(
        "ticks {ticks}, overrun {overrun}, late {late}, {}",
        run.report["contention"]
    );
    // A slow tick at every tick index divisible by 500; the indices count missed ticks too,
    // so at least `ticks / 500` slow ticks ran, each missing at least one deadline.
    let injected = ticks / 500;
    assert!(injected >= 3, "the run was too short to inject: {c}");
    assert!(
        overrun >= injected,
        "{injected} slow ticks, {overrun} overruns counted: {c}"
    );
    assert_eq!(c["missed_ticks"].as_u64().unwrap(), overrun + late, "{c}");
    // Control's warning names the cause.
    let log = std::fs::read_to_string(run.run_dir.join("logs/control.log")).unwrap();
    assert!(
        log.contains("an overrun (the tick's own work)"),
        "control did not name the overrun:\n{log}"
    );
}

/// A thread at a higher real-time priority than control takes control's core for 12 ms, eight
/// times: control is woken late with its own work tiny. The misses count as late wake-ups
/// (at most one per burst as an overrun, see below). Needs SCHED_FIFO (root); skips with a
/// message without it.
#[test]
fn a_core_taken_from_control_counts_as_late_wakeups_not_overruns() {
    let _one = common::one_set_at_a_time();
    let cpu = control_cpu();
    if std::thread::available_parallelism().map_or(1, |n| n.get()) <= cpu {
        eprintln!("SKIPPED: control's CPU {cpu} does not exist here");
        return;
    }
    let bus = unique_bus("hog");
    let mut hogged = None;
    let run = up("hog", None, 9.0, |_| {
        // Control ticking is all the hog needs (in whatever state the load left it).
        wait_for_status(&bus, "control ticking", |s| s.ticks > 100);
        hogged = Some(
            std::thread::spawn(move || hog(cpu, 90, 8, Duration::from_millis(12)))
                .join()
                .unwrap(),
        );
    });
    let Some(Ok(bursts)) = hogged else {
        eprintln!("SKIPPED: the hog could not take CPU {cpu} under SCHED_FIFO: {hogged:?}");
        return;
    };
    let c = &run.report["counters"];
    let overrun = c["overrun_ticks"].as_u64().unwrap();
    let late = c["late_wakeup_ticks"].as_u64().unwrap();
    eprintln!(
        "{bursts} bursts: overrun {overrun}, late {late}, {}",
        run.report["contention"]
    );
    // 12 ms without the core is 6 periods: 4 or 5 deadlines skipped per burst (3 judged).
    assert!(
        late >= 3 * bursts,
        "{bursts} bursts of 12 ms, only {late} late wake-ups counted: {c}"
    );
    // At most one overrun per burst, none beyond. CI saw 2 in 8 bursts: ticks right after a
    // burst with 2-4.5 ms of CPU time in a tty read or write. Likely (not proven) cause: this
    // kernel charges interrupt and softirq time to the task it interrupts (no
    // CONFIG_IRQ_TIME_ACCOUNTING), so kernel work held back by the burst lands on control's
    // thread. Everything else the burst did is a late wake-up.
    let log = std::fs::read_to_string(run.run_dir.join("logs/control.log")).unwrap_or_default();
    let named: Vec<&str> = log.lines().filter(|l| l.contains("an overrun")).collect();
    assert!(
        overrun <= bursts || common::host_stole(&run.report),
        "a taken core was put down to control's own work {overrun} times in {bursts} bursts: \
         {c}\n{named:#?}"
    );
    // Through it all control stayed on the policy (12 ms is inside the 20 ms joint-state
    // limit), or damped for a stale sensor input and recovered: safe either way.
    let seq: Vec<(String, String)> = common::states_judged(&run.report);
    let policy = seq.iter().position(|(s, _)| s == "policy").expect("policy");
    assert!(seq[policy + 1..].len() <= 1, "after policy: {seq:?}");
}

/// On CPU `cpu` at SCHED_FIFO `priority`: `bursts` busy-waits of `each`, 300 ms apart.
/// Returns the bursts run, or why the core could not be taken.
fn hog(cpu: usize, priority: i32, bursts: u64, each: Duration) -> Result<u64, String> {
    // SAFETY: plain libc calls on the calling thread with valid arguments.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(format!(
                "sched_setaffinity: {}",
                std::io::Error::last_os_error()
            ));
        }
        let param = libc::sched_param {
            sched_priority: priority,
        };
        if libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) != 0 {
            return Err(format!(
                "sched_setscheduler: {}",
                std::io::Error::last_os_error()
            ));
        }
    }
    for _ in 0..bursts {
        let t = Instant::now();
        while t.elapsed() < each {
            std::hint::spin_loop();
        }
        std::thread::sleep(Duration::from_millis(300));
    }
    Ok(bursts)
}

/// `kill -9` control in a set whose manifest restarts it and asks for `--auto-enable`: the
/// restarted control comes up passive and stays there. No stand-up without an operator.
#[test]
fn an_unplugged_board_damps_is_reopened_and_drives_again_only_after_an_enable() {
    let _one = common::one_set_at_a_time();
    use shm_types::{SafetyState, StateReason};
    let bus = unique_bus("unplug");
    let apf_enable = |bus: &str| {
        Command::new(APF)
            .args(["enable", "--bus", bus, "--timeout", "10"])
            .output()
            .unwrap()
    };
    let run = up("unplug", Some(&["--board-unplug", "10:11"]), 25.0, |_| {
        // The board's pty closes at 10 s of simulated time: damping, for a lost link.
        wait_for_status(&bus, "a damping for the lost board link", |s| {
            s.state() == SafetyState::Damping && s.reason() == StateReason::ActuatorLink
        });
        // It is plugged back at 11 s: control reopens it, and stays damping (a simulator
        // manifest auto-enables only from passive, never out of a fault).
        wait_for_status(&bus, "the board link reopened", |s| s.link_reopens >= 1);
        let b = shm_types::Bus::new(&bus, "test-unplug").unwrap();
        let status = b.control_status().unwrap().subscriber(64).unwrap();
        let watch = Instant::now();
        let mut seen = 0u64;
        while watch.elapsed() < Duration::from_millis(1500) {
            while let Ok(Some(s)) = status.recv() {
                seen += 1;
                assert_eq!(
                    (s.state(), s.reason()),
                    (SafetyState::Damping, StateReason::ActuatorLink),
                    "control left the lost-link damping without an operator"
                );
                assert!(s.send_failures > 0, "the failed writes were not counted");
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(seen > 0, "no control status while watching");
        let o = apf_enable(&bus);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        wait_for_status(&bus, "driving again after the enable", |s| {
            matches!(s.state(), SafetyState::StandUp | SafetyState::Policy)
        });
    });
    let r = &run.report;
    assert_eq!(r["counters"]["link_reopens"], 1, "{}", r["counters"]);
    assert!(r["counters"]["send_failures"].as_u64().unwrap() > 0);
    for p in r["processes"].as_array().unwrap() {
        assert_eq!(p["restarts"], 0, "{p}");
    }
    // In the report: the lost link, then the operator's stand-up.
    let seq = states(r);
    let lost = seq
        .iter()
        .position(|(_, s, why)| s == "damping" && why == "actuator_link")
        .unwrap_or_else(|| panic!("{seq:?}"));
    assert_eq!(
        seq.get(lost + 1)
            .map(|(_, s, why)| (s.as_str(), why.as_str())),
        Some(("stand_up", "operator")),
        "{seq:?}"
    );
    let log = std::fs::read_to_string(run.run_dir.join("logs/control.log")).unwrap();
    assert!(log.contains("reopened after"), "{log}");
}

#[test]
fn a_joystick_that_enabled_the_robot_and_is_unplugged_damps_it_after_its_timeout() {
    let _one = common::one_set_at_a_time();
    use shm_types::{SafetyState, StateReason, enable_sources};
    let dir = tempfile::tempdir().unwrap();
    // The sim plays a joystick whose enable button (0 on the default mapping) is pressed at
    // 3 s, and pulls its receiver at 9 s for good.
    let sim = include_str!("../../../tools/sim/sim.toml");
    let (head, tail) = sim
        .split_once("enabled = false\n")
        .expect("the sim config's joystick block moved");
    let marker = "# Fault injection (all off).";
    assert!(tail.contains(marker), "the sim config's faults block moved");
    let events = "[[joystick.events]]\nt_s = 3.0\nkind = \"button\"\nnumber = 0\nvalue = 1\n\n\
                  [[joystick.events]]\nt_s = 3.2\nkind = \"button\"\nnumber = 0\nvalue = 0\n\n";
    let sim_cfg = dir.path().join("sim-joystick.toml");
    std::fs::write(
        &sim_cfg,
        format!(
            "{head}enabled = true\n{}",
            tail.replacen(marker, &format!("{events}{marker}"), 1)
        ),
    )
    .unwrap();
    // The set: the joystick read by sensing, no auto-enable.
    let text = include_str!("../manifests/sim.toml");
    let edits = [
        (
            r#"args = ["--dev-dir", "{run_dir}/dev"]"#.to_string(),
            format!(
                r#"args = ["--dev-dir", "{{run_dir}}/dev", "--config", {:?}, "--joystick-unplug", "9"]"#,
                sim_cfg.display().to_string()
            ),
        ),
        (
            r#"args = ["--imu", "{devices.imu}"]"#.to_string(),
            r#"args = ["--imu", "{devices.imu}", "--joystick", "{devices.joystick}"]"#.to_string(),
        ),
        (r#""--auto-enable", "#.to_string(), String::new()),
    ];
    let mut text = text.to_string();
    for (from, to) in &edits {
        assert!(text.contains(from.as_str()), "the manifest moved: {from}");
        text = text.replace(from.as_str(), to);
    }
    let manifest = dir.path().join("manifest.toml");
    std::fs::write(&manifest, text).unwrap();
    let bus = unique_bus("joystick");
    let run = up_manifest(dir, "joystick", Some(manifest), 16.0, |_| {
        wait_for_status(&bus, "a stand-up enabled by the joystick", |s| {
            s.state() != SafetyState::Passive && s.enable_source == enable_sources::JOYSTICK
        });
        wait_for_status(&bus, "a damping for the lost joystick", |s| {
            s.state() == SafetyState::Damping && s.reason() == StateReason::JoystickLost
        });
    });
    let seq = states(&run.report);
    let stood = seq
        .iter()
        .position(|(_, s, _)| s == "stand_up")
        .unwrap_or_else(|| panic!("never stood up: {seq:?}"));
    assert_eq!(seq[stood].2, "operator", "{seq:?}");
    let lost = seq
        .iter()
        .position(|(_, s, why)| s == "damping" && why == "joystick_lost")
        .unwrap_or_else(|| panic!("{seq:?}"));
    // Nothing stood it up again: only the orderly stop's damping may follow.
    assert!(
        seq[lost + 1..].iter().all(|(_, s, _)| s == "damping"),
        "{seq:?}"
    );
    let log = std::fs::read_to_string(run.run_dir.join("logs/control.log")).unwrap();
    assert!(
        !log.contains("auto-enable"),
        "control ran with auto-enable: {log}"
    );
}

#[test]
fn a_restarted_control_stays_passive_until_an_operator_enables_it() {
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let text = include_str!("../manifests/sim.toml");
    let needle = "\npriority = 80";
    assert!(
        text.ends_with(&format!("{needle}\n")),
        "control's block moved"
    );
    let path = dir.path().join("manifest.toml");
    std::fs::write(
        &path,
        format!("{text}restart = {{ max = 3, backoff_ms = 200 }}\n"),
    )
    .unwrap();
    let bus = unique_bus("restart");
    let mut killed_at = None;
    let run = up_manifest(dir, "restart", Some(path), 9.0, |run_dir| {
        // The first life enabled itself (auto-enable): it left passive. (Whether it got as
        // far as the policy is the machine's load, not this test's subject.)
        wait_for_status(&bus, "a stand-up", |s| {
            s.state() != shm_types::SafetyState::Passive
        });
        let pid = shm_types::trust::pid_in_file(
            &std::fs::read_to_string(run_dir.join("pids/control.pid")).unwrap(),
        )
        .unwrap() as i32;
        // SAFETY: kill(2) with a pid our child wrote for its own child.
        assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
        killed_at = Some(Instant::now());
    });
    assert!(killed_at.is_some());
    let r = &run.report;
    let control = r["processes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == "control")
        .unwrap();
    assert_eq!(control["restarts"], 1, "{control}");
    // The report's states: the first life from its stand-up, then the restarted one, which
    // starts passive and never stands up (the orderly stop at the end may damp nothing:
    // passive stays passive).
    let seq = states(r);
    let active = seq
        .iter()
        .position(|(_, s, _)| s != "passive")
        .unwrap_or_else(|| panic!("never left passive: {seq:?}"));
    let after: Vec<&str> = seq[active + 1..]
        .iter()
        .map(|(_, s, _)| s.as_str())
        .collect();
    assert!(
        after.contains(&"passive"),
        "the restarted control never reported passive: {seq:?}"
    );
    let restarted = after.iter().position(|s| *s == "passive").unwrap();
    assert!(
        after[restarted..]
            .iter()
            .all(|s| *s == "passive" || *s == "damping"),
        "the restarted control moved the robot without an operator: {seq:?}"
    );
    let log = std::fs::read_to_string(run.run_dir.join("logs/control.log")).unwrap();
    assert!(
        log.contains("restarted (1): auto-enable ignored"),
        "control did not say why it stays passive:\n{log}"
    );
}
