//! `apf log export RUN.mcap --ros2 DIR`: a logger recording as a rosbag2 bag, the layout
//! `ros2 bag info/play` (rosbag2's MCAP storage plugin) and Foxglove's ROS 2 mode open.
//!
//! - `DIR/<DIR's name>_0.mcap`: MCAP profile `ros2`; one schema per ROS 2 type, encoding
//!   `ros2msg` (the `.msg` text, then each type it uses after a line of 80 `=` and
//!   `MSG: pkg/Type`, as rosbag2 writes them); one channel per recorded topic that has a
//!   ROS 2 type (the bridge's: `sensor_msgs` where a standard type exists, `apf_msgs` for the
//!   rest; the operator's command topics have none and are left out, and counted), message
//!   encoding `cdr`, channel metadata `offered_qos_profiles` and `topic_type_hash`; a
//!   `rosbag2` metadata record holding the bag's description, as rosbag2 writes it.
//! - `DIR/metadata.yaml`: `rosbag2_bagfile_information` version 9: storage `mcap`, each
//!   topic's name, type, `cdr`, QoS and RIHS01 type hash with its message count, the start
//!   time and duration.
//! - Times: the recording's stamps are `CLOCK_MONOTONIC`; a bag's are UNIX time. Each file's
//!   opening metadata record holds both clocks read together when the logger opened it, so
//!   every stamp moves by that one offset (the message times, and the `std_msgs/Header`
//!   stamps, which are the sample times). The JSON recording is left as it was.
//!
//! Untrusted input: a message that is not its topic's JSON, or a file without the opening
//! clocks, is an error naming the file, the topic and the key. A file that ends in a truncated
//! tail (a killed logger) is exported up to it, and said so.

use anyhow::{Context as _, bail};
use bridge::{RosType, WallClock};
use logger::Sample;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The rosbag2 metadata version written (ROS 2 Jazzy's).
pub const BAG_VERSION: u32 = 9;
/// QoS of every topic: the bridge's live ROS 2 publishers' (a sensor stream's profile).
const QOS_DEPTH: u32 = 10;

/// What an export wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BagSummary {
    /// The bag's MCAP file.
    pub mcap: PathBuf,
    /// Per topic: name, ROS 2 type, messages.
    pub topics: Vec<(String, &'static str, u64)>,
    /// Messages of topics without a ROS 2 type, left out.
    pub left_out: u64,
    /// The recording ended in a truncated tail (exported up to it).
    pub truncated: bool,
}

/// A duration or time as rosbag2 writes it (`sec`, `nsec`).
#[derive(Debug, Serialize)]
struct SecNsec {
    sec: i64,
    nsec: u32,
}

/// rmw's "infinite" duration, as rosbag2 writes an unset deadline, lifespan or lease.
const INFINITE: SecNsec = SecNsec {
    sec: 9_223_372_036,
    nsec: 854_775_807,
};

/// One offered QoS profile, in the form of rosbag2's version 9 metadata.
#[derive(Debug, Serialize)]
struct Qos {
    history: &'static str,
    depth: u32,
    reliability: &'static str,
    durability: &'static str,
    deadline: SecNsec,
    lifespan: SecNsec,
    liveliness: &'static str,
    liveliness_lease_duration: SecNsec,
    avoid_ros_namespace_conventions: bool,
}

fn offered_qos() -> Vec<Qos> {
    vec![Qos {
        history: "keep_last",
        depth: QOS_DEPTH,
        reliability: "best_effort",
        durability: "volatile",
        deadline: INFINITE,
        lifespan: INFINITE,
        liveliness: "automatic",
        liveliness_lease_duration: INFINITE,
        avoid_ros_namespace_conventions: false,
    }]
}

#[derive(Debug, Serialize)]
struct Nanoseconds {
    nanoseconds: u64,
}

#[derive(Debug, Serialize)]
struct SinceEpoch {
    nanoseconds_since_epoch: u64,
}

#[derive(Debug, Serialize)]
struct TopicMetadata {
    name: String,
    #[serde(rename = "type")]
    type_name: &'static str,
    serialization_format: &'static str,
    offered_qos_profiles: Vec<Qos>,
    type_description_hash: &'static str,
}

#[derive(Debug, Serialize)]
struct TopicCount {
    topic_metadata: TopicMetadata,
    message_count: u64,
}

#[derive(Debug, Serialize)]
struct FileInfo {
    path: String,
    starting_time: SinceEpoch,
    duration: Nanoseconds,
    message_count: u64,
}

/// `rosbag2_bagfile_information`.
#[derive(Debug, Serialize)]
struct BagInfo {
    version: u32,
    storage_identifier: &'static str,
    relative_file_paths: Vec<String>,
    starting_time: SinceEpoch,
    duration: Nanoseconds,
    message_count: u64,
    topics_with_message_count: Vec<TopicCount>,
    compression_format: &'static str,
    compression_mode: &'static str,
    files: Vec<FileInfo>,
    custom_data: BTreeMap<String, String>,
    ros_distro: &'static str,
}

#[derive(Debug, Serialize)]
struct MetadataFile<'a> {
    rosbag2_bagfile_information: &'a BagInfo,
}

