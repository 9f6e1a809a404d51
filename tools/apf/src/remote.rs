//! Watching and commanding a set from another machine, through its telemetry bridge over
//! Zenoh (`apf status --remote`, `apf monitor --remote`, `apf estop --remote`, `apf enable
//! --remote`).
//!
//! These tools connect to an endpoint the bridge listens on (or a Zenoh router it connects
//! to) and find bridges by a `get` on `apf/<robot>/<bus>/bridge`. What they show comes only
//! from what the bridge publishes: the logger's JSON, decoded here by field name (a Zenoh user
//! without our code can do the same), and the set's budgets from the `set.json` `apf up`
//! wrote. Nothing of the robot's machine is read: processes come from their heartbeats (no CPU
//! or memory figures), and there is no contention reading.

use crate::RemoteArgs;
use crate::monitor::{SetView, Snapshot, View};
use crate::status::ProcessRow;
use anyhow::{Context as _, bail};
use bridge::zenoh;
use serde::Serialize;
use serde_json::Value;
use shm_types::{ControlStatus, Heartbeat, LatencySnapshot, Message, fixed_str, heartbeat_states};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use zenoh::Wait as _;

/// How long a `get` waits for replies.
const GET_TIMEOUT: Duration = Duration::from_secs(3);

/// A Zenoh session connected to `endpoint` (client mode: it fails at once when nothing
/// answers there; no multicast scouting, no listening).
pub fn open(
    endpoint: &str,
    config_file: Option<&std::path::Path>,
) -> anyhow::Result<zenoh::Session> {
    let mut config = match config_file {
        Some(p) => zenoh::Config::from_file(p)
            .map_err(|e| anyhow::anyhow!("zenoh config {}: {e}", p.display()))?,
        None => zenoh::Config::default(),
    };
    let set = |c: &mut zenoh::Config, key: &str, value: &str| {
        c.insert_json5(key, value)
            .map_err(|e| anyhow::anyhow!("zenoh config {key}: {e}"))
    };
    set(&mut config, "mode", "\"client\"")?;
    set(&mut config, "scouting/multicast/enabled", "false")?;
    set(
        &mut config,
        "connect/endpoints",
        &serde_json::to_string(&[endpoint]).expect("a string serialises"),
    )?;
    zenoh::open(config).wait().map_err(|e| {
        anyhow::anyhow!(
            "cannot reach a bridge at {endpoint}: {e} (is `apf up --bridge {endpoint}` running \
             there, listening on an address this machine reaches?)"
        )
    })
}

/// One bridge as `apf status --remote` lists it: its own `bridge` reply.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BridgeRow {
    /// The robot's name.
    pub robot: String,
    /// The bus root.
    pub bus: String,
    /// What the bridge said of itself (its `BridgeInfo` JSON).
    pub info: Value,
    /// With `--window`: samples a second per topic, as they arrived here.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub rates_hz: BTreeMap<String, f64>,
    /// With `--window`: samples a second per topic the bridge put on Zenoh over about the
    /// same window (its `published` counters); fewer arriving here is loss on the way.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub published_hz: BTreeMap<String, f64>,
}

/// Per topic, samples a second the bridge published between two of its `bridge` replies.
fn published_rates(before: &Value, after: &Value) -> BTreeMap<String, f64> {
    let up = |v: &Value| v.get("uptime_s").and_then(Value::as_f64).unwrap_or(0.0);
    let span = up(after) - up(before);
    let Some(topics) = after.get("topics").and_then(Value::as_object) else {
        return BTreeMap::new();
    };
    topics
        .iter()
        .filter(|_| span > 0.0)
        .map(|(t, c)| {
            let n = |v: &Value| v.get("published").and_then(Value::as_u64).unwrap_or(0);
            let was = before.get("topics").and_then(|ts| ts.get(t)).map_or(0, n);
            (t.clone(), n(c).saturating_sub(was) as f64 / span)
        })
        .collect()
}

