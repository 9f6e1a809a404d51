//! The bridge process: its command line and checks, and the set-up around its forward (the
//! bus side, the Zenoh session with its publishers and queryables, the Foxglove view), which
//! `forward` (its module) runs as a stage: drain the bus (the logger's recorder), keep each
//! allow-listed topic's newest sample, put it on Zenoh at most at the topic's rate.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use crate::commands::Commands;
use crate::counts::{BridgeSummary, key_expr};
use crate::forward::{BusSide, Channel, Forward, Names, declare_requests};
use anyhow::{Context as _, bail};
use clap::Parser;
use logger::{BUS_TOPICS, Recorder};
use rt::clock::MonotonicClock;
use rt::node::RealTime;
use rt::periodic::PeriodicLoop;
use rt::stage::Driver;
use rt::thread::RtSetup;
use shm_types::{Bus, PublisherId};
use zenoh::Wait as _;

/// Publishes allow-listed bus topics on Zenoh (read-only, loopback by default).
#[derive(Debug, Clone, Parser)]
#[command(name = "apf-bridge", version)]
pub struct Args {
    /// `--cpu`, `--priority`, `--duration` (rt::node). Give it a housekeeping core, no
    /// priority: it is not real-time.
    #[command(flatten)]
    pub common: rt::node::CommonArgs,
    /// The robot's name in the key expressions (`apf/<robot>/<bus>/<topic>`): letters,
    /// digits, `_` and `-`.
    #[arg(long, default_value = "agile_pf")]
    pub robot: String,
    /// Zenoh endpoints to listen on. Default: loopback only. One off loopback must be `tls/`
    /// with a certificate and client authentication in `--zenoh-config` (see
    /// [`crate::access`]).
    #[arg(long, num_args = 1.., default_values_t = [String::from("tcp/127.0.0.1:7447")])]
    pub listen: Vec<String>,
    /// Zenoh endpoints to connect to (a router, or a laptop's listening session).
    #[arg(long, num_args = 1..)]
    pub connect: Vec<String>,
    /// A Zenoh config file (JSON5): TLS, user/password, scouting. `--listen` and `--connect`
    /// replace its endpoints; the bridge writes its `access_control` section.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Topics to publish, `TOPIC` (every sample) or `TOPIC=HZ` (at most HZ, the newest
    /// sample), comma-separated. Default: see [`default_topics`].
    #[arg(long, value_delimiter = ',')]
    pub topics: Vec<String>,
    /// How often the bus is drained, ms.
    #[arg(long, default_value_t = 2)]
    pub poll_ms: u64,
    /// Operator commands a remote operator may send (`estop`, `estop_release`, `enable`),
    /// comma-separated; the list must hold `estop`. Default: none, the bridge is read-only.
    /// See [`crate::commands`].
    #[arg(long, value_delimiter = ',')]
    pub remote_commands: Vec<String>,
    /// Who may send them, comma-separated: users of the usrpwd dictionary, or the common
    /// names of their mTLS certificates. Required with `--remote-commands`; every other
    /// session's command is dropped by Zenoh's access control.
    #[arg(long, value_delimiter = ',', value_name = "NAMES")]
    pub remote_operators: Vec<String>,
    /// A remote `enable` holds while its operator's deadman (`command/hold`, 10 a second from
    /// `apf enable --remote`) arrives; this long without one, the bridge publishes an e-stop.
    #[arg(long, default_value_t = crate::commands::DEADMAN_MS, value_name = "MS")]
    pub deadman_ms: u64,
    /// Also serve the topics to the Foxglove app over its WebSocket protocol on HOST:PORT
    /// (`127.0.0.1:8765`; the app connects to `ws://HOST:PORT`), the channels and schemas the
    /// MCAP logger writes. Plain WebSocket, no authentication: loopback only (reach it
    /// through an SSH tunnel).
    #[arg(long, value_name = "HOST:PORT")]
    pub foxglove: Option<String>,
    /// Also publish the topics to ROS 2 the way its Zenoh middleware does (rmw_zenoh, Jazzy
    /// and later): node `/<robot>/apf_bridge`, topics `/<robot>/<topic>`, CDR, best effort
    /// (see [`crate::ros2::rmw`]). Publish only, at the same rates.
    #[arg(long)]
    pub ros2: bool,
    /// With `--ros2`: the ROS domain id (`ROS_DOMAIN_ID` on the laptop).
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub ros2_domain: u32,
    /// Robot profile (TOML, `rt/robots/*.toml`) whose joint names label the forwarded joint
    /// arrays (the JSON schemas, Foxglove's channels, ROS 2 `JointState.name`). Without it
    /// the joints are labelled with the Agile-PF names.
    #[arg(long, value_name = "FILE")]
    pub profile: Option<PathBuf>,
}

