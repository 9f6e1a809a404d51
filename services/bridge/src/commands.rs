//! Remote operator commands: off unless the manifest opts in (`--remote-commands`), never
//! actions or joint targets.
//!
//! A remote operator sends a Zenoh `get` on `apf/<robot>/<bus>/command/<name>` (`estop`,
//! `estop_release`, `enable`). The bridge answers every such request:
//!
//! - refused (a Zenoh error reply, JSON `{"command", "accepted": false, "reason"}`) when remote
//!   commands are off, the command is not on the list, or too many are in flight; nothing is
//!   published on the bus;
//! - otherwise it publishes the [`OperatorCommand`] on the bus (stamped with the bridge's own
//!   clock: a remote clock is not trusted; control judges it as any local `apf estop`) and
//!   replies once control's status shows the command taken and carried out, or after
//!   [`COMMAND_WAIT`]: `{"command", "accepted": true, "taken", "done", "status"}`, `status`
//!   being control's last status as the logger's JSON.
//!
//! When remote commands are on, the e-stop is always among them ([`parse_remote_commands`]
//! refuses a list without it).

use anyhow::bail;
use shm_types::{ControlStatus, OperatorCommand, Publisher, monotonic_ns, operator_commands};
use std::time::Duration;
use zenoh::Wait as _;

/// How long the bridge waits for control to take and carry out a command before it replies
/// that it did not.
pub const COMMAND_WAIT: Duration = Duration::from_secs(2);

/// Commands in flight at most; more are refused (a flood cannot fill control's queue).
pub const MAX_IN_FLIGHT: usize = 8;

/// The commands `--remote-commands` may list, by their key-expression chunk.
pub const COMMAND_NAMES: [(&str, u32); 3] = [
    ("estop", operator_commands::ESTOP),
    ("estop_release", operator_commands::ESTOP_RELEASE),
    ("enable", operator_commands::ENABLE),
];

/// Parses `--remote-commands` (names from [`COMMAND_NAMES`]; `release` for `estop_release`):
/// an empty list keeps the bridge read-only; a non-empty one must hold `estop`.
pub fn parse_remote_commands(values: &[String]) -> anyhow::Result<Vec<u32>> {
    let mut out = Vec::new();
    for v in values.iter().map(|v| v.trim()).filter(|v| !v.is_empty()) {
        let name = if v == "release" { "estop_release" } else { v };
        let Some((_, code)) = COMMAND_NAMES.iter().find(|(n, _)| *n == name) else {
            bail!(
                "--remote-commands: unknown command `{v}` (allowed: estop, estop_release, enable)"
            );
        };
        if !out.contains(code) {
            out.push(*code);
        }
    }
    if !out.is_empty() && !out.contains(&operator_commands::ESTOP) {
        bail!(
            "--remote-commands: the e-stop must be allowed whenever remote commands are on \
             (add `estop` to the list)"
        );
    }
    Ok(out)
}

/// A command's key-expression chunk, or `None` for a code the bridge does not know.
pub fn command_name(code: u32) -> Option<&'static str> {
    COMMAND_NAMES
        .iter()
        .find(|(_, c)| *c == code)
        .map(|(n, _)| *n)
}

/// What the bridge did with remote command requests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct CommandCount {
    /// Published on the bus.
    pub forwarded: u64,
    /// Refused (remote commands off, not allowed, too many in flight, unknown).
    pub refused: u64,
    /// Forwarded and shown carried out by control's status.
    pub done: u64,
}

struct InFlight {
    query: zenoh::query::Query,
    code: u32,
    taken_before: u64,
    deadline_ns: u64,
}

/// The remote command side of the bridge: the allow-list, the bus publisher (only when the
/// list is not empty) and the requests waiting for control.
pub struct Commands {
    allowed: Vec<u32>,
    publisher: Option<Publisher<OperatorCommand>>,
    in_flight: Vec<InFlight>,
    /// Counters.
    pub count: CommandCount,
}

impl core::fmt::Debug for Commands {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Commands")
            .field("allowed", &self.allowed_names())
            .field("in_flight", &self.in_flight.len())
            .field("count", &self.count)
            .finish()
    }
}

