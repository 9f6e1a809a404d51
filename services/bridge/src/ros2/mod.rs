//! The bus topics as ROS 2 messages: type names, `.msg` definitions, RIHS01 type hashes and
//! CDR encoders, for the bridge's rmw_zenoh output ([`rmw`]) and for anything else that
//! writes ROS 2 data (a rosbag2 export).
//!
//! - Standard types where they exist: `sensor_msgs/msg/JointState`, `sensor_msgs/msg/Imu`,
//!   `sensor_msgs/msg/Joy`. Our own package `apf_msgs` (its `.msg` files, `package.xml` and
//!   `CMakeLists.txt` in `services/bridge/msg/apf_msgs`, a colcon workspace builds it) for
//!   the rest: control status, latency snapshots, policy actions, joint commands, heartbeats.
//!   The operator's command topics (`swap_request`, `operator_command`) have no ROS 2 type:
//!   they are commands, not telemetry.
//! - Payloads: the CDR encapsulation header `00 01 00 00` (little-endian CDR), then the
//!   message in XCDR1 little-endian ([`cdr_encoding`], RustDDS's serde CDR).
//! - Stamps: `std_msgs/Header` stamps are the sample time on the wall clock
//!   ([`WallClock`]: the bus's `CLOCK_MONOTONIC` time plus one offset measured once); the
//!   `apf_msgs` types also carry the bus header itself ([`BusHeader`]: sequence number and
//!   monotonic stamps), so a sample can be found in a recording.
//! - The type hashes are the RIHS01 hashes ROS 2 computes from the definitions; the bridge's
//!   tests check every one against `rosbags`' own computation from the same `.msg` files.

pub mod rmw;

use logger::Sample;
use serde::Serialize;
use shm_types::{
    ControlStatus, Heartbeat, ImuSample, JOINT_COUNT, JointCommand, JointState, JoystickState,
    LatencySnapshot, PolicyAction, SafetyState, StateReason, lock_states,
};

/// A ROS 2 message type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RosType {
    /// `sensor_msgs/msg/JointState`.
    pub name: &'static str,
    /// `RIHS01_<sha256 hex>`: the type hash ROS 2 computes from the definition.
    pub hash: &'static str,
    /// The definition (`.msg` text) of the type itself.
    pub msg: &'static str,
    /// The types its fields use, recursively, in the order a `ros2msg` schema lists them.
    pub depends: &'static [&'static RosType],
}

impl RosType {
    /// The DDS name rmw_zenoh puts in key expressions: `sensor_msgs::msg::dds_::JointState_`.
    pub fn dds_name(&self) -> String {
        let (pkg_msg, ty) = self.name.rsplit_once('/').expect("pkg/msg/Type");
        format!("{}::dds_::{ty}_", pkg_msg.replace('/', "::"))
    }

    /// The full definition as MCAP's `ros2msg` schema encoding and rosbag2 store it: the
    /// type's own text, then each dependency after a line of 80 `=` and `MSG: pkg/Type`.
    pub fn ros2msg_schema(&self) -> String {
        let mut out = self.msg.trim_end().to_string();
        for d in self.depends {
            out.push('\n');
            out.push_str(&"=".repeat(80));
            out.push_str("\nMSG: ");
            out.push_str(&d.name.replace("/msg/", "/"));
            out.push('\n');
            out.push_str(d.msg.trim_end());
        }
        out.push('\n');
        out
    }
}

/// The standard definitions our topics use (ROS 2 Jazzy's common_interfaces, comments left
/// out: they are not part of the type or its hash).
pub mod std_types {
    use super::RosType;

