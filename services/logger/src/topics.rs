//! Every bus topic as an MCAP channel: its topic name, JSON schema and JSON encoding.
//!
//! JSON schema + JSON messages are decoded natively by Foxglove and by the Python `mcap`
//! reader (no plugin, no generated code). Field names are the `shm_types` field names, so a
//! plot path reads like the Rust code (`/apf/joint_state.joints[2].q_rad`). Enumerations are
//! written as their code and their name. A NaN or infinite float is written as `null` (JSON
//! has no NaN); the schemas allow it. Nanosecond stamps are JSON integers: exact in JavaScript
//! up to 2^53 ns (104 days of uptime on `CLOCK_MONOTONIC`).

use serde::Serialize;
use serde_json::{Value, json};
use shm_types::{
    CommandMode, ControlStatus, Header, Heartbeat, ImuSample, JOINT_COUNT, JointCommand,
    JointState, JoystickState, LatencySnapshot, Message, OperatorCommand, PolicyAction,
    SafetyState, StateReason, SwapRequest, lock_states, operator_commands,
};

/// Prefix of every channel topic in the file.
pub const TOPIC_PREFIX: &str = "/apf/";
/// The logger's own statistics channel (counts, drops, bytes), written about once a second.
pub const STATS_TOPIC: &str = "/apf/logger_stats";
/// Message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "json";
/// Schema encoding of every channel.
pub const SCHEMA_ENCODING: &str = "jsonschema";

/// The bus topics, in channel order (`Sample::topic_index`).
pub const BUS_TOPICS: [&str; 10] = [
    ImuSample::TOPIC,
    JoystickState::TOPIC,
    JointState::TOPIC,
    JointCommand::TOPIC,
    PolicyAction::TOPIC,
    ControlStatus::TOPIC,
    LatencySnapshot::TOPIC,
    Heartbeat::TOPIC,
    SwapRequest::TOPIC,
    OperatorCommand::TOPIC,
];

/// The joint names of a run, in wire order (every array of six on the bus is in its robot
/// profile's joint order): the labels of the recorded and forwarded joint arrays.
pub type JointNames = [String; JOINT_COUNT];

/// The joint names of the robot profile `profile` (`--profile`), or without one the Agile-PF
/// names (`robots::agile_pf_joint_names`). A profile that cannot be used is an error naming
/// its file and key.
pub fn joint_names(profile: Option<&std::path::Path>) -> Result<JointNames, robots::ProfileError> {
    match profile {
        Some(path) => Ok(robots::RobotProfile::load(path)?.joints),
        None => Ok(robots::agile_pf_joint_names().map(String::from)),
    }
}

/// The joint names a recorded channel states in its metadata ([`JOINT_NAMES_KEY`]); `None`
/// when it states none (a file written before the logger recorded them: read as Agile-PF's).
/// A value that is not [`JOINT_COUNT`] non-empty names is an error saying what it holds.
pub fn recorded_joint_names(
    metadata: &std::collections::BTreeMap<String, String>,
) -> Result<Option<JointNames>, String> {
    let Some(v) = metadata.get(JOINT_NAMES_KEY) else {
        return Ok(None);
    };
    let names: Vec<String> = v.split(',').map(|n| n.trim().to_string()).collect();
    if names.iter().any(String::is_empty) {
        return Err(format!(
            "channel metadata '{JOINT_NAMES_KEY}' = '{v}': an empty name"
        ));
    }
    let count = names.len();
    names.try_into().map(Some).map_err(|_| {
        format!(
            "channel metadata '{JOINT_NAMES_KEY}' = '{v}': {count} names, the bus has {JOINT_COUNT} joints"
        )
    })
}

/// MCAP topic of a bus topic: `/apf/<topic>`.
pub fn channel_topic(bus_topic: &str) -> String {
    format!("{TOPIC_PREFIX}{bus_topic}")
}

