//! The bridge process: drain the bus (the logger's recorder), keep each allow-listed topic's
//! newest sample, put it on Zenoh at most at the topic's rate.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use crate::commands::{CommandCount, Commands};
use anyhow::{Context as _, bail};
use clap::Parser;
use logger::{BUS_TOPICS, Counters, Recorder, Sample};
use rt::thread::RtSetup;
use shm_types::{
    Bus, ControlStatus, Heartbeat, PublisherId, fixed_str, heartbeat_states, monotonic_ns,
};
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

/// `apf/<robot>/<bus>/<topic>`.
pub fn key_expr(robot: &str, bus: &str, topic: &str) -> String {
    format!("apf/{robot}/{bus}/{topic}")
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

/// Per topic: what the bridge did with its samples.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct TopicCount {
    /// Put on Zenoh.
    pub published: u64,
    /// Replaced by a newer sample before their turn (decimation).
    pub decimated: u64,
    /// Refused by Zenoh (a put that failed).
    pub failed: u64,
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct BridgeSummary {
    /// Per allow-listed topic.
    pub topics: BTreeMap<String, TopicCount>,
    /// Samples lost before the bridge read them (sequence gaps) or for lack of queue room.
    pub bus_drops: u64,
    /// JSON bytes put on Zenoh.
    pub bytes: u64,
    /// CDR bytes put on Zenoh for ROS 2 (`--ros2`).
    pub ros2_bytes: u64,
    /// Remote command requests.
    pub commands: CommandCount,
}

/// What a `get` on `apf/<robot>/<bus>/bridge` answers (and the bridge puts there each
/// second): who it is and what it did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BridgeInfo<'a> {
    /// `--robot`.
    pub robot: &'a str,
    /// The bus root.
    pub bus: &'a str,
    /// Seconds since the bridge started.
    pub uptime_s: f64,
    /// The allow-listed topics and their rates (`null`: every sample).
    pub rates: BTreeMap<&'static str, Option<f64>>,
    /// The remote commands it forwards (empty: read-only).
    pub remote_commands: Vec<&'static str>,
    /// Its counters.
    #[serde(flatten)]
    pub summary: BridgeSummary,
}

/// Samples the queue between the bus and the publisher holds.
const QUEUE_CAPACITY: usize = 4096;

