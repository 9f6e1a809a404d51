//! The operator in the loop, end to end: the real `apf up` runs the built-in simulated set on a
//! private bus; this test runs the real `apf estop` and `apf enable`, watches control's status
//! and joint commands over the bus, `kill -9`s control, and reads the run report.
//!
//! Every wait is a watchdog (a failure when it expires), never a timing assertion.

mod common;

use common::set::{Set, WATCHDOG};
use shm_types::{CommandMode, ControlStatus, SafetyState, StateReason};
use std::process::Output;
use std::time::{Duration, Instant};

/// What the operator test asks of a set beyond [`Set`]'s.
trait OperatorSet {
    fn enable(&self) -> Output;
}

impl OperatorSet for Set {
    /// `apf enable`, retried (up to 5 times) when control took it but a sensor input starved
    /// at that moment on a loaded machine (it then recovers by itself, or takes the next one).
    fn enable(&self) -> Output {
        for _ in 0..5 {
            let out = self.apf(&["enable"]);
            let err = String::from_utf8_lossy(&out.stderr);
            if out.status.success() || !(err.contains("stale_imu") || err.contains("stale_joint")) {
                return out;
            }
            std::thread::sleep(Duration::from_millis(500));
        }
        panic!("control never took an enable\n{}", self.logs());
    }
}

fn latched(s: &ControlStatus) -> bool {
    s.estop_latched == 1
        && s.state() == SafetyState::Damping
        && s.reason() == StateReason::EStopCommand
}

#[test]
fn a_software_estop_is_latched_across_a_control_restart_and_needs_a_release_and_an_enable() {
    let _one = common::one_set_at_a_time();
    let set = Set::start("operator");
    let commands = set.node.joint_command().unwrap().subscriber(256).unwrap();
    set.wait_for("policy (auto-enabled simulator)", |s| {
        s.state() == SafetyState::Policy
    });
    while commands.recv().ok().flatten().is_some() {}

    // The e-stop: control's tick that takes it commands damping.
    let out = set.apf(&["estop"]);
    assert!(out.status.success(), "apf estop failed\n{}", set.logs());
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("e-stop latched"),
        "apf estop does not say the e-stop is latched"
    );
    let s = set.wait_for("the latched e-stop", latched);
    let stopped_at = s.state_since_ns;
    let mut after = 0;
    let started = Instant::now();
    while after < 50 {
        match commands.recv() {
            Ok(Some(c)) if c.header.sample_time_ns >= stopped_at => {
                assert_eq!(
                    c.mode(),
                    CommandMode::Damping,
                    "a command of tick {} after the e-stop's tick is not damping",
                    c.tick
                );
                after += 1;
            }
            Ok(Some(_)) => {}
            _ => std::thread::sleep(Duration::from_millis(2)),
        }
        assert!(
            started.elapsed() < WATCHDOG,
            "no joint commands after the e-stop"
        );
    }

    // An enable under the latch is taken and changes nothing.
    let out = set.apf(&["enable"]);
    assert!(
        !out.status.success(),
        "an enable under a latched e-stop succeeded"
    );
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("e-stop latched"),
        "apf enable does not say why it was refused"
    );
    assert!(latched(&set.status.latest().unwrap().unwrap_or(s)));

    // kill -9 control: the restarted control comes up with the e-stop still latched.
    let before = set.status.latest().unwrap().unwrap_or(s);
    let pid = set.pid("control");
    // SAFETY: kill(2) on a pid our child wrote for its own child.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    set.wait_for("the restarted control, latched", |s| {
        s.ticks < before.ticks && latched(s)
    });
    assert_ne!(set.pid("control"), pid, "control was not restarted");
    // It stays there: no automatic recovery, no auto-enable.
    std::thread::sleep(Duration::from_secs(1));
    assert!(latched(&set.status.latest().unwrap().unwrap()));

    // Released: still damping, until the fresh enable.
    let out = set.apf(&["estop", "--release"]);
    assert!(
        out.status.success(),
        "apf estop --release failed\n{}",
        set.logs()
    );
    let s = set.wait_for("the release", |s| s.estop_latched == 0);
    assert_eq!(
        (s.state(), s.reason()),
        (SafetyState::Damping, StateReason::EStopCommand)
    );
    std::thread::sleep(Duration::from_secs(1));
    let s = set.status.latest().unwrap().unwrap_or(s);
    assert_eq!(s.state(), SafetyState::Damping, "moved without an enable");
    assert!(
        !set.run_dir.join("estop").exists(),
        "the latch file outlived the release"
    );

    let out = set.enable();
    assert!(out.status.success(), "apf enable failed\n{}", set.logs());
    set.wait_for("policy after the enable", |s| {
        s.state() == SafetyState::Policy
    });

    let r = set.finish();
    let c = &r["counters"];
    assert_eq!(c["estop_latched"], false, "{c}");
    assert!(c["operator_commands"].as_u64().unwrap() >= 2, "{c}");
    assert_eq!(c["rejected_commands"], 0, "{c}");
    let states = common::state_names(&r);
    assert!(states.contains(&"policy"), "{states:?}");
}