/// One received message of any topic, as queued between the subscriber and the writer.
#[derive(Debug, Clone, Copy)]
pub enum Sample {
    /// `imu`.
    Imu(ImuSample),
    /// `joystick`.
    Joystick(JoystickState),
    /// `joint_state`.
    JointState(JointState),
    /// `joint_command`.
    JointCommand(JointCommand),
    /// `policy_action`.
    PolicyAction(PolicyAction),
    /// `control_status`.
    ControlStatus(ControlStatus),
    /// `latency`.
    Latency(LatencySnapshot),
    /// `heartbeat`.
    Heartbeat(Heartbeat),
    /// `swap_request`.
    SwapRequest(SwapRequest),
    /// `operator_command`.
    OperatorCommand(OperatorCommand),
}

impl Sample {
    /// Index into [`BUS_TOPICS`].
    pub fn topic_index(&self) -> usize {
        match self {
            Sample::Imu(_) => 0,
            Sample::Joystick(_) => 1,
            Sample::JointState(_) => 2,
            Sample::JointCommand(_) => 3,
            Sample::PolicyAction(_) => 4,
            Sample::ControlStatus(_) => 5,
            Sample::Latency(_) => 6,
            Sample::Heartbeat(_) => 7,
            Sample::SwapRequest(_) => 8,
            Sample::OperatorCommand(_) => 9,
        }
    }

    /// The message header.
    pub fn header(&self) -> &Header {
        match self {
            Sample::Imu(m) => m.header(),
            Sample::Joystick(m) => m.header(),
            Sample::JointState(m) => m.header(),
            Sample::JointCommand(m) => m.header(),
            Sample::PolicyAction(m) => m.header(),
            Sample::ControlStatus(m) => m.header(),
            Sample::Latency(m) => m.header(),
            Sample::Heartbeat(m) => m.header(),
            Sample::SwapRequest(m) => m.header(),
            Sample::OperatorCommand(m) => m.header(),
        }
    }

    /// Appends the message as one compact JSON object.
    pub fn write_json(&self, out: &mut Vec<u8>) -> serde_json::Result<()> {
        match self {
            Sample::Imu(m) => serde_json::to_writer(out, &ImuJson::from(m)),
            Sample::Joystick(m) => serde_json::to_writer(out, &JoystickJson::from(m)),
            Sample::JointState(m) => serde_json::to_writer(out, &JointStateJson::from(m)),
            Sample::JointCommand(m) => serde_json::to_writer(out, &JointCommandJson::from(m)),
            Sample::PolicyAction(m) => serde_json::to_writer(out, &PolicyActionJson::from(m)),
            Sample::ControlStatus(m) => serde_json::to_writer(out, &ControlStatusJson::from(m)),
            Sample::Latency(m) => serde_json::to_writer(out, &LatencyJson::from(m)),
            Sample::Heartbeat(m) => serde_json::to_writer(out, &HeartbeatJson::from(m)),
            Sample::SwapRequest(m) => serde_json::to_writer(out, &SwapRequestJson::from(m)),
            Sample::OperatorCommand(m) => serde_json::to_writer(out, &OperatorCommandJson::from(m)),
        }
    }
}

/// Schema name (the `shm_types` type name) and JSON schema of a bus topic's channel; `joints`
/// names the entries of its per-joint arrays (the run's robot profile's joint order).
pub fn schema(topic_index: usize, joints: &JointNames) -> (&'static str, Value) {
    let header = header_schema();
    let (name, props) = match topic_index {
        0 => ("apf.ImuSample", imu_props(header)),
        1 => ("apf.JoystickState", joystick_props(header)),
        2 => ("apf.JointState", joint_state_props(header, joints)),
        3 => ("apf.JointCommand", joint_command_props(header, joints)),
        4 => ("apf.PolicyAction", policy_action_props(header)),
        5 => ("apf.ControlStatus", control_status_props(header)),
        6 => ("apf.LatencySnapshot", latency_props(header)),
        7 => ("apf.Heartbeat", heartbeat_props(header)),
        8 => ("apf.SwapRequest", swap_request_props(header)),
        // 9, the last topic.
        _ => ("apf.OperatorCommand", operator_command_props(header)),
    };
    (name, object(props))
}