/// The arguments checked: what they mean.
#[derive(Debug, Clone)]
pub struct Checked {
    /// The allow-listed topics with their rates.
    pub topics: Vec<TopicRate>,
    /// The remote commands allowed (`shm_types::operator_commands` codes).
    pub allowed: Vec<u32>,
    /// `--duration`.
    pub duration: Option<Duration>,
    /// The joint names of `--profile` (the Agile-PF names without one).
    pub joint_names: logger::JointNames,
}

/// One allow-listed topic and its rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TopicRate {
    /// Index into the logger's `BUS_TOPICS`.
    pub index: usize,
    /// At most this many samples a second (`None`: every sample).
    pub max_hz: Option<f64>,
}

/// The default allow-list: latency snapshots, control status, heartbeats and policy actions in
/// full; joint state, joint commands and the IMU at 50 Hz. Not the joystick or the operator
/// and swap requests (commands, not telemetry).
pub fn default_topics() -> Vec<String> {
    [
        "latency",
        "control_status",
        "heartbeat",
        "policy_action",
        "joint_state=50",
        "joint_command=50",
        "imu=50",
    ]
    .map(String::from)
    .to_vec()
}

/// Parses `--topics` values.
pub fn parse_topics(values: &[String]) -> anyhow::Result<Vec<TopicRate>> {
    let mut out: Vec<TopicRate> = Vec::new();
    for v in values {
        let (name, hz) = match v.split_once('=') {
            Some((n, r)) => {
                let hz: f64 = r
                    .trim()
                    .parse()
                    .ok()
                    .filter(|h: &f64| h.is_finite() && *h >= 0.0)
                    .with_context(|| {
                        format!("--topics {v}: the rate must be a number of Hz >= 0")
                    })?;
                (n.trim(), (hz > 0.0).then_some(hz))
            }
            None => (v.trim(), None),
        };
        let Some(index) = BUS_TOPICS.iter().position(|t| *t == name) else {
            bail!(
                "--topics: unknown topic `{name}` (the bus has {})",
                BUS_TOPICS.join(", ")
            );
        };
        if out.iter().any(|t| t.index == index) {
            bail!("--topics: `{name}` given twice");
        }
        out.push(TopicRate { index, max_hz: hz });
    }
    Ok(out)
}

fn check_chunk(what: &str, s: &str) -> anyhow::Result<()> {
    if s.is_empty()
        || !s
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
    {
        bail!("{what} `{s}`: letters, digits, '_' or '-' only (it is a key-expression chunk)");
    }
    Ok(())
}

/// The Zenoh session's configuration from the arguments, checked for access (endpoints off
/// loopback need TLS and authentication, remote commands named operators), with the
/// generated `access_control` section; and the operators.
fn zenoh_config(args: &Args) -> anyhow::Result<(zenoh::Config, Vec<String>)> {
    let mut config = match &args.zenoh_config {
        Some(p) => zenoh::Config::from_file(p)
            .map_err(|e| anyhow::anyhow!("zenoh config {}: {e}", p.display()))?,
        None => {
            let mut c = zenoh::Config::default();
            // Loopback by default: no announcing on a network nobody chose.
            c.insert_json5("scouting/multicast/enabled", "false")
                .map_err(|e| anyhow::anyhow!("zenoh config: {e}"))?;
            c
        }
    };
    let list = |v: &[String]| serde_json::to_string(v).expect("strings serialise");
    config
        .insert_json5("listen/endpoints", &list(&args.listen))
        .map_err(|e| anyhow::anyhow!("--listen {:?}: {e}", args.listen))?;
    if !args.connect.is_empty() {
        config
            .insert_json5("connect/endpoints", &list(&args.connect))
            .map_err(|e| anyhow::anyhow!("--connect {:?}: {e}", args.connect))?;
    }
    let security = crate::access::Security::of(&config);
    crate::access::check_endpoints("--listen", &args.listen, true, &security)?;
    crate::access::check_endpoints("--connect", &args.connect, false, &security)?;
    let operators = crate::access::check_operators(
        &args.remote_operators,
        args.remote_commands.iter().any(|c| !c.trim().is_empty()),
        &security,
    )?;
    let mut acl = crate::access::access_control(&operators, &security);
    if args.ros2 {
        crate::access::allow_ros2(&mut acl, args.ros2_domain);
    }
    config
        .insert_json5("access_control", &acl.to_string())
        .map_err(|e| anyhow::anyhow!("zenoh config access_control: {e}"))?;
    Ok((config, operators))
}