    /// `builtin_interfaces/msg/Time`.
    pub const TIME: RosType = RosType {
        name: "builtin_interfaces/msg/Time",
        hash: "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197",
        msg: "int32 sec\nuint32 nanosec\n",
        depends: &[],
    };
    /// `std_msgs/msg/Header`.
    pub const HEADER: RosType = RosType {
        name: "std_msgs/msg/Header",
        hash: "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01",
        msg: "builtin_interfaces/Time stamp\nstring frame_id\n",
        depends: &[&TIME],
    };
    /// `geometry_msgs/msg/Quaternion`.
    pub const QUATERNION: RosType = RosType {
        name: "geometry_msgs/msg/Quaternion",
        hash: "RIHS01_8a765f66778c8ff7c8ab94afcc590a2ed5325a1d9a076ffff38fbce36f458684",
        msg: "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
        depends: &[],
    };
    /// `geometry_msgs/msg/Vector3`.
    pub const VECTOR3: RosType = RosType {
        name: "geometry_msgs/msg/Vector3",
        hash: "RIHS01_cc12fe83e4c02719f1ce8070bfd14aecd40f75a96696a67a2a1f37f7dbb0765d",
        msg: "float64 x\nfloat64 y\nfloat64 z\n",
        depends: &[],
    };
    /// `sensor_msgs/msg/JointState`.
    pub const JOINT_STATE: RosType = RosType {
        name: "sensor_msgs/msg/JointState",
        hash: "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
        msg: "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
        depends: &[&HEADER, &TIME],
    };
    /// `sensor_msgs/msg/Imu`.
    pub const IMU: RosType = RosType {
        name: "sensor_msgs/msg/Imu",
        hash: "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b",
        msg: "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n",
        depends: &[&HEADER, &TIME, &QUATERNION, &VECTOR3],
    };
    /// `sensor_msgs/msg/Joy`.
    pub const JOY: RosType = RosType {
        name: "sensor_msgs/msg/Joy",
        hash: "RIHS01_0d356c79cad3401e35ffeb75a96a96e08be3ef896b8b83841d73e890989372c5",
        msg: "std_msgs/Header header\nfloat32[] axes\nint32[] buttons\n",
        depends: &[&HEADER, &TIME],
    };
}

/// Our own message package `apf_msgs` (`services/bridge/msg/apf_msgs/msg/*.msg`).
pub mod apf_msgs {
    use super::RosType;
    use super::std_types::{HEADER, TIME};

    /// `apf_msgs/msg/BusHeader`.
    pub const BUS_HEADER: RosType = RosType {
        name: "apf_msgs/msg/BusHeader",
        hash: "RIHS01_b1983a8861b15072411feed64d877d6de9340b63937ea2649b3c6a0e22074b25",
        msg: include_str!("../../msg/apf_msgs/msg/BusHeader.msg"),
        depends: &[],
    };
    /// `apf_msgs/msg/ControlStatus`.
    pub const CONTROL_STATUS: RosType = RosType {
        name: "apf_msgs/msg/ControlStatus",
        hash: "RIHS01_b5e5af1c10a6a885151c08f1506ca3e6901c459b5eae16b7cc774db81c9541a5",
        msg: include_str!("../../msg/apf_msgs/msg/ControlStatus.msg"),
        depends: &[&HEADER, &TIME, &BUS_HEADER],
    };
    /// `apf_msgs/msg/LatencySnapshot`.
    pub const LATENCY_SNAPSHOT: RosType = RosType {
        name: "apf_msgs/msg/LatencySnapshot",
        hash: "RIHS01_696bd0d5297e0aa50d5f84dd731084594a62446b75ebfc319e4a0dd09559e7cc",
        msg: include_str!("../../msg/apf_msgs/msg/LatencySnapshot.msg"),
        depends: &[&HEADER, &TIME, &BUS_HEADER],
    };
    /// `apf_msgs/msg/PolicyAction`.
    pub const POLICY_ACTION: RosType = RosType {
        name: "apf_msgs/msg/PolicyAction",
        hash: "RIHS01_67a2fa7bade1b108f70e17ab6fc1c08724435eed5b905c75aab2704c9830864c",
        msg: include_str!("../../msg/apf_msgs/msg/PolicyAction.msg"),
        depends: &[&HEADER, &TIME, &BUS_HEADER],
    };
    /// `apf_msgs/msg/JointCommand`.
    pub const JOINT_COMMAND: RosType = RosType {
        name: "apf_msgs/msg/JointCommand",
        hash: "RIHS01_7bfa63a72c8fe4c1215d6717e043c9061bec1dd2322a0ce571d3a313768508e9",
        msg: include_str!("../../msg/apf_msgs/msg/JointCommand.msg"),
        depends: &[&HEADER, &TIME, &BUS_HEADER],
    };
    /// `apf_msgs/msg/Heartbeat`.
    pub const HEARTBEAT: RosType = RosType {
        name: "apf_msgs/msg/Heartbeat",
        hash: "RIHS01_eb5484ec4344cf6a58232531d365e96c6da2528c2680d78d9619804ef99fb980",
        msg: include_str!("../../msg/apf_msgs/msg/Heartbeat.msg"),
        depends: &[&HEADER, &TIME, &BUS_HEADER],
    };

