//! The robot's own set, as shipped, on the simulator's devices: the robot manifest
//! (`manifests/agile_pf_rdkx5.toml`: its control config, its policy, its robot profile, no
//! auto-enable) with the simulator started first and the profile's devices pointed at the
//! simulator's pseudo-terminals (a profile over the robot's that changes only `[devices]`,
//! `[cpus]` for this machine's 2 cores and the simulated set's stale limits; it is still a
//! robot's profile, so nothing may stand it up without an operator).
//!
//! The robot must stand up only on an operator's enable and, after every fault, stay damped
//! (or passive) until the next one: it is enabled, faulted (`kill -9` sensing, inference,
//! control), watched for longer than the simulator's automatic recovery takes, and enabled
//! again. This test's own process, outside the set, is the stray: its enable (to a passive
//! robot and to a damped one), its swap request and its e-stop release (of the owner's
//! e-stop) on the bus are each dropped and counted, and the robot stays down until the
//! owner's `apf` commands. Every wait is a watchdog, never a timing assertion.

mod common;

use shm_types::{
    Bus, ControlStatus, OperatorCommand, PublisherId, SafetyState, Subscriber, SwapRequest,
    monotonic_ns, operator_commands,
};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output};
use std::time::{Duration, Instant};

const APF: &str = env!("CARGO_BIN_EXE_apf");
const WATCHDOG: Duration = Duration::from_secs(60);
/// How long a faulted robot is watched: longer than a restart (200 ms backoff, start-up), the
/// simulator's recovery hold (1 s) and a stand-up (2 s) together.
const WATCH: Duration = Duration::from_secs(5);

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The robot manifest with the simulator in front of it and the robot's profile laid under
/// one with the simulator's devices, in `dir`.
fn robot_manifest_on_sim_devices(dir: &Path) -> PathBuf {
    let robots = repo().join("rt/robots");
    let profile = dir.join("agile_pf_on_sim_devices.toml");
    std::fs::write(
        &profile,
        format!(
            r#"base = "{}"
[robot]
name = "agile_pf_on_sim_devices"
note = "the robot's profile with the simulator's ptys in place of its USB devices"
[stale]
joint_state_ms = 20.0
imu_ms = 50.0
[devices]
imu = "{{run_dir}}/dev/imu"
joystick = "{{run_dir}}/dev/joystick"
board = "{{run_dir}}/dev/board"
[cpus]
logger = 0
sim = 0
sensing = 0
inference = 0
control = 1
"#,
            robots.join("agile_pf.toml").display()
        ),
    )
    .unwrap();
    let text = include_str!("../manifests/agile_pf_rdkx5.toml");
    let anchor = "\n# The HI14M0";
    assert!(
        text.contains(anchor),
        "the robot manifest changed its layout"
    );
    let sim = r#"
[[process]]
name = "sim"
command = "apf:sim"
args = ["--dev-dir", "{run_dir}/dev"]
priority = 70
ready_file = "{run_dir}/dev/ready"
"#;
    let robot_profile = "{repo}/rt/robots/agile_pf.toml";
    assert!(text.contains(robot_profile));
    let text = text
        .replacen(anchor, &format!("{sim}{anchor}"), 1)
        .replace(robot_profile, &profile.display().to_string());
    assert!(
        !text.contains("\"--auto-"),
        "the robot manifest stands up by itself"
    );
    let manifest = dir.join("robot_on_sim.toml");
    std::fs::write(&manifest, text).unwrap();
    manifest
}

struct Set {
    child: Child,
    bus: String,
    run_dir: PathBuf,
    status: Subscriber<ControlStatus>,
    node: Bus,
    _dir: tempfile::TempDir,
}

impl Set {
    fn start() -> Set {
        let dir = tempfile::tempdir().unwrap();
        let manifest = robot_manifest_on_sim_devices(dir.path());
        let run_dir = dir.path().join("run");
        let bus = format!("apf-robot-set-{}", std::process::id());
        let node = Bus::new(&bus, "robot-set-test").unwrap();
        let status = node.control_status().unwrap().subscriber(1).unwrap();
        let child = Command::new(APF)
            .arg("up")
            .arg(&manifest)
            // Ended by SIGINT once the test is done; the duration is only a backstop.
            .args(["--duration", "300", "--bus", &bus])
            .arg("--run-dir")
            .arg(&run_dir)
            .spawn()
            .expect("apf starts");
        Set {
            child,
            bus,
            run_dir,
            status,
            node,
            _dir: dir,
        }
    }

    fn logs(&self) -> String {
        common::logs_of(&self.run_dir)
    }

    fn latest(&self) -> Option<ControlStatus> {
        self.status.latest().ok().flatten()
    }

