//! The bridge's forward as a stage ([`rt::stage::Stage`]): each tick drains the bus, puts each
//! allow-listed topic's newest sample on Zenoh (and to Foxglove and ROS 2 when they are on) at
//! most at its rate, answers the requests that need the loop's state (remote commands, the
//! bridge's counters) and beats. A [`rt::stage::Driver`] ticks it every `--poll-ms`.

use crate::commands::Commands;
use crate::counts::{BridgeInfo, BridgeSummary, TopicCount, key_expr};
use logger::{Counters, Recorder, Sample};
use rt::clock::Clock;
use rt::stage::{Flow, Stage, StageReport, Tick};
use shm_types::{ControlStatus, Heartbeat, Publisher, fixed_str, heartbeat_states};
use std::sync::Arc;
use std::time::Duration;
use zenoh::Wait as _;

/// Samples the queue between the bus and the publisher holds.
const QUEUE_CAPACITY: usize = 4096;
/// The heartbeat's period on the bus.
const HEARTBEAT_NS: u64 = 100_000_000;
/// How often the counters are put on `apf/<robot>/<bus>/bridge`.
const STATS_NS: u64 = 1_000_000_000;

/// A Zenoh queryable whose queries the loop takes itself.
pub(crate) type PolledQueryable =
    zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>;

/// One allow-listed topic: where its samples go and its decimation.
pub(crate) struct Channel {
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

impl Channel {
    /// A topic `name` put on `publisher` at most `max_hz` times a second (`None`: every
    /// sample), also to Foxglove and ROS 2 when given.
    pub(crate) fn new(
        name: &'static str,
        max_hz: Option<f64>,
        publisher: zenoh::pubsub::Publisher<'static>,
        foxglove: Option<Arc<foxglove::RawChannel>>,
        ros2: Option<crate::ros2::rmw::Ros2Topic>,
    ) -> Channel {
        Channel {
            name,
            max_hz,
            publisher,
            foxglove,
            ros2,
            pending: None,
            next_put_ns: 0,
            count: TopicCount::default(),
        }
    }

    /// Keeps `sample` as the newest, counting the one it replaces as decimated.
    fn hold(&mut self, sample: Sample) {
        if self.pending.replace(sample).is_some() {
            self.count.decimated += 1;
        }
    }

    /// Puts the pending sample when a rate-limited topic's turn has come at `now_ns`, and
    /// sets the next deadline; the JSON bytes put.
    fn put_when_due(&mut self, now_ns: u64, json: &mut Vec<u8>) -> u64 {
        let Some(hz) = self.max_hz else {
            return 0;
        };
        if self.pending.is_none() || now_ns < self.next_put_ns {
            return 0;
        }
        let bytes = self.put(json);
        let period = (1e9 / hz) as u64;
        // A period after the last deadline; after a stall longer than a period, from now.
        self.next_put_ns = if now_ns > self.next_put_ns + period {
            now_ns + period
        } else {
            self.next_put_ns + period
        };
        bytes
    }