/// One recorded message, re-encoded: wall-clock time, topic number, CDR payload.
struct Cdr {
    time_ns: u64,
    topic: usize,
    payload: Vec<u8>,
}

/// The recording's clocks at open: the offset from `CLOCK_MONOTONIC` to UNIX time.
fn clock_of(file: &Path, buf: &[u8]) -> anyhow::Result<WallClock> {
    let reader =
        mcap::read::LinearReader::new_with_options(buf, mcap::read::Options::IgnoreEndMagic.into())
            .with_context(|| format!("{} is not an MCAP file", file.display()))?;
    for record in reader {
        // The clocks are in the file's first records: a damaged tail does not matter here.
        let Ok(record) = record else { break };
        let mcap::records::Record::Metadata(m) = record else {
            continue;
        };
        if m.name != logger::METADATA_NAME {
            continue;
        }
        let key = |k: &str| -> anyhow::Result<i64> {
            let v = m.metadata.get(k).with_context(|| {
                format!("{}: metadata '{}' has no key {k}", file.display(), m.name)
            })?;
            v.parse().with_context(|| {
                format!(
                    "{}: metadata '{}' key {k}: '{v}' is not an integer",
                    file.display(),
                    m.name
                )
            })
        };
        let monotonic = key(logger::MONOTONIC_AT_OPEN_KEY)?;
        let unix = key(logger::UNIX_AT_OPEN_KEY)?;
        return Ok(WallClock {
            offset_ns: unix - monotonic,
        });
    }
    bail!(
        "{}: no '{}' metadata record with the clocks at open (not a recording of the logger?)",
        file.display(),
        logger::METADATA_NAME
    )
}