/// Properties of `apf.ImuSample`.
fn imu_props(header: Value) -> Value {
    json!({
        "header": header,
        "quat_wxyz": floats(4, "orientation, world from body, [w, x, y, z]"),
        "gyro_rad_s": floats(3, "angular velocity, body frame, rad/s"),
        "accel_m_s2": floats(3, "specific force, m/s²"),
        "device_time_us": int("the IMU's own timestamp, µs"),
        "crc_errors": int("frames dropped so far for a bad CRC"),
        "framing_errors": int("frames dropped so far for bad framing"),
    })
}

/// Properties of `apf.JoystickState`.
fn joystick_props(header: Value) -> Value {
    json!({
        "header": header,
        "vx_m_s": float("forward velocity command, m/s"),
        "vy_m_s": float("sideways velocity command, m/s"),
        "yaw_rate_rad_s": float("yaw-rate command, rad/s"),
        "buttons": int("shm_types::buttons flags held"),
        "connected": int("1 while the device is connected"),
    })
}

/// Properties of `apf.JointState`.
fn joint_state_props(header: Value, joints: &JointNames) -> Value {
    json!({
        "header": header,
        "joints": joints_schema(joints, json!({
            "q_rad": float("position, rad"),
            "dq_rad_s": float("velocity, rad/s"),
            "torque_nm": float("measured torque, N·m"),
            "temperature_c": float("motor temperature, °C"),
            "status": int("shm_types::joint_status flags"),
            "error_code": int("motor error code (0 = none)"),
        })),
        "board_time_us": int("the lower board's clock, µs"),
        "crc_errors": int("feedback frames dropped for a bad CRC"),
        "framing_errors": int("feedback frames dropped for bad framing"),
    })
}

/// Properties of `apf.JointCommand`.
fn joint_command_props(header: Value, joints: &JointNames) -> Value {
    json!({
        "header": header,
        "joints": joints_schema(joints, json!({
            "q_des_rad": float("desired position, rad"),
            "dq_des_rad_s": float("desired velocity, rad/s"),
            "kp_nm_rad": float("position gain, N·m/rad"),
            "kd_nm_s_rad": float("velocity gain, N·m·s/rad"),
            "tau_ff_nm": float("feed-forward torque, N·m"),
        })),
        "mode": int("shm_types::CommandMode code"),
        "mode_name": string("disabled, damping, position_pd or torque"),
        "policy_id": int("policy behind the action (0 = none)"),
        "action_seq": int("sequence number of that action (0 = none)"),
        "tick": int("control tick that built this command"),
    })
}

/// Properties of `apf.PolicyAction`.
fn policy_action_props(header: Value) -> Value {
    json!({
        "header": header,
        "raw": floats(JOINT_COUNT, "model outputs after clipping"),
        "q_target_rad": floats(JOINT_COUNT, "joint targets, rad"),
        "policy_id": int("policy (hash of its config)"),
        "flags": int("shm_types::action_flags"),
        "valid": {"type": "boolean", "description": "PolicyAction::is_valid()"},
        "obs_start_ns": int("policy step began building the observation, ns"),
        "obs_built_ns": int("observation built, ns"),
        "inference_start_ns": int("inference start, ns"),
        "inference_end_ns": int("inference end, ns"),
        "imu_seq": int("header.seq of the IMU sample the observation was built from"),
        "joint_seq": int("header.seq of the joint state the observation was built from"),
        "command": floats(3, "velocity command the observation used: vx m/s, vy m/s, yaw rate rad/s"),
        "episode_step": int("policy steps since the episode began (0: this step started one)"),
    })
}