    /// Puts the pending sample; the JSON bytes put.
    fn put(&mut self, json: &mut Vec<u8>) -> u64 {
        let Some(sample) = self.pending.take() else {
            return 0;
        };
        json.clear();
        if sample.write_json(json).is_err() {
            self.count.failed += 1;
            return 0;
        }
        if let Some(f) = &self.foxglove {
            // The recording's log time (the logger's): the sample's publish time.
            f.log_with_meta(
                json,
                foxglove::PartialMetadata {
                    log_time: Some(sample.header().publish_time_ns),
                },
            );
        }
        if let Some(r) = &mut self.ros2 {
            // Its own buffer: the JSON is still needed below.
            r.put(&sample);
        }
        match self.publisher.put(json.as_slice()).wait() {
            Ok(()) => {
                self.count.published += 1;
                json.len() as u64
            }
            Err(_) => {
                self.count.failed += 1;
                0
            }
        }
    }
}

/// The bus side of the forward: the recorder (every topic's subscriber, trusting only the
/// set when there is one), the queue it drains into, and the heartbeat the bridge publishes.
pub(crate) struct BusSide {
    pub(crate) recorder: Recorder,
    pub(crate) heartbeat: Publisher<Heartbeat>,
}

/// The Zenoh side the loop answers itself: remote commands and the bridge's counters (a
/// `get` on `apf/<robot>/<bus>/bridge`, and a put there each second).
pub(crate) struct Requests {
    pub(crate) commands: PolledQueryable,
    pub(crate) info: PolledQueryable,
    pub(crate) stats_key: String,
    pub(crate) stats: zenoh::pubsub::Publisher<'static>,
}

/// Names the bridge gives in its counters.
pub(crate) struct Names {
    /// `--robot`.
    pub(crate) robot: String,
    /// The bus root.
    pub(crate) bus: String,
}

/// The forward stage. Its `start` takes the start time, each `process` is one poll, its
/// `stop` ends a held remote enable (nobody watches it once the bridge has gone).
pub(crate) struct Forward {
    names: Names,
    bus: BusSide,
    counters: Counters,
    producer: rtrb::Producer<Sample>,
    consumer: rtrb::Consumer<Sample>,
    /// Per bus topic, its channel's index (`None`: not allow-listed).
    by_index: Vec<Option<usize>>,
    channels: Vec<Channel>,
    commands: Commands,
    requests: Requests,
    duration: Option<Duration>,
    process_name: [u8; 32],
    started_ns: u64,
    end_ns: Option<u64>,
    next_heartbeat_ns: u64,
    next_stats_ns: u64,
    bytes: u64,
    json: Vec<u8>,
    /// Control's last status: what remote commands are judged by.
    last_status: Option<ControlStatus>,
}

impl Forward {
    /// `channels[i]` carries bus topic `topic_index[i]`; the stage asks to stop when
    /// `duration` has passed since its start.
    pub(crate) fn new(
        names: Names,
        bus: BusSide,
        channels: Vec<(usize, Channel)>,
        commands: Commands,
        requests: Requests,
        duration: Option<Duration>,
    ) -> Forward {
        let (producer, consumer) = rtrb::RingBuffer::<Sample>::new(QUEUE_CAPACITY);
        let by_index = (0..logger::BUS_TOPICS.len())
            .map(|i| channels.iter().position(|(t, _)| *t == i))
            .collect();
        Forward {
            names,
            bus,
            counters: Counters::default(),
            producer,
            consumer,
            by_index,
            channels: channels.into_iter().map(|(_, c)| c).collect(),
            commands,
            requests,
            duration,
            process_name: fixed_str("bridge"),
            started_ns: 0,
            end_ns: None,
            next_heartbeat_ns: 0,
            next_stats_ns: 0,
            bytes: 0,
            json: Vec::with_capacity(4096),
            last_status: None,
        }
    }

    /// What the forward did so far.
    pub(crate) fn summary(&self) -> BridgeSummary {
        BridgeSummary {
            topics: self
                .channels
                .iter()
                .map(|c| (c.name.to_string(), c.count))
                .collect(),
            bus_drops: self.counters.drops(),
            bytes: self.bytes,
            ros2_bytes: self
                .channels
                .iter()
                .filter_map(|c| c.ros2.as_ref())
                .map(|r| r.bytes)
                .sum(),
            commands: self.commands.count,
        }
    }

    /// The bridge's counters as JSON ([`BridgeInfo`]) at `now_ns`.
    fn info_json(&self, now_ns: u64) -> String {
        let info = BridgeInfo {
            robot: &self.names.robot,
            bus: &self.names.bus,
            uptime_s: now_ns.saturating_sub(self.started_ns) as f64 / 1e9,
            rates: self.channels.iter().map(|c| (c.name, c.max_hz)).collect(),
            remote_commands: self.commands.allowed_names(),
            summary: self.summary(),
        };
        serde_json::to_string(&info).unwrap_or_default()
    }

    /// Moves what the bus has into the channels; puts those without a rate at once.
    fn drain(&mut self) {
        self.bus.recorder.drain(&mut self.producer, &self.counters);
        while let Ok(sample) = self.consumer.pop() {
            if let Sample::ControlStatus(s) = &sample {
                self.last_status = Some(*s);
            }
            let Some(c) = self.by_index[sample.topic_index()] else {
                continue;
            };
            let ch = &mut self.channels[c];
            ch.hold(sample);
            if ch.max_hz.is_none() {
                self.bytes += ch.put(&mut self.json);
            }
        }
    }

    /// Remote commands (and their deadman), then requests for the counters.
    fn answer<C: Clock>(&mut self, clock: &C, now_ns: u64) {
        // Requests first: a deadman queued while this loop was held up (a busy host) is the
        // operator's, and counts before the limit is checked.
        while let Ok(Some(query)) = self.requests.commands.try_recv() {
            self.commands.request(query, self.last_status.as_ref());
        }
        self.commands.check_deadman(clock.now_ns());
        self.commands.settle(self.last_status.as_ref(), now_ns);
        while let Ok(Some(query)) = self.requests.info.try_recv() {
            let _ = query
                .reply(
                    self.requests.stats_key.as_str(),
                    self.info_json(clock.now_ns()),
                )
                .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                .wait();
        }
    }

