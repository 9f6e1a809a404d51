//! The real `apf-logger` process recording real full-rate traffic over real shared memory,
//! read back by an independent reader (the Python `mcap` package, `tests/read_mcap.py`) and by
//! `apf log check` / `apf log export`: counts, encodings, stamps, drops; a SIGKILLed logger's
//! file; rotation; the CSV round trip.

#[path = "common/traffic.rs"]
mod traffic;

use logger::topics::{BUS_TOPICS, STATS_TOPIC, channel_topic};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const WATCHDOG: Duration = Duration::from_secs(60);

fn unique_root(tag: &str) -> String {
    format!("apf-test-logger-{tag}-{}", std::process::id())
}

/// The logger process, killed on drop so a failing assertion leaves nothing running.
struct Logger(Option<Child>);

impl Logger {
    fn start(root: &str, args: &[&str]) -> Logger {
        let child = Command::new(env!("CARGO_BIN_EXE_apf-logger"))
            .args(args)
            .env("APF_BUS", root)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("starting apf-logger");
        let l = Logger(Some(child));
        if let Err(e) = traffic::wait_for_logger(root, WATCHDOG) {
            panic!("{e}");
        }
        l
    }

    fn signal(&mut self, sig: i32) {
        let pid = self.0.as_ref().expect("running").id() as i32;
        // SAFETY: kill(2) on our own child's pid; no memory is involved.
        let r = unsafe { libc::kill(pid, sig) };
        assert_eq!(r, 0, "kill({pid}, {sig})");
    }

