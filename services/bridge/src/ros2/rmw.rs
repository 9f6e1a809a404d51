//! The bus topics on Zenoh the way ROS 2's Zenoh middleware (rmw_zenoh, Jazzy and later)
//! publishes them, so a ROS 2 laptop (`RMW_IMPLEMENTATION=rmw_zenoh_cpp`) sees a node
//! `/<robot>/apf_bridge` and its publishers, and `ros2 topic echo` decodes the samples.
//!
//! - Data: `<domain>/<robot>/<topic>/<pkg>::msg::dds_::<Type>_/<RIHS01 hash>`, a CDR payload
//!   ([`super::encode`]) and the attachment rmw_zenoh requires ([`attachment`]).
//! - Graph: liveliness tokens `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP>/
//!   <enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]`, every `/` inside a name
//!   written `%`.
//! - QoS: best effort, volatile, keep the last 10 (a sensor stream's profile); a laptop's
//!   default (reliable) subscription does not match it in ROS 2's rules, so subscribe with
//!   `--qos-reliability best_effort` (or the sensor-data profile).
//! - Publish only: the bridge declares no ROS 2 subscription or service.

use super::{RosType, WallClock};
use logger::Sample;

/// The node's name.
pub const NODE_NAME: &str = "apf_bridge";

/// The liveliness tokens' admin space.
pub const LIVELINESS_PREFIX: &str = "@ros2_lv";

/// The publishers' QoS in a liveliness token: best effort (2), depth 10; the rest rmw_zenoh's
/// defaults (volatile, keep last, no deadline, lifespan or liveliness lease), left empty.
pub const QOS: &str = "2::,10:,:,:,,";

/// A ROS 2 name (a namespace or topic chunk) from a bus name: letters, digits and `_`, not
/// starting with a digit.
pub fn check_ros_name(what: &str, s: &str) -> anyhow::Result<()> {
    let ok = !s.is_empty()
        && !s.starts_with(|c: char| c.is_ascii_digit())
        && s.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_');
    anyhow::ensure!(
        ok,
        "{what} `{s}`: a ROS 2 name takes letters, digits and '_' and starts with a letter or '_'"
    );
    Ok(())
}

/// `/agile_pf/joint_state` → `%agile_pf%joint_state` (rmw_zenoh's mangling).
pub fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

/// The data key of a topic: `0/agile_pf/joint_state/sensor_msgs::msg::dds_::JointState_/RIHS01_…`.
pub fn data_key(domain: u32, topic: &str, ty: &RosType) -> String {
    format!(
        "{domain}/{}/{}/{}",
        topic.trim_matches('/'),
        ty.dds_name(),
        ty.hash
    )
}

/// A Zenoh session id as rmw_zenoh writes it in tokens: the id's bytes from the most
/// significant (a little-endian u128), each in hex without a leading zero.
pub fn zid_string(zid: &zenoh::session::ZenohId) -> String {
    zid.to_le_bytes()
        .iter()
        .rev()
        .map(|b| format!("{b:x}"))
        .collect()
}

/// Who the node is in its tokens.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeInfo {
    /// The ROS domain id.
    pub domain: u32,
    /// [`zid_string`] of the session.
    pub zid: String,
    /// `/<robot>`.
    pub namespace: String,
}

impl NodeInfo {
    fn prefix(&self, entity_id: u32, kind: &str) -> String {
        // Node id 0, the enclave "/" (rcl's default), mangled like every name.
        format!(
            "{LIVELINESS_PREFIX}/{}/{}/0/{entity_id}/{kind}/%/{}/{NODE_NAME}",
            self.domain,
            self.zid,
            mangle(&self.namespace)
        )
    }

    /// The node's token (entity id 0).
    pub fn node_token(&self) -> String {
        self.prefix(0, "NN")
    }

