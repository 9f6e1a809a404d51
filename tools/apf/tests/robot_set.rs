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

use common::set::{Set, WATCHDOG};
use shm_types::{
    ControlStatus, OperatorCommand, PublisherId, SafetyState, SwapRequest, monotonic_ns,
    operator_commands,
};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
/// How long a faulted robot is watched: longer than a restart (200 ms backoff, start-up), the
/// simulator's recovery hold (1 s) and a stand-up (2 s) together.
const WATCH: Duration = Duration::from_secs(5);

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The robot manifest with the simulator in front of it and the robot's profile laid under
/// one with the simulator's devices (`rt/robots/agile_pf_on_sim_devices.toml`, which
/// `tools/scripts/robot_on_sim.sh` runs too), in `dir`.
fn robot_manifest_on_sim_devices(dir: &Path) -> PathBuf {
    let profile = repo().join("rt/robots/agile_pf_on_sim_devices.toml");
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

/// What the robot-set test asks of a set beyond [`Set`]'s.
trait RobotSet {
    fn stays_down(&self, after: &str, watch: Duration) -> ControlStatus;
    fn enable(&self);
    fn stray(&self, what: &str);
}

impl RobotSet for Set {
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
}

#[test]
fn the_robot_set_stands_up_only_on_an_operators_enable_also_after_every_fault() {
    let _one = common::one_set_at_a_time();
    let set = Set::start_with(
        "robot-set",
        |dir| Some(robot_manifest_on_sim_devices(dir)),
        300,
    );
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
