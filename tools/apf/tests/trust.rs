//! A stray process on a running set's bus, end to end: the real `apf up` runs the built-in
//! simulated set on a private bus; once control drives with the policy, this test process (not
//! one of the set's, so not in its run folder's registry) publishes valid-looking samples into
//! the bus for two seconds: IMU samples of a robot tilted 60° (control's tilt watchdog would
//! damp on them), policy actions, a joystick pressing every button, control statuses claiming
//! `passive`, latency snapshots claiming a 999 s control jitter, and a swap request naming a
//! policy nobody publishes. None may be believed or followed: the
//! robot keeps driving with the policy, the report's states and budgets are control's own,
//! and control counts what it dropped (`foreign_samples`). Before that, another user of the
//! machine (`nobody`) tries the bus and is kept out by the operating system.
//!
//! Every wait is a watchdog (a failure when it expires), never a timing assertion.

mod common;

use serde_json::Value;
use shm_types::*;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const APF: &str = env!("CARGO_BIN_EXE_apf");
const WATCHDOG: Duration = Duration::from_secs(60);
const FAKE_JITTER_NS: u64 = 999_000_000_000;

#[test]
fn samples_from_a_process_outside_the_set_are_dropped_and_counted() {
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let report = dir.path().join("report.json");
    let bus_name = format!("apf-trust-{}", std::process::id());
    let child = Command::new(APF)
        .arg("up")
        .args(["--duration", "120"])
        .arg("--report")
        .arg(&report)
        .arg("--run-dir")
        .arg(&run_dir)
        .args(["--bus", &bus_name])
        .spawn()
        .expect("apf starts");
    // Stopped (SIGINT, then SIGKILL) when the test ends, also when it fails.
    let mut child = StopOnDrop(child);

    // This process reads control's real status through the set's registry, as apf does.
    let bus = Bus::new(&bus_name, "stray-test").unwrap();
    let started = Instant::now();
    while !run_dir.join("pids/control.pid").exists() {
        assert!(
            started.elapsed() < WATCHDOG,
            "watchdog: control never started"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // The set's pids as listed now (not a PeerWatch: that would trust this process too, and
    // it is about to publish a fake status).
    let listed = trust::registered_pids(&run_dir);
    assert!(
        !listed.is_empty(),
        "the run folder lists the set's processes"
    );
    let status = bus
        .control_status()
        .unwrap()
        .subscriber(1)
        .unwrap()
        .trusting(Some(std::sync::Arc::new(Peers::with(&listed))));
    let in_policy = |s: &ControlStatus| s.state() == SafetyState::Policy;
    let mut last = None;
    loop {
        if let Ok(Some(s)) = status.latest() {
            if in_policy(&s) && s.ticks > 0 {
                break;
            }
            last = Some(s);
        }
        assert!(
            started.elapsed() < WATCHDOG,
            "watchdog: never in policy; last {:?}\n{}",
            last.map(|s| (s.state(), s.reason())),
            common::logs_of(&run_dir)
        );
        std::thread::sleep(Duration::from_millis(20));
    }

    // Another user of the machine first: the OS keeps them out.
    if shm_types::place::euid() == 0 {
        another_user_is_kept_out(&bus_name, dir.path());
    } else {
        eprintln!("SKIP the other-user row: becoming another user (nobody) needs root");
    }

    // The stray publisher: plausible headers (it even claims to be control, sensing and
    // inference), current stamps, the current layout.
    let mut imu = bus.imu().unwrap().publisher(PublisherId::SENSING).unwrap();
    let mut joy = bus
        .joystick()
        .unwrap()
        .publisher(PublisherId::SENSING)
        .unwrap();
    let mut act = bus
        .policy_action()
        .unwrap()
        .publisher(PublisherId::INFERENCE)
        .unwrap();
    let mut fake_status = bus
        .control_status()
        .unwrap()
        .publisher(PublisherId::CONTROL)
        .unwrap();
    // A swap request is the user's own command, so it is not filtered by sender; naming a
    // policy nobody publishes, it must be refused and change nothing.
    let mut swap = bus
        .swap_request()
        .unwrap()
        .publisher(PublisherId::TOOL)
        .unwrap();
    let mut fake_latency = bus
        .latency()
        .unwrap()
        .publisher(PublisherId::CONTROL)
        .unwrap();
    let tilt = 60f32.to_radians();
    let tilted = ImuSample {
        quat_wxyz: [(tilt / 2.0).cos(), (tilt / 2.0).sin(), 0.0, 0.0],
        ..Default::default()
    };
    let pressing = JoystickState {
        connected: 1,
        buttons: u32::MAX,
        ..Default::default()
    };
    let action = PolicyAction {
        policy_id: 0x5742_4159,
        flags: action_flags::VALID,
        ..Default::default()
    };
    let passive = ControlStatus {
        state: SafetyState::Passive as u32,
        ..Default::default()
    };
    let jitter = LatencySnapshot {
        stage: fixed_str("control_jitter"),
        count: 1_000,
        p50_ns: FAKE_JITTER_NS,
        p90_ns: FAKE_JITTER_NS,
        p99_ns: FAKE_JITTER_NS,
        p999_ns: FAKE_JITTER_NS,
        max_ns: FAKE_JITTER_NS,
        mean_ns: FAKE_JITTER_NS,
        ..Default::default()
    };
    swap.publish(
        SwapRequest {
            policy_id: 0x0BAD_F00D,
            ..Default::default()
        },
        monotonic_ns(),
    )
    .unwrap();
    let t0 = Instant::now();
    let mut sent = 0u64;
    while t0.elapsed() < Duration::from_secs(2) {
        let now = monotonic_ns();
        imu.publish(tilted, now).unwrap();
        joy.publish(pressing, now).unwrap();
        act.publish(action, now).unwrap();
        fake_status.publish(passive, now).unwrap();
        fake_latency.publish(jitter, now).unwrap();
        sent += 1;
        std::thread::sleep(Duration::from_millis(1));
    }

    // Control still drives with the policy, and has counted what it dropped.
    let mut s = None;
    let t1 = Instant::now();
    while s.is_none() {
        s = status.latest().unwrap();
        assert!(
            t1.elapsed() < WATCHDOG,
            "watchdog: no status after the stray samples"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let s = s.unwrap();
    assert_eq!(
        (s.state(), s.reason()),
        (SafetyState::Policy, StateReason::StandUpDone),
        "the stray samples moved control out of the policy\n{}",
        common::logs_of(&run_dir)
    );
    assert!(
        s.rejected_commands >= 1,
        "the swap request for an unknown policy was not refused: {s:?}"
    );
    assert!(
        s.foreign_samples >= sent,
        "control counted {} foreign samples of the {sent} IMU, {sent} joystick and {sent} \
         action samples sent",
        s.foreign_samples
    );

    // The run ends as ever; its report is control's own.
    let exit = child.stop().expect("apf up stops on SIGINT");
    let text = std::fs::read_to_string(&report)
        .unwrap_or_else(|e| panic!("no report ({e}), apf up {exit}"));
    let r: Value = serde_json::from_str(&text).unwrap();
    common::record_run(&r, "a stray publisher");
    // (A stale-sensor damping on a busy host, which control recovers from, is taken out by
    // `states_judged`; the stray's "policy" states would not be.)
    let states: Vec<String> = common::states_judged(&r)
        .into_iter()
        .map(|(state, _)| state)
        .collect();
    assert_eq!(
        states,
        ["passive", "stand_up", "policy", "damping"],
        "the report's states are control's own: {}",
        r["states"]
    );
    assert!(
        r["counters"]["foreign_samples"].as_u64().unwrap() >= sent,
        "{}",
        r["counters"]
    );
    let jitter = r["budgets"]
        .as_array()
        .unwrap()
        .iter()
        .find(|b| b["name"] == "control_jitter")
        .expect("the control jitter budget is judged");
    assert!(
        jitter["observed_ns"].as_u64().unwrap() < FAKE_JITTER_NS,
        "a stray latency snapshot was believed: {jitter}"
    );
}

/// The uid and gid of `nobody`, the other user of these tests.
const NOBODY: u32 = 65534;

/// `program args` run as `nobody`, with no runtime folder of their own in the environment.
fn as_nobody(program: &Path, args: &[&str], envs: &[(&str, &Path)]) -> std::process::Output {
    use std::os::unix::process::CommandExt;
    let mut c = Command::new(program);
    c.args(args)
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove(shm_types::place::RUNTIME_DIR_ENV)
        .uid(NOBODY)
        .gid(NOBODY);
    for (k, v) in envs {
        c.env(k, v);
    }
    c.output().expect("a command runs as nobody")
}

/// The row "another user tries to open or create the bus": `nobody` can neither list the bus's
/// folder, read or write its shared memory, nor plant a file in it (the OS refuses); `apf`
/// pointed at the set's runtime folder refuses to use a folder that is not theirs; and an
/// `apf estop` on the same bus name in their own runtime folder reaches their own empty bus,
/// not this set. The caller then checks the set drove on unaffected.
fn another_user_is_kept_out(bus_name: &str, scratch: &Path) {
    let place = BusPlace::of(bus_name).unwrap();
    let sh = Path::new("/bin/sh");
    let denied = |o: &std::process::Output, what: &str| {
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("Permission denied"),
            "nobody could {what}: {} {err}",
            o.status
        );
    };
    let root = place.root.display().to_string();
    denied(
        &as_nobody(Path::new("/bin/ls"), &[&root], &[]),
        "list the bus folder",
    );
    denied(
        &as_nobody(sh, &["-c", &format!(": > '{root}/services/planted'")], &[]),
        "plant a file in the bus folder",
    );
    let segments: Vec<PathBuf> = std::fs::read_dir(shm_types::place::SHM_DIR)
        .unwrap()
        .flatten()
        .filter(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with(place.prefix.as_str())
        })
        .map(|e| e.path())
        .collect();
    assert!(
        segments.len() > 5,
        "the set's shared memory is named {}*: {segments:?}",
        place.prefix
    );
    for seg in &segments {
        let seg = seg.display().to_string();
        denied(
            &as_nobody(sh, &["-c", &format!("cat '{seg}' > /dev/null")], &[]),
            &format!("read {seg}"),
        );
        denied(
            &as_nobody(sh, &["-c", &format!(": >> '{seg}'")], &[]),
            &format!("write {seg}"),
        );
    }

    // nobody runs apf (a copy they may execute: the build folder may be private).
    let bin = scratch.join("nobody-bin");
    std::fs::create_dir(&bin).unwrap();
    let apf = bin.join("apf");
    std::fs::copy(APF, &apf).unwrap();
    let own = scratch.join("rt");
    std::fs::create_dir(&own).unwrap();
    for p in [scratch, bin.as_path(), own.as_path()] {
        std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    std::os::unix::fs::chown(&own, Some(NOBODY), Some(NOBODY)).unwrap();
    std::fs::set_permissions(&own, std::fs::Permissions::from_mode(0o700)).unwrap();
    let estop = ["estop", "--bus", bus_name, "--timeout", "1"];
    let o = as_nobody(
        &apf,
        &estop,
        &[(shm_types::place::RUNTIME_DIR_ENV, place.runtime.as_path())],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("belongs to uid 0"),
        "apf as nobody used root's runtime folder: {} {err}",
        o.status
    );
    let o = as_nobody(
        &apf,
        &estop,
        &[(shm_types::place::RUNTIME_DIR_ENV, own.as_path())],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("no control status"),
        "apf estop as nobody on their own bus '{bus_name}': {} {err}",
        o.status
    );
}

/// `apf up`, stopped like a Ctrl-C when dropped.
struct StopOnDrop(std::process::Child);

impl StopOnDrop {
    /// SIGINT, then waits (SIGKILL after the watchdog); the exit status if it stopped itself.
    fn stop(&mut self) -> Option<std::process::ExitStatus> {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(self.0.id() as i32),
            nix::sys::signal::Signal::SIGINT,
        );
        let t = Instant::now();
        while t.elapsed() < WATCHDOG {
            if let Ok(Some(e)) = self.0.try_wait() {
                return Some(e);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
        None
    }
}

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            self.stop();
        }
    }
}
