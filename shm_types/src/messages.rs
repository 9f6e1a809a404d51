//! Message layouts. All fields are fixed-size and plain old data; SI units, radians, and
//! nanoseconds on the [`crate::monotonic_ns`] clock unless a name says otherwise.

use crate::{JOINT_COUNT, LAYOUT_VERSION};
use iceoryx2::prelude::ZeroCopySend;

/// Quality of service of one topic. Kept beside the message so the setting has one home.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Samples a late subscriber receives on connecting (1 = the latest value).
    pub history_size: usize,
    /// Largest receive buffer a subscriber may ask for (the logger asks for all of it;
    /// control asks for 1 to always read the newest).
    pub subscriber_max_buffer_size: usize,
    /// Publishers at once (two inference processes publish during a policy hot-swap).
    pub max_publishers: usize,
    /// Subscribers at once.
    pub max_subscribers: usize,
}

impl Qos {
    const STATE: Qos = Qos {
        history_size: 1,
        subscriber_max_buffer_size: 512,
        max_publishers: 2,
        max_subscribers: 16,
    };
}

/// A message that travels on one topic of the bus.
pub trait Message: ZeroCopySend + Copy + Default + core::fmt::Debug + 'static {
    /// Topic name below the bus root, e.g. `"imu"` → service `apf/imu`.
    const TOPIC: &'static str;
    /// Quality of service for the topic.
    const QOS: Qos = Qos::STATE;
    /// The common header.
    fn header(&self) -> &Header;
    /// The common header, mutable (the publisher stamps it).
    fn header_mut(&mut self) -> &mut Header;
}

/// Identifies which process published a sample. The high 16 bits name the role, the low 16 bits
/// an instance (two inference processes during a hot-swap differ in the instance).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, ZeroCopySend)]
#[type_name("apf::PublisherId")]
pub struct PublisherId(pub u32);

impl PublisherId {
    /// The simulator process.
    pub const SIM: PublisherId = PublisherId(1 << 16);
    /// The sensing process (IMU, joystick).
    pub const SENSING: PublisherId = PublisherId(2 << 16);
    /// The motor-bus side (joint state from the lower board or CAN).
    pub const MOTOR_BUS: PublisherId = PublisherId(3 << 16);
    /// An inference process (add an instance number for hot-swaps).
    pub const INFERENCE: PublisherId = PublisherId(4 << 16);
    /// The control process.
    pub const CONTROL: PublisherId = PublisherId(5 << 16);
    /// The logger.
    pub const LOGGER: PublisherId = PublisherId(6 << 16);
    /// The supervisor / CLI.
    pub const SUPERVISOR: PublisherId = PublisherId(7 << 16);
    /// Tests and tools.
    pub const TOOL: PublisherId = PublisherId(8 << 16);
    /// The telemetry bridge (its heartbeat; it publishes nothing else on the bus).
    pub const BRIDGE: PublisherId = PublisherId(9 << 16);

    /// The same role with another instance number.
    pub const fn instance(self, instance: u16) -> PublisherId {
        PublisherId((self.0 & 0xFFFF_0000) | instance as u32)
    }
    /// The role part.
    pub const fn role(self) -> u16 {
        (self.0 >> 16) as u16
    }
}

/// The header every message starts with.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("apf::Header")]
pub struct Header {
    /// Per-publisher sequence number, starting at 1 (0 = never published).
    pub seq: u64,
    /// When the data was sampled (sensor arrival, observation time, ...).
    pub sample_time_ns: u64,
    /// When the sample was handed to shared memory.
    pub publish_time_ns: u64,
    /// Who published it.
    pub publisher: PublisherId,
    /// [`LAYOUT_VERSION`] of the publisher.
    pub layout_version: u32,
}

impl Default for Header {
    fn default() -> Self {
        Header {
            seq: 0,
            sample_time_ns: 0,
            publish_time_ns: 0,
            publisher: PublisherId::default(),
            layout_version: LAYOUT_VERSION,
        }
    }
}

impl Header {
    /// Publish time minus sample time, saturating at 0.
    pub fn transport_ns(&self) -> u64 {
        self.publish_time_ns.saturating_sub(self.sample_time_ns)
    }
}

macro_rules! message {
    ($ty:ty, $topic:literal $(, $qos:expr)?) => {
        impl Message for $ty {
            const TOPIC: &'static str = $topic;
            $(const QOS: Qos = $qos;)?
            fn header(&self) -> &Header {
                &self.header
            }
            fn header_mut(&mut self) -> &mut Header {
                &mut self.header
            }
        }
    };
}

/// Compile-time size check: a layout change that forgets the version bump fails to build.
macro_rules! assert_size {
    ($ty:ty, $size:expr) => {
        const _: () = assert!(core::mem::size_of::<$ty>() == $size);
    };
}

assert_size!(Header, 32);

// --- IMU -------------------------------------------------------------------------------------

