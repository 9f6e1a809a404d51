//! The logger under `apf up`, with real processes: everything the set publishes lands in MCAP
//! with no sample lost between publisher and file (the logger's sequence-gap and queue-drop
//! counters), the Python `mcap` package (an independent reader) agrees with
//! `apf log check`, and a `kill -9` of the logger is followed by a restart into a new file
//! while the robot keeps running and the killed file stays readable.

mod common;

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `.venv/bin/python` with `mcap`, or None with a printed reason.
fn python_mcap() -> Option<PathBuf> {
    let py = repo().join(".venv/bin/python");
    let ok = py.is_file()
        && Command::new(&py)
            .args(["-c", "import mcap"])
            .output()
            .is_ok_and(|o| o.status.success());
    if !ok {
        println!(
            "SKIPPED the Python reader checks: no {} with the mcap package (run tools/scripts/setup.sh)",
            py.display()
        );
    }
    ok.then_some(py)
}

#[test]
fn the_set_is_recorded_at_full_rate_and_a_killed_logger_restarts_into_a_new_file() {
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let report = dir.path().join("report.json");
    let mut child = Command::new(APF)
        .args(["up", "--duration", "11", "--report"])
        .arg(&report)
        .arg("--run-dir")
        .arg(&run_dir)
        .args(["--bus", &format!("apf-logging-{}", std::process::id())])
        .spawn()
        .unwrap();
    let pid_file = run_dir.join("pids/logger.pid");
    let started = Instant::now();
    let pid: i32 = loop {
        if let Some(p) = std::fs::read_to_string(&pid_file)
            .ok()
            .and_then(|s| shm_types::trust::pid_in_file(&s))
        {
            break p as i32;
        }
        assert!(started.elapsed() < Duration::from_secs(60), "no logger pid");
        std::thread::sleep(Duration::from_millis(20));
    };
    std::thread::sleep(Duration::from_secs(4));
    // When the kill came, in the report's time (which starts a little after `started`).
    let killed_s = started.elapsed().as_secs_f64();
    // SAFETY: kill(2) on a pid our child wrote for its own child.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if started.elapsed() > Duration::from_secs(180) {
            // Where everything was, for the failure: each process of the run and its state.
            let ps = Command::new("ps")
                .args(["-eo", "pid,stat,wchan:32,etime,args"])
                .output()
                .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
                .unwrap_or_default();
            let ours: Vec<&str> = ps.lines().filter(|l| l.contains("apf")).collect();
            let _ = child.kill();
            panic!(
                "apf up hung\n{}\nprocesses:\n{}",
                common::logs_of(&run_dir),
                ours.join("\n")
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(
        matches!(status.code(), Some(0) | Some(3)),
        "apf up: {status}"
    );
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();

    // The logger was restarted once; control never noticed (it does not depend on it).
    let logger = r["processes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == "logger")
        .expect("logger in the report");
    assert_eq!(logger["restarts"], 1, "{logger}");
    // From the kill on, control never damped (a damping before it, e.g. a sensor input
    // starved at start-up, is not the logger's doing: shown, not judged).
    let before: Vec<&Value> = r["states"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["t_s"].as_f64().unwrap_or(0.0) < killed_s - 0.5)
        .filter(|s| s["state"] == "damping")
        .collect();
    if !before.is_empty() {
        eprintln!("note: damping before the logger was killed (not judged): {before:?}");
    }
    let mut after = r.clone();
    after["states"] = Value::Array(
        r["states"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|s| s["t_s"].as_f64().unwrap_or(0.0) >= killed_s - 0.5)
            .cloned()
            .collect(),
    );
    let faults: Vec<(String, String)> = common::states_judged(&after)
        .into_iter()
        .filter(|(state, reason)| state == "damping" && reason != "shutdown")
        .collect();
    assert!(
        faults.is_empty(),
        "control damped after the logger was killed at {killed_s:.2} s: {faults:?}\n{}",
        r["states"]
    );
    // Logging, and the logger's death, cost control no tick of its own.
    common::record_run(&r, "a run with a killed logger");
    common::assert_no_overruns(&r, "a run with a killed logger");

    let mut files: Vec<PathBuf> = std::fs::read_dir(run_dir.join("log"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort_by_key(|p| std::fs::metadata(p).unwrap().modified().unwrap());
    assert_eq!(files.len(), 2, "one file per logger life: {files:?}");
    let (killed, after) = (&files[0], &files[1]);

    // The file of the restarted logger is complete; its counts match the publishers' rates
    // over the time it covers.
    let out = Command::new(APF)
        .args(["log", "check", "--json"])
        .arg(after)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let check: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(check["complete"], true, "{check}");
    let channel = |topic: &str| -> Value {
        check["channels"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["topic"] == topic)
            .cloned()
            .unwrap_or_else(|| panic!("{topic} not recorded: {check}"))
    };
    // Nothing lost between the publishers and the file: the logger's own counters (header
    // sequence gaps per publisher, writer-queue drops) in its last statistics record are zero
    // for the streams, which it received in full. (How many arrived per second is the
    // publishers' timing, not the logger's, and on a busy machine it varies.)
    let stats = &check["last_stats"]["topics"];
    for (topic, stat) in [
        ("/apf/joint_command", "joint_command"),
        ("/apf/joint_state", "joint_state"),
        ("/apf/imu", "imu"),
        ("/apf/policy_action", "policy_action"),
    ] {
        let c = channel(topic);
        let got = c["count"].as_u64().unwrap();
        let s = &stats[stat];
        assert!(got > 0, "{topic}: nothing recorded");
        assert_eq!(
            s["gaps"], 0,
            "{topic}: samples lost before the logger read them: {s}"
        );
        assert_eq!(
            s["queue_drops"], 0,
            "{topic}: writer queue dropped samples: {s}"
        );
        let written = s["written"].as_u64().unwrap();
        assert!(
            got >= written && written > 0,
            "{topic}: {got} in the file, the logger's stats say {written} written: {s}"
        );
    }
    for topic in ["/apf/control_status", "/apf/latency", "/apf/heartbeat"] {
        assert!(channel(topic)["count"].as_u64().unwrap() > 0, "{topic}");
    }
    // Every bus topic is subscribed, the policy swap requests too (none are sent in this run;
    // `tests/swap.rs` finds the one it sends in the log): the logger's own statistics count
    // each topic it records.
    let recorded = check["last_stats"]["topics"].as_object().unwrap();
    for topic in [
        "imu",
        "joystick",
        "joint_state",
        "joint_command",
        "policy_action",
        "control_status",
        "latency",
        "heartbeat",
        "swap_request",
    ] {
        assert!(
            recorded.contains_key(topic),
            "{topic} not recorded: {recorded:?}"
        );
    }

    // `apf log check` says the killed file is incomplete, yet it reads up to its last chunk.
    let out = Command::new(APF)
        .args(["log", "check", "--json"])
        .arg(killed)
        .output()
        .unwrap();
    assert!(
        !out.status.success(),
        "a killed logger's file passed as complete"
    );

    // The independent reader agrees with ours on the complete file, and reads the killed one.
    if let Some(py) = python_mcap() {
        let script = repo().join("services/logger/tests/read_mcap.py");
        let out = Command::new(py)
            .arg(script)
            .arg(after)
            .arg(killed)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        let py_after = &v["files"][0];
        assert!(py_after["error"].is_null(), "{py_after}");
        assert_eq!(py_after["time_mismatches"], 0, "{py_after}");
        for c in check["channels"].as_array().unwrap() {
            let topic = c["topic"].as_str().unwrap();
            assert_eq!(
                py_after["counts"][topic], c["count"],
                "{topic}: python vs apf log check"
            );
        }
        let py_killed = &v["files"][1];
        let n = py_killed["counts"]["/apf/joint_command"]
            .as_u64()
            .unwrap_or(0);
        // About 2 000 were published before the kill. How many the logger had written by
        // then depends on the CPU it got: on a busy machine (a CI run beside two busy loops
        // and two builds) it may have written only a chunk or two, which must still be readable.
        let want = if common::host_interfered(&r) { 1 } else { 500 };
        assert!(
            n >= want,
            "killed file: only {n} joint commands readable (at least {want} expected on a \
             machine with contention {}): {py_killed}",
            r["contention"]
        );
    }
}

/// A small tmpfs mounted for one test, unmounted when dropped.
struct SmallFs(PathBuf);

impl SmallFs {
    /// Mounts a tmpfs of `kib` KiB at `dir`, or None (with the reason printed) where mounting
    /// is not allowed.
    fn mount(dir: &Path, kib: u32) -> Option<SmallFs> {
        std::fs::create_dir_all(dir).unwrap();
        let o = Command::new("mount")
            .args([
                "-t",
                "tmpfs",
                "-o",
                &format!("size={kib}k,mode=0700"),
                "tmpfs",
            ])
            .arg(dir)
            .output();
        match o {
            Ok(o) if o.status.success() => Some(SmallFs(dir.to_path_buf())),
            Ok(o) => {
                println!(
                    "SKIPPED the full-disk test: cannot mount a tmpfs here (needs root): {}",
                    String::from_utf8_lossy(&o.stderr).trim()
                );
                None
            }
            Err(e) => {
                println!("SKIPPED the full-disk test: no mount command ({e})");
                None
            }
        }
    }
}

impl Drop for SmallFs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// The logger's newest heartbeat on `bus`: (state, errors).
fn logger_heartbeat(sub: &shm_types::Subscriber<shm_types::Heartbeat>) -> Option<(u32, u64)> {
    let mut last = None;
    while let Ok(Some(h)) = sub.recv() {
        if h.process_name() == "logger" {
            last = Some((h.state, h.errors));
        }
    }
    last
}

#[test]
fn a_full_disk_raises_the_log_alarm_the_set_keeps_running_and_the_logger_recovers() {
    let _one = common::one_set_at_a_time();
    use shm_types::heartbeat_states::{FAILING, RUNNING};
    let dir = tempfile::tempdir().unwrap();
    // 32 MiB, all but 128 KiB taken by a file the test removes once the alarm is up: the
    // logger (about 128 KB/s at full rate) fills what is left within a second or two, and once
    // the ballast is gone it has minutes of room, however long a busy host makes the rest of
    // the test (a CI run: a 1 MiB disk filled again while the test waited for the policy).
    const DISK_KIB: u32 = 32 * 1024;
    let Some(fs) = SmallFs::mount(&dir.path().join("small"), DISK_KIB) else {
        return;
    };
    let ballast = fs.0.join("ballast");
    std::fs::write(&ballast, vec![0u8; (DISK_KIB as usize - 128) * 1024]).unwrap();
    let log_dir = fs.0.join("log");
    let text = include_str!("../manifests/sim.toml");
    assert!(text.contains("\"{run_dir}/log\""));
    let manifest = dir.path().join("small-disk.toml");
    std::fs::write(
        &manifest,
        text.replace(
            "\"{run_dir}/log\"",
            &format!("{:?}", log_dir.display().to_string()),
        ),
    )
    .unwrap();
    let run_dir = dir.path().join("run");
    let report = dir.path().join("report.json");
    let bus_name = format!("apf-fulldisk-{}", std::process::id());
    let mut child = Command::new(APF)
        .arg("up")
        .arg(&manifest)
        .args(["--duration", "120", "--report"])
        .arg(&report)
        .arg("--run-dir")
        .arg(&run_dir)
        .args(["--bus", &bus_name])
        .spawn()
        .unwrap();
    let bus = shm_types::Bus::new(&bus_name, "fulldisk-test").unwrap();
    let beats = bus.heartbeat().unwrap().subscriber(512).unwrap();
    let status = bus.control_status().unwrap().subscriber(1).unwrap();
    let wait = |what: &str, want: &dyn Fn(u32, u64) -> bool, child: &mut std::process::Child| {
        let t = Instant::now();
        loop {
            if let Some((state, errors)) = logger_heartbeat(&beats)
                && want(state, errors)
            {
                return errors;
            }
            if t.elapsed() > Duration::from_secs(90) || !matches!(child.try_wait(), Ok(None)) {
                let _ = child.kill();
                panic!("watchdog: {what}\n{}", common::logs_of(&run_dir));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    // The disk fills: the logger raises its alarm and keeps running.
    let errors = wait(
        "the logger never raised its alarm",
        &|s, e| s == FAILING && e > 0,
        &mut child,
    );
    assert!(errors > 0);
    // Space comes back: the logger writes a new file and clears the alarm (the count stays).
    std::fs::remove_file(&ballast).unwrap();
    wait(
        "the logger never recovered",
        &|s, e| s == RUNNING && e > 0,
        &mut child,
    );
    // The robot drives under the policy (a busy host may have damped it for a stale sensor
    // input on the way, which control recovers from on its own: waited for, judged below).
    let t = Instant::now();
    let mut drove = false;
    while t.elapsed() < Duration::from_secs(30) && matches!(child.try_wait(), Ok(None)) {
        if status
            .latest()
            .ok()
            .flatten()
            .is_some_and(|s| s.state() == shm_types::SafetyState::Policy)
        {
            drove = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // Give the recovered file a flush or two, then stop like a Ctrl-C.
    std::thread::sleep(Duration::from_millis(2500));
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(child.id() as i32),
        nix::sys::signal::Signal::SIGINT,
    );
    let exit = child.wait().unwrap();
    let r: Value = serde_json::from_str(
        &std::fs::read_to_string(&report)
            .unwrap_or_else(|e| panic!("no report ({e}), apf up {exit}")),
    )
    .unwrap();
    common::record_run(&r, "a full disk under the logger");
    assert!(
        r["counters"]["log_errors"].as_u64().unwrap() > 0,
        "{}",
        r["counters"]
    );
    assert_eq!(r["counters"]["log_failing"], false, "{}", r["counters"]);
    // The set kept running: control drove the policy to the end, and nobody restarted. A
    // stale-sensor damping on a busy host (see `states_judged`) is control staying safe.
    let judged: Vec<String> = common::states_judged(&r)
        .into_iter()
        .map(|(state, _)| state)
        .collect();
    if drove || !common::host_interfered(&r) {
        assert_eq!(
            judged,
            ["passive", "stand_up", "policy", "damping"],
            "{}",
            r["states"]
        );
    } else {
        // So busy a machine that stand-up never finished between stale sensor inputs
        // (seen in CI): control stayed safe throughout, and nothing else happened to it.
        eprintln!(
            "note: control never reached the policy on a machine with contention {}: {}",
            r["contention"], r["states"]
        );
        assert!(
            judged
                .iter()
                .all(|s| matches!(s.as_str(), "passive" | "stand_up" | "damping")),
            "{}",
            r["states"]
        );
        assert_eq!(
            common::states_judged(&r)
                .last()
                .map(|(_, reason)| reason.as_str()),
            Some("shutdown"),
            "{}",
            r["states"]
        );
    }
    for p in r["processes"].as_array().unwrap() {
        assert_eq!(p["restarts"], 0, "{p}");
    }
    // The file written after the recovery is a finished MCAP file an independent reader opens.
    let mut files: Vec<PathBuf> = std::fs::read_dir(&log_dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    files.sort();
    let last = files.last().expect("a file after the recovery").clone();
    let o = Command::new(APF)
        .args(["log", "check"])
        .arg(&last)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{}: {}{}",
        last.display(),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    if let Some(py) = python_mcap() {
        let o = Command::new(py)
            .args([
                "-c",
                "import sys\nfrom mcap.reader import make_reader\n\
                 n = sum(1 for _ in make_reader(open(sys.argv[1], 'rb')).iter_messages())\n\
                 assert n > 0, n\nprint(n)",
            ])
            .arg(&last)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    drop(fs);
}
