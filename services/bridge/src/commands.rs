//! Remote operator commands: off unless the manifest opts in (`--remote-commands`, with the
//! operators allowed to send them, `--remote-operators`), never actions or joint targets.
//!
//! A remote operator sends a Zenoh `get` on `apf/<robot>/<bus>/command/<name>` (`estop`,
//! `estop_release`, `enable`; the key exactly, no wildcard) with a JSON payload `{"nonce"}`
//! (1 to 64 letters, digits, `_` or `-`, fresh for each request). Zenoh's access control
//! (written by the bridge, [`crate::access`]) lets the get through only from a named operator.
//! The bridge answers every request that reaches it, each reply naming the `robot`, the `bus`
//! and echoing the `nonce`:
//!
//! - refused (a Zenoh error reply, JSON `{"robot", "bus", "nonce", "command", "accepted":
//!   false, "reason"}`) when remote commands are off, the command is not on the list, the key
//!   or the nonce is not as above, or too many are in flight; nothing is published on the bus;
//! - otherwise it publishes the [`OperatorCommand`] on the bus (stamped with the bridge's own
//!   clock: a remote clock is not trusted; control judges it as any local `apf estop`) and
//!   replies once control's status shows the command taken and carried out, or after
//!   [`COMMAND_WAIT`]: `{"robot", "bus", "nonce", "command", "accepted": true, "taken",
//!   "done", "status"}`, `status` being control's last status as the logger's JSON.
//!
//! A remote `enable` holds only while its operator keeps a deadman: `get`s on
//! `apf/<robot>/<bus>/command/hold` ([`HOLD_KEY`]) carrying the enable's nonce, which `apf
//! enable --remote` sends 10 times a second until it is stopped (each answered `{"robot",
//! "bus", "nonce", "command": "hold", "held"}`; through the same access control as the
//! commands, so only an operator's count). When none has arrived for
//! `--deadman-ms` ([`DEADMAN_MS`] by default), the bridge publishes an e-stop on the bus (the
//! same path as a remote `estop`), so control damps and latches. The last remote enable's
//! operator holds; an enable replaces the hold of the one before. The bridge also publishes
//! that e-stop when it stops while a hold is on, and, having left a file in the run folder
//! ([`HOLD_FILE`]) while one is on, when it starts again after dying with one.
//!
//! When remote commands are on, the e-stop is always among them ([`parse_remote_commands`]
//! refuses a list without it).

use anyhow::bail;
use shm_types::{ControlStatus, OperatorCommand, Publisher, monotonic_ns, operator_commands};
use std::path::PathBuf;
use std::time::Duration;
use zenoh::Wait as _;

/// The deadman's default limit, ms: a remote enable's operator silent this long damps the
/// robot.
pub const DEADMAN_MS: u64 = 200;

/// The deadman's key-expression chunks under `apf/<robot>/<bus>/`: a `get`, like a command.
pub const HOLD_KEY: &str = "command/hold";
const HOLD_NAME: &str = "hold";

/// In the run folder while a remote enable is held: a bridge that starts and finds it e-stops.
pub const HOLD_FILE: &str = "bridge-remote-hold";

/// Who answers: named in every reply, so a remote tool can tell its robot's answer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    /// `--robot`.
    pub robot: String,
    /// The bus root.
    pub bus: String,
}

/// A request's nonce: 1 to 64 letters, digits, `_` or `-`, from the payload `{"nonce": ..}`.
pub fn parse_nonce(payload: &[u8]) -> Option<String> {
    let v: serde_json::Value = serde_json::from_slice(payload).ok()?;
    let n = v.get("nonce")?.as_str()?;
    (!n.is_empty()
        && n.len() <= 64
        && n.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-'))
    .then(|| n.to_string())
}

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
    /// E-stops the bridge published because a remote enable's deadman stopped (or the bridge
    /// stopped, or started after dying, with one held).
    pub deadman_estops: u64,
}