/// One IMU sample (HI14M0 or the simulated IMU), in the IMU's body frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("apf::ImuSample")]
pub struct ImuSample {
    /// `sample_time_ns` is the host arrival time of the frame.
    pub header: Header,
    /// Orientation, world from body, `[w, x, y, z]`.
    pub quat_wxyz: [f32; 4],
    /// Angular velocity, rad/s.
    pub gyro_rad_s: [f32; 3],
    /// Specific force, m/s².
    pub accel_m_s2: [f32; 3],
    /// The device's own timestamp, microseconds.
    pub device_time_us: u64,
    /// Frames dropped so far for a bad CRC.
    pub crc_errors: u32,
    /// Frames dropped so far for bad framing (length, sync, unknown packet).
    pub framing_errors: u32,
}
message!(ImuSample, "imu");
assert_size!(ImuSample, 88);

impl ImuSample {
    /// Gravity's direction in the body frame for this sample's orientation (see
    /// [`projected_gravity`]).
    pub fn projected_gravity(&self) -> [f32; 3] {
        projected_gravity(self.quat_wxyz)
    }
}

/// Projected gravity: the world's down (0, 0, −1) seen in the body frame, for an orientation
/// `[w, x, y, z]` (world from body, as [`ImuSample::quat_wxyz`]); upright is (0, 0, −1). The
/// quaternion need not be normalised. One that cannot be an orientation (a component not
/// finite, or a norm below 1e-3, e.g. the all-zero quaternion of a device that has not
/// converged) gives NaN, which control's tilt watchdog and every observation check treat as
/// invalid, never as upright.
pub fn projected_gravity(quat_wxyz: [f32; 4]) -> [f32; 3] {
    // Hand-written, not glam: one row of R is 3.9 ns a call, glam's `DQuat` rotation 12.1 ns
    // (f32 `Quat` 8.3 ns), same results (release, 100 000 random quaternions, 2026-12).
    let [w, x, y, z] = quat_wxyz.map(f64::from);
    let n2 = w * w + x * x + y * y + z * z;
    if !(n2.is_finite() && n2 >= 1e-6) {
        return [f32::NAN; 3];
    }
    // Rᵀ·(0, 0, −1) is minus the third row of R; dividing by |q|² normalises.
    let gx = -2.0 * (x * z - w * y) / n2;
    let gy = -2.0 * (y * z + w * x) / n2;
    let gz = -(1.0 - 2.0 * (x * x + y * y) / n2);
    [gx as f32, gy as f32, gz as f32]
}

// --- Joystick --------------------------------------------------------------------------------

/// Bit flags of [`JoystickState::buttons`].
pub mod buttons {
    /// Enable: passive → stand-up → policy.
    pub const ENABLE: u32 = 1 << 0;
    /// Emergency stop: damping at once.
    pub const ESTOP: u32 = 1 << 1;
    /// Mode change.
    pub const MODE: u32 = 1 << 2;
}

/// The operator's command from the wireless joystick.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("apf::JoystickState")]
pub struct JoystickState {
    /// `sample_time_ns` is when the newest event arrived.
    pub header: Header,
    /// Forward velocity command, m/s.
    pub vx_m_s: f32,
    /// Sideways velocity command, m/s.
    pub vy_m_s: f32,
    /// Yaw-rate command, rad/s.
    pub yaw_rate_rad_s: f32,
    /// [`buttons`] flags currently held.
    pub buttons: u32,
    /// 1 while the device is connected.
    pub connected: u32,
    /// Padding kept explicit so the layout has no hidden bytes.
    pub _reserved: u32,
}
message!(JoystickState, "joystick");
assert_size!(JoystickState, 56);

// --- Joints ----------------------------------------------------------------------------------

/// Bit flags of [`JointSample::status`].
pub mod joint_status {
    /// The motor answered in the last bus cycle.
    pub const ANSWERED: u32 = 1 << 0;
    /// The motor reports a fault (over-temperature, over-current, encoder, ...).
    pub const FAULT: u32 = 1 << 1;
    /// The motor is enabled.
    pub const ENABLED: u32 = 1 << 2;
    /// The motor did not answer for longer than the bus timeout.
    pub const TIMEOUT: u32 = 1 << 3;
    /// The lower board reports its command timeout: it had no valid command for its timeout
    /// and damps every joint on its own (set on every joint of the frame).
    pub const BOARD_TIMEOUT: u32 = 1 << 4;
    /// The lower board's CAN controller reported an error since its previous frame (every
    /// joint of the frame).
    pub const BOARD_CAN_ERROR: u32 = 1 << 5;
    /// The lower board dropped a corrupt or invalid host frame since its previous frame
    /// (every joint of the frame).
    pub const BOARD_RX_ERROR: u32 = 1 << 6;
}

/// Measured state of one joint.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("apf::JointSample")]
pub struct JointSample {
    /// Position, rad.
    pub q_rad: f32,
    /// Velocity, rad/s.
    pub dq_rad_s: f32,
    /// Measured torque, N·m.
    pub torque_nm: f32,
    /// Motor temperature, °C.
    pub temperature_c: f32,
    /// [`joint_status`] flags.
    pub status: u32,
    /// Motor's own error code (0 = none).
    pub error_code: u32,
}