    /// Waits for exit under the watchdog; returns (success, stderr).
    fn wait(mut self) -> (std::process::ExitStatus, String) {
        let mut child = self.0.take().expect("running");
        let deadline = Instant::now() + WATCHDOG;
        loop {
            if let Some(status) = child.try_wait().unwrap() {
                let out = child.wait_with_output().unwrap();
                return (status, String::from_utf8_lossy(&out.stderr).into_owned());
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                panic!("apf-logger did not exit within {WATCHDOG:?}");
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Logger {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// `.venv/bin/python` with the `mcap` package, or None with a printed reason.
fn python_mcap(test: &str) -> Option<PathBuf> {
    let py = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python");
    let ok = py.is_file()
        && Command::new(&py)
            .args(["-c", "import mcap"])
            .output()
            .is_ok_and(|o| o.status.success());
    if ok {
        Some(py)
    } else {
        println!(
            "SKIPPED the Python reader part of {test}: no {} with the mcap package (run \
             tools/scripts/setup.sh)",
            py.display()
        );
        None
    }
}

fn python_read(py: &Path, files: &[PathBuf]) -> Vec<Value> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/read_mcap.py");
    let out = Command::new(py).arg(script).args(files).output().unwrap();
    assert!(
        out.status.success(),
        "read_mcap.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    v["files"].as_array().unwrap().clone()
}

fn within_1_percent(got: u64, expected: u64) -> bool {
    got.abs_diff(expected) as f64 <= (expected as f64 * 0.01).max(1.0)
}

#[test]
fn full_rate_traffic_is_recorded_completely_and_reads_in_python_check_and_export() {
    let root = unique_root("full");
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("run.mcap");
    let mut logger = Logger::start(&root, &["--out", file.to_str().unwrap()]);
    let published = traffic::publish_full_rate(&root, Duration::from_secs(2));
    // Let the last samples reach the recorder before the stop.
    std::thread::sleep(Duration::from_millis(50));
    logger.signal(libc::SIGTERM);
    let (status, stderr) = logger.wait();
    assert!(status.success(), "apf-logger: {stderr}");
    assert!(stderr.contains("logger stopped"), "{stderr}");

    // Our own reader.
    let r = logger::check::check(&file).unwrap();
    assert!(r.complete, "{r:?}");
    assert_eq!(r.drops, Some(0), "{:?}", r.last_stats);
    for (i, topic) in BUS_TOPICS.iter().enumerate() {
        let got = r.count(&channel_topic(topic));
        // The logger's own heartbeats are on the heartbeat channel too.
        if *topic == "heartbeat" {
            assert!(got >= published[i], "{topic}: {got} < {}", published[i]);
        } else {
            assert_eq!(got, published[i], "{topic}");
        }
    }
    // Named, so dropping a topic from `BUS_TOPICS` cannot pass unnoticed: the policy swap
    // requests are recorded like every other topic.
    let swaps = published[traffic::SWAP_REQUEST];
    assert!(swaps > 0);
    assert_eq!(r.count("/apf/swap_request"), swaps);
    assert!(r.count(STATS_TOPIC) >= 1);
    assert_eq!(r.last_stats.as_ref().unwrap()["final"], true);

    // The independent reader.
    if let Some(py) = python_mcap("full_rate_traffic") {
        let f = &python_read(&py, std::slice::from_ref(&file))[0];
        assert!(f["error"].is_null(), "{f}");
        assert_eq!(
            f["time_mismatches"], 0,
            "log time = publish time = header stamp"
        );
        let total: u64 = f["counts"]
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_u64().unwrap())
            .sum();
        assert_eq!(f["summary_messages"].as_u64(), Some(total), "{f}");
        for (i, topic) in BUS_TOPICS.iter().enumerate() {
            let t = channel_topic(topic);
            let got = f["tool_counts"][&t].as_u64().unwrap_or(0);
            assert!(
                within_1_percent(got, published[i]),
                "{t}: python read {got}, {} published",
                published[i]
            );
            assert_eq!(f["schema_encodings"][&t], "jsonschema");
            assert_eq!(f["message_encodings"][&t], "json");
        }
        assert_eq!(f["last_stats"]["drops"], 0);
    }

    // Export: the gap tool's CSV, checked against the generated values.
    let csv = dir.path().join("joints.csv");
    let s = logger::export::export(&file, &[], &csv).unwrap();
    assert!(!s.truncated);
    let mut expected_cols = vec!["t".to_string()];
    for j in robots::agile_pf_joint_names() {
        for c in ["q_des", "q", "dq", "tau"] {
            expected_cols.push(format!("{j}.{c}"));
        }
    }
    assert_eq!(s.columns, expected_cols);
    // Every joint state after the first command is a row.
    assert!(
        s.rows as u64 >= published[2] - 2 && s.rows as u64 <= published[2],
        "{} rows for {} joint states",
        s.rows,
        published[2]
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next().unwrap(), expected_cols.join(","));
    let mut last_t = -1.0;
    for line in lines {
        let v: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
        assert!(v[0] > last_t, "t increases");
        last_t = v[0];
        // Joint 0's q is 0.001·k: recover the tick, then check every column.
        let k = (v[2] / 0.001).round() as u64;
        for j in 0..6 {
            let (qd, q, dq, tau) = (v[1 + 4 * j], v[2 + 4 * j], v[3 + 4 * j], v[4 + 4 * j]);
            assert!((q - f64::from(traffic::q(k, j))).abs() < 1e-6, "q {line}");
            assert!(
                (dq - f64::from(traffic::dq(k, j))).abs() < 1e-6,
                "dq {line}"
            );
            // The command held at the state's sample time is the previous tick's (or, if it
            // was published in the same microsecond, this tick's).
            let held = [k.saturating_sub(1), k]
                .into_iter()
                .find(|kc| (qd - f64::from(traffic::q_des(*kc, j))).abs() < 1e-6)
                .unwrap_or_else(|| panic!("q_des {qd} is no command of tick {k} or before"));
            let expect_tau = f64::from(traffic::KP) * (qd - q)
                + f64::from(traffic::KD) * (0.0 - dq)
                + f64::from(traffic::tau_ff(held, j));
            assert!(
                (tau - expect_tau).abs() < 1e-4,
                "tau {tau} vs {expect_tau}: {line}"
            );
        }
    }
    // Deadlines are absolute, 2 ms apart: the last row is at least 1.99 s after the first.
    assert!(last_t >= 1.9, "the rows span the run: {last_t} s");
}

#[test]
fn a_sigkilled_logger_leaves_a_file_readable_up_to_its_last_complete_chunk() {
    let root = unique_root("kill");
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("killed.mcap");
    let mut logger = Logger::start(
        &root,
        &["--out", file.to_str().unwrap(), "--flush-ms", "200"],
    );
    let published = traffic::publish_full_rate(&root, Duration::from_millis(1500));
    logger.signal(libc::SIGKILL);
    let (status, _) = logger.wait();
    assert!(!status.success());
    // What the killed logger's node left in /dev/shm goes, as `apf down` removes it.
    let place = shm_types::BusPlace::of(&root).unwrap();
    assert_eq!(
        place.remove_dead_nodes().unwrap(),
        1,
        "the killed logger's node is the one dead node of its bus"
    );
    assert!(place.remove_if_unused(), "something of the bus is left");

    let r = logger::check::check(&file).unwrap();
    assert!(!r.complete, "a killed file is reported incomplete");
    assert!(r.truncated.is_some());
    let imu = r.count("/apf/imu");
    // Chunks close every 200 ms: most of the 1.5 s is in complete chunks.
    assert!(
        imu >= published[0] / 2 && imu <= published[0],
        "{imu} of {} IMU samples readable",
        published[0]
    );
    assert!(
        r.count(STATS_TOPIC) >= 1,
        "a stats record per flushed chunk"
    );
    assert_eq!(r.drops, Some(0));
    // `apf log check` says so and fails.
    let e = logger::cli::run(logger::cli::LogCommand::Check {
        file: file.clone(),
        json: false,
    })
    .unwrap_err();
    assert!(e.to_string().contains("incomplete"), "{e}");

    if let Some(py) = python_mcap("a_sigkilled_logger") {
        let f = &python_read(&py, std::slice::from_ref(&file))[0];
        assert!(
            f["summary_messages"].is_null(),
            "no summary in a killed file"
        );
        for (i, topic) in BUS_TOPICS.iter().enumerate() {
            let t = channel_topic(topic);
            let got = f["counts"][&t].as_u64().unwrap_or(0);
            assert_eq!(
                got,
                r.count(&t),
                "{t}: both readers see the same messages: {f}"
            );
            if *topic != "heartbeat" {
                assert!(got > 0 && got <= published[i], "{t}: {got}");
            }
        }
    }

    // Export still works up to the tail.
    let csv = dir.path().join("killed.csv");
    let s = logger::export::export(&file, &["joint_state".into(), "joint_command".into()], &csv)
        .unwrap();
    assert!(s.rows > 0);
}

#[test]
fn files_rotate_by_age_and_every_rotated_file_is_complete_with_nothing_lost() {
    let root = unique_root("rotate");
    let dir = tempfile::tempdir().unwrap();
    let mut logger = Logger::start(
        &root,
        &[
            "--out",
            dir.path().to_str().unwrap(),
            "--rotate-s",
            "0.5",
            "--flush-ms",
            "100",
        ],
    );
    let published = traffic::publish_full_rate(&root, Duration::from_secs(2));
    std::thread::sleep(Duration::from_millis(50));
    logger.signal(libc::SIGTERM);
    let (status, stderr) = logger.wait();
    assert!(status.success(), "{stderr}");

    let mut files: Vec<PathBuf> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    assert!(files.len() >= 3, "rotated every 0.5 s: {files:?}");
    let mut totals = [0u64; BUS_TOPICS.len()];
    for (k, f) in files.iter().enumerate() {
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        assert!(name.ends_with(&format!("-{k:03}.mcap")), "{name}");
        let r = logger::check::check(f).unwrap();
        assert!(r.complete, "{name}: {r:?}");
        for (i, topic) in BUS_TOPICS.iter().enumerate() {
            totals[i] += r.count(&channel_topic(topic));
        }
    }
    for (i, topic) in BUS_TOPICS.iter().enumerate() {
        if *topic != "heartbeat" {
            assert_eq!(totals[i], published[i], "{topic} over all files");
        }
    }
    if let Some(py) = python_mcap("files_rotate") {
        for f in python_read(&py, &files) {
            assert!(f["error"].is_null(), "{f}");
            assert!(f["summary_messages"].as_u64().is_some(), "{f}");
        }
    }
}

#[test]
fn bad_arguments_are_refused_naming_the_flag() {
    let out = Command::new(env!("CARGO_BIN_EXE_apf-logger"))
        .args(["--out", "/tmp/x.mcap", "--rotate-mb", "0"])
        .env("APF_BUS", unique_root("args"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("--rotate-mb"), "{stderr}");
}

/// A run of another robot is labelled with its profile's joint names, not Agile-PF's: the
/// schemas, the channel metadata and the exported CSV columns.
#[test]
fn a_tron1_run_is_labelled_with_the_tron1_profiles_joint_names() {
    let profile = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt/robots/tron1.toml");
    let tron1 = robots::RobotProfile::load(&profile).unwrap().joints;
    let agile_pf = robots::agile_pf_joint_names();
    assert!(tron1.iter().all(|n| !agile_pf.contains(&n.as_str())));
    let root = unique_root("profile");
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("tron1.mcap");
    let mut logger = Logger::start(
        &root,
        &[
            "--out",
            file.to_str().unwrap(),
            "--profile",
            profile.to_str().unwrap(),
        ],
    );
    traffic::publish_full_rate(&root, Duration::from_millis(300));
    std::thread::sleep(Duration::from_millis(50));
    logger.signal(libc::SIGTERM);
    let (status, stderr) = logger.wait();
    assert!(status.success(), "apf-logger: {stderr}");

    // The file as written: every joint channel's metadata and schema name TRON1's joints.
    let buf = std::fs::read(&file).unwrap();
    let summary = mcap::Summary::read(&buf).unwrap().expect("a summary");
    for topic in ["joint_state", "joint_command"] {
        let ch = summary
            .channels
            .values()
            .find(|c| c.topic == channel_topic(topic))
            .unwrap();
        assert_eq!(ch.metadata[logger::JOINT_NAMES_KEY], tron1.join(","));
        let schema: Value = serde_json::from_slice(&ch.schema.as_ref().unwrap().data).unwrap();
        let described = schema["properties"]["joints"]["description"]
            .as_str()
            .unwrap();
        assert_eq!(described, format!("per joint: {}", tron1.join(", ")));
    }
    // The export's columns.
    let (csv, s) = logger::export_csv(&file, &[]).unwrap();
    let mut expected = vec!["t".to_string()];
    for j in &tron1 {
        for c in ["q_des", "q", "dq", "tau"] {
            expected.push(format!("{j}.{c}"));
        }
    }
    assert_eq!(s.columns, expected);
    assert_eq!(csv.lines().next().unwrap(), expected.join(","));
}

#[test]
fn a_profile_that_cannot_be_used_is_refused_naming_the_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("five_joints.toml");
    let agile_pf = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt/robots/agile_pf.toml"),
    )
    .unwrap();
    let joints = agile_pf
        .lines()
        .find(|l| l.starts_with("joints"))
        .expect("agile_pf.toml states its joints");
    std::fs::write(
        &bad,
        agile_pf.replace(joints, r#"joints = ["a", "b", "c", "d", "e"]"#),
    )
    .unwrap();
    for (profile, expect) in [
        (dir.path().join("missing.toml"), "missing.toml"),
        (bad.clone(), "five_joints.toml"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_apf-logger"))
            .args(["--out", dir.path().join("x.mcap").to_str().unwrap()])
            .args(["--profile", profile.to_str().unwrap()])
            .env("APF_BUS", unique_root("badprofile"))
            .output()
            .unwrap();
        assert!(!out.status.success());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            stderr.contains("--profile") && stderr.contains(expect),
            "{stderr}"
        );
        if profile == bad {
            assert!(stderr.contains("robot.joints"), "{stderr}");
        }
    }
    assert!(!dir.path().join("x.mcap").exists());
}
