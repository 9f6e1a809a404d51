//! The supervisor of `apf up` against deliberately broken children: small `sh` scripts in a
//! manifest of their own, run by the real `apf up` binary. One never gets ready, one ignores
//! SIGTERM, one crashes after a delay.
//!
//! Every child writes its pid to a file of the test's, so the test can check with `/proc`
//! that nothing is left running, whatever the supervisor says.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn write_manifest(dir: &Path, text: &str) -> PathBuf {
    let path = dir.join("manifest.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// Runs `apf up` with a watchdog (a hung supervisor is a failure, not a wait).
fn up(dir: &Path, manifest: &Path, tag: &str, extra: &[&str]) -> Output {
    let mut child = Command::new(APF)
        .arg("up")
        .arg(manifest)
        .arg("--run-dir")
        .arg(dir.join("run"))
        .args(["--bus", &format!("apf-sup-{tag}-{}", std::process::id())])
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("apf up did not finish");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "status {}\nstdout:\n{}\nstderr:\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// Runs `apf down` for a bus when a test ends, passed or not, so no set outlives it.
struct DownOnDrop(String);

impl Drop for DownOnDrop {
    fn drop(&mut self) {
        if shm_types::place::runtime_dir()
            .join("runs")
            .join(format!("{}.json", self.0))
            .exists()
        {
            let _ = Command::new(APF).args(["down", "--bus", &self.0]).output();
        }
    }
}

fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| {
            let state = s[s.rfind(')').unwrap() + 1..].split_whitespace().next();
            !matches!(state, Some("Z") | Some("X"))
        })
        .unwrap_or(false)
}

/// Every pid the scripts recorded (one line each) in `file`.
fn pids_in(file: &Path) -> Vec<u32> {
    std::fs::read_to_string(file)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| l.trim().parse().ok())
        .collect()
}