/// Measured state of the six joints, in the robot profile's joint order.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("apf::JointState")]
pub struct JointState {
    /// `sample_time_ns` is the host arrival time of the feedback frame.
    pub header: Header,
    /// Per joint.
    pub joints: [JointSample; JOINT_COUNT],
    /// The lower board's clock, microseconds.
    pub board_time_us: u64,
    /// Feedback frames dropped so far for a bad CRC.
    pub crc_errors: u32,
    /// Feedback frames dropped so far for bad framing.
    pub framing_errors: u32,
}
message!(JointState, "joint_state");
assert_size!(JointState, 32 + 6 * 24 + 16);

/// What the actuators do with a [`JointCommand`].
#[repr(u32)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum CommandMode {
    /// No torque.
    #[default]
    Disabled = 0,
    /// Damping only: kp = 0, kd > 0, no feed-forward.
    Damping = 1,
    /// The actuators run their own PD on the targets and gains.
    PositionPd = 2,
    /// The actuators apply `tau_ff_nm` only (the PD is computed by control).
    Torque = 3,
}

/// Target and gains for one joint.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("apf::JointTarget")]
pub struct JointTarget {
    /// Desired position, rad.
    pub q_des_rad: f32,
    /// Desired velocity, rad/s.
    pub dq_des_rad_s: f32,
    /// Position gain, N·m/rad.
    pub kp_nm_rad: f32,
    /// Velocity gain, N·m·s/rad.
    pub kd_nm_s_rad: f32,
    /// Feed-forward torque, N·m.
    pub tau_ff_nm: f32,
}

/// Command for the six joints, from control to the motor bus.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("apf::JointCommand")]
pub struct JointCommand {
    /// `sample_time_ns` is the sample time of the newest observation behind this command
    /// (the action's observation time), so the action delay is write time minus it.
    pub header: Header,
    /// Per joint.
    pub joints: [JointTarget; JOINT_COUNT],
    /// What to do with the targets: a [`CommandMode`] as `u32` (see [`JointCommand::mode`]).
    pub mode: u32,
    /// Policy that produced the action behind this command (0 = none).
    pub policy_id: u32,
    /// Sequence number of that action (0 = none).
    pub action_seq: u64,
    /// Control tick that built this command.
    pub tick: u64,
}
message!(JointCommand, "joint_command");

impl JointCommand {
    /// The mode; an unknown code reads as [`CommandMode::Disabled`] (no torque).
    pub fn mode(&self) -> CommandMode {
        CommandMode::from_u32(self.mode)
    }
}

impl CommandMode {
    /// Decodes a wire code; unknown codes decode to the safe [`CommandMode::Disabled`].
    pub fn from_u32(code: u32) -> CommandMode {
        match code {
            1 => CommandMode::Damping,
            2 => CommandMode::PositionPd,
            3 => CommandMode::Torque,
            _ => CommandMode::Disabled,
        }
    }
}
assert_size!(JointCommand, 32 + 6 * 20 + 8 + 16);

// --- Policy ----------------------------------------------------------------------------------

/// Bit flags of [`PolicyAction::flags`].
pub mod action_flags {
    /// The action is valid and may be applied.
    pub const VALID: u32 = 1 << 0;
    /// The model produced a NaN or infinite value (targets are zeroed, not valid).
    pub const NON_FINITE: u32 = 1 << 1;
    /// The raw action exceeded its clip range.
    pub const OUT_OF_RANGE: u32 = 1 << 2;
    /// The action was computed in shadow during a hot-swap: not for control to apply.
    pub const SHADOW: u32 = 1 << 3;
}

/// One action of the RL policy.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("apf::PolicyAction")]
pub struct PolicyAction {
    /// `sample_time_ns` is the sample time of the newest sensor data in the observation.
    pub header: Header,
    /// Model outputs after clipping.
    pub raw: [f32; JOINT_COUNT],
    /// Joint targets, rad (`action_scale · raw + default`, clamped).
    pub q_target_rad: [f32; JOINT_COUNT],
    /// Which policy (hash of its config) produced it.
    pub policy_id: u32,
    /// [`action_flags`].
    pub flags: u32,
    /// When the policy step began building the observation (its inputs already read).
    pub obs_start_ns: u64,
    /// When the observation was built.
    pub obs_built_ns: u64,
    /// Inference start.
    pub inference_start_ns: u64,
    /// Inference end.
    pub inference_end_ns: u64,
    /// `header.seq` of the IMU sample the observation was built from (`apf replay` finds it
    /// in a recording by this).
    pub imu_seq: u64,
    /// `header.seq` of the joint state the observation was built from.
    pub joint_seq: u64,
    /// The velocity command the observation used (the joystick's, or zero when it was absent
    /// or stale): forward m/s, sideways m/s, yaw rate rad/s.
    pub command: [f32; 3],
    /// Policy steps since the episode began: 0 when this step started one (history
    /// initialised, gait phase 0, last action 0).
    pub episode_step: u32,
}
message!(PolicyAction, "policy_action");
assert_size!(PolicyAction, 32 + 48 + 8 + 32 + 16 + 16);

impl PolicyAction {
    /// True when control may apply it.
    pub fn is_valid(&self) -> bool {
        self.flags & action_flags::VALID != 0
            && self.flags & (action_flags::NON_FINITE | action_flags::OUT_OF_RANGE) == 0
            && self.q_target_rad.iter().all(|q| q.is_finite())
    }
}

