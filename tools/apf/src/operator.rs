//! `apf enable` and `apf estop [--release]`: the operator's commands to a running set's
//! control, and the wait for control to show it acted on them.
//!
//! Each command is one request to control's operator socket in the set's run folder
//! (`control::operator_socket`: control checks who asks, from the kernel's peer credentials,
//! publishes it from its own process and answers once its status shows the command taken, its
//! `operator_commands` counter grown, and what followed). The tool says so; it exits 1 when
//! control refused it, did not take it in time, or took it and did not do what was asked (an
//! enable under a latched e-stop or an active fault). Without a socket (no set of this user on
//! that bus) it fails saying so: a command published on the bus by any other process is
//! dropped by control.

use anyhow::{Context as _, bail};
use control::{
    OperatorReply as Reply, OperatorRequest as Request, OperatorVerdict as Verdict,
    operator_socket_path as socket_path,
};
use shm_types::{ControlStatus, enable_sources, fault_flags, operator_commands};
use std::path::{Path, PathBuf};
use std::time::Duration;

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

/// Did control do what `cmd` asked, given its status after taking it? (The remote operator's
/// check, so only built with the `bridge` feature.)
#[cfg(any(feature = "bridge", test))]
pub fn done(cmd: Command, s: &ControlStatus) -> bool {
    s.shows(cmd.code())
}

/// The operator socket of the set on bus `root`: `$APF_OPERATOR_SOCKET` when set (an operator
/// on another account, who cannot read the set's registry), else `operator.sock` in the run
/// folder the run registry names for `root` (`apf up`), else in `$APF_RUN_DIR` (a shell of a
/// systemd set).
pub fn socket_of(root: &str) -> anyhow::Result<PathBuf> {
    if let Some(p) = std::env::var_os(SOCKET_ENV).filter(|p| !p.is_empty()) {
        return Ok(PathBuf::from(p));
    }
    let entry = crate::status::registry_path(root);
    if let Ok(text) = std::fs::read_to_string(&entry) {
        let v: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("run registry entry {} is not JSON", entry.display()))?;
        if let Some(dir) = v["run_dir"].as_str() {
            return Ok(socket_path(Path::new(dir)));
        }
    }
    if let Some(dir) = std::env::var_os(shm_types::trust::RUN_DIR_ENV).filter(|d| !d.is_empty()) {
        return Ok(socket_path(Path::new(&dir)));
    }
    bail!(
        "no set of yours runs on bus '{root}' (no run registry entry {}, no ${}), so there is no \
         operator socket to send the command to; an operator on another account names it with \
         {SOCKET_ENV}=<the set's run folder>/{}",
        entry.display(),
        shm_types::trust::RUN_DIR_ENV,
        control::SOCKET_FILE
    )
}

/// Environment variable naming the operator socket outright.
pub const SOCKET_ENV: &str = "APF_OPERATOR_SOCKET";

/// Sends `req` to the operator socket at `path`; a connection error says what it means.
pub fn ask(path: &Path, req: Request, slack: Duration) -> anyhow::Result<Reply> {
    control::operator_request(path, req, slack).map_err(|e| {
        use std::io::ErrorKind::*;
        let what = match e.kind() {
            NotFound => "it does not exist: is control running in that set?".to_string(),
            ConnectionRefused => "nobody listens on it: control is not running".to_string(),
            PermissionDenied => format!(
                "permission denied: only the set's own user, root and members of group {} may \
                 command the robot, and the run folder must let them reach the socket",
                control::OPERATORS_GROUP
            ),
            WouldBlock | TimedOut => "control did not answer in time".to_string(),
            _ => e.to_string(),
        };
        anyhow::anyhow!("operator socket {}: {what}", path.display())
    })
}

/// Sends `cmd` to the control of bus `root` through its operator socket and waits up to
/// `timeout` for it to act.
pub fn send(root: &str, cmd: Command, timeout: Duration) -> anyhow::Result<()> {
    let path = socket_of(root)?;
    let req = Request::Command {
        code: cmd.code(),
        wait: timeout,
    };
    let reply = ask(&path, req, Duration::from_secs(2))?;
    let (verdict, issued, s) = match reply {
        Reply::Refused(why) => bail!("control refused the {}: {why}", cmd.name()),
        Reply::Answer {
            verdict,
            issued_ns,
            status,
        } => (verdict, issued_ns, status.map(|s| s.status())),
    };
    match (verdict, s) {
        (Verdict::Done, Some(s)) => {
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
            Ok(())
        }
        (_, None) => bail!(
            "no control status on bus '{root}' yet: the {} was sent but nobody acknowledged it",
            cmd.name()
        ),
        (Verdict::TakenNotDone, Some(s)) => bail!(
            "control took the {} but is {} (active faults: {})",
            cmd.name(),
            describe(&s),
            fault_names(s.fault_flags)
        ),
        (_, Some(s)) => bail!(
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