/// Every bridge the session reaches, optionally only `robot`'s and `bus`'s.
pub fn bridges(
    session: &zenoh::Session,
    robot: Option<&str>,
    bus: Option<&str>,
) -> anyhow::Result<Vec<BridgeRow>> {
    let key = format!("apf/{}/{}/bridge", robot.unwrap_or("*"), bus.unwrap_or("*"));
    let replies = session
        .get(&key)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(GET_TIMEOUT)
        .wait()
        .map_err(|e| anyhow::anyhow!("get {key}: {e}"))?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv() {
        let Ok(sample) = reply.result() else { continue };
        let parts: Vec<&str> = sample.key_expr().as_str().split('/').collect();
        let (Some(robot), Some(bus)) = (parts.get(1), parts.get(2)) else {
            continue;
        };
        let info: Value = serde_json::from_slice(&sample.payload().to_bytes())
            .unwrap_or_else(|e| Value::String(format!("not JSON: {e}")));
        out.push(BridgeRow {
            robot: robot.to_string(),
            bus: bus.to_string(),
            info,
            rates_hz: BTreeMap::new(),
            published_hz: BTreeMap::new(),
        });
    }
    out.sort_by(|a, b| (&a.robot, &a.bus).cmp(&(&b.robot, &b.bus)));
    out.dedup_by(|a, b| a.robot == b.robot && a.bus == b.bus);
    Ok(out)
}