// --- Policy hot-swap -------------------------------------------------------------------------

/// "Follow this policy from the next tick on": written by `apf swap-policy`, read by control
/// (the protocol is in `control::swap`). The topic keeps its last request (history 1), so a
/// restarted control follows the promoted policy too.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("apf::SwapRequest")]
pub struct SwapRequest {
    /// `sample_time_ns` is when the request was made.
    pub header: Header,
    /// The policy to follow (0: follow non-shadow actions, the start-up rule).
    pub policy_id: u32,
    /// The policy the requester saw driving when it asked (0 if none): for logs.
    pub from_policy_id: u32,
}
message!(
    SwapRequest,
    "swap_request",
    Qos {
        history_size: 1,
        // Requests are rare, but a reader that sleeps must not lose a burst (a test sends
        // 50 in 50 ms); 64 samples of 40 bytes cost nothing.
        subscriber_max_buffer_size: 64,
        max_publishers: 2,
        max_subscribers: 8,
    }
);
assert_size!(SwapRequest, 32 + 8);

// --- Policy contract -------------------------------------------------------------------------

/// Bits of [`PolicyContract::stated`]: which optional facts the policy config states.
pub mod contract_stated {
    /// `joint_names` holds the policy's joint order.
    pub const JOINTS: u32 = 1 << 0;
    /// `kp` holds the position gains it was trained with.
    pub const KP: u32 = 1 << 1;
    /// `kd` holds the velocity gains it was trained with.
    pub const KD: u32 = 1 << 2;
    /// `action_delay_min_ms`/`action_delay_max_ms` hold the trained delay range.
    pub const ACTION_DELAY: u32 = 1 << 3;
}

/// What a policy was trained with, published by its inference process at start (history: a
/// control that starts later reads it) and checked by control against the robot profile before
/// it follows the policy's actions (`robots::check`; `control::contract`).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("apf::PolicyContract")]
pub struct PolicyContract {
    /// `sample_time_ns` is when the policy was loaded.
    pub header: Header,
    /// The policy these facts are of (its actions carry the same id).
    pub policy_id: u32,
    /// [`contract_stated`] bits.
    pub stated: u32,
    /// Digest of the values (`robots::Contract::digest`).
    pub digest: u64,
    /// Joint names, NUL-padded UTF-8, in the policy's order.
    pub joint_names: [[u8; 24]; JOINT_COUNT],
    /// Joint angles for a zero action, rad.
    pub default_joint_pos_rad: [f32; JOINT_COUNT],
    /// Trained PD position gains, N·m/rad.
    pub kp: [f32; JOINT_COUNT],
    /// Trained PD velocity gains, N·m·s/rad.
    pub kd: [f32; JOINT_COUNT],
    /// q_des = scale · action + default.
    pub action_scale: f32,
    /// Actions are clipped to ±clip.
    pub action_clip: f32,
    /// Policy rate, Hz.
    pub policy_rate_hz: f64,
    /// Shortest action delay it was trained with, ms.
    pub action_delay_min_ms: f64,
    /// Longest action delay it was trained with, ms.
    pub action_delay_max_ms: f64,
    /// Contract keys whose difference the policy config allows, one bit each in
    /// `robots::CONTRACT_KEYS` order.
    pub allowed: u32,
    /// Not part of the contract (nor of its digest): the engine the publishing process runs
    /// the policy on ([`policy_engines`]), for reports and the monitor.
    pub engine: u32,
    /// Why that engine ([`engine_reasons`]).
    pub engine_reason: u32,
    /// The largest |Δaction| between the built-in MLP engine and the reference engine over
    /// the load-time check (read only when `engine_check_frames` > 0).
    pub engine_max_delta: f32,
    /// Sensor frames that check ran on (0: none).
    pub engine_check_frames: u32,
    /// Not part of the contract either: the schedule the publishing process steps on (its
    /// `--schedule` name), NUL-padded UTF-8.
    pub schedule: [u8; 16],
    /// Zero.
    pub reserved: u32,
}

/// Codes of [`PolicyContract::engine`].
pub mod policy_engines {
    /// Not stated.
    pub const UNKNOWN: u32 = 0;
    /// ONNX Runtime.
    pub const ORT: u32 = 1;
    /// tract.
    pub const TRACT: u32 = 2;
    /// The built-in MLP engine.
    pub const MLP: u32 = 3;

    /// A code's name ("unknown" for any other code).
    pub fn name(code: u32) -> &'static str {
        match code {
            ORT => "ort",
            TRACT => "tract",
            MLP => "mlp",
            _ => "unknown",
        }
    }
}

/// Codes of [`PolicyContract::engine_reason`].
pub mod engine_reasons {
    /// Not stated.
    pub const UNKNOWN: u32 = 0;
    /// Named by the process's `--backend`.
    pub const FORCED: u32 = 1;
    /// The built-in MLP engine runs the graph and matched the reference engine.
    pub const MLP_MATCHES: u32 = 2;
    /// The built-in MLP engine cannot run the graph (an op or layout it does not know).
    pub const MLP_CANNOT_RUN: u32 = 3;
    /// The built-in MLP engine runs the graph but its actions differ from the reference
    /// engine's by more than the tolerance.
    pub const MLP_DIFFERS: u32 = 4;