/// Properties of `apf.ControlStatus`.
fn control_status_props(header: Value) -> Value {
    json!({
        "header": header,
        "state": int("shm_types::SafetyState code"),
        "state_name": string("passive, stand_up, policy or damping"),
        "reason": int("shm_types::StateReason code"),
        "reason_name": string("why the state was entered"),
        "fault_flags": int("shm_types::fault_flags active now"),
        "active_policy_id": int("policy whose actions are applied (0 = none)"),
        "state_since_ns": int("when the current state was entered, ns"),
        "ticks": int("control ticks so far"),
        "missed_ticks": int("ticks whose deadline passed"),
        "overrun_ticks": int("missed ticks through control's own work (an overrun)"),
        "late_wakeup_ticks": int("missed ticks with the work inside its budget (woken late)"),
        "stale_actions": int("actions dropped as stale"),
        "invalid_actions": int("actions dropped as invalid"),
        "policy_swaps": int("policy switches at a tick boundary"),
        "estop_latched": int("1 while a software e-stop is latched"),
        "enable_source": int("shm_types::enable_sources code: 0 none, 1 joystick, 2 command, 3 auto"),
        "operator_commands": int("operator commands accepted"),
        "rejected_commands": int("operator commands refused"),
        "send_failures": int("command writes to the actuators that failed"),
        "foreign_samples": int("bus samples control dropped: sent by a process outside the set, or of another layout"),
        "link_reopens": int("times the actuator link was reopened after it dropped"),
        "unchecked_actions": int("actions dropped because their policy's contract was not checked against the robot profile or was refused"),
        "lock_state": int("shm_types::lock_states code: 0 free, 1 slewing, 2 locked"),
        "lock_state_name": string("free, slewing or locked"),
        "lock_phase_error_ns": int("the tick's filtered offset from where the IMU lock wants it, ns (positive: later; 0 while free)"),
        "lock_lead_ns": int("how long after an IMU sample's arrival the lock places the tick, ns"),
        "lock_losses": int("times the lock fell back to the free grid because the IMU went quiet"),
    })
}

/// Properties of `apf.LatencySnapshot`.
fn latency_props(header: Value) -> Value {
    json!({
        "header": header,
        "stage": string("stage name"),
        "count": int("samples recorded"),
        "min_ns": int("minimum, ns"),
        "p50_ns": int("median, ns"),
        "p90_ns": int("90th percentile, ns"),
        "p99_ns": int("99th percentile, ns"),
        "p999_ns": int("99.9th percentile, ns"),
        "max_ns": int("maximum, ns"),
        "mean_ns": int("mean, ns"),
        "interval_count": int("samples in the last interval"),
        "interval_ns": int("length of that interval, ns"),
    })
}

/// Properties of `apf.Heartbeat`.
fn heartbeat_props(header: Value) -> Value {
    json!({
        "header": header,
        "process": string("process name"),
        "pid": int("OS process id"),
        "state": int("0 = running normally, 1 = failing at its job (the logger cannot write)"),
        "started_ns": int("when the process started, ns"),
        "errors": int("errors the process counted against its own job (the logger: failed writes)"),
    })
}

/// Properties of `apf.SwapRequest`.
fn swap_request_props(header: Value) -> Value {
    json!({
        "header": header,
        "policy_id": int("policy control is asked to follow (0 = the start-up rule)"),
        "from_policy_id": int("policy the requester saw driving (0 = none)"),
    })
}

/// Properties of `apf.OperatorCommand`.
fn operator_command_props(header: Value) -> Value {
    json!({
        "header": header,
        "command": int("shm_types::operator_commands code: 1 enable, 2 e-stop, 3 e-stop release"),
        "command_name": string("enable, estop or estop_release"),
    })
}