    /// Every type of the package, for tools that register them (a bag's reader).
    pub const ALL: [&RosType; 6] = [
        &BUS_HEADER,
        &CONTROL_STATUS,
        &HEARTBEAT,
        &JOINT_COMMAND,
        &LATENCY_SNAPSHOT,
        &POLICY_ACTION,
    ];
}

/// The ROS 2 type of a bus topic (an index into the logger's `BUS_TOPICS`); `None` for the
/// command topics, which are not published to ROS 2.
pub fn ros_type(topic_index: usize) -> Option<&'static RosType> {
    Some(match logger::BUS_TOPICS.get(topic_index).copied()? {
        "imu" => &std_types::IMU,
        "joystick" => &std_types::JOY,
        "joint_state" => &std_types::JOINT_STATE,
        "joint_command" => &apf_msgs::JOINT_COMMAND,
        "policy_action" => &apf_msgs::POLICY_ACTION,
        "control_status" => &apf_msgs::CONTROL_STATUS,
        "latency" => &apf_msgs::LATENCY_SNAPSHOT,
        "heartbeat" => &apf_msgs::HEARTBEAT,
        _ => return None,
    })
}

/// The `frame_id` of the IMU's messages.
pub const IMU_FRAME: &str = "imu";

/// The wall clock's offset from the bus's `CLOCK_MONOTONIC`, measured once, so every stamp
/// of one run moves with the samples' own times (never steps with NTP mid-run).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WallClock {
    /// `CLOCK_REALTIME − CLOCK_MONOTONIC`, ns.
    pub offset_ns: i64,
}

impl WallClock {
    /// Measures the offset now.
    pub fn now() -> WallClock {
        let wall = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as i64);
        WallClock {
            offset_ns: wall - shm_types::monotonic_ns() as i64,
        }
    }

    /// A monotonic time on the wall clock, ns since the UNIX epoch.
    pub fn wall_ns(&self, monotonic_ns: u64) -> i64 {
        (monotonic_ns as i64).saturating_add(self.offset_ns)
    }

    fn stamp(&self, monotonic_ns: u64) -> Time {
        let ns = self.wall_ns(monotonic_ns).max(0);
        Time {
            sec: (ns / 1_000_000_000).min(i32::MAX as i64) as i32,
            nanosec: (ns % 1_000_000_000) as u32,
        }
    }
}

#[derive(Serialize)]
struct Time {
    sec: i32,
    nanosec: u32,
}

#[derive(Serialize)]
struct StdHeader<'a> {
    stamp: Time,
    frame_id: &'a str,
}

/// `apf_msgs/msg/BusHeader`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct BusHeader {
    seq: u64,
    sample_time_ns: u64,
    publish_time_ns: u64,
    publisher: u32,
}

impl From<&shm_types::Header> for BusHeader {
    fn from(h: &shm_types::Header) -> Self {
        BusHeader {
            seq: h.seq,
            sample_time_ns: h.sample_time_ns,
            publish_time_ns: h.publish_time_ns,
            publisher: h.publisher.0,
        }
    }
}