    /// A code's name ("unknown" for any other code).
    pub fn name(code: u32) -> &'static str {
        match code {
            FORCED => "forced",
            MLP_MATCHES => "mlp_matches",
            MLP_CANNOT_RUN => "mlp_cannot_run",
            MLP_DIFFERS => "mlp_differs",
            _ => "unknown",
        }
    }
}
message!(
    PolicyContract,
    "policy_contract",
    Qos {
        history_size: 1,
        subscriber_max_buffer_size: 16,
        // The driving policy and a candidate, and one more for a swap started while a
        // previous candidate's process is still ending.
        max_publishers: 4,
        max_subscribers: 8,
    }
);
assert_size!(PolicyContract, 32 + 16 + 144 + 72 + 8 + 24 + 40);

impl PolicyContract {
    /// [`PolicyContract::schedule`] as text ("" when not stated).
    pub fn schedule_name(&self) -> &str {
        crate::str_from_fixed(&self.schedule)
    }
}

// --- Operator commands -----------------------------------------------------------------------

/// Codes of [`OperatorCommand::command`].
pub mod operator_commands {
    /// The operator enables the robot: passive (or damping whose fault has cleared, with no
    /// e-stop latched) → stand-up → policy. The software twin of the joystick's enable button.
    pub const ENABLE: u32 = 1;
    /// Software e-stop: the motors go to the configured safe mode at once and stay there,
    /// latched, until [`ESTOP_RELEASE`] and then a fresh [`ENABLE`].
    pub const ESTOP: u32 = 2;
    /// Releases a latched software e-stop. The robot stays in its safe mode until an enable.
    pub const ESTOP_RELEASE: u32 = 3;

    /// A code's name, for logs, tools and recordings ("unknown" for any other code).
    pub fn name(code: u32) -> &'static str {
        match code {
            ENABLE => "enable",
            ESTOP => "estop",
            ESTOP_RELEASE => "estop_release",
            _ => "unknown",
        }
    }
}

/// An operator's command to control, from `apf enable` / `apf estop`.
///
/// The topic keeps no history: a control that starts (or restarts) never receives a command
/// given before it subscribed, so an old enable cannot stand the robot up.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("apf::OperatorCommand")]
pub struct OperatorCommand {
    /// `sample_time_ns` is when the operator gave the command.
    pub header: Header,
    /// One of [`operator_commands`].
    pub command: u32,
    /// Padding kept explicit so the layout has no hidden bytes.
    pub _reserved: u32,
}
message!(
    OperatorCommand,
    "operator_command",
    Qos {
        history_size: 0,
        subscriber_max_buffer_size: 16,
        max_publishers: 4,
        max_subscribers: 8,
    }
);
assert_size!(OperatorCommand, 32 + 8);

/// Where control's enable came from ([`ControlStatus::enable_source`]).
pub mod enable_sources {
    /// Not enabled since it started (or since the last fault).
    pub const NONE: u32 = 0;
    /// The joystick's enable button: losing the joystick is then a fault.
    pub const JOYSTICK: u32 = 1;
    /// An `apf enable` command.
    pub const COMMAND: u32 = 2;
    /// `--auto-enable` (simulator manifests only).
    pub const AUTO: u32 = 3;
}

// --- Control status --------------------------------------------------------------------------

/// The control service's safety state.
#[repr(u32)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum SafetyState {
    /// No torque.
    #[default]
    Passive = 0,
    /// Interpolating to the stand pose.
    StandUp = 1,
    /// Applying policy actions.
    Policy = 2,
    /// kp = 0, kd > 0: the safe state after any fault.
    Damping = 3,
}

impl SafetyState {
    /// Lower-case name used in reports.
    pub fn name(self) -> &'static str {
        match self {
            SafetyState::Passive => "passive",
            SafetyState::StandUp => "stand_up",
            SafetyState::Policy => "policy",
            SafetyState::Damping => "damping",
        }
    }
}

/// Why the safety state last changed.
#[repr(u32)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum StateReason {
    /// No reason recorded (start-up).
    #[default]
    None = 0,
    /// Operator request (enable button or command).
    Operator = 1,
    /// Stand-up interpolation finished.
    StandUpDone = 2,
    /// E-stop from the joystick.
    EStopJoystick = 3,
    /// E-stop from a command.
    EStopCommand = 4,
    /// The newest action is older than the stale limit.
    StaleAction = 5,
    /// Joint state stopped arriving.
    StaleJointState = 6,
    /// IMU samples stopped arriving.
    StaleImu = 7,
    /// A motor reports a fault or stopped answering.
    MotorFault = 8,
    /// Base tilt beyond the limit.
    Tilt = 9,
    /// Inference flagged the action invalid.
    InvalidAction = 10,
    /// The action was older than the action-delay budget.
    ActionTooOld = 11,
    /// Orderly shutdown.
    Shutdown = 12,
    /// The joystick, the enable source, disconnected or went silent.
    JoystickLost = 13,
    /// Writing commands to the actuators failed `max_send_failures` ticks in a row.
    ActuatorLink = 14,
}

