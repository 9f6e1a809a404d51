//! `apf monitor`, `apf status` and `apf down` against a real running set: `apf up` (the
//! built-in sim manifest) on a private bus, watched from other processes the way a user
//! watches it from another shell. The monitor's terminal UI runs inside a real tmux terminal
//! and its screen is captured with `tmux capture-pane`.
//!
//! One set serves every check (starting one costs seconds on two cores).

use serde_json::Value;
use std::process::{Child, Command, Output};
use std::time::{Duration, Instant};

const APF: &str = env!("CARGO_BIN_EXE_apf");

/// Kills `apf up` (and so its children, via its stop path) if a check panics.
struct UpGuard(Child);

impl Drop for UpGuard {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(self.0.id() as i32),
                nix::sys::signal::Signal::SIGTERM,
            );
            let t = Instant::now();
            while t.elapsed() < Duration::from_secs(30) {
                if let Ok(Some(_)) = self.0.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

fn apf(args: &[&str]) -> Output {
    Command::new(APF).args(args).output().expect("apf runs")
}

fn text(o: &Output) -> String {
    format!(
        "status {}\nstdout:\n{}\nstderr:\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// Waits (watchdog, not a timing assertion) until `f` holds.
fn wait_for(what: &str, limit: Duration, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < limit, "gave up waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn snapshot(bus: &str) -> Value {
    let o = apf(&["monitor", "--bus", bus, "--once", "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", text(&o)))
}

/// Names of this bus's iceoryx2 services that exist now, asked of iceoryx2 itself.
fn services_of(bus: &str) -> Vec<String> {
    use iceoryx2::prelude::*;
    set_log_level_from_env_or(LogLevel::Error);
    let mut out = Vec::new();
    let config = shm_types::BusPlace::of(bus).unwrap().config().unwrap();
    ipc::Service::list(&config, |s| {
        let n = s.static_details.name().as_str();
        if n.starts_with(&format!("{bus}/")) {
            out.push(n.to_string());
        }
        CallbackProgression::Continue
    })
    .unwrap();
    out
}

fn check_tui_in_tmux(bus: &str, procs: &[&str]) {
    if Command::new("tmux").arg("-V").output().is_err() {
        eprintln!(
            "SKIP the tmux screen check: tmux is not installed (tools/scripts/setup.sh installs it)"
        );
        return;
    }
    let session = format!("apf-monitor-test-{}", std::process::id());
    let socket = format!("apf-test-{}", std::process::id());
    // A private tmux server (-L), so the test never touches a user's sessions.
    let tmux = |args: &[&str]| {
        Command::new("tmux")
            .arg("-L")
            .arg(&socket)
            .args(args)
            .output()
            .unwrap()
    };
    let o = tmux(&[
        "new-session",
        "-d",
        "-s",
        &session,
        "-x",
        "110",
        "-y",
        "64",
        &format!("{APF} monitor --bus {bus}; sleep 30"),
    ]);
    assert!(o.status.success(), "tmux: {}", text(&o));
    let capture = || {
        let o = tmux(&["capture-pane", "-p", "-t", &session]);
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let mut screen = String::new();
    let t = Instant::now();
    // The screen is complete once the processes table shows a CPU figure for every process.
    while t.elapsed() < Duration::from_secs(30) {
        screen = capture();
        if screen.contains("state policy")
            && screen.contains("action_delay")
            && screen.contains("host: steal")
            && procs.iter().all(|p| screen.contains(&format!("│{p} ")))
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let quit_and_kill = || {
        let _ = tmux(&["send-keys", "-t", &session, "q"]);
        std::thread::sleep(Duration::from_millis(300));
        let after = capture();
        let _ = tmux(&["kill-server"]);
        after
    };
    for stage in ["action_delay", "inference", "control_jitter"] {
        if !screen.contains(stage) {
            quit_and_kill();
            panic!("the monitor screen lacks stage {stage}:\n{screen}");
        }
    }
    for want in [
        "state policy",
        "budgets",
        "PASS",
        "missed",
        "crc",
        "processes",
    ] {
        if !screen.contains(want) {
            quit_and_kill();
            panic!("the monitor screen lacks `{want}`:\n{screen}");
        }
    }
    for p in procs {
        if !screen.contains(&format!("│{p} ")) {
            quit_and_kill();
            panic!("the monitor screen lacks the process row {p}:\n{screen}");
        }
    }
    eprintln!("monitor screen:\n{screen}");
    // q quits: the monitor leaves the alternate screen and the shell's `sleep` remains.
    let after = quit_and_kill();
    assert!(
        !after.contains("q quits"),
        "the monitor did not quit on q:\n{after}"
    );
}

#[test]
fn monitor_status_and_down_against_a_running_set() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let bus = format!("apf-mon-{}", std::process::id());
    let child = Command::new(APF)
        .arg("up")
        .arg("--run-dir")
        .arg(&run_dir)
        .args(["--bus", &bus])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut up = UpGuard(child);
    let procs = ["logger", "sim", "sensing", "inference", "control"];

    // The registry entry names the run; run.json and the manifest copy are in the run folder.
    let reg = shm_types::place::runtime_dir()
        .join("runs")
        .join(format!("{bus}.json"));
    wait_for("the registry entry", Duration::from_secs(60), || {
        reg.exists()
    });
    let info: Value = serde_json::from_str(&std::fs::read_to_string(&reg).unwrap()).unwrap();
    assert_eq!(info["bus"], bus);
    assert_eq!(info["pid"].as_u64(), Some(up.0.id() as u64));
    assert!(run_dir.join("manifest.toml").exists());
    assert!(run_dir.join("run.json").exists());

    // --once --json, until control drives with the policy and the snapshot has seen every
    // stage's latency report twice (a rate needs two; the first second of the policy state
    // may hold only one).
    let mut snap = Value::Null;
    wait_for(
        "the policy state and every stage's rate in the snapshot",
        Duration::from_secs(90),
        || {
            snap = snapshot(&bus);
            snap["safety"]["state"] == "policy"
                && ["inference", "action_delay", "control_jitter"]
                    .iter()
                    .all(|st| snap["stages"][st]["rate_hz"].as_f64().unwrap_or(0.0) > 0.0)
        },
    );
    for stage in ["inference", "action_delay", "control_jitter"] {
        let s = &snap["stages"][stage];
        assert!(s["count"].as_u64().unwrap() > 0, "{stage}: {snap:#}");
        assert!(s["rate_hz"].as_f64().unwrap() > 0.0, "{stage}: {snap:#}");
        assert!(s["max_ns"].as_u64().unwrap() >= s["p50_ns"].as_u64().unwrap());
    }
    let budgets = snap["budgets"].as_array().unwrap();
    assert_eq!(budgets.len(), 3, "the manifest's three budgets: {snap:#}");
    assert!(budgets.iter().all(|b| b["samples"].as_u64().unwrap() > 0));
    // The measured delay beside the range the built-in policy was trained with ([0, 20] ms).
    let t = &snap["trained_delay"];
    assert_eq!(t["trained_ms"], serde_json::json!([0.0, 20.0]), "{snap:#}");
    assert!(t["max_ms"].as_f64().unwrap() > 0.0, "{snap:#}");
    assert!(t["inside"].is_boolean(), "{snap:#}");
    assert!(snap["counters"]["control_ticks"].as_u64().unwrap() > 0);
    // Missed ticks by cause, and how contended the machine is, beside the figures.
    for k in ["missed_ticks", "overrun_ticks", "late_wakeup_ticks"] {
        assert!(snap["counters"][k].is_u64(), "{k}: {snap:#}");
    }
    let h = &snap["contention"];
    assert!(
        h["steal_pct"].as_f64().is_some_and(|v| v >= 0.0)
            && h["outside_cpu_pct"].as_f64().is_some_and(|v| v >= 0.0)
            && h["contended"].is_boolean(),
        "no contention figures in the snapshot: {snap:#}"
    );
    let rows = snap["processes"].as_array().unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(names, procs);
    for r in rows {
        assert_eq!(r["alive"], true, "{r}");
        assert!(r["rss_bytes"].as_u64().unwrap() > 0, "{r}");
        assert!(r["cpu_percent"].as_f64().unwrap() >= 0.0, "{r}");
    }
    // Every process of the set does work at 50-500 Hz: over the sampling interval the set as
    // a whole used CPU.
    let total_cpu: f64 = rows
        .iter()
        .map(|r| r["cpu_percent"].as_f64().unwrap())
        .sum();
    assert!(total_cpu > 0.0, "{snap:#}");

    // The terminal UI in a real terminal.
    check_tui_in_tmux(&bus, &procs);

    // apf status: one line per process.
    let o = apf(&["status", "--bus", &bus]);
    assert!(o.status.success(), "{}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("safety policy"), "{out}");
    for p in procs {
        let line = out
            .lines()
            .find(|l| l.starts_with(&format!("{p} ")))
            .unwrap_or_else(|| panic!("no status line for {p}:\n{out}"));
        assert!(line.contains(" yes "), "{line}");
        assert!(line.contains("MiB"), "{line}");
    }
    assert!(
        !services_of(&bus).is_empty(),
        "the running set has services"
    );

    // apf down: orderly stop (control to damping first), nothing of the bus left.
    let o = apf(&["down", "--bus", &bus]);
    assert!(o.status.success(), "{}", text(&o));
    let status = up.0.wait().unwrap();
    assert!(
        matches!(status.code(), Some(0) | Some(3)),
        "apf up ended with {status}"
    );
    let mut table = String::new();
    use std::io::Read;
    up.0.stdout
        .take()
        .unwrap()
        .read_to_string(&mut table)
        .unwrap();
    assert!(
        table.contains("damping (shutdown)"),
        "control went to damping on the way down:\n{table}"
    );
    assert!(!reg.exists(), "the registry entry is removed");
    let left = services_of(&bus);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
    let o = apf(&["status", "--bus", &bus]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("no set is running on bus"),
        "{}",
        text(&o)
    );
}