/// Schema of the `/apf/logger_stats` channel.
pub fn stats_schema() -> Value {
    let counts = object(json!({
        "received": int("samples read from the bus"),
        "gaps": int("samples lost before the logger read them (header sequence gaps)"),
        "queue_drops": int("samples read but dropped because the writer queue was full"),
        "written": int("samples written to files so far"),
    }));
    let mut per_topic = serde_json::Map::new();
    for t in BUS_TOPICS {
        per_topic.insert(t.to_string(), counts.clone());
    }
    object(json!({
        "time_ns": int("CLOCK_MONOTONIC when written, ns"),
        "file_index": int("0 for the first file of the run, +1 per rotation"),
        "topics": object(Value::Object(per_topic)),
        "drops": int("gaps + queue drops over every topic, since the start of the run"),
        "json_bytes": int("uncompressed message bytes written, since the start of the run"),
        "file_bytes": int("bytes of this file flushed so far"),
        "final": {"type": "boolean", "description": "written when the logger stops cleanly"},
    }))
}

/// The channel metadata key of the joint names (comma separated, in wire order).
pub const JOINT_NAMES_KEY: &str = "joint_names";

/// Metadata of every channel: joint names (the `joints` arrays are in this order) and the
/// layout version.
pub fn channel_metadata(joints: &JointNames) -> std::collections::BTreeMap<String, String> {
    let mut m = std::collections::BTreeMap::new();
    m.insert(JOINT_NAMES_KEY.into(), joints.join(","));
    m.insert(
        "layout_version".into(),
        shm_types::LAYOUT_VERSION.to_string(),
    );
    m
}

fn object(props: Value) -> Value {
    let required: Vec<String> = props
        .as_object()
        .map(|o| o.keys().cloned().collect())
        .unwrap_or_default();
    json!({"type": "object", "properties": props, "required": required})
}

fn float(d: &str) -> Value {
    json!({"type": ["number", "null"], "description": d})
}

fn int(d: &str) -> Value {
    json!({"type": "integer", "description": d})
}

fn string(d: &str) -> Value {
    json!({"type": "string", "description": d})
}

fn floats(n: usize, d: &str) -> Value {
    json!({"type": "array", "items": {"type": ["number", "null"]}, "minItems": n,
           "maxItems": n, "description": d})
}

fn joints_schema(joints: &JointNames, item: Value) -> Value {
    json!({"type": "array", "items": object(item), "minItems": JOINT_COUNT,
           "maxItems": JOINT_COUNT,
           "description": format!("per joint: {}", joints.join(", "))})
}

fn header_schema() -> Value {
    object(json!({
        "seq": int("per-publisher sequence number, from 1"),
        "sample_time_ns": int("when the data was sampled, CLOCK_MONOTONIC ns"),
        "publish_time_ns": int("when it was published, CLOCK_MONOTONIC ns"),
        "publisher": int("shm_types::PublisherId (role << 16 | instance)"),
        "layout_version": int("shm_types::LAYOUT_VERSION of the publisher"),
    }))
}

// --- JSON mirrors: borrowed views serialised without allocating per field ----------------

#[derive(Serialize)]
struct HeaderJson {
    seq: u64,
    sample_time_ns: u64,
    publish_time_ns: u64,
    publisher: u32,
    layout_version: u32,
}

impl From<&Header> for HeaderJson {
    fn from(h: &Header) -> Self {
        HeaderJson {
            seq: h.seq,
            sample_time_ns: h.sample_time_ns,
            publish_time_ns: h.publish_time_ns,
            publisher: h.publisher.0,
            layout_version: h.layout_version,
        }
    }
}

#[derive(Serialize)]
struct ImuJson {
    header: HeaderJson,
    quat_wxyz: [f32; 4],
    gyro_rad_s: [f32; 3],
    accel_m_s2: [f32; 3],
    device_time_us: u64,
    crc_errors: u32,
    framing_errors: u32,
}

impl From<&ImuSample> for ImuJson {
    fn from(m: &ImuSample) -> Self {
        ImuJson {
            header: (&m.header).into(),
            quat_wxyz: m.quat_wxyz,
            gyro_rad_s: m.gyro_rad_s,
            accel_m_s2: m.accel_m_s2,
            device_time_us: m.device_time_us,
            crc_errors: m.crc_errors,
            framing_errors: m.framing_errors,
        }
    }
}