impl StateReason {
    /// Snake-case name used in reports.
    pub fn name(self) -> &'static str {
        match self {
            StateReason::None => "",
            StateReason::Operator => "operator",
            StateReason::StandUpDone => "stand_up_done",
            StateReason::EStopJoystick => "estop_joystick",
            StateReason::EStopCommand => "estop_command",
            StateReason::StaleAction => "stale_action",
            StateReason::StaleJointState => "stale_joint_state",
            StateReason::StaleImu => "stale_imu",
            StateReason::MotorFault => "motor_fault",
            StateReason::Tilt => "tilt",
            StateReason::InvalidAction => "invalid_action",
            StateReason::ActionTooOld => "action_too_old",
            StateReason::Shutdown => "shutdown",
            StateReason::JoystickLost => "joystick_lost",
            StateReason::ActuatorLink => "actuator_link",
        }
    }
}

/// Bit flags of [`ControlStatus::fault_flags`]: the faults active now.
pub mod fault_flags {
    /// Policy action stale.
    pub const STALE_ACTION: u32 = 1 << 0;
    /// Joint state stale.
    pub const STALE_JOINT_STATE: u32 = 1 << 1;
    /// IMU stale.
    pub const STALE_IMU: u32 = 1 << 2;
    /// A motor faulted or is silent.
    pub const MOTOR_FAULT: u32 = 1 << 3;
    /// Tilt limit exceeded.
    pub const TILT: u32 = 1 << 4;
    /// Invalid action received.
    pub const INVALID_ACTION: u32 = 1 << 5;
    /// E-stop held (joystick) or latched (command).
    pub const ESTOP: u32 = 1 << 6;
    /// The joystick is the enable source and is gone.
    pub const JOYSTICK_LOST: u32 = 1 << 7;
    /// Command writes to the actuators keep failing.
    pub const ACTUATOR_LINK: u32 = 1 << 8;
}

/// State of the control service, published every tick.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("apf::ControlStatus")]
pub struct ControlStatus {
    /// `sample_time_ns` is the tick's wake-up time.
    pub header: Header,
    /// Current state: a [`SafetyState`] as `u32` (see [`ControlStatus::state`]).
    pub state: u32,
    /// Why it was entered: a [`StateReason`] as `u32` (see [`ControlStatus::reason`]).
    pub reason: u32,
    /// [`fault_flags`] active now.
    pub fault_flags: u32,
    /// Policy whose actions are applied (0 = none).
    pub active_policy_id: u32,
    /// When the current state was entered.
    pub state_since_ns: u64,
    /// Control ticks so far.
    pub ticks: u64,
    /// Ticks whose deadline passed before the loop ran them (`overrun_ticks +
    /// late_wakeup_ticks`).
    pub missed_ticks: u64,
    /// Missed ticks whose previous tick's own work (CPU time, or time it blocked) ran past the
    /// work budget: control's own fault.
    pub overrun_ticks: u64,
    /// Missed ticks after a tick whose own work was inside its budget: the thread was woken
    /// or run late (the scheduler, the host).
    pub late_wakeup_ticks: u64,
    /// Actions dropped as stale.
    pub stale_actions: u64,
    /// Actions dropped as invalid.
    pub invalid_actions: u64,
    /// Policy switches at a tick boundary.
    pub policy_swaps: u64,
    /// 1 while a software e-stop is latched (released only by an e-stop release).
    pub estop_latched: u32,
    /// Where the current enable came from: one of [`enable_sources`].
    pub enable_source: u32,
    /// Operator commands accepted so far (an `apf` command waits for this to grow).
    pub operator_commands: u64,
    /// Operator commands refused (another layout version, an unknown code, a stamp from the
    /// future or older than the command age limit) and swap requests refused (naming a
    /// policy control is not receiving).
    pub rejected_commands: u64,
    /// Command writes to the actuators that failed (the board link, or the motor-bus topic).
    pub send_failures: u64,
    /// Samples control's subscribers dropped: sent by a process the set does not list,
    /// stamped with another layout version, or repeating or going back on their publisher's
    /// sequence number (`shm_types::trust`, `Subscriber::recv`).
    pub foreign_samples: u64,
    /// Times the actuator link (the lower board's serial device) was reopened after it
    /// dropped. Driving resumes only through an operator's enable.
    pub link_reopens: u64,
    /// Actions dropped because their policy's contract was not checked against the robot
    /// profile (none received yet) or was refused (`control::contract`).
    pub unchecked_actions: u64,
    /// The tick grid's lock to the IMU: one of [`lock_states`].
    pub lock_state: u32,
    /// The lock's phase error, ns: the tick's offset from where the lock wants it (the newest
    /// IMU sample's arrival plus [`ControlStatus::lock_lead_ns`]), filtered; positive when
    /// the tick comes later than that. 0 while free.
    pub lock_phase_error_ns: i32,
    /// How long after an IMU sample's arrival the lock places the tick, ns: the measured
    /// sample → action cost plus the margin.
    pub lock_lead_ns: u64,
    /// Times the lock fell back to the free grid because the IMU went quiet.
    pub lock_losses: u64,
}
message!(ControlStatus, "control_status");