/// Why a sample could not be encoded.
#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    /// The topic has no ROS 2 type ([`ros_type`]).
    #[error("the bus topic `{0}` has no ROS 2 type")]
    NoType(&'static str),
    /// The CDR serialiser failed.
    #[error("CDR encoding: {0}")]
    Cdr(#[from] cdr_encoding::Error),
}

/// The CDR encapsulation header: little-endian plain CDR (`CDR_LE`), no options.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Writes `sample` as its ROS 2 type's CDR payload (encapsulation header included) into
/// `out`, which is cleared first; a joint state's `name` is `joints` (the run's robot
/// profile's joint names).
pub fn encode(
    sample: &Sample,
    clock: &WallClock,
    joints: &logger::JointNames,
    out: &mut Vec<u8>,
) -> Result<(), EncodeError> {
    out.clear();
    out.extend_from_slice(&CDR_LE_HEADER);
    match sample {
        Sample::Imu(m) => cdr(out, &imu(m, clock)),
        Sample::Joystick(m) => {
            let (axes, buttons) = joy_values(m);
            cdr(
                out,
                &Joy {
                    header: header(&m.header, clock, ""),
                    axes: &axes,
                    buttons: &buttons,
                },
            )
        }
        Sample::JointState(m) => {
            let (position, velocity, effort) = joint_values(m);
            cdr(
                out,
                &JointStateMsg {
                    header: header(&m.header, clock, ""),
                    name: joints,
                    position: &position,
                    velocity: &velocity,
                    effort: &effort,
                },
            )
        }
        Sample::JointCommand(m) => cdr(out, &joint_command(m, clock)),
        Sample::PolicyAction(m) => cdr(out, &policy_action(m, clock)),
        Sample::ControlStatus(m) => cdr(out, &control_status(m, clock)),
        Sample::Latency(m) => cdr(out, &latency(m, clock)),
        Sample::Heartbeat(m) => cdr(out, &heartbeat(m, clock)),
        Sample::SwapRequest(_) => Err(EncodeError::NoType("swap_request")),
        Sample::OperatorCommand(_) => Err(EncodeError::NoType("operator_command")),
    }
}

fn cdr<T: Serialize>(out: &mut Vec<u8>, msg: &T) -> Result<(), EncodeError> {
    // Alignment counts from the first byte after the encapsulation header, as XCDR1 says.
    cdr_encoding::to_writer::<T, byteorder::LittleEndian, _>(&mut *out, msg)?;
    Ok(())
}

fn header<'a>(h: &shm_types::Header, clock: &WallClock, frame_id: &'a str) -> StdHeader<'a> {
    StdHeader {
        stamp: clock.stamp(h.sample_time_ns),
        frame_id,
    }
}

#[derive(Serialize)]
struct JointStateMsg<'a> {
    header: StdHeader<'a>,
    name: &'a [String],
    position: &'a [f64],
    velocity: &'a [f64],
    effort: &'a [f64],
}

type JointValues = [f64; JOINT_COUNT];

fn joint_values(m: &JointState) -> (JointValues, JointValues, JointValues) {
    (
        m.joints.map(|j| f64::from(j.q_rad)),
        m.joints.map(|j| f64::from(j.dq_rad_s)),
        m.joints.map(|j| f64::from(j.torque_nm)),
    )
}

#[derive(Serialize)]
struct Quaternion {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

#[derive(Serialize)]
struct Vector3 {
    x: f64,
    y: f64,
    z: f64,
}

impl From<[f32; 3]> for Vector3 {
    fn from(v: [f32; 3]) -> Self {
        let [x, y, z] = v.map(f64::from);
        Vector3 { x, y, z }
    }
}

#[derive(Serialize)]
struct Imu<'a> {
    header: StdHeader<'a>,
    orientation: Quaternion,
    orientation_covariance: [f64; 9],
    angular_velocity: Vector3,
    angular_velocity_covariance: [f64; 9],
    linear_acceleration: Vector3,
    linear_acceleration_covariance: [f64; 9],
}