struct InFlight {
    query: zenoh::query::Query,
    nonce: String,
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
    me: Identity,
    deadman_ns: u64,
    /// The held remote enable: its nonce and when its deadman last arrived.
    hold: Option<(String, u64)>,
    /// Deadman requests since the hold began: all, and those with its nonce (for the log).
    beats: (u64, u64),
    hold_file: Option<PathBuf>,
    /// Counters.
    pub count: CommandCount,
}

impl core::fmt::Debug for Commands {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Commands")
            .field("allowed", &self.allowed_names())
            .field("in_flight", &self.in_flight.len())
            .field("held", &self.hold.is_some())
            .field("count", &self.count)
            .finish()
    }
}

impl Commands {
    /// `publisher` must be `Some` exactly when `allowed` is not empty; `deadman` is how long
    /// a held enable lasts without its deadman; `hold_file` marks a held enable on disk (the
    /// run folder's [`HOLD_FILE`]).
    pub fn new(
        allowed: Vec<u32>,
        publisher: Option<Publisher<OperatorCommand>>,
        me: Identity,
        deadman: Duration,
        hold_file: Option<PathBuf>,
    ) -> Commands {
        Commands {
            allowed,
            publisher,
            in_flight: Vec::new(),
            me,
            deadman_ns: deadman.as_nanos() as u64,
            hold: None,
            beats: (0, 0),
            hold_file,
            count: CommandCount::default(),
        }
    }

    /// Whether a remote enable is held.
    pub fn held(&self) -> bool {
        self.hold.is_some()
    }

    /// At start: a hold file left by a bridge that died holding a remote enable means nobody
    /// holds it now: e-stop.
    pub fn damp_orphaned_hold(&mut self) {
        if let Some(path) = &self.hold_file
            && path.exists()
        {
            self.hold = Some((String::new(), 0));
            self.damp_held(monotonic_ns(), "the bridge before this one died holding it");
        }
    }

    /// A deadman with `nonce`: refreshes the hold whose enable carried it; whether it did.
    pub fn hold_beat(&mut self, nonce: &str, now_ns: u64) -> bool {
        self.beats.0 += 1;
        match self.hold.as_mut() {
            Some((n, last)) if n == nonce => {
                self.beats.1 += 1;
                *last = now_ns;
                true
            }
            _ => false,
        }
    }

    /// E-stops when the held enable's deadman is older than the limit.
    pub fn check_deadman(&mut self, now_ns: u64) {
        if let Some((_, last)) = self.hold
            && now_ns.saturating_sub(last) > self.deadman_ns
        {
            let silent_ms = now_ns.saturating_sub(last) / 1_000_000;
            let (all, ours) = self.beats;
            self.damp_held(
                now_ns,
                &format!(
                    "no deadman from the operator for {silent_ms} ms; {ours} of {all} deadman \
                     requests since the enable carried its nonce"
                ),
            );
        }
    }

    /// Ends a held remote enable with an e-stop on the bus (nothing when none is held).
    pub fn damp_held(&mut self, now_ns: u64, why: &str) {
        if self.hold.take().is_none() {
            return;
        }
        let cmd = OperatorCommand {
            command: operator_commands::ESTOP,
            ..Default::default()
        };
        match self.publisher.as_mut().map(|p| p.publish(cmd, now_ns)) {
            Some(Ok(_)) => {
                self.count.deadman_estops += 1;
                tracing::warn!("remote enable no longer held ({why}): e-stop published");
            }
            Some(Err(e)) => {
                tracing::error!("remote enable no longer held ({why}): the e-stop failed: {e:?}")
            }
            None => tracing::error!("remote enable no longer held ({why}): no command publisher"),
        }
        if let Some(path) = &self.hold_file
            && let Err(e) = std::fs::remove_file(path)
            && e.kind() != std::io::ErrorKind::NotFound
        {
            tracing::error!("{}: {e}", path.display());
        }
    }