/// Codes of [`ControlStatus::lock_state`].
pub mod lock_states {
    /// No lock: the ticks keep their grid (no IMU, the IMU lost, or the lock off).
    pub const FREE: u32 = 0;
    /// Moving the grid towards the IMU's phase, in bounded steps.
    pub const SLEWING: u32 = 1;
    /// The grid follows the IMU within the lock's tolerance.
    pub const LOCKED: u32 = 2;

    /// The state's name, as reports and the monitor print it.
    pub fn name(code: u32) -> &'static str {
        match code {
            SLEWING => "slewing",
            LOCKED => "locked",
            _ => "free",
        }
    }
}

impl ControlStatus {
    /// The safety state; an unknown code reads as [`SafetyState::Damping`].
    pub fn state(&self) -> SafetyState {
        SafetyState::from_u32(self.state)
    }
    /// The reason for the last state change.
    pub fn reason(&self) -> StateReason {
        StateReason::from_u32(self.reason)
    }
    /// Whether this status shows operator command `code` carried out: an e-stop latched with
    /// the motors damping, a release with no latch left, an enable standing up or walking.
    /// (Whether control *took* the command is its `operator_commands` counter.)
    pub fn shows(&self, code: u32) -> bool {
        match code {
            operator_commands::ESTOP => {
                self.estop_latched != 0 && self.state() == SafetyState::Damping
            }
            operator_commands::ESTOP_RELEASE => self.estop_latched == 0,
            operator_commands::ENABLE => {
                matches!(self.state(), SafetyState::StandUp | SafetyState::Policy)
            }
            _ => false,
        }
    }
}

impl SafetyState {
    /// Decodes a wire code; unknown codes decode to [`SafetyState::Damping`].
    pub fn from_u32(code: u32) -> SafetyState {
        match code {
            0 => SafetyState::Passive,
            1 => SafetyState::StandUp,
            2 => SafetyState::Policy,
            _ => SafetyState::Damping,
        }
    }
}

impl StateReason {
    /// Every reason, in code order.
    pub const ALL: [StateReason; 15] = [
        StateReason::None,
        StateReason::Operator,
        StateReason::StandUpDone,
        StateReason::EStopJoystick,
        StateReason::EStopCommand,
        StateReason::StaleAction,
        StateReason::StaleJointState,
        StateReason::StaleImu,
        StateReason::MotorFault,
        StateReason::Tilt,
        StateReason::InvalidAction,
        StateReason::ActionTooOld,
        StateReason::Shutdown,
        StateReason::JoystickLost,
        StateReason::ActuatorLink,
    ];
    /// Decodes a wire code; unknown codes decode to [`StateReason::None`].
    pub fn from_u32(code: u32) -> StateReason {
        Self::ALL
            .get(code as usize)
            .copied()
            .unwrap_or(StateReason::None)
    }
}
assert_size!(ControlStatus, 32 + 16 + 64 + 8 + 24 + 16 + 8 + 24);

// --- Latency ---------------------------------------------------------------------------------

/// Percentiles of one stage's latency histogram, cumulative since the publisher started.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("apf::LatencySnapshot")]
pub struct LatencySnapshot {
    /// `sample_time_ns` is when the snapshot was taken.
    pub header: Header,
    /// Stage name, NUL-padded (see [`crate::fixed_str`]).
    pub stage: [u8; 32],
    /// Samples recorded.
    pub count: u64,
    /// Minimum, ns.
    pub min_ns: u64,
    /// Median, ns.
    pub p50_ns: u64,
    /// 90th percentile, ns.
    pub p90_ns: u64,
    /// 99th percentile, ns.
    pub p99_ns: u64,
    /// 99.9th percentile, ns.
    pub p999_ns: u64,
    /// Maximum, ns.
    pub max_ns: u64,
    /// Mean, ns.
    pub mean_ns: u64,
    /// Samples recorded in the last snapshot interval (for rates).
    pub interval_count: u64,
    /// Length of that interval, ns.
    pub interval_ns: u64,
}
message!(
    LatencySnapshot,
    "latency",
    Qos {
        history_size: 32,
        subscriber_max_buffer_size: 512,
        max_publishers: 16,
        max_subscribers: 16,
    }
);
assert_size!(LatencySnapshot, 32 + 32 + 80);

impl LatencySnapshot {
    /// The stage name.
    pub fn stage_name(&self) -> &str {
        crate::str_from_fixed(&self.stage)
    }
}

// --- Heartbeat -------------------------------------------------------------------------------

/// Codes of [`Heartbeat::state`].
pub mod heartbeat_states {
    /// Running normally.
    pub const RUNNING: u32 = 0;
    /// Running but failing at its job: the logger cannot write its files (a full disk, a write
    /// error). An alarm: the report, `apf status` and the monitor show it; the set runs on.
    pub const FAILING: u32 = 1;
}