/// What the arguments mean, checked: the topics with their rates, the remote commands, the
/// duration, the profile's joint names. Every bad value is an error naming its flag (and a
/// profile's, its file and key).
pub fn check_args(args: &Args) -> anyhow::Result<Checked> {
    check_chunk("--robot", &args.robot)?;
    anyhow::ensure!(
        (1..=1000).contains(&args.poll_ms),
        "--poll-ms must be in 1..=1000 (got {})",
        args.poll_ms
    );
    let topics = if args.topics.is_empty() {
        parse_topics(&default_topics())?
    } else {
        parse_topics(&args.topics)?
    };
    let allowed = crate::commands::parse_remote_commands(&args.remote_commands)?;
    let duration = match args.common.duration {
        Some(d) if !(d.is_finite() && d > 0.0) => bail!("--duration must be > 0 (got {d})"),
        d => d.map(Duration::from_secs_f64),
    };
    anyhow::ensure!(
        (50..=1000).contains(&args.deadman_ms),
        "--deadman-ms must be in 50..=1000 (got {})",
        args.deadman_ms
    );
    zenoh_config(args)?;
    if args.ros2 {
        crate::ros2::rmw::check_ros_name("--robot", &args.robot)?;
        anyhow::ensure!(
            args.ros2_domain <= 232,
            "--ros2-domain must be in 0..=232 (got {})",
            args.ros2_domain
        );
    }
    if let Some(a) = &args.foxglove {
        let (host, port) = parse_host_port(a)?;
        crate::access::check_foxglove_host(a, &host, port)?;
    }
    let joint_names = logger::joint_names(args.profile.as_deref()).context("--profile")?;
    Ok(Checked {
        topics,
        allowed,
        duration,
        joint_names,
    })
}

/// `--foxglove HOST:PORT` (`[::1]:8765` for IPv6).
fn parse_host_port(s: &str) -> anyhow::Result<(String, u16)> {
    let bad = || anyhow::anyhow!("--foxglove {s}: give HOST:PORT, e.g. 127.0.0.1:8765");
    let (host, port) = s.rsplit_once(':').ok_or_else(bad)?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let port: u16 = port.parse().map_err(|_| bad())?;
    if host.is_empty() {
        return Err(bad());
    }
    Ok((host.to_string(), port))
}

/// A topic's Foxglove channel: the MCAP logger's topic name, JSON with its JSON schema.
fn foxglove_channel(
    ctx: &Arc<foxglove::Context>,
    topic_index: usize,
    joints: &logger::JointNames,
) -> anyhow::Result<Arc<foxglove::RawChannel>> {
    let (name, schema) = logger::schema(topic_index, joints);
    let topic = logger::channel_topic(BUS_TOPICS[topic_index]);
    foxglove::ChannelBuilder::new(topic.clone())
        .message_encoding(logger::MESSAGE_ENCODING)
        .schema(foxglove::Schema::new(
            name,
            logger::SCHEMA_ENCODING,
            schema.to_string().into_bytes(),
        ))
        .context(ctx)
        .build_raw()
        .map_err(|e| anyhow::anyhow!("Foxglove channel {topic}: {e}"))
}