/// The one bridge `robot` and `bus` name (either may be left out when only one matches).
pub fn pick(
    session: &zenoh::Session,
    robot: Option<&str>,
    bus: Option<&str>,
) -> anyhow::Result<(String, String)> {
    let rows = bridges(session, robot, bus)?;
    match rows.as_slice() {
        [one] => Ok((one.robot.clone(), one.bus.clone())),
        [] => bail!(
            "no bridge answers for robot {} bus {} (a get on apf/{}/{}/bridge had no reply)",
            robot.unwrap_or("*"),
            bus.unwrap_or("*"),
            robot.unwrap_or("*"),
            bus.unwrap_or("*"),
        ),
        many => bail!(
            "{} sets answer: {}; pick one with --robot and --bus",
            many.len(),
            many.iter()
                .map(|r| format!("{}/{}", r.robot, r.bus))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// `apf status --remote`: every robot and bus the endpoint reaches; with `window`, also how
/// many samples a second of each topic arrive here.
pub fn status(
    args: &RemoteArgs,
    bus: Option<&str>,
    window: Option<Duration>,
    json: bool,
) -> anyhow::Result<()> {
    let endpoint = args
        .remote
        .as_deref()
        .context("--remote is required here")?;
    let session = open(endpoint, args.zenoh_config.as_deref())?;
    let mut rows = bridges(&session, args.robot.as_deref(), bus)?;
    if let Some(window) = window {
        let rates = topic_rates(&session, args.robot.as_deref(), bus, window)?;
        let after = bridges(&session, args.robot.as_deref(), bus)?;
        for r in &mut rows {
            if let Some(a) = after.iter().find(|a| a.robot == r.robot && a.bus == r.bus) {
                r.published_hz = published_rates(&r.info, &a.info);
                r.info = a.info.clone();
            }
            let prefix = format!("apf/{}/{}/", r.robot, r.bus);
            r.rates_hz = rates
                .iter()
                .filter_map(|(k, hz)| Some((k.strip_prefix(&prefix)?.to_string(), *hz)))
                .collect();
        }
    }
    let _ = session.close().wait();
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else if rows.is_empty() {
        println!("no bridge answers at {endpoint}");
    } else {
        for r in &rows {
            let up = r
                .info
                .get("uptime_s")
                .and_then(Value::as_f64)
                .unwrap_or(0.0);
            let commands = r
                .info
                .get("remote_commands")
                .and_then(Value::as_array)
                .map(|a| {
                    a.iter()
                        .filter_map(Value::as_str)
                        .collect::<Vec<_>>()
                        .join(",")
                })
                .filter(|s| !s.is_empty())
                .unwrap_or_else(|| "off".into());
            println!(
                "robot {}  bus {}  bridge up {up:.0} s  remote commands {commands}",
                r.robot, r.bus
            );
            if !r.rates_hz.is_empty() {
                println!("  {:<16} {:>10} {:>12}", "topic", "arrived", "published");
            }
            for (topic, hz) in &r.rates_hz {
                let published = r
                    .published_hz
                    .get(topic)
                    .map_or_else(|| "-".to_string(), |p| format!("{p:.2} Hz"));
                println!(
                    "  {topic:<16} {:>10} {published:>12}",
                    format!("{hz:.2} Hz")
                );
            }
        }
    }
    if rows.is_empty() {
        bail!("no bridge answers at {endpoint}");
    }
    Ok(())
}

/// Samples a second per key under `apf/<robot>/<bus>/<topic>`, measured over `window`:
/// (arrivals − 1) over the time between the first and the last.
pub fn topic_rates(
    session: &zenoh::Session,
    robot: Option<&str>,
    bus: Option<&str>,
    window: Duration,
) -> anyhow::Result<BTreeMap<String, f64>> {
    let key = format!("apf/{}/{}/*", robot.unwrap_or("*"), bus.unwrap_or("*"));
    let sub = session
        .declare_subscriber(&key)
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribe {key}: {e}"))?;
    let mut seen: BTreeMap<String, (u64, Instant, Instant)> = BTreeMap::new();
    let end = Instant::now() + window;
    while let Some(left) = end.checked_duration_since(Instant::now()) {
        let Ok(Some(sample)) = sub.recv_timeout(left) else {
            continue;
        };
        let now = Instant::now();
        let e = seen
            .entry(sample.key_expr().as_str().to_string())
            .or_insert((0, now, now));
        e.0 += 1;
        e.2 = now;
    }
    Ok(seen
        .into_iter()
        .filter(|(k, _)| !k.ends_with("/bridge"))
        .map(|(k, (n, first, last))| {
            let span = last.duration_since(first).as_secs_f64();
            (
                k,
                if n > 1 && span > 0.0 {
                    (n - 1) as f64 / span
                } else {
                    0.0
                },
            )
        })
        .collect())
}

// --- Decoding the logger's JSON -----------------------------------------------------------

fn u(v: &Value, key: &str) -> u64 {
    v.get(key).and_then(Value::as_u64).unwrap_or(0)
}

/// A bus sample of `topic` from the JSON the bridge forwards (the logger's encoding), read by
/// the logger's own decoder: every field, checked; `None` if it is not that topic's JSON.
fn decode(topic: &str, v: &Value) -> Option<logger::Sample> {
    let i = logger::BUS_TOPICS.iter().position(|t| *t == topic)?;
    logger::Sample::from_json(i, v).ok()
}

/// A `latency` sample from its JSON.
pub fn decode_latency(v: &Value) -> Option<LatencySnapshot> {
    match decode(LatencySnapshot::TOPIC, v)? {
        logger::Sample::Latency(s) => Some(s),
        _ => None,
    }
}

/// A `control_status` sample from its JSON.
pub fn decode_status(v: &Value) -> Option<ControlStatus> {
    match decode(ControlStatus::TOPIC, v)? {
        logger::Sample::ControlStatus(s) => Some(s),
        _ => None,
    }
}

/// A `heartbeat` sample from its JSON.
pub fn decode_heartbeat(v: &Value) -> Option<Heartbeat> {
    match decode(Heartbeat::TOPIC, v)? {
        logger::Sample::Heartbeat(h) => Some(h),
        _ => None,
    }
}

// --- apf monitor --remote -------------------------------------------------------------------

/// A process is shown alive while its heartbeats (10 a second) arrive within this.
const HEARTBEAT_FRESH: Duration = Duration::from_secs(1);

/// The monitor's view fed over Zenoh.
pub struct RemoteWatcher {
    session: zenoh::Session,
    robot: String,
    view: View,
    subs: Vec<(
        &'static str,
        zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    )>,
    /// Control's last status, and when it arrived here: the robot's clock then.
    status_at: Option<(u64, Instant)>,
    /// Per process: its last heartbeat and when it arrived (control's status stands for
    /// control's).
    heartbeats: BTreeMap<String, (Heartbeat, Instant)>,
    last_arrival: Option<Instant>,
}

impl core::fmt::Debug for RemoteWatcher {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("RemoteWatcher")
            .field("robot", &self.robot)
            .field("bus", &self.view.set.bus)
            .finish()
    }
}

impl RemoteWatcher {
    /// Connects, finds the set and subscribes to what the monitor shows.
    pub fn attach(args: &RemoteArgs, bus: Option<&str>) -> anyhow::Result<RemoteWatcher> {
        let endpoint = args
            .remote
            .as_deref()
            .context("--remote is required here")?;
        let session = open(endpoint, args.zenoh_config.as_deref())?;
        let (robot, bus) = pick(&session, args.robot.as_deref(), bus)?;
        let set_key = format!("apf/{robot}/{bus}/set");
        let mut set = SetView {
            bus: bus.clone(),
            run_dir: format!("(on {robot}, via {endpoint})"),
            budget_note: Some(format!("no reply to a get on {set_key}")),
            ..SetView::default()
        };
        let replies = session
            .get(&set_key)
            .timeout(GET_TIMEOUT)
            .wait()
            .map_err(|e| anyhow::anyhow!("get {set_key}: {e}"))?;
        if let Ok(reply) = replies.recv() {
            match reply.result() {
                Ok(sample) => match serde_json::from_slice::<SetView>(&sample.payload().to_bytes())
                {
                    Ok(s) => {
                        set = SetView {
                            run_dir: format!("{} on {robot}", s.run_dir),
                            ..s
                        }
                    }
                    Err(e) => set.budget_note = Some(format!("{set_key}: not a set view: {e}")),
                },
                Err(e) => {
                    set.budget_note = Some(format!(
                        "{set_key}: {}",
                        String::from_utf8_lossy(&e.payload().to_bytes())
                    ))
                }
            }
        }
        let mut subs = Vec::new();
        for topic in [
            "latency",
            "control_status",
            "heartbeat",
            "imu",
            "joint_state",
        ] {
            let key = format!("apf/{robot}/{bus}/{topic}");
            let sub = session
                .declare_subscriber(&key)
                .wait()
                .map_err(|e| anyhow::anyhow!("subscribe {key}: {e}"))?;
            subs.push((topic, sub));
        }
        Ok(RemoteWatcher {
            session,
            robot,
            view: View {
                set,
                ..View::default()
            },
            subs,
            status_at: None,
            heartbeats: BTreeMap::new(),
            last_arrival: None,
        })
    }

    /// Takes everything that arrived.
    pub fn poll(&mut self) {
        for (topic, sub) in &self.subs {
            while let Ok(Some(sample)) = sub.try_recv() {
                let Ok(v) = serde_json::from_slice::<Value>(&sample.payload().to_bytes()) else {
                    continue;
                };
                let now = Instant::now();
                self.last_arrival = Some(now);
                match *topic {
                    "latency" => {
                        if let Some(s) = decode_latency(&v) {
                            self.view.latency(s);
                        }
                    }
                    "control_status" => {
                        if let Some(s) = decode_status(&v) {
                            self.status_at = Some((s.header.publish_time_ns, now));
                            let control = Heartbeat {
                                process: fixed_str("control"),
                                pid: 0,
                                ..Default::default()
                            };
                            self.heartbeats.insert("control".into(), (control, now));
                            self.view.last_status = Some(s);
                        }
                    }
                    "heartbeat" => {
                        if let Some(h) = decode_heartbeat(&v) {
                            self.view.heartbeat(&h);
                            self.heartbeats
                                .insert(h.process_name().to_string(), (h, now));
                        }
                    }
                    "imu" => self.view.imu_errors = (u(&v, "crc_errors"), u(&v, "framing_errors")),
                    "joint_state" => {
                        self.view.joint_errors = (u(&v, "crc_errors"), u(&v, "framing_errors"))
                    }
                    _ => {}
                }
            }
        }
        self.view.rows = self
            .heartbeats
            .iter()
            .map(|(name, (h, at))| {
                let alive = at.elapsed() < HEARTBEAT_FRESH;
                ProcessRow {
                    name: name.clone(),
                    pid: (h.pid != 0).then_some(h.pid),
                    alive,
                    restarts: 0,
                    // Not measured from here: null in the JSON, "-" on screen.
                    cpu_percent: f64::NAN,
                    rss_bytes: 0,
                    state: if !alive {
                        "-".into()
                    } else if h.state == heartbeat_states::FAILING {
                        "failing".into()
                    } else {
                        "running".into()
                    },
                }
            })
            .collect();
    }

    /// The screen: "now" on the robot's clock is control's last status time plus the time
    /// since it arrived here.
    pub fn snapshot(&self) -> Snapshot {
        let now = self.status_at.map_or(0, |(t, at)| {
            t.saturating_add(at.elapsed().as_nanos() as u64)
        });
        let alive = self
            .last_arrival
            .is_some_and(|t| t.elapsed() < Duration::from_secs(2));
        self.view.snapshot(now, alive)
    }

    /// The budgets' note, for the screen.
    pub fn budget_note(&self) -> Option<&str> {
        self.view.set.budget_note.as_deref()
    }

    /// Closes the session.
    pub fn close(self) {
        let _ = self.session.close().wait();
    }
}

/// `apf monitor --remote --once --json`: collects for `collect`, prints one snapshot.
pub fn monitor_once_json(
    args: &RemoteArgs,
    bus: Option<&str>,
    collect: Duration,
) -> anyhow::Result<()> {
    let mut w = RemoteWatcher::attach(args, bus)?;
    let end = Instant::now() + collect;
    while Instant::now() < end {
        w.poll();
        std::thread::sleep(Duration::from_millis(50));
    }
    w.poll();
    println!("{}", serde_json::to_string_pretty(&w.snapshot())?);
    w.close();
    Ok(())
}

impl crate::monitor::Source for RemoteWatcher {
    fn poll(&mut self) {
        RemoteWatcher::poll(self)
    }
    fn snapshot(&self) -> Snapshot {
        RemoteWatcher::snapshot(self)
    }
    fn budget_note(&self) -> Option<&str> {
        RemoteWatcher::budget_note(self)
    }
}

/// `apf monitor --remote`: the terminal UI over Zenoh.
pub fn monitor_tui(args: &RemoteArgs, bus: Option<&str>) -> anyhow::Result<()> {
    crate::monitor::tui(RemoteWatcher::attach(args, bus)?)
}

// --- apf estop / enable --remote ------------------------------------------------------------

/// A fresh request nonce: 16 random bytes from the kernel, in hex.
fn new_nonce() -> anyhow::Result<String> {
    use std::io::Read as _;
    let mut b = [0u8; 16];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut b))
        .context("reading /dev/urandom for the request's nonce")?;
    Ok(b.iter().map(|x| format!("{x:02x}")).collect())
}