/// A process's sign of life, about 10 Hz.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("apf::Heartbeat")]
pub struct Heartbeat {
    /// `sample_time_ns` is when it was sent.
    pub header: Header,
    /// Process name, NUL-padded.
    pub process: [u8; 32],
    /// OS process id.
    pub pid: u32,
    /// [`heartbeat_states`] code.
    pub state: u32,
    /// When the process started.
    pub started_ns: u64,
    /// Errors the process counted against its own job since it started (the logger: failed
    /// writes and file creations); 0 for most.
    pub errors: u64,
}
message!(
    Heartbeat,
    "heartbeat",
    Qos {
        history_size: 16,
        subscriber_max_buffer_size: 512,
        max_publishers: 16,
        max_subscribers: 16,
    }
);
assert_size!(Heartbeat, 32 + 32 + 24);

impl Heartbeat {
    /// The process name.
    pub fn process_name(&self) -> &str {
        crate::str_from_fixed(&self.process)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f32; 3], b: [f32; 3]) -> bool {
        a.iter().zip(b).all(|(a, b)| (a - b).abs() < 1e-6)
    }

    #[test]
    fn projected_gravity_follows_the_body_tilt_and_refuses_what_is_no_orientation() {
        let h = std::f32::consts::FRAC_1_SQRT_2;
        assert!(close(
            projected_gravity([1.0, 0.0, 0.0, 0.0]),
            [0.0, 0.0, -1.0]
        ));
        // Pitched nose-down 90° about y: R·(1,0,0) = (0,0,−1), so Rᵀ·(0,0,−1) = (1,0,0).
        assert!(close(projected_gravity([h, 0.0, h, 0.0]), [1.0, 0.0, 0.0]));
        // Rolled 90° about x: R·(0,1,0) = (0,0,1), so Rᵀ·(0,0,−1) = (0,−1,0).
        assert!(close(projected_gravity([h, h, 0.0, 0.0]), [0.0, -1.0, 0.0]));
        // Yaw changes nothing.
        assert!(close(projected_gravity([h, 0.0, 0.0, h]), [0.0, 0.0, -1.0]));
        // Not normalised: the same answer.
        assert!(close(
            projected_gravity([2.0 * h, 2.0 * h, 0.0, 0.0]),
            [0.0, -1.0, 0.0]
        ));
        // A quaternion that is no orientation is NaN, never upright: zero (a device that has
        // not converged), nearly zero, not finite.
        for bad in [
            [0.0; 4],
            [1e-4, 0.0, 0.0, 0.0],
            [f32::NAN, 0.0, 0.0, 0.0],
            [f32::INFINITY, 0.0, 0.0, 0.0],
        ] {
            assert!(projected_gravity(bad).iter().all(|g| g.is_nan()), "{bad:?}");
        }
        let s = ImuSample {
            quat_wxyz: [h, h, 0.0, 0.0],
            ..ImuSample::default()
        };
        assert!(close(s.projected_gravity(), [0.0, -1.0, 0.0]));
    }

    #[test]
    fn type_names_are_explicit_and_unique() {
        // SAFETY: type_name() is only unsafe to implement, not to call.
        let names = unsafe {
            [
                <ImuSample as ZeroCopySend>::type_name(),
                <JoystickState as ZeroCopySend>::type_name(),
                <JointState as ZeroCopySend>::type_name(),
                <JointCommand as ZeroCopySend>::type_name(),
                <PolicyAction as ZeroCopySend>::type_name(),
                <SwapRequest as ZeroCopySend>::type_name(),
                <ControlStatus as ZeroCopySend>::type_name(),
                <LatencySnapshot as ZeroCopySend>::type_name(),
                <Heartbeat as ZeroCopySend>::type_name(),
            ]
        };
        for (i, a) in names.iter().enumerate() {
            assert!(a.starts_with("apf::"), "{a}");
            for b in &names[i + 1..] {
                assert_ne!(a, b);
            }
        }
    }

    #[test]
    fn action_validity_needs_the_flag_and_finite_targets() {
        let mut a = PolicyAction {
            flags: action_flags::VALID,
            ..Default::default()
        };
        assert!(a.is_valid());
        a.q_target_rad[3] = f32::NAN;
        assert!(!a.is_valid());
        a.q_target_rad[3] = 0.0;
        a.flags |= action_flags::NON_FINITE;
        assert!(!a.is_valid());
        a.flags = 0;
        assert!(!a.is_valid());
    }

    #[test]
    fn enum_codes_round_trip_and_unknown_codes_are_safe() {
        for r in StateReason::ALL {
            assert_eq!(StateReason::from_u32(r as u32), r);
        }
        for st in [
            SafetyState::Passive,
            SafetyState::StandUp,
            SafetyState::Policy,
            SafetyState::Damping,
        ] {
            assert_eq!(SafetyState::from_u32(st as u32), st);
        }
        assert_eq!(SafetyState::from_u32(99), SafetyState::Damping);
        assert_eq!(CommandMode::from_u32(99), CommandMode::Disabled);
        assert_eq!(
            CommandMode::from_u32(CommandMode::Torque as u32),
            CommandMode::Torque
        );
    }

    #[test]
    fn publisher_id_instances_keep_their_role() {
        let id = PublisherId::INFERENCE.instance(7);
        assert_eq!(id.role(), 4);
        assert_eq!(id.0 & 0xFFFF, 7);
    }
}