#[derive(Serialize)]
struct JoystickJson {
    header: HeaderJson,
    vx_m_s: f32,
    vy_m_s: f32,
    yaw_rate_rad_s: f32,
    buttons: u32,
    connected: u32,
}

impl From<&JoystickState> for JoystickJson {
    fn from(m: &JoystickState) -> Self {
        JoystickJson {
            header: (&m.header).into(),
            vx_m_s: m.vx_m_s,
            vy_m_s: m.vy_m_s,
            yaw_rate_rad_s: m.yaw_rate_rad_s,
            buttons: m.buttons,
            connected: m.connected,
        }
    }
}

#[derive(Serialize)]
struct JointSampleJson {
    q_rad: f32,
    dq_rad_s: f32,
    torque_nm: f32,
    temperature_c: f32,
    status: u32,
    error_code: u32,
}

#[derive(Serialize)]
struct JointStateJson {
    header: HeaderJson,
    joints: [JointSampleJson; JOINT_COUNT],
    board_time_us: u64,
    crc_errors: u32,
    framing_errors: u32,
}

impl From<&JointState> for JointStateJson {
    fn from(m: &JointState) -> Self {
        JointStateJson {
            header: (&m.header).into(),
            joints: m.joints.map(|j| JointSampleJson {
                q_rad: j.q_rad,
                dq_rad_s: j.dq_rad_s,
                torque_nm: j.torque_nm,
                temperature_c: j.temperature_c,
                status: j.status,
                error_code: j.error_code,
            }),
            board_time_us: m.board_time_us,
            crc_errors: m.crc_errors,
            framing_errors: m.framing_errors,
        }
    }
}

#[derive(Serialize)]
struct JointTargetJson {
    q_des_rad: f32,
    dq_des_rad_s: f32,
    kp_nm_rad: f32,
    kd_nm_s_rad: f32,
    tau_ff_nm: f32,
}

#[derive(Serialize)]
struct JointCommandJson {
    header: HeaderJson,
    joints: [JointTargetJson; JOINT_COUNT],
    mode: u32,
    mode_name: &'static str,
    policy_id: u32,
    action_seq: u64,
    tick: u64,
}

/// Name of a command mode as written in `mode_name`.
pub fn mode_name(mode: CommandMode) -> &'static str {
    match mode {
        CommandMode::Disabled => "disabled",
        CommandMode::Damping => "damping",
        CommandMode::PositionPd => "position_pd",
        CommandMode::Torque => "torque",
    }
}

impl From<&JointCommand> for JointCommandJson {
    fn from(m: &JointCommand) -> Self {
        JointCommandJson {
            header: (&m.header).into(),
            joints: m.joints.map(|j| JointTargetJson {
                q_des_rad: j.q_des_rad,
                dq_des_rad_s: j.dq_des_rad_s,
                kp_nm_rad: j.kp_nm_rad,
                kd_nm_s_rad: j.kd_nm_s_rad,
                tau_ff_nm: j.tau_ff_nm,
            }),
            mode: m.mode,
            mode_name: mode_name(m.mode()),
            policy_id: m.policy_id,
            action_seq: m.action_seq,
            tick: m.tick,
        }
    }
}

#[derive(Serialize)]
struct PolicyActionJson {
    header: HeaderJson,
    raw: [f32; JOINT_COUNT],
    q_target_rad: [f32; JOINT_COUNT],
    policy_id: u32,
    flags: u32,
    valid: bool,
    obs_start_ns: u64,
    obs_built_ns: u64,
    inference_start_ns: u64,
    inference_end_ns: u64,
    imu_seq: u64,
    joint_seq: u64,
    command: [f32; 3],
    episode_step: u32,
}

