//! A stray process on a running set's bus, end to end: the real `apf up` runs the built-in
//! simulated set on a private bus; once control drives with the policy, this test process (not
//! one of the set's, so not in its run folder's registry) publishes valid-looking samples into
//! the bus for two seconds: IMU samples of a robot tilted 60° (control's tilt watchdog would
//! damp on them), policy actions, a joystick pressing every button, control statuses claiming
//! `passive`, latency snapshots claiming a 999 s control jitter, and a swap request naming a
//! policy nobody publishes. None may be believed or followed: the
//! robot keeps driving with the policy, the report's states and budgets are control's own,
//! and control counts what it dropped (`foreign_samples`). Then the owner's `apf estop` (over
//! control's operator socket) latches an e-stop, and the stray process publishes an e-stop
//! release, an enable and a swap request back to the start-up policy, one at a time: each is
//! dropped and counted (`rejected_commands`), and the robot stays down; the owner's `apf estop
//! --release` and `apf enable` then stand it up again. Before all that, another user of the
//! machine (`nobody`) tries the bus and the operator socket and is kept out: by the operating
//! system, and, when the folder's permissions are loosened, by control's check of the socket
//! peer's credentials.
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
/// What another account runs: needs nothing from the checkout (see the binary's docs).
const PROBE: &str = env!("CARGO_BIN_EXE_apf-peer-probe");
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
        another_user_is_kept_out(&bus_name, &run_dir, &status);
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
    // A swap request from outside the set: dropped (and it names a policy nobody publishes).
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

    // The topic has two publisher slots; the next stray takes this one's.
    drop(swap);
    stray_commands_are_dropped_and_the_owners_pass(&bus, &bus_name, &status, &run_dir);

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
        [
            "passive", "stand_up", "policy", "damping", "stand_up", "policy", "damping"
        ],
        "the report's states are control's own (the second damping is the owner's e-stop): {}",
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