/// Orientation world from body, angular velocity and specific force in the body frame; the
/// covariances unknown (all zero, as `sensor_msgs/Imu` says).
fn imu<'a>(m: &ImuSample, clock: &WallClock) -> Imu<'a> {
    let [w, x, y, z] = m.quat_wxyz.map(f64::from);
    Imu {
        header: header(&m.header, clock, IMU_FRAME),
        orientation: Quaternion { x, y, z, w },
        orientation_covariance: [0.0; 9],
        angular_velocity: m.gyro_rad_s.into(),
        angular_velocity_covariance: [0.0; 9],
        linear_acceleration: m.accel_m_s2.into(),
        linear_acceleration_covariance: [0.0; 9],
    }
}

#[derive(Serialize)]
struct Joy<'a> {
    header: StdHeader<'a>,
    axes: &'a [f32],
    buttons: &'a [i32],
}

/// Joy's axes: forward m/s, sideways m/s, yaw rate rad/s; its buttons: enable, e-stop, mode
/// (1 while held), then connected.
fn joy_values(m: &JoystickState) -> ([f32; 3], [i32; 4]) {
    use shm_types::buttons::{ENABLE, ESTOP, MODE};
    let held = |b: u32| i32::from(m.buttons & b != 0);
    (
        [m.vx_m_s, m.vy_m_s, m.yaw_rate_rad_s],
        [
            held(ENABLE),
            held(ESTOP),
            held(MODE),
            i32::from(m.connected != 0),
        ],
    )
}

#[derive(Serialize)]
struct JointCommandMsg<'a> {
    header: StdHeader<'a>,
    bus: BusHeader,
    q_des_rad: [f32; JOINT_COUNT],
    dq_des_rad_s: [f32; JOINT_COUNT],
    kp_nm_rad: [f32; JOINT_COUNT],
    kd_nm_s_rad: [f32; JOINT_COUNT],
    tau_ff_nm: [f32; JOINT_COUNT],
    mode: u32,
    policy_id: u32,
    action_seq: u64,
    tick: u64,
}

fn joint_command<'a>(m: &JointCommand, clock: &WallClock) -> JointCommandMsg<'a> {
    JointCommandMsg {
        header: header(&m.header, clock, ""),
        bus: (&m.header).into(),
        q_des_rad: m.joints.map(|j| j.q_des_rad),
        dq_des_rad_s: m.joints.map(|j| j.dq_des_rad_s),
        kp_nm_rad: m.joints.map(|j| j.kp_nm_rad),
        kd_nm_s_rad: m.joints.map(|j| j.kd_nm_s_rad),
        tau_ff_nm: m.joints.map(|j| j.tau_ff_nm),
        mode: m.mode,
        policy_id: m.policy_id,
        action_seq: m.action_seq,
        tick: m.tick,
    }
}

#[derive(Serialize)]
struct PolicyActionMsg<'a> {
    header: StdHeader<'a>,
    bus: BusHeader,
    raw: [f32; JOINT_COUNT],
    q_target_rad: [f32; JOINT_COUNT],
    policy_id: u32,
    flags: u32,
    obs_start_ns: u64,
    obs_built_ns: u64,
    inference_start_ns: u64,
    inference_end_ns: u64,
    imu_seq: u64,
    joint_seq: u64,
    command: [f32; 3],
    episode_step: u32,
}

fn policy_action<'a>(m: &PolicyAction, clock: &WallClock) -> PolicyActionMsg<'a> {
    PolicyActionMsg {
        header: header(&m.header, clock, ""),
        bus: (&m.header).into(),
        raw: m.raw,
        q_target_rad: m.q_target_rad,
        policy_id: m.policy_id,
        flags: m.flags,
        obs_start_ns: m.obs_start_ns,
        obs_built_ns: m.obs_built_ns,
        inference_start_ns: m.inference_start_ns,
        inference_end_ns: m.inference_end_ns,
        imu_seq: m.imu_seq,
        joint_seq: m.joint_seq,
        command: m.command,
        episode_step: m.episode_step,
    }
}