    /// A publisher's token.
    pub fn publisher_token(&self, entity_id: u32, topic: &str, ty: &RosType) -> String {
        format!(
            "{}/{}/{}/{}/{QOS}",
            self.prefix(entity_id, "MP"),
            mangle(topic),
            mangle(&ty.dds_name()),
            ty.hash
        )
    }
}

/// An entity's GID as rmw_zenoh makes it: XXH3-128 of its liveliness token, the low 64 bits
/// then the high 64 bits, each little-endian.
pub fn gid(token: &str) -> [u8; 16] {
    let h = xxhash_rust::xxh3::xxh3_128(token.as_bytes());
    let mut out = [0u8; 16];
    out[..8].copy_from_slice(&(h as u64).to_le_bytes());
    out[8..].copy_from_slice(&((h >> 64) as u64).to_le_bytes());
    out
}

/// The attachment every rmw_zenoh sample carries (Zenoh's serializer): the publisher's
/// sequence number (from 1) and the source time (ns since the UNIX epoch) as i64
/// little-endian, then the 16-byte GID as a sequence (its length 16 as one LEB128 byte).
pub fn attachment(seq: i64, source_time_ns: i64, gid: &[u8; 16]) -> [u8; 33] {
    let mut out = [0u8; 33];
    out[..8].copy_from_slice(&seq.to_le_bytes());
    out[8..16].copy_from_slice(&source_time_ns.to_le_bytes());
    out[16] = 16;
    out[17..].copy_from_slice(gid);
    out
}

/// The bridge's ROS 2 node: its graph token and the wall clock its stamps use.
#[derive(Debug)]
pub struct Ros2Node {
    info: NodeInfo,
    robot: String,
    clock: WallClock,
    joints: logger::JointNames,
    _token: zenoh::liveliness::LivelinessToken,
}

impl Ros2Node {
    /// Declares the node `/<robot>/apf_bridge` in `domain`; its joint states name `joints`.
    pub fn declare(
        session: &zenoh::Session,
        domain: u32,
        robot: &str,
        joints: logger::JointNames,
    ) -> anyhow::Result<Self> {
        use zenoh::Wait as _;
        let info = NodeInfo {
            domain,
            zid: zid_string(&session.zid()),
            namespace: format!("/{robot}"),
        };
        let key = info.node_token();
        let token = session
            .liveliness()
            .declare_token(key.clone())
            .wait()
            .map_err(|e| anyhow::anyhow!("declaring the ROS 2 node token {key}: {e}"))?;
        tracing::info!(
            "ROS 2 (rmw_zenoh) node /{robot}/{NODE_NAME} in domain {domain}, topics /{robot}/<topic>"
        );
        Ok(Ros2Node {
            info,
            robot: robot.to_string(),
            clock: WallClock::now(),
            joints,
            _token: token,
        })
    }

    /// The publisher of a bus topic (an index into `BUS_TOPICS`), entity id `1 + n`; `None`
    /// for a topic without a ROS 2 type.
    pub fn topic(
        &self,
        session: &zenoh::Session,
        topic_index: usize,
        n: usize,
    ) -> anyhow::Result<Option<Ros2Topic>> {
        let Some(ty) = super::ros_type(topic_index) else {
            return Ok(None);
        };
        let topic = format!("/{}/{}", self.robot, logger::BUS_TOPICS[topic_index]);
        let (id, clock, joints) = (1 + n as u32, self.clock, self.joints.clone());
        Ros2Topic::declare(session, &self.info, id, &topic, ty, clock, joints).map(Some)
    }
}

/// One topic's ROS 2 publisher: its Zenoh publisher, its graph token, its GID and count.
#[derive(Debug)]
pub struct Ros2Topic {
    publisher: zenoh::pubsub::Publisher<'static>,
    _token: zenoh::liveliness::LivelinessToken,
    gid: [u8; 16],
    seq: i64,
    clock: WallClock,
    joints: logger::JointNames,
    buf: Vec<u8>,
    /// Payload bytes put.
    pub bytes: u64,
    /// Samples refused (an encoding error or a failed put).
    pub failed: u64,
}