/// Every message of a topic with a ROS 2 type, as CDR on the wall clock, in time order;
/// the count of messages left out, and whether the file ended in a truncated tail.
fn read_cdr(file: &Path, buf: &[u8], clock: &WallClock) -> anyhow::Result<(Vec<Cdr>, u64, bool)> {
    let stream =
        mcap::MessageStream::new_with_options(buf, mcap::read::Options::IgnoreEndMagic.into())
            .with_context(|| format!("{} is not an MCAP file", file.display()))?;
    let (mut out, mut left_out, mut truncated) = (Vec::new(), 0u64, false);
    let mut scratch = Vec::new();
    // Per channel, the joint names it states (the logger's `--profile`; Agile-PF's if none).
    let mut joints: BTreeMap<u16, logger::JointNames> = BTreeMap::new();
    for m in stream {
        let Ok(m) = m else {
            truncated = true;
            break;
        };
        let Some(topic) = m.channel.topic.strip_prefix(logger::TOPIC_PREFIX) else {
            continue;
        };
        let Some(index) = logger::BUS_TOPICS.iter().position(|t| *t == topic) else {
            continue;
        };
        if bridge::ros_type(index).is_none() {
            left_out += 1;
            continue;
        }
        let what = || {
            format!(
                "{}: message {} on {}",
                file.display(),
                m.sequence,
                m.channel.topic
            )
        };
        let value: serde_json::Value =
            serde_json::from_slice(&m.data).with_context(|| format!("{}: not JSON", what()))?;
        let sample = Sample::from_json(index, &value).with_context(what)?;
        let names = match joints.entry(m.channel.id) {
            std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::btree_map::Entry::Vacant(e) => {
                let stated = logger::recorded_joint_names(&m.channel.metadata)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", what()))?;
                e.insert(match stated {
                    Some(n) => n,
                    None => logger::joint_names(None)?,
                })
            }
        };
        bridge::encode(&sample, clock, names, &mut scratch).with_context(what)?;
        out.push(Cdr {
            time_ns: u64::try_from(clock.wall_ns(m.log_time)).unwrap_or(0),
            topic: index,
            payload: scratch.clone(),
        });
    }
    // Stable: messages of one time keep the recording's order.
    out.sort_by_key(|c| c.time_ns);
    Ok((out, left_out, truncated))
}

/// The bag's description from its messages (`files` names `mcap_name`).
fn bag_info(messages: &[Cdr], mcap_name: &str, source: &Path, clock: &WallClock) -> BagInfo {
    let mut counts: BTreeMap<usize, u64> = BTreeMap::new();
    for c in messages {
        *counts.entry(c.topic).or_default() += 1;
    }
    let start = messages.first().map_or(0, |c| c.time_ns);
    let end = messages.last().map_or(0, |c| c.time_ns);
    let topics = counts
        .iter()
        .filter_map(|(&i, &n)| {
            let ty = bridge::ros_type(i)?;
            Some(TopicCount {
                topic_metadata: TopicMetadata {
                    name: logger::channel_topic(logger::BUS_TOPICS[i]),
                    type_name: ty.name,
                    serialization_format: "cdr",
                    offered_qos_profiles: offered_qos(),
                    type_description_hash: ty.hash,
                },
                message_count: n,
            })
        })
        .collect();
    let count = messages.len() as u64;
    BagInfo {
        version: BAG_VERSION,
        storage_identifier: "mcap",
        relative_file_paths: vec![mcap_name.to_string()],
        starting_time: SinceEpoch {
            nanoseconds_since_epoch: start,
        },
        duration: Nanoseconds {
            nanoseconds: end - start,
        },
        message_count: count,
        topics_with_message_count: topics,
        compression_format: "",
        compression_mode: "",
        files: vec![FileInfo {
            path: mcap_name.to_string(),
            starting_time: SinceEpoch {
                nanoseconds_since_epoch: start,
            },
            duration: Nanoseconds {
                nanoseconds: end - start,
            },
            message_count: count,
        }],
        custom_data: BTreeMap::from([
            ("apf.recording".to_string(), source.display().to_string()),
            (
                "apf.monotonic_to_unix_offset_ns".to_string(),
                clock.offset_ns.to_string(),
            ),
        ]),
        ros_distro: "jazzy",
    }
}

