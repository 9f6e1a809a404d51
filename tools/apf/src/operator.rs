//! `apf enable` and `apf estop [--release]`: the operator's commands to a running set's
//! control, and the wait for control to show it acted on them.
//!
//! Each command is one [`OperatorCommand`] sample (see `control::operator` for how control
//! checks it). The tool keeps its publisher until control's status shows the command was
//! taken (its `operator_commands` counter grew) and what followed, then says so; it exits 1
//! when control did not take it in time, or took it and did not do what was asked (an enable
//! under a latched e-stop or an active fault).

use anyhow::{Context as _, bail};
use shm_types::{
    Bus, ControlStatus, OperatorCommand, PublisherId, enable_sources, fault_flags, monotonic_ns,
    operator_commands,
};
use std::time::{Duration, Instant};

/// Which command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// `apf enable`.
    Enable,
    /// `apf estop`.
    Estop,
    /// `apf estop --release`.
    Release,
}

impl Command {
    /// Its [`operator_commands`] code.
    pub fn code(self) -> u32 {
        match self {
            Command::Enable => operator_commands::ENABLE,
            Command::Estop => operator_commands::ESTOP,
            Command::Release => operator_commands::ESTOP_RELEASE,
        }
    }
    /// Its name in messages.
    pub fn name(self) -> &'static str {
        match self {
            Command::Enable => "enable",
            Command::Estop => "e-stop",
            Command::Release => "e-stop release",
        }
    }
}

/// A `ControlStatus::enable_source` code's name.
pub fn enable_source_name(code: u32) -> &'static str {
    match code {
        enable_sources::JOYSTICK => "joystick",
        enable_sources::COMMAND => "command",
        enable_sources::AUTO => "auto",
        _ => "none",
    }
}

/// Names of the fault flags set in `flags`.
fn fault_names(flags: u32) -> String {
    let names = [
        (fault_flags::STALE_ACTION, "stale_action"),
        (fault_flags::STALE_JOINT_STATE, "stale_joint_state"),
        (fault_flags::STALE_IMU, "stale_imu"),
        (fault_flags::MOTOR_FAULT, "motor_fault"),
        (fault_flags::TILT, "tilt"),
        (fault_flags::INVALID_ACTION, "invalid_action"),
        (fault_flags::ESTOP, "estop"),
        (fault_flags::JOYSTICK_LOST, "joystick_lost"),
        (fault_flags::ACTUATOR_LINK, "actuator_link"),
    ];
    let set: Vec<&str> = names
        .iter()
        .filter(|(f, _)| flags & f != 0)
        .map(|(_, n)| *n)
        .collect();
    if set.is_empty() {
        "none".to_string()
    } else {
        set.join(", ")
    }
}

/// A status in a line: state, reason, e-stop latch.
pub fn describe(s: &ControlStatus) -> String {
    let reason = s.reason().name();
    format!(
        "{}{}{}",
        s.state().name(),
        if reason.is_empty() {
            String::new()
        } else {
            format!(" ({reason})")
        },
        if s.estop_latched != 0 {
            ", e-stop latched"
        } else {
            ""
        }
    )
}

/// Did control do what `cmd` asked, given its status after taking it?
pub fn done(cmd: Command, s: &ControlStatus) -> bool {
    s.shows(cmd.code())
}

/// Sends `cmd` to the control of bus `root` and waits up to `timeout` for it to act.
pub fn send(root: &str, cmd: Command, timeout: Duration) -> anyhow::Result<()> {
    let bus =
        Bus::new(root, "apf-operator").with_context(|| format!("cannot open bus '{root}'"))?;
    let status = bus.control_status()?.subscriber(1)?;
    let mut publisher = bus
        .operator_command()?
        .publisher(PublisherId::SUPERVISOR.instance(1))?;
    // The status before: what "taken" is judged against (history 1 gives the newest at once
    // when control runs).
    let before = status.latest().ok().flatten();
    if before.is_none() && cmd != Command::Estop {
        // Give a control that is there one status period to show itself.
        std::thread::sleep(Duration::from_millis(20));
    }
    let before = before.or_else(|| status.latest().ok().flatten());
    let taken_before = before.map_or(0, |s| s.operator_commands);
    let issued = monotonic_ns();
    publisher
        .publish(
            OperatorCommand {
                command: cmd.code(),
                ..Default::default()
            },
            issued,
        )
        .map_err(|e| anyhow::anyhow!("cannot publish the {}: {e:?}", cmd.name()))?;
    let started = Instant::now();
    let mut last = before;
    while started.elapsed() < timeout {
        if let Ok(Some(s)) = status.latest() {
            last = Some(s);
            if s.operator_commands > taken_before && done(cmd, &s) {
                let after_ms = s.state_since_ns.saturating_sub(issued) as f64 / 1e6;
                let when = if s.state_since_ns >= issued {
                    format!(", entered {after_ms:.2} ms after the command")
                } else {
                    String::new()
                };
                println!(
                    "apf {}: control took it: {}{when}{}",
                    cmd.name(),
                    describe(&s),
                    match cmd {
                        Command::Release => "; the robot stays in its safe mode until `apf enable`",
                        Command::Estop => "; release: `apf estop --release`, then `apf enable`",
                        Command::Enable => "",
                    }
                );
                return Ok(());
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    match last {
        None => bail!(
            "no control status on bus '{root}': is a set running there (`apf status --bus \
             {root}`)? The {} was published but nobody acknowledged it",
            cmd.name()
        ),
        Some(s) if s.operator_commands > taken_before => bail!(
            "control took the {} but is {} (active faults: {})",
            cmd.name(),
            describe(&s),
            fault_names(s.fault_flags)
        ),
        Some(s) => bail!(
            "control did not take the {} within {:.1} s (it is {}; commands refused so far: {})",
            cmd.name(),
            timeout.as_secs_f64(),
            describe(&s),
            s.rejected_commands
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faults_and_states_are_named_for_the_operator() {
        assert_eq!(fault_names(0), "none");
        assert_eq!(
            fault_names(fault_flags::ESTOP | fault_flags::TILT),
            "tilt, estop"
        );
        let s = ControlStatus {
            state: shm_types::SafetyState::Damping as u32,
            reason: shm_types::StateReason::EStopCommand as u32,
            estop_latched: 1,
            ..Default::default()
        };
        assert_eq!(describe(&s), "damping (estop_command), e-stop latched");
        assert!(done(Command::Estop, &s));
        assert!(!done(Command::Release, &s));
        assert!(!done(Command::Enable, &s));
        assert_eq!(enable_source_name(enable_sources::AUTO), "auto");
        assert_eq!(enable_source_name(77), "none");
    }
}