/// `apf_msgs/msg/ControlStatus`, its fields in the `.msg` file's order (CDR has no names).
#[derive(Serialize)]
struct ControlStatusMsg<'a> {
    header: StdHeader<'a>,
    bus: BusHeader,
    state: u32,
    state_name: &'static str,
    reason: u32,
    reason_name: &'static str,
    fault_flags: u32,
    active_policy_id: u32,
    state_since_ns: u64,
    ticks: u64,
    missed_ticks: u64,
    overrun_ticks: u64,
    late_wakeup_ticks: u64,
    stale_actions: u64,
    invalid_actions: u64,
    policy_swaps: u64,
    estop_latched: u32,
    enable_source: u32,
    operator_commands: u64,
    rejected_commands: u64,
    send_failures: u64,
    foreign_samples: u64,
    link_reopens: u64,
    unchecked_actions: u64,
    lock_state: u32,
    lock_state_name: &'static str,
    lock_phase_error_ns: i32,
    lock_lead_ns: u64,
    lock_losses: u64,
}

fn control_status<'a>(m: &ControlStatus, clock: &WallClock) -> ControlStatusMsg<'a> {
    // Taken apart without `..`: a field added to `ControlStatus` stops this compiling until
    // the message carries it (and the `.msg` file, which a test compares with the logger's
    // JSON).
    let ControlStatus {
        header: h,
        state,
        reason,
        fault_flags,
        active_policy_id,
        state_since_ns,
        ticks,
        missed_ticks,
        overrun_ticks,
        late_wakeup_ticks,
        stale_actions,
        invalid_actions,
        policy_swaps,
        estop_latched,
        enable_source,
        operator_commands,
        rejected_commands,
        send_failures,
        foreign_samples,
        link_reopens,
        unchecked_actions,
        lock_state,
        lock_phase_error_ns,
        lock_lead_ns,
        lock_losses,
    } = *m;
    ControlStatusMsg {
        header: header(&h, clock, ""),
        bus: (&h).into(),
        state,
        state_name: SafetyState::from_u32(state).name(),
        reason,
        reason_name: StateReason::from_u32(reason).name(),
        fault_flags,
        active_policy_id,
        state_since_ns,
        ticks,
        missed_ticks,
        overrun_ticks,
        late_wakeup_ticks,
        stale_actions,
        invalid_actions,
        policy_swaps,
        estop_latched,
        enable_source,
        operator_commands,
        rejected_commands,
        send_failures,
        foreign_samples,
        link_reopens,
        unchecked_actions,
        lock_state,
        lock_state_name: lock_states::name(lock_state),
        lock_phase_error_ns,
        lock_lead_ns,
        lock_losses,
    }
}

#[derive(Serialize)]
struct LatencyMsg<'a> {
    header: StdHeader<'a>,
    bus: BusHeader,
    stage: &'a str,
    count: u64,
    min_ns: u64,
    p50_ns: u64,
    p90_ns: u64,
    p99_ns: u64,
    p999_ns: u64,
    max_ns: u64,
    mean_ns: u64,
    interval_count: u64,
    interval_ns: u64,
}

fn latency<'a>(m: &'a LatencySnapshot, clock: &WallClock) -> LatencyMsg<'a> {
    LatencyMsg {
        header: header(&m.header, clock, ""),
        bus: (&m.header).into(),
        stage: m.stage_name(),
        count: m.count,
        min_ns: m.min_ns,
        p50_ns: m.p50_ns,
        p90_ns: m.p90_ns,
        p99_ns: m.p99_ns,
        p999_ns: m.p999_ns,
        max_ns: m.max_ns,
        mean_ns: m.mean_ns,
        interval_count: m.interval_count,
        interval_ns: m.interval_ns,
    }
}