    /// The heartbeat on the bus every 100 ms, the counters on Zenoh every second.
    fn beat<C: Clock>(&mut self, clock: &C, now_ns: u64) {
        if now_ns >= self.next_heartbeat_ns {
            self.next_heartbeat_ns = now_ns + HEARTBEAT_NS;
            let hb = Heartbeat {
                process: self.process_name,
                pid: std::process::id(),
                state: heartbeat_states::RUNNING,
                started_ns: self.started_ns,
                ..Default::default()
            };
            let _ = self.bus.heartbeat.publish(hb, now_ns);
        }
        if now_ns >= self.next_stats_ns {
            self.next_stats_ns = now_ns + STATS_NS;
            let _ = self
                .requests
                .stats
                .put(self.info_json(clock.now_ns()))
                .wait();
        }
    }
}

impl<C: Clock> Stage<C> for Forward {
    fn start(&mut self, clock: &C) -> anyhow::Result<()> {
        self.started_ns = clock.now_ns();
        self.end_ns = self
            .duration
            .map(|d| self.started_ns.saturating_add(d.as_nanos() as u64));
        self.next_heartbeat_ns = 0;
        self.next_stats_ns = self.started_ns + STATS_NS;
        Ok(())
    }

    fn process(&mut self, tick: &Tick<'_, C>) -> Flow {
        if tick.stop_requested || self.end_ns.is_some_and(|e| tick.clock.now_ns() >= e) {
            return Flow::Stop;
        }
        self.drain();
        let now = tick.clock.now_ns();
        for ch in &mut self.channels {
            self.bytes += ch.put_when_due(now, &mut self.json);
        }
        self.answer(tick.clock, now);
        self.beat(tick.clock, now);
        Flow::Continue
    }