/// Writes the bag's MCAP file.
fn write_mcap(path: &Path, messages: &[Cdr], info: &BagInfo) -> anyhow::Result<()> {
    let ctx = || format!("writing {}", path.display());
    let file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .with_context(ctx)?;
    let mut w = mcap::WriteOptions::new()
        .profile("ros2")
        .library(concat!(
            "apf ",
            env!("CARGO_PKG_VERSION"),
            " (rosbag2 layout)"
        ))
        .compression(Some(mcap::Compression::Zstd))
        .create(std::io::BufWriter::new(file))
        .with_context(ctx)?;
    let qos = yaml_serde::to_string(&offered_qos()).context("QoS as YAML")?;
    let mut channels: BTreeMap<usize, (u16, u32)> = BTreeMap::new();
    let mut schemas: BTreeMap<&'static str, u16> = BTreeMap::new();
    for c in messages {
        if channels.contains_key(&c.topic) {
            continue;
        }
        let ty: &RosType = bridge::ros_type(c.topic).expect("read_cdr kept typed topics only");
        let schema = match schemas.get(ty.name) {
            Some(&id) => id,
            None => {
                let id = w
                    .add_schema(ty.name, "ros2msg", ty.ros2msg_schema().as_bytes())
                    .with_context(ctx)?;
                schemas.insert(ty.name, id);
                id
            }
        };
        let meta = BTreeMap::from([
            ("offered_qos_profiles".to_string(), qos.clone()),
            ("topic_type_hash".to_string(), ty.hash.to_string()),
        ]);
        let topic = logger::channel_topic(logger::BUS_TOPICS[c.topic]);
        let id = w
            .add_channel(schema, &topic, "cdr", &meta)
            .with_context(ctx)?;
        channels.insert(c.topic, (id, 0));
    }
    for c in messages {
        let (id, seq) = channels.get_mut(&c.topic).expect("channel added above");
        *seq += 1;
        let header = mcap::records::MessageHeader {
            channel_id: *id,
            sequence: *seq,
            log_time: c.time_ns,
            publish_time: c.time_ns,
        };
        w.write_to_known_channel(&header, &c.payload)
            .with_context(ctx)?;
    }
    let described = yaml_serde::to_string(info).context("the bag's description as YAML")?;
    w.write_metadata(&mcap::records::Metadata {
        name: "rosbag2".into(),
        metadata: BTreeMap::from([("serialized_metadata".to_string(), described)]),
    })
    .with_context(ctx)?;
    w.finish().with_context(ctx)?;
    Ok(())
}

/// Writes the bag into `dir` (a new folder, or an empty one) from the recording `file`.
pub fn export(file: &Path, dir: &Path) -> anyhow::Result<BagSummary> {
    if dir.exists() && std::fs::read_dir(dir).map_or(true, |mut d| d.next().is_some()) {
        bail!(
            "--ros2 {}: exists and is not an empty folder",
            dir.display()
        );
    }
    let buf = std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
    let clock = clock_of(file, &buf)?;
    let (messages, left_out, truncated) = read_cdr(file, &buf, &clock)?;
    let name = dir
        .file_name()
        .with_context(|| format!("--ros2 {}: give a folder name", dir.display()))?
        .to_string_lossy()
        .into_owned();
    let mcap_name = format!("{name}_0.mcap");
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let info = bag_info(&messages, &mcap_name, file, &clock);
    let mcap = dir.join(&mcap_name);
    write_mcap(&mcap, &messages, &info)?;
    let yaml = yaml_serde::to_string(&MetadataFile {
        rosbag2_bagfile_information: &info,
    })
    .context("metadata.yaml")?;
    let meta = dir.join("metadata.yaml");
    std::fs::write(&meta, yaml).with_context(|| format!("writing {}", meta.display()))?;
    Ok(BagSummary {
        mcap,
        topics: info
            .topics_with_message_count
            .iter()
            .map(|t| {
                (
                    t.topic_metadata.name.clone(),
                    t.topic_metadata.type_name,
                    t.message_count,
                )
            })
            .collect(),
        left_out,
        truncated,
    })
}