impl From<&PolicyAction> for PolicyActionJson {
    fn from(m: &PolicyAction) -> Self {
        PolicyActionJson {
            header: (&m.header).into(),
            raw: m.raw,
            q_target_rad: m.q_target_rad,
            policy_id: m.policy_id,
            flags: m.flags,
            valid: m.is_valid(),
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
}

#[derive(Serialize)]
struct ControlStatusJson {
    header: HeaderJson,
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

impl From<&ControlStatus> for ControlStatusJson {
    fn from(m: &ControlStatus) -> Self {
        // Taken apart without `..`: a field added to `ControlStatus` stops this compiling
        // until the JSON carries it.
        let ControlStatus {
            header,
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
        ControlStatusJson {
            header: (&header).into(),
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
}

#[derive(Serialize)]
struct LatencyJson<'a> {
    header: HeaderJson,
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

impl<'a> From<&'a LatencySnapshot> for LatencyJson<'a> {
    fn from(m: &'a LatencySnapshot) -> Self {
        LatencyJson {
            header: (&m.header).into(),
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
}

#[derive(Serialize)]
struct HeartbeatJson<'a> {
    header: HeaderJson,
    process: &'a str,
    pid: u32,
    state: u32,
    started_ns: u64,
    errors: u64,
}

impl<'a> From<&'a Heartbeat> for HeartbeatJson<'a> {
    fn from(m: &'a Heartbeat) -> Self {
        HeartbeatJson {
            header: (&m.header).into(),
            process: m.process_name(),
            pid: m.pid,
            state: m.state,
            started_ns: m.started_ns,
            errors: m.errors,
        }
    }
}

#[derive(Serialize)]
struct SwapRequestJson {
    header: HeaderJson,
    policy_id: u32,
    from_policy_id: u32,
}

impl From<&SwapRequest> for SwapRequestJson {
    fn from(m: &SwapRequest) -> Self {
        SwapRequestJson {
            header: (&m.header).into(),
            policy_id: m.policy_id,
            from_policy_id: m.from_policy_id,
        }
    }
}

#[derive(Serialize)]
struct OperatorCommandJson {
    header: HeaderJson,
    command: u32,
    command_name: &'static str,
}

impl From<&OperatorCommand> for OperatorCommandJson {
    fn from(m: &OperatorCommand) -> Self {
        OperatorCommandJson {
            header: (&m.header).into(),
            command: m.command,
            command_name: operator_commands::name(m.command),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::fixed_str;

    fn every_sample() -> Vec<Sample> {
        let mut js = JointState::default();
        js.joints[2].q_rad = f32::NAN;
        vec![
            Sample::Imu(ImuSample::default()),
            Sample::Joystick(JoystickState::default()),
            Sample::JointState(js),
            Sample::JointCommand(JointCommand::default()),
            Sample::PolicyAction(PolicyAction::default()),
            Sample::ControlStatus(ControlStatus::default()),
            Sample::Latency(LatencySnapshot {
                stage: fixed_str("inference"),
                ..Default::default()
            }),
            Sample::Heartbeat(Heartbeat::default()),
            Sample::SwapRequest(SwapRequest {
                policy_id: 0x4491_d12e,
                from_policy_id: 0xced2_40d9,
                ..Default::default()
            }),
            Sample::OperatorCommand(OperatorCommand {
                command: operator_commands::ESTOP,
                ..Default::default()
            }),
        ]
    }

    /// Every key of `v` is a property of `schema`, every required property is present, and
    /// values have the schema's JSON type (recursively).
    fn conforms(path: &str, v: &Value, schema: &Value) {
        let ty = &schema["type"];
        let type_ok =
            |name: &str| ty == name || ty.as_array().is_some_and(|a| a.contains(&json!(name)));
        match v {
            Value::Object(o) => {
                assert!(type_ok("object"), "{path}: object where schema says {ty}");
                let props = schema["properties"].as_object().unwrap();
                for (k, x) in o {
                    let s = props
                        .get(k)
                        .unwrap_or_else(|| panic!("{path}.{k} is not in the schema"));
                    conforms(&format!("{path}.{k}"), x, s);
                }
                for k in props.keys() {
                    assert!(
                        o.contains_key(k),
                        "{path}.{k} is in the schema but not written"
                    );
                }
            }
            Value::Array(a) => {
                assert!(type_ok("array"), "{path}: array where schema says {ty}");
                assert_eq!(
                    a.len() as u64,
                    schema["minItems"].as_u64().unwrap(),
                    "{path}"
                );
                for (i, x) in a.iter().enumerate() {
                    conforms(&format!("{path}[{i}]"), x, &schema["items"]);
                }
            }
            Value::Null => assert!(type_ok("null"), "{path}: null not allowed"),
            Value::Bool(_) => assert!(type_ok("boolean"), "{path}: bool"),
            Value::String(_) => assert!(type_ok("string"), "{path}: string"),
            Value::Number(n) => assert!(
                type_ok("number") || (type_ok("integer") && (n.is_u64() || n.is_i64())),
                "{path}: number where schema says {ty}"
            ),
        }
    }

    #[test]
    fn every_topic_serialises_to_json_that_matches_its_schema() {
        let samples = every_sample();
        assert_eq!(samples.len(), BUS_TOPICS.len());
        for (i, s) in samples.iter().enumerate() {
            assert_eq!(s.topic_index(), i);
            let mut buf = Vec::new();
            s.write_json(&mut buf).unwrap();
            let v: Value = serde_json::from_slice(&buf).unwrap();
            let (name, schema) = schema(i, &joint_names(None).unwrap());
            conforms(name, &v, &schema);
        }
    }

    #[test]
    fn nan_is_written_as_null_and_enums_carry_their_names() {
        let s = every_sample();
        let mut buf = Vec::new();
        s[2].write_json(&mut buf).unwrap();
        let v: Value = serde_json::from_slice(&buf).unwrap();
        assert!(v["joints"][2]["q_rad"].is_null());
        let mut buf = Vec::new();
        s[5].write_json(&mut buf).unwrap();
        let v: Value = serde_json::from_slice(&buf).unwrap();
        assert_eq!(v["state_name"], "passive");
        let mut buf = Vec::new();
        s[6].write_json(&mut buf).unwrap();
        let v: Value = serde_json::from_slice(&buf).unwrap();
        assert_eq!(v["stage"], "inference");
        let mut buf = Vec::new();
        s[8].write_json(&mut buf).unwrap();
        let v: Value = serde_json::from_slice(&buf).unwrap();
        assert_eq!(v["policy_id"], 0x4491_d12e_u32);
        assert_eq!(v["from_policy_id"], 0xced2_40d9_u32);
    }

    #[test]
    fn recorded_joint_names_are_read_back_and_a_wrong_count_is_refused() {
        let names = joint_names(None).unwrap();
        let meta = channel_metadata(&names);
        assert_eq!(recorded_joint_names(&meta), Ok(Some(names)));
        assert_eq!(recorded_joint_names(&Default::default()), Ok(None));
        let mut five = meta.clone();
        five.insert(JOINT_NAMES_KEY.into(), "a,b,c,d,e".into());
        let e = recorded_joint_names(&five).unwrap_err();
        assert!(e.contains("5 names") && e.contains(JOINT_NAMES_KEY), "{e}");
        let mut empty = meta;
        empty.insert(JOINT_NAMES_KEY.into(), "a,,c,d,e,f".into());
        assert!(recorded_joint_names(&empty).unwrap_err().contains("empty"));
    }

    #[test]
    fn the_swap_requests_are_a_recorded_topic() {
        let i = BUS_TOPICS.iter().position(|t| *t == "swap_request");
        assert_eq!(i, Some(8));
        assert_eq!(schema(8, &joint_names(None).unwrap()).0, "apf.SwapRequest");
    }

    #[test]
    fn the_stats_schema_lists_every_topic() {
        let s = stats_schema();
        let topics = s["properties"]["topics"]["properties"].as_object().unwrap();
        assert_eq!(topics.len(), BUS_TOPICS.len());
    }
}