/// A command reply's body (an error reply's too), if it is JSON from `robot`/`bus` answering
/// `nonce`; else why it is not ours.
fn our_reply(body: &[u8], robot: &str, bus: &str, nonce: &str) -> Result<Value, String> {
    let v: Value = serde_json::from_slice(body).map_err(|e| format!("not JSON: {e}"))?;
    let field = |k: &str| {
        v.get(k)
            .and_then(Value::as_str)
            .unwrap_or("(none)")
            .to_string()
    };
    if field("robot") != robot || field("bus") != bus {
        return Err(format!(
            "from robot {} bus {}, not {robot}/{bus}",
            field("robot"),
            field("bus")
        ));
    }
    if field("nonce") != nonce {
        return Err(format!("for another request (nonce {})", field("nonce")));
    }
    Ok(v)
}

/// The deadman of a remote enable: a `get` of `apf/<robot>/<bus>/command/hold` with
/// `{"nonce"}` every [`DEADMAN_PERIOD`] until `stop` is set (a query, as the commands: the
/// path the bridge's access control lets an operator use).
fn deadman(
    session: &zenoh::Session,
    key: String,
    nonce: &str,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> anyhow::Result<std::thread::JoinHandle<()>> {
    let session = session.clone();
    let body = serde_json::json!({ "nonce": nonce }).to_string();
    std::thread::Builder::new()
        .name("deadman".into())
        .spawn(move || {
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                // Sent on `wait`; the answer is dropped unread (the status says the rest).
                let _ = session
                    .get(&key)
                    .payload(body.as_str())
                    .callback(|_| ())
                    .timeout(Duration::from_secs(1))
                    .wait();
                std::thread::sleep(DEADMAN_PERIOD);
            }
        })
        .context("starting the deadman thread")
}