/// Runs the bridge until `stop` is set or the duration passes: sets up the bus side, the Zenoh
/// session with its publishers and queryables, and the Foxglove view, then ticks the
/// forward stage every `--poll-ms` on this thread.
pub fn run(args: &Args, stop: Arc<AtomicBool>) -> anyhow::Result<BridgeSummary> {
    let Checked {
        topics,
        allowed,
        duration,
        joint_names,
    } = check_args(args)?;
    let foxglove_addr = args.foxglove.as_deref().map(parse_host_port).transpose()?;
    // Pinned before Zenoh starts its threads: they inherit the core. The forward runs on this
    // thread; the Foxglove front's threads are helpers, off this core.
    let real_time = RealTime::enter(&RtSetup {
        cpu: args.common.cpu,
        fifo_priority: args.common.priority,
        lock_memory: false,
        prefault_stack_bytes: 0,
    });
    let bus = Bus::from_env("bridge").context("opening the bus as 'bridge'")?;
    let names = Names {
        robot: args.robot.clone(),
        bus: bus.root().to_string(),
    };
    check_chunk("the bus name", &names.bus)?;
    let (bus_side, watch) = open_bus_side(&bus)?;
    let commands = remote_commands(args, &bus, allowed, &names, watch.as_ref())?;
    let (config, operators) = zenoh_config(args)?;
    let session = zenoh::open(config)
        .wait()
        .map_err(|e| anyhow::anyhow!("opening the Zenoh session: {e}"))?;
    let live = foxglove_addr
        .map(|(host, port)| LiveView::start(&names, &host, port))
        .transpose()?;
    let ros2_node = args
        .ros2
        .then(|| {
            let (domain, robot) = (args.ros2_domain, &args.robot);
            crate::ros2::rmw::Ros2Node::declare(&session, domain, robot, joint_names.clone())
        })
        .transpose()?;
    let outputs = Outputs {
        live: live.as_ref(),
        ros2: ros2_node.as_ref(),
        joints: &joint_names,
    };
    let channels = declare_channels(&session, &names, &topics, &outputs)?;
    let _schemas = schema_queryable(&session, &names, &topics, &joint_names)?;
    let _set = set_queryable(&session, &names, watch.as_ref())?;
    let requests = declare_requests(&session, &names)?;
    log_start(args, &names, &topics, &commands, &operators);

    let mut forward = Forward::new(names, bus_side, channels, commands, requests, duration);
    let poll_ns = Duration::from_millis(args.poll_ms).as_nanos() as u64;
    Driver::periodic(PeriodicLoop::new(MonotonicClock, poll_ns)).run(&mut forward, &stop)?;
    drop(real_time);
    let s = forward.summary();
    drop(forward);
    if let Some(live) = live {
        live.stop();
    }
    let _ = session.close().wait();
    Ok(s)
}

/// The recorder on every topic (trusting only the set's processes when there is a run
/// folder) and the heartbeat publisher; the run folder's registry.
fn open_bus_side(bus: &Bus) -> anyhow::Result<(BusSide, Option<shm_types::PeerWatch>)> {
    let mut recorder = Recorder::new(bus).context("subscribing to the topics")?;
    // Only the set's processes go off the robot: a sample from anyone else on the bus is
    // dropped (and counted by the subscriber), as control does.
    let watch =
        shm_types::PeerWatch::from_env().context("reading the run folder's process registry")?;
    match &watch {
        Some(w) => {
            recorder.set_trust(Some(w.peers()));
            tracing::info!(
                "forwarding only the set's processes ({} listed in {})",
                w.peers().pids().len(),
                w.run_dir().display()
            );
        }
        None => tracing::warn!(
            "no run folder ({} unset): the bridge forwards every publisher of the bus",
            shm_types::trust::RUN_DIR_ENV
        ),
    }
    let heartbeat = bus
        .heartbeat()
        .and_then(|s| s.publisher(PublisherId::BRIDGE))
        .context("creating the heartbeat publisher")?;
    Ok((
        BusSide {
            recorder,
            heartbeat,
        },
        watch,
    ))
}

/// The remote command side: its bus publisher only when commands are on; an orphaned hold
/// (a bridge that died while a remote enable was held) is damped at once.
fn remote_commands(
    args: &Args,
    bus: &Bus,
    allowed: Vec<u32>,
    names: &Names,
    watch: Option<&shm_types::PeerWatch>,
) -> anyhow::Result<Commands> {
    let publisher = if allowed.is_empty() {
        None
    } else {
        Some(
            bus.operator_command()
                .and_then(|s| s.publisher(PublisherId::BRIDGE))
                .context("creating the operator command publisher (--remote-commands)")?,
        )
    };
    let mut commands = Commands::new(
        allowed,
        publisher,
        crate::commands::Identity {
            robot: names.robot.clone(),
            bus: names.bus.clone(),
        },
        Duration::from_millis(args.deadman_ms),
        watch.map(|w| w.run_dir().join(crate::commands::HOLD_FILE)),
    );
    // A bridge that died while a remote enable was held: nobody holds it now.
    commands.damp_orphaned_hold();
    Ok(commands)
}

/// The Foxglove live view: its own context, so only the bridge's channels are served.
struct LiveView {
    ctx: Arc<foxglove::Context>,
    server: foxglove::WebSocketServerHandle,
    front: crate::foxglove_front::FoxgloveFront,
}