struct Channel {
    name: &'static str,
    max_hz: Option<f64>,
    publisher: zenoh::pubsub::Publisher<'static>,
    /// The same samples to Foxglove clients (`--foxglove`).
    foxglove: Option<Arc<foxglove::RawChannel>>,
    /// The same samples to ROS 2 (`--ros2`), for topics that have a ROS 2 type.
    ros2: Option<crate::ros2::rmw::Ros2Topic>,
    pending: Option<Sample>,
    /// When a rate-limited topic may put next: deadlines a period apart (not "a period after
    /// the last put", which the poll's lateness would stretch: 46.8 Hz for 50 in a test).
    next_put_ns: u64,
    count: TopicCount,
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
/// duration. Every bad value is an error naming its flag.
pub fn check_args(args: &Args) -> anyhow::Result<(Vec<TopicRate>, Vec<u32>, Option<Duration>)> {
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
    Ok((topics, allowed, duration))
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
) -> anyhow::Result<Arc<foxglove::RawChannel>> {
    let (name, schema) = logger::schema(topic_index);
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

/// Runs the bridge until `stop` is set or the duration passes.
pub fn run(args: &Args, stop: Arc<AtomicBool>) -> anyhow::Result<BridgeSummary> {
    let (topics, allowed, duration) = check_args(args)?;
    let foxglove_addr = args.foxglove.as_deref().map(parse_host_port).transpose()?;
    // Pinned before Zenoh starts its threads: they inherit the core.
    RtSetup {
        cpu: args.common.cpu,
        fifo_priority: args.common.priority,
        lock_memory: false,
        prefault_stack_bytes: 0,
    }
    .apply();
    let bus = Bus::from_env("bridge").context("opening the bus as 'bridge'")?;
    let bus_name = bus.root().to_string();
    check_chunk("the bus name", &bus_name)?;
    let mut recorder = Recorder::new(&bus).context("subscribing to the topics")?;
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
    let mut heartbeat = bus
        .heartbeat()
        .and_then(|s| s.publisher(PublisherId::BRIDGE))
        .context("creating the heartbeat publisher")?;
    // The operator command publisher exists only when remote commands are on.
    let command_publisher = if allowed.is_empty() {
        None
    } else {
        Some(
            bus.operator_command()
                .and_then(|s| s.publisher(PublisherId::BRIDGE))
                .context("creating the operator command publisher (--remote-commands)")?,
        )
    };
    let (config, operators) = zenoh_config(args)?;
    let mut commands = Commands::new(
        allowed,
        command_publisher,
        crate::commands::Identity {
            robot: args.robot.clone(),
            bus: bus_name.clone(),
        },
        Duration::from_millis(args.deadman_ms),
        watch
            .as_ref()
            .map(|w| w.run_dir().join(crate::commands::HOLD_FILE)),
    );
    // A bridge that died while a remote enable was held: nobody holds it now.
    commands.damp_orphaned_hold();
    let session = zenoh::open(config)
        .wait()
        .map_err(|e| anyhow::anyhow!("opening the Zenoh session: {e}"))?;
    // The Foxglove live view: its own context, so only the bridge's channels are served.
    let live = match &foxglove_addr {
        Some((host, port)) => {
            let ctx = foxglove::Context::new();
            // The SDK's server on an ephemeral loopback port behind the front, which also
            // takes the protocol's older subprotocol name (crate::foxglove_front).
            let server = foxglove::WebSocketServer::new()
                .name(format!("apf bridge {}/{bus_name}", args.robot))
                .bind("127.0.0.1", 0)
                .context(&ctx)
                .start_blocking()
                .map_err(|e| anyhow::anyhow!("--foxglove {host}:{port}: {e}"))?;
            let backend = std::net::SocketAddr::from(([127, 0, 0, 1], server.port()));
            let front = crate::foxglove_front::FoxgloveFront::start(host, *port, backend)
                .with_context(|| format!("--foxglove {host}:{port}"))?;
            tracing::info!(
                "Foxglove live view on ws://{host}:{} (the app: Open connection, Foxglove WebSocket)",
                front.port()
            );
            Some((ctx, (server, front)))
        }
        None => None,
    };
    let ros2_node = args
        .ros2
        .then(|| crate::ros2::rmw::Ros2Node::declare(&session, args.ros2_domain, &args.robot))
        .transpose()?;
    let mut channels = Vec::new();
    for t in &topics {
        let name = BUS_TOPICS[t.index];
        let key = key_expr(&args.robot, &bus_name, name);
        let publisher = session
            .declare_publisher(key.clone())
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .wait()
            .map_err(|e| anyhow::anyhow!("declaring {key}: {e}"))?;
        channels.push(Channel {
            name,
            max_hz: t.max_hz,
            publisher,
            foxglove: match &live {
                Some((ctx, _)) => Some(foxglove_channel(ctx, t.index)?),
                None => None,
            },
            ros2: match &ros2_node {
                Some(node) => node.topic(&session, t.index, channels.len())?,
                None => None,
            },
            pending: None,
            next_put_ns: 0,
            count: TopicCount::default(),
        });
    }
    // Each topic's JSON schema, on request.
    let schemas: BTreeMap<String, String> = topics
        .iter()
        .map(|t| {
            let (_, schema) = logger::schema(t.index);
            (
                key_expr(
                    &args.robot,
                    &bus_name,
                    &format!("{}/schema", BUS_TOPICS[t.index]),
                ),
                schema.to_string(),
            )
        })
        .collect();
    let _schema_queryable = session
        .declare_queryable(key_expr(&args.robot, &bus_name, "*/schema"))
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
        .map_err(|e| anyhow::anyhow!("declaring the schema queryable: {e}"))?;
    // What the set is (budgets, policy), as `apf up` wrote it in the run folder: for a remote
    // `apf monitor`. Read at each request.
    let set_file = watch.as_ref().map(|w| w.run_dir().join("set.json"));
    let _set_queryable = session
        .declare_queryable(key_expr(&args.robot, &bus_name, "set"))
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
        .map_err(|e| anyhow::anyhow!("declaring the set queryable: {e}"))?;
    // Remote commands and the bridge's own state: answered in the loop below, which holds
    // control's status and the counters.
    let command_queryable = session
        .declare_queryable(key_expr(&args.robot, &bus_name, "command/*"))
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the command queryable: {e}"))?;
    let stats_key = key_expr(&args.robot, &bus_name, "bridge");
    let info_queryable = session
        .declare_queryable(stats_key.clone())
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring {stats_key}: {e}"))?;
    let stats_publisher = session
        .declare_publisher(stats_key.clone())
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
        .congestion_control(zenoh::qos::CongestionControl::Drop)
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring {stats_key}: {e}"))?;
    tracing::info!(
        robot = %args.robot,
        bus = %bus_name,
        listen = ?args.listen,
        connect = ?args.connect,
        remote_commands = %if commands.allowed_names().is_empty() {
            "off (read-only)".to_string()
        } else {
            format!(
                "{} from {} (deadman {} ms)",
                commands.allowed_names().join(","),
                operators.join(","),
                args.deadman_ms
            )
        },
        topics = %topics
            .iter()
            .map(|t| match t.max_hz {
                Some(h) => format!("{}={h}", BUS_TOPICS[t.index]),
                None => BUS_TOPICS[t.index].to_string(),
            })
            .collect::<Vec<_>>()
            .join(","),
        "bridge publishing on apf/{}/{bus_name}/<topic>",
        args.robot
    );

    let counters = Counters::default();
    let (mut producer, mut consumer) = rtrb::RingBuffer::<Sample>::new(QUEUE_CAPACITY);
    let by_index: Vec<Option<usize>> = (0..BUS_TOPICS.len())
        .map(|i| topics.iter().position(|t| t.index == i))
        .collect();
    let started = monotonic_ns();
    let end = duration.map(|d| started.saturating_add(d.as_nanos() as u64));
    let poll = Duration::from_millis(args.poll_ms);
    let (mut next_heartbeat, mut next_stats) = (0u64, started + 1_000_000_000);
    let mut bytes = 0u64;
    let mut json = Vec::with_capacity(4096);
    let process = fixed_str("bridge");
    let rates: BTreeMap<&'static str, Option<f64>> =
        channels.iter().map(|c| (c.name, c.max_hz)).collect();
    let info = |channels: &[Channel], commands: &Commands, bytes: u64| {
        let i = BridgeInfo {
            robot: &args.robot,
            bus: &bus_name,
            uptime_s: monotonic_ns().saturating_sub(started) as f64 / 1e9,
            rates: rates.clone(),
            remote_commands: commands.allowed_names(),
            summary: summary(channels, &counters, bytes, commands),
        };
        serde_json::to_string(&i).unwrap_or_default()
    };
    let mut last_status: Option<ControlStatus> = None;
    while !stop.load(Ordering::Relaxed) && end.is_none_or(|e| monotonic_ns() < e) {
        recorder.drain(&mut producer, &counters);
        while let Ok(sample) = consumer.pop() {
            if let Sample::ControlStatus(s) = &sample {
                last_status = Some(*s);
            }
            let Some(c) = by_index[sample.topic_index()] else {
                continue;
            };
            let ch = &mut channels[c];
            if ch.pending.replace(sample).is_some() {
                ch.count.decimated += 1;
            }
            if ch.max_hz.is_none() {
                bytes += put(ch, &mut json);
            }
        }
        let now = monotonic_ns();
        for ch in &mut channels {
            if let Some(hz) = ch.max_hz
                && ch.pending.is_some()
                && now >= ch.next_put_ns
            {
                bytes += put(ch, &mut json);
                let period = (1e9 / hz) as u64;
                // A period after the last deadline; after a stall longer than a period, from now.
                ch.next_put_ns = if now > ch.next_put_ns + period {
                    now + period
                } else {
                    ch.next_put_ns + period
                };
            }
        }
        // Requests first: a deadman queued while this loop was held up (a busy host) is the
        // operator's, and counts before the limit is checked.
        while let Ok(Some(query)) = command_queryable.try_recv() {
            commands.request(query, last_status.as_ref());
        }
        commands.check_deadman(monotonic_ns());
        commands.settle(last_status.as_ref(), now);
        while let Ok(Some(query)) = info_queryable.try_recv() {
            let _ = query
                .reply(stats_key.as_str(), info(&channels, &commands, bytes))
                .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                .wait();
        }
        if now >= next_heartbeat {
            next_heartbeat = now + 100_000_000;
            let hb = Heartbeat {
                process,
                pid: std::process::id(),
                state: heartbeat_states::RUNNING,
                started_ns: started,
                ..Default::default()
            };
            let _ = heartbeat.publish(hb, now);
        }
        if now >= next_stats {
            next_stats = now + 1_000_000_000;
            let _ = stats_publisher
                .put(info(&channels, &commands, bytes))
                .wait();
        }
        std::thread::sleep(poll);
    }
    // Nobody watches a held remote enable once the bridge has gone.
    commands.damp_held(monotonic_ns(), "the bridge stops");
    let s = summary(&channels, &counters, bytes, &commands);
    drop(channels);
    if let Some((_, (server, front))) = live {
        drop(front);
        server.stop().wait_blocking();
    }
    let _ = session.close().wait();
    Ok(s)
}

/// Puts the channel's pending sample; the JSON bytes put.
fn put(ch: &mut Channel, json: &mut Vec<u8>) -> u64 {
    let Some(sample) = ch.pending.take() else {
        return 0;
    };
    json.clear();
    if sample.write_json(json).is_err() {
        ch.count.failed += 1;
        return 0;
    }
    if let Some(f) = &ch.foxglove {
        // The recording's log time (the logger's): the sample's publish time.
        f.log_with_meta(
            json,
            foxglove::PartialMetadata {
                log_time: Some(sample.header().publish_time_ns),
            },
        );
    }
    if let Some(r) = &mut ch.ros2 {
        // Its own buffer: the JSON is still needed below.
        r.put(&sample);
    }
    match ch.publisher.put(json.as_slice()).wait() {
        Ok(()) => {
            ch.count.published += 1;
            json.len() as u64
        }
        Err(_) => {
            ch.count.failed += 1;
            0
        }
    }
}

fn summary(
    channels: &[Channel],
    counters: &Counters,
    bytes: u64,
    commands: &Commands,
) -> BridgeSummary {
    BridgeSummary {
        topics: channels
            .iter()
            .map(|c| (c.name.to_string(), c.count))
            .collect(),
        bus_drops: counters.drops(),
        bytes,
        ros2_bytes: channels
            .iter()
            .filter_map(|c| c.ros2.as_ref())
            .map(|r| r.bytes)
            .sum(),
        commands: commands.count,
    }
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
    fn key_chunks_are_checked() {
        assert!(check_chunk("--robot", "agile_pf-2").is_ok());
        for bad in ["", "a/b", "a*", "$x"] {
            assert!(check_chunk("--robot", bad).is_err(), "{bad}");
        }
        assert_eq!(key_expr("r", "b", "imu"), "apf/r/b/imu");
    }
}