/// The newest status (watchdog: one must come).
fn newest(status: &Subscriber<ControlStatus>) -> ControlStatus {
    let t = Instant::now();
    loop {
        if let Ok(Some(s)) = status.latest() {
            return s;
        }
        assert!(t.elapsed() < WATCHDOG, "watchdog: no control status");
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Waits for a status that `pred` accepts, published after `after_ns`; the last one seen
/// otherwise, for the failure.
fn wait_status(
    status: &Subscriber<ControlStatus>,
    after_ns: u64,
    what: &str,
    run_dir: &Path,
    pred: impl Fn(&ControlStatus) -> bool,
) -> ControlStatus {
    let t = Instant::now();
    let mut last = None;
    loop {
        if let Ok(Some(s)) = status.latest() {
            if s.header.sample_time_ns > after_ns && pred(&s) {
                return s;
            }
            last = Some(s);
        }
        assert!(
            t.elapsed() < WATCHDOG,
            "watchdog: {what}; last status {last:?}\n{}",
            common::logs_of(run_dir)
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// `apf ARGS --bus BUS` as this (the set's) user.
fn apf(args: &[&str], bus: &str) -> std::process::Output {
    let o = Command::new(APF)
        .args(args)
        .args(["--bus", bus])
        .output()
        .unwrap();
    println!(
        "apf {}: {}\n{}{}",
        args.join(" "),
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// The owner latches an e-stop over the socket; then this process, outside the set, publishes
/// a release, an enable and a swap request back to the start-up rule on the bus, one at a
/// time, each only once control counted the one before: all dropped, the robot stays down.
/// Then the owner's release and enable stand it up.
fn stray_commands_are_dropped_and_the_owners_pass(
    bus: &Bus,
    bus_name: &str,
    status: &Subscriber<ControlStatus>,
    run_dir: &Path,
) {
    let latched = |s: &ControlStatus| s.estop_latched != 0 && s.state() == SafetyState::Damping;
    let o = apf(&["estop"], bus_name);
    assert!(o.status.success(), "the owner's apf estop failed");
    let before = wait_status(status, 0, "the owner's e-stop", run_dir, latched);

    let mut commands = bus
        .operator_command()
        .unwrap()
        .publisher(PublisherId::SUPERVISOR.instance(1))
        .unwrap();
    let mut swaps = bus
        .swap_request()
        .unwrap()
        .publisher(PublisherId::TOOL.instance(2))
        .unwrap();
    let mut rejected = before.rejected_commands;
    let mut last_ns = 0;
    for what in ["estop release", "enable", "swap request"] {
        let now = monotonic_ns();
        match what {
            "estop release" => commands.publish(
                OperatorCommand {
                    command: operator_commands::ESTOP_RELEASE,
                    ..Default::default()
                },
                now,
            ),
            "enable" => commands.publish(
                OperatorCommand {
                    command: operator_commands::ENABLE,
                    ..Default::default()
                },
                now,
            ),
            // Policy 0, the start-up rule, is a request control would follow from anyone it
            // believes: counted only because it is dropped.
            _ => swaps.publish(SwapRequest::default(), now),
        }
        .unwrap();
        let s = wait_status(
            status,
            now,
            &format!("the stray {what} counted as rejected"),
            run_dir,
            |s| s.rejected_commands > rejected,
        );
        assert!(
            latched(&s) && s.operator_commands == before.operator_commands,
            "control took the stray {what}: {s:?}\n{}",
            common::logs_of(run_dir)
        );
        rejected = s.rejected_commands;
        last_ns = s.header.sample_time_ns;
    }
    // Half a second more (well past the listener's poll and the command age limit): still down.
    std::thread::sleep(Duration::from_millis(500));
    let s = newest(status);
    assert!(s.header.sample_time_ns > last_ns);
    assert!(
        latched(&s) && s.operator_commands == before.operator_commands,
        "the robot moved on stray commands: {s:?}"
    );
    assert_eq!(s.policy_swaps, before.policy_swaps);

    // The owner's commands still pass.
    let o = apf(&["estop", "--release"], bus_name);
    assert!(o.status.success(), "the owner's release failed");
    let o = apf(&["enable"], bus_name);
    assert!(o.status.success(), "the owner's enable failed");
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("control took it"),
        "{o:?}"
    );
    wait_status(status, 0, "policy after the owner's enable", run_dir, |s| {
        s.state() == SafetyState::Policy && s.estop_latched == 0
    });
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

/// The row "another user tries to open or create the bus, or to command the robot": `nobody`
/// can neither list the bus's folder, read or write its shared memory, nor plant a file in it
/// (the OS refuses); a bus client pointed at the set's runtime folder refuses to use a folder
/// that is not theirs, and one on the same bus name in their own runtime folder reaches their
/// own empty bus, not this set; the operator socket is out of their reach (the OS refuses),
/// and when the run folder and the socket are opened up to everyone, control itself refuses
/// them (the peer's uid is neither the set's nor root, nor in the operators' group) and
/// counts it. The caller then checks the set drove on unaffected.
///
/// What `nobody` runs is a copy of the probe in a fresh folder under `/tmp`: it loads nothing
/// from the checkout, which may sit in a folder other users cannot enter.
fn another_user_is_kept_out(bus_name: &str, run_dir: &Path, status: &Subscriber<ControlStatus>) {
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

    // nobody's own folder and their copy of the probe.
    let scratch = tempfile::Builder::new()
        .prefix("apf-nobody-")
        .tempdir_in("/tmp")
        .unwrap();
    let probe = scratch.path().join("apf-peer-probe");
    std::fs::copy(PROBE, &probe).unwrap();
    let own = scratch.path().join("rt");
    std::fs::create_dir(&own).unwrap();
    for p in [scratch.path(), own.as_path()] {
        std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    std::fs::set_permissions(&probe, std::fs::Permissions::from_mode(0o755)).unwrap();
    std::os::unix::fs::chown(&own, Some(NOBODY), Some(NOBODY)).unwrap();
    std::fs::set_permissions(&own, std::fs::Permissions::from_mode(0o700)).unwrap();
    let ran = |o: &std::process::Output| {
        // 127/126: the copy did not even start; that proves nothing.
        assert!(
            matches!(o.status.code(), Some(0..=2)),
            "the probe did not run as nobody: {o:?}"
        );
    };
    let o = as_nobody(
        &probe,
        &["bus", bus_name],
        &[(shm_types::place::RUNTIME_DIR_ENV, place.runtime.as_path())],
    );
    ran(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("belongs to uid 0"),
        "nobody used root's runtime folder: {} {err}",
        o.status
    );
    let o = as_nobody(
        &probe,
        &["bus", bus_name],
        &[(shm_types::place::RUNTIME_DIR_ENV, own.as_path())],
    );
    ran(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("no control status"),
        "nobody on their own bus '{bus_name}' saw a control: {} {err}",
        o.status
    );

    // The operator socket: the run folder (0700) keeps nobody from reaching it.
    let socket = run_dir.join("operator.sock");
    let socket_arg = socket.display().to_string();
    assert!(socket.exists(), "control serves {}", socket.display());
    let before = newest(status);
    for line in ["enable 1000", "estop-release 1000", "estop 1000"] {
        let o = as_nobody(&probe, &["ask", &socket_arg, line], &[]);
        ran(&o);
        denied(&o, &format!("reach the operator socket ('{line}')"));
    }
    // Opened up to everyone (a folder and socket left world-writable by mistake): control
    // refuses the peer itself, and counts it.
    let mode = |p: &Path, m: u32| {
        std::fs::set_permissions(p, std::fs::Permissions::from_mode(m)).unwrap();
    };
    let test_dir = run_dir.parent().unwrap();
    let test_dir_mode = std::fs::metadata(test_dir).unwrap().permissions().mode() & 0o7777;
    mode(test_dir, 0o711);
    mode(run_dir, 0o711);
    mode(&socket, 0o666);
    let blocked: Vec<&Path> = socket
        .ancestors()
        .skip(1)
        .filter(|d| std::fs::metadata(d).is_ok_and(|m| m.permissions().mode() & 0o001 == 0))
        .collect();
    if !blocked.is_empty() {
        mode(&socket, 0o660);
        mode(run_dir, 0o700);
        mode(test_dir, test_dir_mode);
        eprintln!(
            "SKIP the socket peer check: other users cannot enter {blocked:?} above the test's \
             folder, so the socket cannot be opened up to them (the OS refusal above stands)"
        );
        return;
    }
    let asked = monotonic_ns();
    let o = as_nobody(&probe, &["ask", &socket_arg, "enable 1000"], &[]);
    mode(&socket, 0o660);
    mode(run_dir, 0o700);
    mode(test_dir, test_dir_mode);
    ran(&o);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.code() == Some(2) && out.contains("refused") && out.contains("uid 65534"),
        "control did not refuse nobody's enable: {o:?}"
    );
    let s = wait_status(status, asked, "nobody's enable counted", run_dir, |s| {
        s.rejected_commands > before.rejected_commands
    });
    assert_eq!(
        s.operator_commands, before.operator_commands,
        "control took a command from nobody"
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