impl LiveView {
    fn start(names: &Names, host: &str, port: u16) -> anyhow::Result<LiveView> {
        let ctx = foxglove::Context::new();
        // The SDK's server on an ephemeral loopback port behind the front, which also takes
        // the protocol's older subprotocol name (crate::foxglove_front).
        let server = foxglove::WebSocketServer::new()
            .name(format!("apf bridge {}/{}", names.robot, names.bus))
            .bind("127.0.0.1", 0)
            .context(&ctx)
            .start_blocking()
            .map_err(|e| anyhow::anyhow!("--foxglove {host}:{port}: {e}"))?;
        let backend = std::net::SocketAddr::from(([127, 0, 0, 1], server.port()));
        let front = crate::foxglove_front::FoxgloveFront::start(host, port, backend)
            .with_context(|| format!("--foxglove {host}:{port}"))?;
        tracing::info!(
            "Foxglove live view on ws://{host}:{} (the app: Open connection, Foxglove WebSocket)",
            front.port()
        );
        Ok(LiveView { ctx, server, front })
    }

    fn stop(self) {
        drop(self.front);
        self.server.stop().wait_blocking();
    }
}

/// Where the forwarded topics go besides Zenoh, and the joint names their schemas state.
struct Outputs<'a> {
    live: Option<&'a LiveView>,
    ros2: Option<&'a crate::ros2::rmw::Ros2Node>,
    joints: &'a logger::JointNames,
}

/// Per allow-listed topic, its bus topic index and channel: a Zenoh publisher on
/// `apf/<robot>/<bus>/<topic>` (JSON, dropped under congestion), its Foxglove channel and
/// ROS 2 publisher when those are on.
fn declare_channels(
    session: &zenoh::Session,
    names: &Names,
    topics: &[TopicRate],
    outputs: &Outputs<'_>,
) -> anyhow::Result<Vec<(usize, Channel)>> {
    let mut channels = Vec::new();
    for t in topics {
        let name = BUS_TOPICS[t.index];
        let key = key_expr(&names.robot, &names.bus, name);
        let publisher = session
            .declare_publisher(key.clone())
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .wait()
            .map_err(|e| anyhow::anyhow!("declaring {key}: {e}"))?;
        let foxglove = outputs
            .live
            .map(|l| foxglove_channel(&l.ctx, t.index, outputs.joints))
            .transpose()?;
        let ros2 = match outputs.ros2 {
            Some(node) => node.topic(session, t.index, channels.len())?,
            None => None,
        };
        let channel = Channel::new(name, t.max_hz, publisher, foxglove, ros2);
        channels.push((t.index, channel));
    }
    Ok(channels)
}