#[test]
fn a_child_that_never_gets_ready_fails_the_start_naming_it_and_its_log() {
    let dir = tempfile::tempdir().unwrap();
    let pids = dir.path().join("pids.txt");
    let m = write_manifest(
        dir.path(),
        &format!(
            r#"
[run]
ready_timeout_s = 1.0
stop_timeout_s = 1.0

[[process]]
name = "fine"
command = "sh"
args = ["-c", "echo $$ >> {pids}; echo fine started; exec sleep 60"]

[[process]]
name = "stuck"
command = "sh"
args = ["-c", "echo $$ >> {pids}; echo stuck forever; exec sleep 60"]
ready_file = "{{run_dir}}/stuck.ready"

[[process]]
name = "never-started"
command = "sh"
args = ["-c", "echo $$ >> {pids}; exec sleep 60"]
"#,
            pids = pids.display()
        ),
    );
    let o = up(dir.path(), &m, "hang", &["--duration", "5"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    let log = dir.path().join("run/logs/stuck.log");
    assert!(
        err.contains("process `stuck` did not create")
            && err.contains("stuck.ready")
            && err.contains(&log.display().to_string()),
        "the error names the process, its ready file and its log:\n{err}"
    );
    assert!(
        std::fs::read_to_string(&log)
            .unwrap()
            .contains("stuck forever")
    );
    let started = pids_in(&pids);
    assert_eq!(
        started.len(),
        2,
        "the process after the stuck one never starts"
    );
    for pid in started {
        assert!(!alive(pid), "pid {pid} left running after the failed start");
    }
}

#[test]
fn a_child_that_ignores_sigterm_is_killed_after_the_stop_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let pids = dir.path().join("pids.txt");
    let m = write_manifest(
        dir.path(),
        &format!(
            r#"
[run]
stop_timeout_s = 0.5

[[process]]
name = "polite"
command = "sh"
args = ["-c", "echo $$ >> {pids}; exec sleep 60"]

[[process]]
name = "deaf"
command = "sh"
args = ["-c", "trap '' TERM; echo $$ >> {pids}; echo ignoring TERM; while :; do sleep 0.05; done"]
"#,
            pids = pids.display()
        ),
    );
    let o = up(dir.path(), &m, "deaf", &["--duration", "1"]);
    assert!(matches!(o.status.code(), Some(0) | Some(3)), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("`deaf` ignored SIGTERM for 500ms: killing it"),
        "the escalation is reported:\n{err}"
    );
    assert!(
        !err.contains("`polite` ignored SIGTERM"),
        "the polite one stopped on SIGTERM:\n{err}"
    );
    let started = pids_in(&pids);
    assert_eq!(started.len(), 2);
    for pid in started {
        assert!(!alive(pid), "pid {pid} survived the stop");
    }
}

#[test]
fn a_crashing_child_is_restarted_with_backoff_until_its_budget_is_spent() {
    let dir = tempfile::tempdir().unwrap();
    let pids = dir.path().join("pids.txt");
    let report = dir.path().join("report.json");
    let m = write_manifest(
        dir.path(),
        &format!(
            r#"
[run]
stop_timeout_s = 1.0

[[process]]
name = "steady"
command = "sh"
args = ["-c", "exec sleep 60"]

[[process]]
name = "crashy"
command = "sh"
args = ["-c", "echo $$ >> {pids}; sleep 0.2; echo crashing; exit 7"]
restart = {{ max = 2, backoff_ms = 150 }}
"#,
            pids = pids.display()
        ),
    );
    // 3 lives of 0.2 s plus backoffs of 0.15 s and 0.3 s: about 1.1 s. A watchdog loop below
    // waits for the give-up instead of trusting that sum on a loaded machine.
    let mut child = Command::new(APF)
        .arg("up")
        .arg(&m)
        .arg("--run-dir")
        .arg(dir.path().join("run"))
        .args(["--bus", &format!("apf-sup-crash-{}", std::process::id())])
        .arg("--report")
        .arg(&report)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let log = dir.path().join("run/logs/crashy.log");
    let t = Instant::now();
    loop {
        let lives = std::fs::read_to_string(&log)
            .unwrap_or_default()
            .matches("crashing")
            .count();
        // The third life has crashed, and the supervisor had time to see it.
        if lives >= 3 && pids_in(&pids).iter().all(|&p| !alive(p)) {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "crashy never crashed 3 times"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(800));
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(child.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    )
    .unwrap();
    let t = Instant::now();
    while child.try_wait().unwrap().is_none() {
        assert!(t.elapsed() < Duration::from_secs(60), "apf up did not stop");
        std::thread::sleep(Duration::from_millis(20));
    }
    let o = child.wait_with_output().unwrap();
    assert!(matches!(o.status.code(), Some(0) | Some(3)), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);

    // Exactly three lives: the first start and two restarts, then it gave up.
    assert_eq!(pids_in(&pids).len(), 3, "{err}");
    assert!(err.contains("Restarted { name: \"crashy\""), "{err}");
    assert!(err.contains("GaveUp { name: \"crashy\" }"), "{err}");
    assert!(
        err.contains("exit status: 7"),
        "the exit status is recorded:\n{err}"
    );

    // The backoff doubles: restart n comes at least backoff * 2^(n-1) after exit n.
    let events: Vec<(f64, String)> = err
        .lines()
        .filter_map(|l| {
            let l = l.strip_prefix("apf up:")?.trim_start();
            let (t, rest) = l.split_once("s ")?;
            Some((t.trim().parse().ok()?, rest.to_string()))
        })
        .filter(|(_, e)| e.contains("\"crashy\""))
        .collect();
    let exits: Vec<f64> = events
        .iter()
        .filter(|(_, e)| e.starts_with("Exited"))
        .map(|(t, _)| *t)
        .collect();
    let restarts: Vec<f64> = events
        .iter()
        .filter(|(_, e)| e.starts_with("Restarted"))
        .map(|(t, _)| *t)
        .collect();
    assert_eq!((exits.len(), restarts.len()), (3, 2), "{err}");
    // Event times are printed with 10 ms resolution.
    assert!(restarts[0] - exits[0] >= 0.15 - 0.011, "{events:?}");
    assert!(restarts[1] - exits[1] >= 0.30 - 0.011, "{events:?}");

    // The report counts the restarts per process.
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let procs = r["processes"].as_array().unwrap();
    let restarts_of = |n: &str| {
        procs
            .iter()
            .find(|p| p["name"] == n)
            .unwrap_or_else(|| panic!("{n} not in {procs:?}"))["restarts"]
            .as_u64()
            .unwrap()
    };
    assert_eq!(restarts_of("crashy"), 2);
    assert_eq!(restarts_of("steady"), 0);
}

#[test]
fn a_busy_bus_is_refused_and_apf_down_stops_what_a_killed_apf_up_left() {
    let dir = tempfile::tempdir().unwrap();
    let pids = dir.path().join("pids.txt");
    let m = write_manifest(
        dir.path(),
        &format!(
            r#"
[[process]]
name = "first"
command = "sh"
args = ["-c", "echo $$ >> {pids}; exec sleep 60"]

[[process]]
name = "deaf"
command = "sh"
args = ["-c", "trap '' TERM; echo $$ >> {pids}; while :; do sleep 0.05; done"]
"#,
            pids = pids.display()
        ),
    );
    let bus = format!("apf-sup-orphan-{}", std::process::id());
    let _cleanup = DownOnDrop(bus.clone());
    let mut first = Command::new(APF)
        .arg("up")
        .arg(&m)
        .arg("--run-dir")
        .arg(dir.path().join("run"))
        .args(["--bus", &bus])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let processes = dir.path().join("run/processes.json");
    let t = Instant::now();
    while !(processes.exists() && pids_in(&pids).len() == 2) {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the set never started"
        );
        std::thread::sleep(Duration::from_millis(20));
    }

    // A second set on the same bus is refused, naming the first.
    let o = Command::new(APF)
        .arg("up")
        .arg(&m)
        .arg("--run-dir")
        .arg(dir.path().join("second"))
        .args(["--bus", &bus, "--duration", "1"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!(
            "bus '{bus}' is in use by another set (apf up pid {}",
            first.id()
        )),
        "{err}"
    );

    // apf up dies without stopping anything. Its children get SIGTERM from the kernel
    // (PR_SET_PDEATHSIG): the polite one ends, the deaf one runs on, orphaned.
    first.kill().unwrap();
    first.wait().unwrap();
    let children = pids_in(&pids);
    let pid_of = |name: &str| -> u32 {
        std::fs::read_to_string(dir.path().join(format!("run/pids/{name}.pid")))
            .unwrap()
            .split_whitespace()
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    let (polite, deaf) = (pid_of("first"), pid_of("deaf"));
    let t = Instant::now();
    while alive(polite) {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "the polite child never got SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        alive(deaf),
        "the deaf child runs on after its supervisor died"
    );

    // apf down stops what is left (the deaf one, with SIGKILL) and removes the stale entry.
    let o = Command::new(APF)
        .args(["down", "--bus", &bus])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stderr)
            .contains("had died; stopped what it left running: [deaf]"),
        "{}",
        text(&o)
    );
    for pid in children {
        assert!(!alive(pid), "pid {pid} survived apf down");
    }
    assert!(
        !shm_types::place::runtime_dir()
            .join("runs")
            .join(format!("{bus}.json"))
            .exists()
    );
}