/// How often `apf enable --remote` sends its deadman (the bridge damps after
/// `bridge::DEADMAN_MS` without one).
pub const DEADMAN_PERIOD: Duration = Duration::from_millis(100);

/// Sends `cmd` through the bridge and reports what control did, as the local command does:
/// the request carries a fresh nonce, and only a reply from the robot and bus picked that
/// echoes it counts (others are reported and ignored); when the reply does not yet show the
/// command carried out, control's status is watched until it does or `timeout` passes. An
/// enable keeps its deadman going until Ctrl-C (SIGINT or SIGTERM); the robot damps when it
/// stops.
pub fn command(
    args: &RemoteArgs,
    bus: Option<&str>,
    cmd: crate::operator::Command,
    timeout: Duration,
) -> anyhow::Result<()> {
    let endpoint = args
        .remote
        .as_deref()
        .context("--remote is required here")?;
    let session = open(endpoint, args.zenoh_config.as_deref())?;
    let result = command_on(&session, args, bus, cmd, timeout);
    let _ = session.close().wait();
    result
}

/// Where a remote command goes: the robot and bus picked, and the request's nonce.
struct Target {
    robot: String,
    bus: String,
    nonce: String,
}

/// A remote enable's deadman thread; dropping it (any early return) stops the deadman, so
/// the bridge damps the robot within its limit.
struct Hold {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Hold {
    /// Starts the deadman for `target`'s enable, or nothing for another command.
    fn start(session: &zenoh::Session, target: &Target, enable: bool) -> anyhow::Result<Self> {
        if !enable {
            return Ok(Self {
                stop: std::sync::Arc::default(),
                thread: None,
            });
        }
        let stop = rt::node::stop_flag()?;
        let thread = deadman(
            session,
            format!("apf/{}/{}/{}", target.robot, target.bus, bridge::HOLD_KEY),
            &target.nonce,
            stop.clone(),
        )?;
        Ok(Self {
            stop,
            thread: Some(thread),
        })
    }