/// Each topic's JSON schema, on request (`apf/<robot>/<bus>/<topic>/schema`).
fn schema_queryable(
    session: &zenoh::Session,
    names: &Names,
    topics: &[TopicRate],
    joints: &logger::JointNames,
) -> anyhow::Result<zenoh::query::Queryable<()>> {
    let schemas: BTreeMap<String, String> = topics
        .iter()
        .map(|t| {
            let (_, schema) = logger::schema(t.index, joints);
            let topic = format!("{}/schema", BUS_TOPICS[t.index]);
            (
                key_expr(&names.robot, &names.bus, &topic),
                schema.to_string(),
            )
        })
        .collect();
    session
        .declare_queryable(key_expr(&names.robot, &names.bus, "*/schema"))
        .callback(move |query| {
            for (key, schema) in &schemas {
                if query
                    .key_expr()
                    .intersects(&zenoh::key_expr::KeyExpr::new(key.as_str()).expect("valid key"))
                {
                    let _ = query
                        .reply(key.as_str(), schema.as_str())
                        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                        .wait();
                }
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the schema queryable: {e}"))
}

/// What the set is (budgets, policy), as `apf up` wrote it in the run folder, for a remote
/// `apf monitor` (`apf/<robot>/<bus>/set`). Read at each request.
fn set_queryable(
    session: &zenoh::Session,
    names: &Names,
    watch: Option<&shm_types::PeerWatch>,
) -> anyhow::Result<zenoh::query::Queryable<()>> {
    let set_file = watch.map(|w| w.run_dir().join("set.json"));
    session
        .declare_queryable(key_expr(&names.robot, &names.bus, "set"))
        .callback(move |query| {
            let reply = match &set_file {
                None => Err("the bridge runs outside a set (no run folder)".to_string()),
                Some(p) => std::fs::read(p).map_err(|e| format!("{}: {e}", p.display())),
            };
            let _ = match reply {
                Ok(bytes) => query
                    .reply(query.key_expr().clone(), bytes)
                    .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                    .wait(),
                Err(why) => query.reply_err(why).wait(),
            };
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the set queryable: {e}"))
}

/// The start line: where it publishes, what, and whether remote commands are on.
fn log_start(
    args: &Args,
    names: &Names,
    topics: &[TopicRate],
    commands: &Commands,
    operators: &[String],
) {
    let remote = if commands.allowed_names().is_empty() {
        "off (read-only)".to_string()
    } else {
        format!(
            "{} from {} (deadman {} ms)",
            commands.allowed_names().join(","),
            operators.join(","),
            args.deadman_ms
        )
    };
    let topics = topics
        .iter()
        .map(|t| match t.max_hz {
            Some(h) => format!("{}={h}", BUS_TOPICS[t.index]),
            None => BUS_TOPICS[t.index].to_string(),
        })
        .collect::<Vec<_>>()
        .join(",");
    tracing::info!(
        robot = %names.robot,
        bus = %names.bus,
        listen = ?args.listen,
        connect = ?args.connect,
        remote_commands = %remote,
        topics = %topics,
        "bridge publishing on apf/{}/{}/<topic>",
        names.robot,
        names.bus
    );
}

/// Runs the bridge from its command line (`args[0]` is the program name), as `apf-bridge`
/// and `apf service bridge ...` do.
pub fn main_from_args(args: Vec<String>) -> anyhow::Result<()> {
    let args = Args::try_parse_from(args)?;
    let s = run(&args, rt::node::stop_flag()?)?;
    for (topic, c) in &s.topics {
        tracing::info!(
            topic,
            published = c.published,
            decimated = c.decimated,
            failed = c.failed,
            "topic summary"
        );
    }
    tracing::info!(
        bus_drops = s.bus_drops,
        bytes = s.bytes,
        commands_forwarded = s.commands.forwarded,
        commands_refused = s.commands.refused,
        "bridge stopped"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topics_parse_with_rates_and_bad_ones_are_named() {
        let t = parse_topics(&["latency".into(), "imu=50".into(), "joint_state=0".into()]).unwrap();
        assert_eq!(t[0].max_hz, None);
        assert_eq!(t[1].max_hz, Some(50.0));
        assert_eq!(t[2].max_hz, None, "0 Hz: every sample");
        assert_eq!(BUS_TOPICS[t[1].index], "imu");
        let e = parse_topics(&["imu=fast".into()]).unwrap_err().to_string();
        assert!(e.contains("imu=fast"), "{e}");
        let e = parse_topics(&["wheels".into()]).unwrap_err().to_string();
        assert!(e.contains("wheels") && e.contains("joint_state"), "{e}");
        let e = parse_topics(&["imu".into(), "imu=5".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("twice"), "{e}");
        assert!(parse_topics(&default_topics()).is_ok());
    }

    #[test]
    fn the_profile_names_the_joints_and_a_bad_one_is_refused_naming_its_file() {
        let parse = |extra: &[&str]| {
            let argv = ["apf-bridge"].iter().chain(extra).map(|s| s.to_string());
            check_args(&Args::try_parse_from(argv).unwrap())
        };
        let agile_pf = robots::agile_pf_joint_names().map(String::from);
        assert_eq!(parse(&[]).unwrap().joint_names, agile_pf);
        let tron1 = concat!(env!("CARGO_MANIFEST_DIR"), "/../../rt/robots/tron1.toml");
        let names = parse(&["--profile", tron1]).unwrap().joint_names;
        assert_eq!(names[0], "abad_L_Joint");
        let e = format!(
            "{:#}",
            parse(&["--profile", "/nonexistent/robot.toml"]).unwrap_err()
        );
        assert!(
            e.contains("--profile") && e.contains("/nonexistent/robot.toml"),
            "{e}"
        );
    }

    #[test]
    fn key_chunks_are_checked() {
        assert!(check_chunk("--robot", "agile_pf-2").is_ok());
        for bad in ["", "a/b", "a*", "$x"] {
            assert!(check_chunk("--robot", bad).is_err(), "{bad}");
        }
        assert_eq!(key_expr("r", "b", "imu"), "apf/r/b/imu");
    }
}