    fn stop(&mut self, report: &StageReport) {
        tracing::debug!(
            polls = report.ticks,
            missed = report.missed,
            "forward stopped"
        );
        // Nobody watches a held remote enable once the bridge has gone.
        self.commands
            .damp_held(shm_types::monotonic_ns(), "the bridge stops");
    }
}

/// Remote commands and the bridge's own state: answered by the forward, which holds
/// control's status and the counters.
pub(crate) fn declare_requests(
    session: &zenoh::Session,
    names: &Names,
) -> anyhow::Result<Requests> {
    let commands = session
        .declare_queryable(key_expr(&names.robot, &names.bus, "command/*"))
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the command queryable: {e}"))?;
    let stats_key = key_expr(&names.robot, &names.bus, "bridge");
    let info = session
        .declare_queryable(stats_key.clone())
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring {stats_key}: {e}"))?;
    let stats = session
        .declare_publisher(stats_key.clone())
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
        .congestion_control(zenoh::qos::CongestionControl::Drop)
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring {stats_key}: {e}"))?;
    Ok(Requests {
        commands,
        info,
        stats_key,
        stats,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::commands::Identity;
    use rt::clock::MockClock;
    use shm_types::{Bus, JointState, LatencySnapshot, PublisherId};

    const MS: u64 = 1_000_000;

    fn tick(clock: &MockClock, index: u64, stop_requested: bool) -> Tick<'_, MockClock> {
        Tick::on_time(index, clock, stop_requested)
    }

    /// Samples a subscriber got within 300 ms of the last: (topic, the JSON).
    fn received(
        sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    ) -> Vec<(String, serde_json::Value)> {
        let mut out = Vec::new();
        while let Ok(Some(s)) = sub.recv_timeout(Duration::from_millis(300)) {
            let topic = s
                .key_expr()
                .as_str()
                .rsplit('/')
                .next()
                .unwrap()
                .to_string();
            out.push((
                topic,
                serde_json::from_slice(&s.payload().to_bytes()).unwrap(),
            ));
        }
        out
    }

    /// The stage alone, tick by tick under a mock clock, over a real bus and a real Zenoh
    /// session: a topic without a rate goes out sample by sample, a 50 Hz topic its newest
    /// sample once per 20 ms deadline (the rest counted as decimated), the counters go out
    /// after a second, and the stage ends at its duration or a stop request.
    #[test]
    fn the_forward_decimates_on_its_deadlines_and_ends_on_time() {
        let root = format!("apf-bridge-forward-{}", std::process::id());
        let bus = Bus::new(&root, "bridge-unit").unwrap();
        let bus_side = BusSide {
            recorder: Recorder::new(&bus).unwrap(),
            heartbeat: bus
                .heartbeat()
                .unwrap()
                .publisher(PublisherId::BRIDGE)
                .unwrap(),
        };
        let heartbeats = bus.heartbeat().unwrap().subscriber(16).unwrap();
        let tool = |i: u16| PublisherId::TOOL.instance(i);
        let mut joints = bus.joint_state().unwrap().publisher(tool(1)).unwrap();
        let mut latency = bus.latency().unwrap().publisher(tool(2)).unwrap();

        let mut config = zenoh::Config::default();
        config
            .insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        config.insert_json5("listen/endpoints", "[]").unwrap();
        let session = zenoh::open(config).wait().unwrap();
        let sub = session
            .declare_subscriber(format!("apf/r/{root}/**"))
            .wait()
            .unwrap();
        let names = Names {
            robot: "r".into(),
            bus: root.clone(),
        };
        let channels = [("joint_state", Some(50.0)), ("latency", None)]
            .into_iter()
            .map(|(name, hz)| {
                let index = logger::BUS_TOPICS.iter().position(|t| *t == name).unwrap();
                let key = crate::counts::key_expr("r", &root, name);
                let publisher = session.declare_publisher(key).wait().unwrap();
                (index, Channel::new(name, hz, publisher, None, None))
            })
            .collect();
        let commands = Commands::new(
            Vec::new(),
            None,
            Identity {
                robot: "r".into(),
                bus: root.clone(),
            },
            Duration::from_millis(200),
            None,
        );
        let requests = declare_requests(&session, &names).unwrap();
        let mut forward = Forward::new(
            names,
            bus_side,
            channels,
            commands,
            requests,
            Some(Duration::from_secs(2)),
        );

        let t0 = 10_000 * MS;
        let clock = MockClock::new(t0);
        Stage::<MockClock>::start(&mut forward, &clock).unwrap();
        let publish_joints = |joints: &mut shm_types::Publisher<JointState>, from: u64| {
            for k in from..from + 5 {
                joints.publish(JointState::default(), k).unwrap();
            }
        };
        // Tick 1: samples 1..=5 of the 50 Hz topic, three latency snapshots.
        publish_joints(&mut joints, 1);
        for k in 0..3 {
            latency
                .publish(LatencySnapshot::default(), 100 + k)
                .unwrap();
        }
        clock.set(t0 + 2 * MS);
        assert_eq!(forward.process(&tick(&clock, 1, false)), Flow::Continue);
        // Tick 2, 2 ms later: samples 6..=10, before the topic's next deadline.
        publish_joints(&mut joints, 6);
        clock.set(t0 + 4 * MS);
        assert_eq!(forward.process(&tick(&clock, 2, false)), Flow::Continue);
        // The deadline: 20 ms after the first put.
        clock.set(t0 + 21 * MS);
        assert_eq!(forward.process(&tick(&clock, 3, false)), Flow::Continue);
        clock.set(t0 + 22 * MS);
        assert_eq!(forward.process(&tick(&clock, 4, false)), Flow::Continue);
        // A second after the start: the counters.
        clock.set(t0 + 1_000 * MS);
        assert_eq!(forward.process(&tick(&clock, 5, false)), Flow::Continue);

        let got = received(&sub);
        let times = |topic: &str| -> Vec<u64> {
            got.iter()
                .filter(|(t, _)| t == topic)
                .map(|(_, v)| v["header"]["sample_time_ns"].as_u64().unwrap())
                .collect()
        };
        assert_eq!(times("joint_state"), [5, 10], "the newest at each deadline");
        assert_eq!(times("latency"), [100, 101, 102], "every sample");
        let s = forward.summary();
        assert_eq!(
            s.topics["joint_state"],
            TopicCount {
                published: 2,
                decimated: 8,
                failed: 0
            }
        );
        assert_eq!(s.topics["latency"].published, 3);
        let info = got
            .iter()
            .find(|(t, _)| t == "bridge")
            .map(|(_, v)| v)
            .expect("the counters after a second");
        assert_eq!(info["uptime_s"], 1.0);
        assert_eq!(info["topics"]["joint_state"]["published"], 2);
        assert_eq!(info["bytes"].as_u64(), Some(s.bytes));
        assert!(s.bytes > 0);
        let beat = heartbeats
            .recv()
            .unwrap()
            .expect("a heartbeat at the first tick");
        assert_eq!(&beat.process[..6], b"bridge");
        assert_eq!(beat.started_ns, t0);

        // A stop request ends it at once; so does the end of its duration.
        assert_eq!(forward.process(&tick(&clock, 6, true)), Flow::Stop);
        clock.set(t0 + 2_000 * MS);
        assert_eq!(forward.process(&tick(&clock, 7, false)), Flow::Stop);
        drop(forward);
        let _ = session.close().wait();
    }
}