#[derive(Serialize)]
struct HeartbeatMsg<'a> {
    header: StdHeader<'a>,
    bus: BusHeader,
    process: &'a str,
    pid: u32,
    state: u32,
    started_ns: u64,
    errors: u64,
}

fn heartbeat<'a>(m: &'a Heartbeat, clock: &WallClock) -> HeartbeatMsg<'a> {
    HeartbeatMsg {
        header: header(&m.header, clock, ""),
        bus: (&m.header).into(),
        process: shm_types::str_from_fixed(&m.process),
        pid: m.pid,
        state: m.state,
        started_ns: m.started_ns,
        errors: m.errors,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The field names of a `.msg` definition, in order (comments and blank lines left out).
    fn msg_fields(msg: &str) -> Vec<&str> {
        msg.lines()
            .map(|l| l.split('#').next().unwrap_or("").trim())
            .filter(|l| !l.is_empty())
            .map(|l| l.split_whitespace().nth(1).expect("type and name"))
            .collect()
    }

    /// A TRON1 run's joint states carry TRON1's joint names (the bridge's `--profile`), not
    /// Agile-PF's.
    #[test]
    fn a_joint_state_is_named_with_the_profiles_joints() {
        let profile =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt/robots/tron1.toml");
        let tron1 = logger::joint_names(Some(&profile)).unwrap();
        let mut out = Vec::new();
        let sample = Sample::JointState(JointState::default());
        encode(&sample, &WallClock { offset_ns: 0 }, &tron1, &mut out).unwrap();
        // CDR strings: a u32 length (with the NUL), the bytes, the NUL; in joint order.
        let mut from = 0;
        for name in &tron1 {
            let mut cdr = ((name.len() + 1) as u32).to_le_bytes().to_vec();
            cdr.extend_from_slice(name.as_bytes());
            cdr.push(0);
            let at = out[from..]
                .windows(cdr.len())
                .position(|w| w == cdr.as_slice())
                .unwrap_or_else(|| panic!("{name} is not in the joint state, in order"));
            from += at + cdr.len();
        }
        for name in robots::agile_pf_joint_names() {
            assert!(
                !out.windows(name.len()).any(|w| w == name.as_bytes()),
                "{name}"
            );
        }
    }

    #[test]
    fn the_control_status_message_has_every_field_of_the_loggers_json_in_its_own_order() {
        let m = ControlStatus {
            lock_state: lock_states::LOCKED,
            lock_phase_error_ns: -7,
            ..Default::default()
        };
        let fields = msg_fields(apf_msgs::CONTROL_STATUS.msg);
        assert_eq!(fields[..2], ["header", "bus"]);
        // The same names as the logger's JSON (which a logger test holds to every field of
        // `ControlStatus`): the ROS 2 message leaves none out and adds none.
        let mut json = Vec::new();
        Sample::ControlStatus(m).write_json(&mut json).unwrap();
        let v: serde_json::Value = serde_json::from_slice(&json).unwrap();
        let mut from_json: Vec<&str> = v
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .filter(|k| *k != "header")
            .collect();
        let mut from_msg = fields[2..].to_vec();
        from_json.sort_unstable();
        from_msg.sort_unstable();
        assert_eq!(from_msg, from_json);
        // The CDR encoder writes them in the `.msg` order (CDR carries no names): its struct,
        // serialised with names, lists them in that order after the two headers.
        let named =
            serde_json::to_string(&control_status(&m, &WallClock { offset_ns: 0 })).unwrap();
        let body = &named[named.find("\"bus\":").unwrap()..];
        let at: Vec<usize> = fields[2..]
            .iter()
            .map(|f| {
                body.find(&format!("\"{f}\":"))
                    .unwrap_or_else(|| panic!("the CDR encoder lacks {f}: {named}"))
            })
            .collect();
        assert!(at.is_sorted(), "not in the .msg order: {named}");
    }
}