/// `apf log export FILE --ros2 DIR`: writes the bag and says what it holds.
pub fn run(file: &Path, dir: &Path) -> anyhow::Result<()> {
    let s = export(file, dir)?;
    println!(
        "{}: rosbag2 bag (MCAP, CDR), metadata.yaml beside it",
        s.mcap.display()
    );
    for (topic, ty, n) in &s.topics {
        println!("  {topic:<24} {ty:<32} {n} messages");
    }
    if s.left_out > 0 {
        println!(
            "  {} messages of the command topics left out (no ROS 2 type)",
            s.left_out
        );
    }
    if s.truncated {
        println!("  the recording ends in a truncated tail: exported up to it");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::{ControlStatus, Header, JointState, OperatorCommand};

    /// A logger-like recording: the opening clocks, then `samples` as JSON at their publish
    /// times.
    fn recording(path: &Path, monotonic_at_open: u64, unix_at_open: u64, samples: &[Sample]) {
        let mut w = mcap::WriteOptions::new()
            .create(std::io::BufWriter::new(
                std::fs::File::create(path).unwrap(),
            ))
            .unwrap();
        w.write_metadata(&mcap::records::Metadata {
            name: logger::METADATA_NAME.into(),
            metadata: BTreeMap::from([
                (
                    logger::MONOTONIC_AT_OPEN_KEY.into(),
                    monotonic_at_open.to_string(),
                ),
                (logger::UNIX_AT_OPEN_KEY.into(), unix_at_open.to_string()),
            ]),
        })
        .unwrap();
        let mut ids = BTreeMap::new();
        for (seq, s) in samples.iter().enumerate() {
            let i = s.topic_index();
            let id = *ids.entry(i).or_insert_with(|| {
                let (name, schema) = logger::schema(i, &logger::joint_names(None).unwrap());
                let sid = w
                    .add_schema(name, "jsonschema", schema.to_string().as_bytes())
                    .unwrap();
                let topic = logger::channel_topic(logger::BUS_TOPICS[i]);
                w.add_channel(sid, &topic, "json", &BTreeMap::new())
                    .unwrap()
            });
            let mut buf = Vec::new();
            s.write_json(&mut buf).unwrap();
            let t = s.header().publish_time_ns;
            let header = mcap::records::MessageHeader {
                channel_id: id,
                sequence: seq as u32,
                log_time: t,
                publish_time: t,
            };
            w.write_to_known_channel(&header, &buf).unwrap();
        }
        w.finish().unwrap();
    }

    fn header(seq: u64, t: u64) -> Header {
        Header {
            seq,
            sample_time_ns: t - 100,
            publish_time_ns: t,
            ..Default::default()
        }
    }

    #[test]
    fn a_recording_becomes_a_ros2_bag_on_the_unix_clock() {
        let dir = tempfile::tempdir().unwrap();
        let rec = dir.path().join("run.mcap");
        // Out of time order across topics, as the logger's queue may write them.
        let samples = [
            Sample::ControlStatus(ControlStatus {
                header: header(1, 5_000),
                ticks: 7,
                ..Default::default()
            }),
            Sample::JointState(JointState {
                header: header(1, 4_000),
                ..Default::default()
            }),
            Sample::OperatorCommand(OperatorCommand {
                header: header(1, 4_500),
                ..Default::default()
            }),
            Sample::ControlStatus(ControlStatus {
                header: header(2, 6_000),
                ticks: 8,
                ..Default::default()
            }),
        ];
        let (mono, unix) = (1_000, 1_700_000_000_000_000_000);
        recording(&rec, mono, unix, &samples);
        let bag = dir.path().join("b");
        let s = export(&rec, &bag).unwrap();
        assert_eq!(s.left_out, 1, "the operator command has no ROS 2 type");
        assert_eq!(
            s.topics,
            [
                ("/apf/joint_state".into(), "sensor_msgs/msg/JointState", 1),
                (
                    "/apf/control_status".into(),
                    "apf_msgs/msg/ControlStatus",
                    2
                ),
            ]
        );
        let buf = std::fs::read(bag.join("b_0.mcap")).unwrap();
        let mut times = Vec::new();
        for m in mcap::MessageStream::new(&buf).unwrap() {
            let m = m.unwrap();
            let schema = m.channel.schema.as_ref().unwrap();
            assert_eq!(schema.encoding, "ros2msg");
            assert_eq!(m.channel.message_encoding, "cdr");
            let ty = bridge::ros_type(if m.channel.topic == "/apf/joint_state" {
                2
            } else {
                5
            });
            assert_eq!(schema.name, ty.unwrap().name);
            assert_eq!(m.channel.metadata["topic_type_hash"], ty.unwrap().hash);
            assert!(m.channel.metadata["offered_qos_profiles"].contains("best_effort"));
            assert_eq!(&m.data[..4], &bridge::CDR_LE_HEADER);
            times.push(m.log_time);
        }
        let at = |t: u64| t - mono + unix;
        assert_eq!(times, [at(4_000), at(5_000), at(6_000)]);
        let yaml: serde_json::Value =
            yaml_serde::from_str(&std::fs::read_to_string(bag.join("metadata.yaml")).unwrap())
                .unwrap();
        let info = &yaml["rosbag2_bagfile_information"];
        assert_eq!(info["version"], 9);
        assert_eq!(info["storage_identifier"], "mcap");
        assert_eq!(info["message_count"], 3);
        assert_eq!(info["starting_time"]["nanoseconds_since_epoch"], at(4_000));
        assert_eq!(info["duration"]["nanoseconds"], 2_000);
        let t = &info["topics_with_message_count"][1];
        assert_eq!(t["message_count"], 2);
        assert_eq!(t["topic_metadata"]["serialization_format"], "cdr");
        assert_eq!(
            t["topic_metadata"]["type_description_hash"],
            bridge::apf_msgs::CONTROL_STATUS.hash
        );
        assert_eq!(t["topic_metadata"]["offered_qos_profiles"][0]["depth"], 10);
        // Never over an earlier bag.
        let e = export(&rec, &bag).unwrap_err().to_string();
        assert!(e.contains("not an empty folder"), "{e}");
    }

    #[test]
    fn a_file_without_the_opening_clocks_or_with_a_bad_message_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let rec = dir.path().join("plain.mcap");
        let mut w = mcap::WriteOptions::new()
            .create(std::io::BufWriter::new(
                std::fs::File::create(&rec).unwrap(),
            ))
            .unwrap();
        w.finish().unwrap();
        drop(w);
        let e = format!("{:#}", export(&rec, &dir.path().join("x")).unwrap_err());
        assert!(e.contains("no 'apf' metadata record"), "{e}");

        let rec = dir.path().join("bad.mcap");
        let mut w = mcap::WriteOptions::new()
            .create(std::io::BufWriter::new(
                std::fs::File::create(&rec).unwrap(),
            ))
            .unwrap();
        w.write_metadata(&mcap::records::Metadata {
            name: logger::METADATA_NAME.into(),
            metadata: BTreeMap::from([
                (logger::MONOTONIC_AT_OPEN_KEY.into(), "1".into()),
                (logger::UNIX_AT_OPEN_KEY.into(), "2".into()),
            ]),
        })
        .unwrap();
        let sid = w.add_schema("apf.JointState", "jsonschema", b"{}").unwrap();
        let id = w
            .add_channel(sid, "/apf/joint_state", "json", &BTreeMap::new())
            .unwrap();
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: 3,
            log_time: 10,
            publish_time: 10,
        };
        w.write_to_known_channel(&header, br#"{"header": {"seq": 1}}"#)
            .unwrap();
        w.finish().unwrap();
        drop(w);
        let e = format!("{:#}", export(&rec, &dir.path().join("y")).unwrap_err());
        assert!(
            e.contains("message 3 on /apf/joint_state")
                && e.contains("header.sample_time_ns: missing"),
            "{e}"
        );
    }
}