    fn wait_for(&self, what: &str, pred: impl Fn(&ControlStatus) -> bool) -> ControlStatus {
        let started = Instant::now();
        let mut last = None;
        loop {
            if let Some(s) = self.latest() {
                if pred(&s) {
                    return s;
                }
                last = Some(s);
            }
            assert!(
                started.elapsed() < WATCHDOG,
                "watchdog: no {what} within {WATCHDOG:?}; last status {:?}\n{}",
                last.map(|s| (s.state(), s.reason())),
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Watches control for `watch`: every state it shows must be damping or passive, and it
    /// must be one of those at the end. Returns the last status.
    fn stays_down(&self, after: &str, watch: Duration) -> ControlStatus {
        let started = Instant::now();
        let mut last = None;
        while started.elapsed() < watch {
            if let Some(s) = self.latest() {
                assert!(
                    matches!(s.state(), SafetyState::Damping | SafetyState::Passive),
                    "after {after} the robot left its safe state without an operator: {:?} ({:?})\n{}",
                    s.state(),
                    s.reason(),
                    self.logs()
                );
                last = Some(s);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        last.unwrap_or_else(|| panic!("no control status after {after}\n{}", self.logs()))
    }

    fn apf(&self, args: &[&str]) -> Output {
        common::apf_on_bus(&self.bus, args)
    }

    /// The operator's `apf enable`, until control takes it (a restarted input may still be
    /// coming up, or a sensor starve for a moment on a loaded machine), then the policy.
    fn enable(&self) {
        let started = Instant::now();
        loop {
            if self.apf(&["enable"]).status.success() {
                break;
            }
            assert!(
                started.elapsed() < WATCHDOG,
                "control never took an enable\n{}",
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(500));
        }
        self.wait_for("the policy after the operator's enable", |s| {
            s.state() == SafetyState::Policy
        });
    }

    /// Publishes `what` from this process (outside the set) on the bus, waits until control
    /// counted it rejected, and checks that it changed nothing: the robot stays down.
    fn stray(&self, what: &str) {
        let before = self.wait_for("a status", |_| true);
        let now = monotonic_ns();
        let command = |code| OperatorCommand {
            command: code,
            ..Default::default()
        };
        let op = self.node.operator_command().unwrap();
        let mut commands = op.publisher(PublisherId::SUPERVISOR.instance(7)).unwrap();
        let sw = self.node.swap_request().unwrap();
        let mut swaps = sw.publisher(PublisherId::TOOL.instance(7)).unwrap();
        match what {
            "enable" => commands.publish(command(operator_commands::ENABLE), now),
            "estop release" => commands.publish(command(operator_commands::ESTOP_RELEASE), now),
            // Policy 0, the start-up rule: a request control would follow from the set.
            "swap request" => swaps.publish(SwapRequest::default(), now),
            other => panic!("no stray {other}"),
        }
        .unwrap();
        let s = self.wait_for(&format!("the stray {what} counted as rejected"), |s| {
            s.rejected_commands > before.rejected_commands
        });
        assert_eq!(
            (s.operator_commands, s.policy_swaps, s.estop_latched),
            (
                before.operator_commands,
                before.policy_swaps,
                before.estop_latched
            ),
            "control took the stray {what}\n{}",
            self.logs()
        );
        // A command control took would act on its next tick: a second is ample.
        self.stays_down(&format!("a stray {what}"), Duration::from_secs(1));
    }

    /// The pid `apf up` registered for `name` (its first word: the registry may add more).
    fn pid(&self, name: &str) -> i32 {
        let f = self.run_dir.join(format!("pids/{name}.pid"));
        let text = std::fs::read_to_string(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        text.split_whitespace()
            .next()
            .and_then(|w| w.parse().ok())
            .unwrap_or_else(|| panic!("{}: no pid in {text:?}", f.display()))
    }

    /// `kill -9` the process `name`, then waits until the supervisor has started another.
    fn kill(&self, name: &str) {
        let pid = self.pid(name);
        // SAFETY: kill(2) on a pid our child registered for its own child.
        assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0, "kill {name}");
        let started = Instant::now();
        while std::fs::read_to_string(self.run_dir.join(format!("pids/{name}.pid")))
            .ok()
            .and_then(|t| {
                t.split_whitespace()
                    .next()
                    .and_then(|w| w.parse::<i32>().ok())
            })
            .is_none_or(|p| p == pid || !common::alive(p))
        {
            assert!(
                started.elapsed() < WATCHDOG,
                "{name} was not restarted\n{}",
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn finish(mut self) {
        common::interrupt_set(&mut self.child, &self.run_dir, WATCHDOG);
    }
}

impl Drop for Set {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn the_robot_set_stands_up_only_on_an_operators_enable_also_after_every_fault() {
    let _one = common::one_set_at_a_time();
    let set = Set::start();
    set.wait_for("control's first status", |_| true);
    // Up and running, the robot waits for its operator.
    let s = set.stays_down("start-up", WATCH);
    assert_eq!(s.state(), SafetyState::Passive, "{}", set.logs());
    set.enable();

    for (process, after) in [
        ("sensing", "kill -9 sensing"),
        ("inference", "kill -9 inference"),
        ("control", "kill -9 control"),
    ] {
        let before = set.wait_for("a status", |_| true);
        set.kill(process);
        // Control left the policy (damping, or a restarted control passive), and stays out.
        set.wait_for(&format!("the safe state after {after}"), |s| {
            s.state() != SafetyState::Policy || s.ticks < before.ticks
        });
        let s = set.stays_down(after, WATCH);
        println!("after {after}: {:?} ({:?})", s.state(), s.reason());
        if process == "control" {
            // A passive robot: a stray enable does not stand it up.
            set.stray("enable");
        }
        set.enable();
    }

    // The owner's e-stop; a stray's release, enable and swap request change nothing.
    assert!(set.apf(&["estop"]).status.success(), "{}", set.logs());
    set.wait_for("the owner's e-stop", |s| {
        s.estop_latched != 0 && s.state() == SafetyState::Damping
    });
    for what in ["estop release", "enable", "swap request"] {
        set.stray(what);
    }
    // Released by the owner: still damped, and a stray's enable does not stand it up.
    assert!(
        set.apf(&["estop", "--release"]).status.success(),
        "{}",
        set.logs()
    );
    set.wait_for("the owner's release", |s| s.estop_latched == 0);
    set.stray("enable");
    set.enable();
    set.finish();
}