    /// Ctrl-C (SIGINT or SIGTERM) came.
    fn stopped(&self) -> bool {
        self.stop.load(std::sync::atomic::Ordering::Relaxed)
    }
}

impl Drop for Hold {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A control status from a sample of `apf/<robot>/<bus>/control_status`.
fn status_of(sample: &zenoh::sample::Sample) -> Option<ControlStatus> {
    serde_json::from_slice::<Value>(&sample.payload().to_bytes())
        .ok()
        .as_ref()
        .and_then(decode_status)
}

/// One request for `cmd` and the bridge's reply to it (`true` for a plain reply, `false` for
/// an error reply), or `None` when none of ours came by `deadline`.
fn ask(
    session: &zenoh::Session,
    target: &Target,
    cmd: crate::operator::Command,
    deadline: Instant,
) -> anyhow::Result<Option<(bool, Value)>> {
    let name = bridge::command_name(cmd.code()).expect("every command has a name");
    let key = format!("apf/{}/{}/command/{name}", target.robot, target.bus);
    let replies = session
        .get(&key)
        .payload(serde_json::json!({ "nonce": target.nonce }).to_string())
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(deadline.saturating_duration_since(Instant::now()))
        .wait()
        .map_err(|e| anyhow::anyhow!("get {key}: {e}"))?;
    while let Some(left) = deadline.checked_duration_since(Instant::now()) {
        let Ok(Some(r)) = replies.recv_timeout(left) else {
            break;
        };
        let (ok, body) = match r.result() {
            Ok(s) => (true, s.payload().to_bytes().into_owned()),
            Err(e) => (false, e.payload().to_bytes().into_owned()),
        };
        match our_reply(&body, &target.robot, &target.bus, &target.nonce) {
            Ok(v) => return Ok(Some((ok, v))),
            Err(why) => eprintln!("apf {}: ignored a reply {why}", cmd.name()),
        }
    }
    Ok(None)
}

/// The bridge's reply to `cmd`, asked twice at most: a request or its reply lost on the way
/// (the link, or a host that held either side past the wait) is asked again with the same
/// nonce, which is safe for every command (a second e-stop, release or enable changes
/// nothing the first did not).
fn ask_twice(
    session: &zenoh::Session,
    target: &Target,
    cmd: crate::operator::Command,
    wait: Duration,
) -> anyhow::Result<(bool, Value)> {
    for attempt in 1..=2 {
        let asked = Instant::now();
        if let Some(reply) = ask(session, target, cmd, asked + wait)? {
            return Ok(reply);
        }
        if attempt == 1 {
            eprintln!(
                "apf {} (remote): no reply from the bridge of {}/{} within {:.1} s; asking again",
                cmd.name(),
                target.robot,
                target.bus,
                asked.elapsed().as_secs_f64()
            );
        }
    }
    bail!(
        "no reply from the bridge of {}/{} to the {}, asked twice {:.1} s each (not an \
         operator it lets through, or it is gone)",
        target.robot,
        target.bus,
        cmd.name(),
        wait.as_secs_f64()
    )
}

/// What control did with `cmd` as the bridge's reply shows it, watching control's status
/// until `deadline` when the reply does not yet show it carried out; the status that shows
/// it, or what happened instead.
fn outcome(
    target: &Target,
    cmd: crate::operator::Command,
    (ok, v): (bool, Value),
    statuses: &zenoh::pubsub::Subscriber<
        zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>,
    >,
    deadline: Instant,
) -> anyhow::Result<ControlStatus> {
    let (robot, bus) = (&target.robot, &target.bus);
    if !ok {
        bail!(
            "the bridge of {robot}/{bus} refused the {}: {}",
            cmd.name(),
            v.get("reason")
                .and_then(Value::as_str)
                .unwrap_or("(no reason given)")
        );
    }
    let taken = v.get("taken").and_then(Value::as_bool).unwrap_or(false);
    let mut status = v.get("status").and_then(decode_status);
    // Not shown carried out yet: control's status says when it is.
    while taken && !status.is_some_and(|s| crate::operator::done(cmd, &s)) {
        let Some(left) = deadline.checked_duration_since(Instant::now()) else {
            break;
        };
        if let Ok(Some(sample)) = statuses.recv_timeout(left)
            && let Some(s) = status_of(&sample)
        {
            status = Some(s);
        }
    }
    match status {
        Some(s) if taken && crate::operator::done(cmd, &s) => Ok(s),
        Some(s) if taken => bail!(
            "control on {robot}/{bus} took the {} but is {}",
            cmd.name(),
            crate::operator::describe(&s)
        ),
        Some(s) => bail!(
            "the bridge of {robot}/{bus} published the {} but control did not take it within \
             {:?} (it is {})",
            cmd.name(),
            bridge::COMMAND_WAIT,
            crate::operator::describe(&s)
        ),
        None => bail!(
            "the bridge of {robot}/{bus} published the {} but has seen no control status",
            cmd.name()
        ),
    }
}

/// A remote enable after control took it: the deadman goes on until Ctrl-C, or until
/// control leaves the enabled states on its own (an error then).
fn keep_holding(
    target: &Target,
    hold: Hold,
    statuses: &zenoh::pubsub::Subscriber<
        zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>,
    >,
    mut last: ControlStatus,
) -> anyhow::Result<()> {
    let (robot, bus) = (&target.robot, &target.bus);
    println!(
        "holding: the deadman goes to {robot}/{bus} every {} ms until Ctrl-C; the robot \
         damps when it stops",
        DEADMAN_PERIOD.as_millis()
    );
    while !hold.stopped() {
        if let Ok(Some(sample)) = statuses.recv_timeout(DEADMAN_PERIOD)
            && let Some(s) = status_of(&sample)
            // Queued before the reply's: not news.
            && s.header.publish_time_ns > last.header.publish_time_ns
        {
            last = s;
            if !s.shows(shm_types::operator_commands::ENABLE) {
                bail!(
                    "control on {robot}/{bus} is {}: the enable no longer holds",
                    crate::operator::describe(&s)
                );
            }
        }
    }
    drop(hold);
    println!(
        "deadman released: the bridge of {robot}/{bus} e-stops the robot (it was {})",
        crate::operator::describe(&last)
    );
    Ok(())
}

fn command_on(
    session: &zenoh::Session,
    args: &RemoteArgs,
    bus: Option<&str>,
    cmd: crate::operator::Command,
    timeout: Duration,
) -> anyhow::Result<()> {
    let (robot, bus) = pick(session, args.robot.as_deref(), bus)?;
    let target = Target {
        robot,
        bus,
        nonce: new_nonce()?,
    };
    let status_key = format!("apf/{}/{}/control_status", target.robot, target.bus);
    let statuses = session
        .declare_subscriber(&status_key)
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribe {status_key}: {e}"))?;
    // An enable's deadman starts before the request: the bridge's hold begins when it
    // forwards the enable, and must hear from us within its limit whatever the reply waits.
    let enable = cmd == crate::operator::Command::Enable;
    let hold = Hold::start(session, &target, enable)?;
    let wait = timeout.max(bridge::COMMAND_WAIT + Duration::from_secs(1));
    let reply = ask_twice(session, &target, cmd, wait)?;
    let s = outcome(&target, cmd, reply, &statuses, Instant::now() + wait)?;
    println!(
        "apf {} (remote): robot {} bus {} answered: control took it: {}",
        cmd.name(),
        target.robot,
        target.bus,
        crate::operator::describe(&s)
    );
    if !enable {
        return Ok(());
    }
    keep_holding(&target, hold, &statuses, s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_loggers_json_decodes_back_to_the_bus_types() {
        let s = ControlStatus {
            state: 2,
            ticks: 1234,
            missed_ticks: 3,
            estop_latched: 1,
            operator_commands: 7,
            state_since_ns: 99,
            lock_state: shm_types::lock_states::SLEWING,
            lock_phase_error_ns: -4200,
            lock_lead_ns: 150_000,
            lock_losses: 2,
            ..Default::default()
        };
        let mut json = Vec::new();
        logger::Sample::ControlStatus(s)
            .write_json(&mut json)
            .unwrap();
        let v: Value = serde_json::from_slice(&json).unwrap();
        assert_eq!(decode_status(&v), Some(s));
        let l = LatencySnapshot {
            stage: fixed_str("action_delay"),
            count: 10,
            p50_ns: 5,
            p99_ns: 6,
            p999_ns: 7,
            max_ns: 8,
            interval_count: 2,
            interval_ns: 40,
            ..Default::default()
        };
        json.clear();
        logger::Sample::Latency(l).write_json(&mut json).unwrap();
        let v: Value = serde_json::from_slice(&json).unwrap();
        assert_eq!(decode_latency(&v), Some(l));
        assert_eq!(decode_latency(&Value::Null), None);
        let h = Heartbeat {
            process: fixed_str("control"),
            pid: 4242,
            started_ns: 77,
            ..Default::default()
        };
        json.clear();
        logger::Sample::Heartbeat(h).write_json(&mut json).unwrap();
        let v: Value = serde_json::from_slice(&json).unwrap();
        assert_eq!(decode_heartbeat(&v), Some(h));
        // Another topic's JSON is not a status.
        assert_eq!(decode_status(&v), None);
    }
}