impl Commands {
    /// `publisher` must be `Some` exactly when `allowed` is not empty.
    pub fn new(allowed: Vec<u32>, publisher: Option<Publisher<OperatorCommand>>) -> Commands {
        Commands {
            allowed,
            publisher,
            in_flight: Vec::new(),
            count: CommandCount::default(),
        }
    }

    /// The allowed commands' names.
    pub fn allowed_names(&self) -> Vec<&'static str> {
        self.allowed
            .iter()
            .filter_map(|c| command_name(*c))
            .collect()
    }

    /// Handles one request; `status` is control's last status the bridge saw.
    pub fn request(&mut self, query: zenoh::query::Query, status: Option<&ControlStatus>) {
        let name = query
            .key_expr()
            .as_str()
            .rsplit('/')
            .next()
            .unwrap_or("")
            .to_string();
        let code = COMMAND_NAMES
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, c)| *c);
        let refuse = |why: String| {
            tracing::warn!("remote command `{name}` refused: {why}");
            let body = serde_json::json!({"command": name, "accepted": false, "reason": why});
            let _ = query.reply_err(body.to_string()).wait();
        };
        let Some(code) = code else {
            self.count.refused += 1;
            refuse("unknown command (estop, estop_release, enable)".into());
            return;
        };
        let Some(publisher) = self
            .publisher
            .as_mut()
            .filter(|_| self.allowed.contains(&code))
        else {
            self.count.refused += 1;
            refuse(if self.allowed.is_empty() {
                "remote commands are off on this bridge (the manifest enables them with \
                 --remote-commands)"
                    .into()
            } else {
                format!(
                    "not allowed here (allowed: {})",
                    self.allowed_names().join(", ")
                )
            });
            return;
        };
        if self.in_flight.len() >= MAX_IN_FLIGHT {
            self.count.refused += 1;
            refuse(format!("{MAX_IN_FLIGHT} commands already wait for control"));
            return;
        }
        let now = monotonic_ns();
        let cmd = OperatorCommand {
            command: code,
            ..Default::default()
        };
        if let Err(e) = publisher.publish(cmd, now) {
            self.count.refused += 1;
            refuse(format!("cannot publish it on the bus: {e:?}"));
            return;
        }
        self.count.forwarded += 1;
        tracing::info!("remote command `{name}` published on the bus");
        self.in_flight.push(InFlight {
            query,
            code,
            taken_before: status.map_or(0, |s| s.operator_commands),
            deadline_ns: now + COMMAND_WAIT.as_nanos() as u64,
        });
    }

    /// Replies to the requests control has carried out, or whose wait is over.
    pub fn settle(&mut self, status: Option<&ControlStatus>, now_ns: u64) {
        let mut i = 0;
        while i < self.in_flight.len() {
            let f = &self.in_flight[i];
            let taken = status.is_some_and(|s| s.operator_commands > f.taken_before);
            let done = taken && status.is_some_and(|s| s.shows(f.code));
            if done || now_ns >= f.deadline_ns {
                let f = self.in_flight.swap_remove(i);
                if done {
                    self.count.done += 1;
                }
                let mut json = Vec::new();
                let status_json = status.and_then(|s| {
                    logger::Sample::ControlStatus(*s)
                        .write_json(&mut json)
                        .ok()?;
                    serde_json::from_slice::<serde_json::Value>(&json).ok()
                });
                let body = serde_json::json!({
                    "command": command_name(f.code),
                    "accepted": true,
                    "taken": taken,
                    "done": done,
                    "status": status_json,
                });
                let _ = f
                    .query
                    .reply(f.query.key_expr().clone(), body.to_string())
                    .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                    .wait();
            } else {
                i += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_list_is_checked_and_always_holds_the_estop() {
        assert!(parse_remote_commands(&[]).unwrap().is_empty());
        assert_eq!(
            parse_remote_commands(&["estop".into(), "release".into()]).unwrap(),
            [operator_commands::ESTOP, operator_commands::ESTOP_RELEASE]
        );
        let e = parse_remote_commands(&["enable".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("e-stop must be allowed"), "{e}");
        let e = parse_remote_commands(&["estop".into(), "walk".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("walk"), "{e}");
        assert_eq!(command_name(operator_commands::ENABLE), Some("enable"));
    }
}