    fn start_hold(&mut self, nonce: &str, now_ns: u64) {
        self.hold = Some((nonce.to_string(), now_ns));
        self.beats = (0, 0);
        if let Some(path) = &self.hold_file
            && let Err(e) = std::fs::write(path, format!("{nonce}\n"))
        {
            tracing::error!("{}: {e}", path.display());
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
        let key = query.key_expr().as_str().to_string();
        let prefix = format!("apf/{}/{}/command/", self.me.robot, self.me.bus);
        let name = key.strip_prefix(&prefix).unwrap_or("").to_string();
        let nonce = query.payload().and_then(|p| parse_nonce(&p.to_bytes()));
        if name == HOLD_NAME {
            self.reply_hold(&query, nonce);
            return;
        }
        let forwarded = self
            .check(&name, &prefix, nonce.as_deref())
            .and_then(|(code, nonce)| self.forward(&name, code, nonce.to_string()));
        match forwarded {
            Ok((code, nonce, now)) => self.in_flight.push(InFlight {
                query,
                nonce,
                code,
                taken_before: status.map_or(0, |s| s.operator_commands),
                deadline_ns: now + COMMAND_WAIT.as_nanos() as u64,
            }),
            Err(why) => {
                self.count.refused += 1;
                tracing::warn!("remote command `{key}` refused: {why}");
                let body = serde_json::json!({
                    "robot": self.me.robot, "bus": self.me.bus, "nonce": nonce,
                    "command": name, "accepted": false, "reason": why,
                });
                let _ = query.reply_err(body.to_string()).wait();
            }
        }
    }

    /// A deadman request: refreshes the hold when it carries the held enable's nonce, and
    /// says whether it did.
    fn reply_hold(&mut self, query: &zenoh::query::Query, nonce: Option<String>) {
        let now = monotonic_ns();
        let held = match &nonce {
            Some(n) => self.hold_beat(n, now),
            None => false,
        };
        let body = serde_json::json!({
            "robot": self.me.robot, "bus": self.me.bus, "nonce": nonce,
            "command": HOLD_NAME, "held": held,
        });
        let _ = query
            .reply(query.key_expr().clone(), body.to_string())
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
            .wait();
    }

    /// A command request's code and nonce, or why it is refused: not a command key, no
    /// nonce, not allowed here, or too many in flight.
    fn check<'n>(
        &self,
        name: &str,
        prefix: &str,
        nonce: Option<&'n str>,
    ) -> Result<(u32, &'n str), String> {
        let code = COMMAND_NAMES
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, c)| *c)
            .ok_or_else(|| {
                format!("not a command key: {prefix}<estop|estop_release|enable>, no wildcard")
            })?;
        let nonce = nonce.ok_or_else(|| {
            "no nonce: the payload must be {\"nonce\": \"<1 to 64 of A-Z a-z 0-9 _ ->\"}"
                .to_string()
        })?;
        if self.publisher.is_none() || !self.allowed.contains(&code) {
            return Err(if self.allowed.is_empty() {
                "remote commands are off on this bridge (the manifest enables them with \
                 --remote-commands)"
                    .into()
            } else {
                format!(
                    "not allowed here (allowed: {})",
                    self.allowed_names().join(", ")
                )
            });
        }
        if self.in_flight.len() >= MAX_IN_FLIGHT {
            return Err(format!("{MAX_IN_FLIGHT} commands already wait for control"));
        }
        Ok((code, nonce))
    }

    /// Publishes an allowed command on the bus (an enable starts a hold); its code, nonce and
    /// when it was published, or why it could not be.
    fn forward(
        &mut self,
        name: &str,
        code: u32,
        nonce: String,
    ) -> Result<(u32, String, u64), String> {
        let publisher = self
            .publisher
            .as_mut()
            .ok_or_else(|| "no command publisher".to_string())?;
        let now = monotonic_ns();
        let cmd = OperatorCommand {
            command: code,
            ..Default::default()
        };
        publisher
            .publish(cmd, now)
            .map_err(|e| format!("cannot publish it on the bus: {e:?}"))?;
        self.count.forwarded += 1;
        tracing::info!("remote command `{name}` published on the bus");
        if code == operator_commands::ENABLE {
            self.start_hold(&nonce, now);
        }
        Ok((code, nonce, now))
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
                    "robot": self.me.robot,
                    "bus": self.me.bus,
                    "nonce": f.nonce,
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

    /// The deadman over a real bus: beats with the enable's nonce hold it, a beat with another
    /// nonce does not, and the first check past the limit publishes one e-stop and ends the
    /// hold (its file too); a bridge that starts and finds the file e-stops at once.
    #[test]
    fn a_silent_deadman_publishes_one_estop_on_the_bus() {
        let root = format!("apf-bridge-deadman-{}", std::process::id());
        let bus = shm_types::Bus::new(&root, "bridge-unit").unwrap();
        let service = bus.operator_command().unwrap();
        let sub = service.subscriber(16).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join(HOLD_FILE);
        let me = Identity {
            robot: "r".into(),
            bus: root.clone(),
        };
        let mut c = Commands::new(
            vec![operator_commands::ESTOP, operator_commands::ENABLE],
            Some(service.publisher(shm_types::PublisherId::BRIDGE).unwrap()),
            me.clone(),
            Duration::from_millis(200),
            Some(file.clone()),
        );
        let ms = 1_000_000u64;
        let t0 = 1_000 * ms;
        c.start_hold("n1", t0);
        assert!(c.held() && file.exists());
        // Beats 150 ms apart hold it past several limits' worth of time.
        for i in 1..=5 {
            assert!(c.hold_beat("n1", t0 + i * 150 * ms));
            c.check_deadman(t0 + i * 150 * ms + 199 * ms);
        }
        assert!(c.held());
        assert_eq!(
            sub.recv().unwrap(),
            None,
            "an e-stop while the deadman beat"
        );
        // Another request's nonce does not hold it.
        let last = t0 + 750 * ms;
        assert!(!c.hold_beat("n2", last + 100 * ms));
        c.check_deadman(last + 200 * ms);
        assert!(c.held(), "at the limit: still held");
        c.check_deadman(last + 201 * ms);
        assert!(!c.held() && !file.exists());
        let estop = sub.recv().unwrap().expect("the e-stop on the bus");
        assert_eq!(estop.command, operator_commands::ESTOP);
        assert_eq!(sub.recv().unwrap(), None, "one e-stop only");
        c.check_deadman(last + 10_000 * ms);
        assert_eq!(sub.recv().unwrap(), None);
        assert_eq!(c.count.deadman_estops, 1);
        // A bridge restarted after dying with a hold on finds the file and e-stops.
        std::fs::write(&file, "n3\n").unwrap();
        let mut again = Commands::new(
            vec![operator_commands::ESTOP, operator_commands::ENABLE],
            Some(service.publisher(shm_types::PublisherId::BRIDGE).unwrap()),
            me,
            Duration::from_millis(200),
            Some(file.clone()),
        );
        again.damp_orphaned_hold();
        assert_eq!(
            sub.recv().unwrap().map(|c| c.command),
            Some(operator_commands::ESTOP)
        );
        assert!(!file.exists());
    }

    #[test]
    fn a_nonce_is_short_plain_and_required() {
        assert_eq!(
            parse_nonce(br#"{"nonce": "a1-_Z"}"#).as_deref(),
            Some("a1-_Z")
        );
        for bad in [
            &br#"{"nonce": ""}"#[..],
            br#"{"nonce": "a b"}"#,
            br#"{"nonce": 7}"#,
            br#"{}"#,
            b"nonce",
        ] {
            assert_eq!(parse_nonce(bad), None, "{}", String::from_utf8_lossy(bad));
        }
        let long = format!(r#"{{"nonce": "{}"}}"#, "a".repeat(65));
        assert_eq!(parse_nonce(long.as_bytes()), None);
    }
}