impl Ros2Topic {
    /// Declares the publisher and its liveliness token; its joint states name `joints`.
    pub fn declare(
        session: &zenoh::Session,
        node: &NodeInfo,
        entity_id: u32,
        topic: &str,
        ty: &'static RosType,
        clock: WallClock,
        joints: logger::JointNames,
    ) -> anyhow::Result<Ros2Topic> {
        use zenoh::Wait as _;
        let key = data_key(node.domain, topic, ty);
        let publisher = session
            .declare_publisher(key.clone())
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .wait()
            .map_err(|e| anyhow::anyhow!("declaring the ROS 2 publisher {key}: {e}"))?;
        let token_key = node.publisher_token(entity_id, topic, ty);
        let token = session
            .liveliness()
            .declare_token(token_key.clone())
            .wait()
            .map_err(|e| anyhow::anyhow!("declaring the ROS 2 token {token_key}: {e}"))?;
        Ok(Ros2Topic {
            publisher,
            _token: token,
            gid: gid(&token_key),
            seq: 0,
            clock,
            joints,
            buf: Vec::with_capacity(1024),
            bytes: 0,
            failed: 0,
        })
    }

    /// Encodes and puts one sample; the payload bytes put.
    pub fn put(&mut self, sample: &Sample) -> u64 {
        use zenoh::Wait as _;
        let buf = &mut self.buf;
        if super::encode(sample, &self.clock, &self.joints, buf).is_err() {
            self.failed += 1;
            return 0;
        }
        self.seq += 1;
        let now_ns = self.clock.wall_ns(shm_types::monotonic_ns());
        let att = attachment(self.seq, now_ns, &self.gid);
        match self
            .publisher
            .put(buf.as_slice())
            .attachment(att.as_slice())
            .wait()
        {
            Ok(()) => {
                self.bytes += buf.len() as u64;
                buf.len() as u64
            }
            Err(_) => {
                self.failed += 1;
                0
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros2::std_types::JOINT_STATE;

    #[test]
    fn keys_and_tokens_are_rmw_zenohs() {
        assert_eq!(
            data_key(0, "/agile_pf/joint_state", &JOINT_STATE),
            "0/agile_pf/joint_state/sensor_msgs::msg::dds_::JointState_/\
             RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
        );
        let node = NodeInfo {
            domain: 7,
            zid: "a1b2".into(),
            namespace: "/agile_pf".into(),
        };
        assert_eq!(
            node.node_token(),
            "@ros2_lv/7/a1b2/0/0/NN/%/%agile_pf/apf_bridge"
        );
        assert_eq!(
            node.publisher_token(3, "/agile_pf/joint_state", &JOINT_STATE),
            "@ros2_lv/7/a1b2/0/3/MP/%/%agile_pf/apf_bridge/%agile_pf%joint_state/\
             sensor_msgs::msg::dds_::JointState_/\
             RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e/2::,10:,:,:,,"
        );
        assert!(check_ros_name("--robot", "agile_pf").is_ok());
        for bad in ["agile-pf", "2legs", ""] {
            assert!(check_ros_name("--robot", bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn attachment_is_33_bytes_seq_time_and_gid() {
        let g = gid("@ros2_lv/0/x/0/0/NN/%/%/n");
        let a = attachment(5, -2, &g);
        assert_eq!(&a[..8], &5i64.to_le_bytes());
        assert_eq!(&a[8..16], &(-2i64).to_le_bytes());
        assert_eq!(a[16], 16);
        assert_eq!(&a[17..], &g);
        // XXH3-128 of the empty input, the reference implementation's published value
        // (low half first).
        let e = gid("");
        assert_eq!(u128::from_le_bytes(e), 0x99aa06d3014798d86001c324468d497f);
    }
}
