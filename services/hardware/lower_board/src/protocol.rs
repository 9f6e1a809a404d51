//! Our protocol between the host computer (RDKX5) and the DM-MC02 lower board over USB CDC
//! serial: message types, an encoder that refuses non-finite commands, and a streaming decoder.
//!
//! The normative description, precise enough to write the STM32 firmware from, is
//! `services/hardware/lower_board/PROTOCOL.md`; the tests below check its examples byte for byte.
//!
//! In short: `frame = COBS(body) 0x00`, `body = version u8 | type u8 | seq u16 LE | payload |
//! CRC-32C u32 LE (over version..payload)`, all fields little endian.

use crate::cobs;
use crate::crc::crc32c;

/// Protocol version carried in every frame. Bumped on any change of layout or meaning.
pub const PROTOCOL_VERSION: u8 = 2;
/// Joints per frame, in the project's joint order.
pub const JOINT_COUNT: usize = 6;
/// version + type + seq.
pub const HEADER_LEN: usize = 4;
/// CRC-32C trailer.
pub const CRC_LEN: usize = 4;
/// One joint's record in a [`JointCommandFrame`] payload.
pub const JOINT_COMMAND_RECORD_LEN: usize = 24;
/// Payload of a joint command.
pub const JOINT_COMMAND_LEN: usize = JOINT_COUNT * JOINT_COMMAND_RECORD_LEN;
/// Fixed part of a joint feedback payload (board time, command echo, status).
pub const JOINT_FEEDBACK_HEAD_LEN: usize = 12;
/// One joint's record in a [`JointFeedbackFrame`] payload.
pub const JOINT_FEEDBACK_RECORD_LEN: usize = 16;
/// Payload of a joint feedback.
pub const JOINT_FEEDBACK_LEN: usize =
    JOINT_FEEDBACK_HEAD_LEN + JOINT_COUNT * JOINT_FEEDBACK_RECORD_LEN;
/// Payload of a board info; this layout is frozen across protocol versions.
pub const BOARD_INFO_LEN: usize = 16;
/// Payload of a zero request (joint mask and three reserved bytes).
pub const ZERO_REQUEST_LEN: usize = 4;
/// Longest body (header + payload + CRC).
pub const MAX_BODY_LEN: usize = HEADER_LEN + JOINT_COMMAND_LEN + CRC_LEN;
/// Longest frame on the wire, delimiter included.
pub const MAX_FRAME_LEN: usize = cobs::max_encoded_len(MAX_BODY_LEN) + 1;
/// The board falls back to damping when no valid joint command arrived for this long.
pub const COMMAND_TIMEOUT_MS: u16 = 20;
/// Damping gain the board applies on command timeout, N·m·s/rad.
pub const TIMEOUT_DAMPING_KD: f32 = 1.0;
/// Without commands, the board still sends feedback this often (its heartbeat).
pub const HEARTBEAT_PERIOD_MS: u32 = 100;
/// A motor that has not answered for this long is flagged [`joint_flags::SILENT`].
pub const MOTOR_SILENCE_MS: u32 = 10;

/// Message type byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum MessageType {
    /// Host → board: per-joint setpoints.
    JointCommand = 0x01,
    /// Host → board: ask for a [`BoardInfo`].
    InfoRequest = 0x02,
    /// Host → board: declare the current position of some disabled joints their zero.
    ZeroRequest = 0x03,
    /// Board → host: per-joint state.
    JointFeedback = 0x81,
    /// Board → host: versions and counters.
    BoardInfo = 0x82,
}

impl MessageType {
    /// The type for a type byte, if known.
    pub fn from_u8(b: u8) -> Option<Self> {
        match b {
            0x01 => Some(Self::JointCommand),
            0x02 => Some(Self::InfoRequest),
            0x03 => Some(Self::ZeroRequest),
            0x81 => Some(Self::JointFeedback),
            0x82 => Some(Self::BoardInfo),
            _ => None,
        }
    }

    fn payload_len(self) -> usize {
        match self {
            Self::JointCommand => JOINT_COMMAND_LEN,
            Self::InfoRequest => 0,
            Self::ZeroRequest => ZERO_REQUEST_LEN,
            Self::JointFeedback => JOINT_FEEDBACK_LEN,
            Self::BoardInfo => BOARD_INFO_LEN,
        }
    }
}

/// What a joint's motor should do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(u8)]
pub enum JointMode {
    /// Motor mode off: no torque.
    #[default]
    Disabled = 0,
    /// Pure damping: `tau = -kd * dq`, position and feed-forward ignored.
    Damping = 1,
    /// MIT impedance control with all five fields.
    Enabled = 2,
}

impl JointMode {
    /// The mode for a mode byte, if valid.
    pub fn from_u8(b: u8) -> Option<Self> {
        match b {
            0 => Some(Self::Disabled),
            1 => Some(Self::Damping),
            2 => Some(Self::Enabled),
            _ => None,
        }
    }
}

/// One joint's setpoint: `tau = kp (q_des - q) + kd (dq_des - dq) + tau_ff`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointCommand {
    /// Desired position, rad.
    pub q_des_rad: f32,
    /// Desired velocity, rad/s.
    pub dq_des_rad_s: f32,
    /// Stiffness, N·m/rad, ≥ 0.
    pub kp_nm_per_rad: f32,
    /// Damping, N·m·s/rad, ≥ 0.
    pub kd_nm_s_per_rad: f32,
    /// Feed-forward torque, N·m.
    pub tau_ff_nm: f32,
    /// What the motor should do.
    pub mode: JointMode,
}

/// Host → board: setpoints for all six joints.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointCommandFrame {
    /// In the project's joint order.
    pub joints: [JointCommand; JOINT_COUNT],
}

/// Per-joint feedback flag bits.
pub mod joint_flags {
    /// The motor answered on CAN since the previous feedback frame; if clear, q/dq/tau are the
    /// last values it sent.
    pub const ANSWERED: u8 = 1 << 0;
    /// The motor has not answered for [`super::MOTOR_SILENCE_MS`] or more (or never since
    /// boot): its values are old. The board keeps commanding it.
    pub const SILENT: u8 = 1 << 1;
    /// The board sent this motor the MIT set-zero frame since the previous feedback frame (a
    /// [`super::Message::ZeroRequest`] it accepted): its position now counts from here.
    pub const ZEROED: u8 = 1 << 2;
    /// Every bit a board of this version may set.
    pub const ALL: u8 = ANSWERED | SILENT | ZEROED;
}

/// Board status bits.
pub mod board_status {
    /// No valid joint command for [`super::COMMAND_TIMEOUT_MS`]: every joint is damping.
    pub const COMMAND_TIMEOUT: u16 = 1 << 0;
    /// The CAN controller reported an error (error passive or bus off) since the last feedback.
    pub const CAN_ERROR: u16 = 1 << 1;
    /// The board dropped at least one corrupt or invalid host frame since the last feedback.
    pub const RX_ERROR: u16 = 1 << 2;
    /// Some motor is [`super::joint_flags::SILENT`] or reports a non-zero error code.
    pub const MOTOR_FAULT: u16 = 1 << 3;
    /// Every bit a board of this version may set.
    pub const ALL: u16 = COMMAND_TIMEOUT | CAN_ERROR | RX_ERROR | MOTOR_FAULT;
}

/// One joint's state as the board last heard it from the motor.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointFeedback {
    /// Position, rad.
    pub q_rad: f32,
    /// Velocity, rad/s.
    pub dq_rad_s: f32,
    /// Torque, N·m.
    pub tau_nm: f32,
    /// Motor temperature, °C.
    pub temperature_c: i8,
    /// The motor's own error code, passed through from its CAN feedback (0 = none).
    pub motor_error: u8,
    /// [`joint_flags`] bits.
    pub flags: u8,
    /// The mode the board is applying now (Damping after a command timeout).
    pub mode: JointMode,
}

impl JointFeedback {
    /// Whether the motor answered since the previous feedback frame.
    pub fn answered(&self) -> bool {
        self.flags & joint_flags::ANSWERED != 0
    }
}

/// Board → host: state of all six joints.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointFeedbackFrame {
    /// The board's clock, µs since its boot.
    pub board_time_us: u64,
    /// Sequence number of the last joint command the board applied (0 before the first).
    pub command_seq: u16,
    /// [`board_status`] bits.
    pub status: u16,
    /// In the project's joint order.
    pub joints: [JointFeedback; JOINT_COUNT],
}

/// Board → host: what the board is and what it has seen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BoardInfo {
    /// The protocol version the firmware speaks.
    pub protocol_version: u8,
    /// Joints the firmware drives.
    pub joint_count: u8,
    /// Firmware version, major.minor.patch.
    pub firmware_version: [u8; 3],
    /// The firmware's command timeout, ms.
    pub command_timeout_ms: u16,
    /// Host frames the board dropped for a bad CRC.
    pub rx_crc_errors: u32,
    /// Host frames the board dropped for bad framing, version, type or content.
    pub rx_framing_errors: u32,
}

/// Host → board: set the zero of the joints in `joints` (bit `i` = joint `i`) at their
/// current position, with the MIT set-zero frame. The board does it only for joints the host
/// holds Disabled (motor mode off, not a command timeout); for the others it does nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ZeroRequest {
    /// Joint mask; bits 6 and 7 must be clear.
    pub joints: u8,
}

impl ZeroRequest {
    /// Mask of every joint of the frame.
    pub const ALL_JOINTS: u8 = (1 << JOINT_COUNT) - 1;

    /// Whether joint `j` is asked for.
    pub fn includes(&self, j: usize) -> bool {
        j < JOINT_COUNT && self.joints & (1 << j) != 0
    }
}

/// Any message of the protocol.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Message {
    /// Host → board.
    JointCommand(JointCommandFrame),
    /// Host → board.
    InfoRequest,
    /// Host → board.
    ZeroRequest(ZeroRequest),
    /// Board → host.
    JointFeedback(JointFeedbackFrame),
    /// Board → host.
    BoardInfo(BoardInfo),
}

impl Message {
    /// The type byte of this message.
    pub fn message_type(&self) -> MessageType {
        match self {
            Self::JointCommand(_) => MessageType::JointCommand,
            Self::InfoRequest => MessageType::InfoRequest,
            Self::ZeroRequest(_) => MessageType::ZeroRequest,
            Self::JointFeedback(_) => MessageType::JointFeedback,
            Self::BoardInfo(_) => MessageType::BoardInfo,
        }
    }
}

/// A decoded frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// The sender's sequence number.
    pub seq: u16,
    /// What it carried.
    pub message: Message,
}

/// Which float of a joint record was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Field {
    /// `q_des_rad`.
    QDes,
    /// `dq_des_rad_s`.
    DqDes,
    /// `kp_nm_per_rad`.
    Kp,
    /// `kd_nm_s_per_rad`.
    Kd,
    /// `tau_ff_nm`.
    TauFf,
    /// `q_rad`.
    Q,
    /// `dq_rad_s`.
    Dq,
    /// `tau_nm`.
    Tau,
}

/// Error from [`encode_frame`]: the message must never reach the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// NaN or infinity.
    #[error("joint {joint}: {field:?} is not finite")]
    NonFinite {
        /// Joint index.
        joint: u8,
        /// The field.
        field: Field,
    },
    /// A zero request names a joint the frame does not have.
    #[error("zero request mask {mask:#04x} names joints beyond {JOINT_COUNT}")]
    NoSuchJoint {
        /// The mask.
        mask: u8,
    },
    /// A negative stiffness or damping would push the joint away from its setpoint.
    #[error("joint {joint}: {field:?} is negative")]
    NegativeGain {
        /// Joint index.
        joint: u8,
        /// The field.
        field: Field,
    },
}

impl JointCommandFrame {
    /// Check every field the way both the encoder and the board's decoder do.
    pub fn validate(&self) -> Result<(), EncodeError> {
        for (i, j) in self.joints.iter().enumerate() {
            let joint = i as u8;
            for (field, v) in [
                (Field::QDes, j.q_des_rad),
                (Field::DqDes, j.dq_des_rad_s),
                (Field::Kp, j.kp_nm_per_rad),
                (Field::Kd, j.kd_nm_s_per_rad),
                (Field::TauFf, j.tau_ff_nm),
            ] {
                if !v.is_finite() {
                    return Err(EncodeError::NonFinite { joint, field });
                }
            }
            if j.kp_nm_per_rad < 0.0 {
                return Err(EncodeError::NegativeGain {
                    joint,
                    field: Field::Kp,
                });
            }
            if j.kd_nm_s_per_rad < 0.0 {
                return Err(EncodeError::NegativeGain {
                    joint,
                    field: Field::Kd,
                });
            }
        }
        Ok(())
    }

    /// Every joint in the same mode with zero setpoints and gains.
    pub fn all(mode: JointMode) -> Self {
        Self {
            joints: [JointCommand {
                mode,
                ..JointCommand::default()
            }; JOINT_COUNT],
        }
    }
}

impl JointFeedbackFrame {
    /// Check that every float is finite.
    pub fn validate(&self) -> Result<(), EncodeError> {
        for (i, j) in self.joints.iter().enumerate() {
            for (field, v) in [
                (Field::Q, j.q_rad),
                (Field::Dq, j.dq_rad_s),
                (Field::Tau, j.tau_nm),
            ] {
                if !v.is_finite() {
                    return Err(EncodeError::NonFinite {
                        joint: i as u8,
                        field,
                    });
                }
            }
        }
        Ok(())
    }
}

fn put_f32(out: &mut [u8], at: usize, v: f32) {
    out[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

fn get_f32(p: &[u8], at: usize) -> f32 {
    f32::from_le_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]])
}

fn get_u16(p: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([p[at], p[at + 1]])
}

fn get_u32(p: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]])
}

/// Write `msg`'s payload into `out` (exactly its payload length).
fn write_payload(msg: &Message, out: &mut [u8]) -> Result<(), EncodeError> {
    match msg {
        Message::JointCommand(c) => {
            c.validate()?;
            for (i, j) in c.joints.iter().enumerate() {
                let r = &mut out[i * JOINT_COMMAND_RECORD_LEN..(i + 1) * JOINT_COMMAND_RECORD_LEN];
                put_f32(r, 0, j.q_des_rad);
                put_f32(r, 4, j.dq_des_rad_s);
                put_f32(r, 8, j.kp_nm_per_rad);
                put_f32(r, 12, j.kd_nm_s_per_rad);
                put_f32(r, 16, j.tau_ff_nm);
                r[20] = j.mode as u8;
                r[21..24].fill(0);
            }
        }
        Message::InfoRequest => {}
        Message::ZeroRequest(z) => {
            if z.joints & !ZeroRequest::ALL_JOINTS != 0 {
                return Err(EncodeError::NoSuchJoint { mask: z.joints });
            }
            out[0] = z.joints;
            out[1..4].fill(0);
        }
        Message::JointFeedback(f) => {
            f.validate()?;
            out[0..8].copy_from_slice(&f.board_time_us.to_le_bytes());
            out[8..10].copy_from_slice(&f.command_seq.to_le_bytes());
            out[10..12].copy_from_slice(&f.status.to_le_bytes());
            for (i, j) in f.joints.iter().enumerate() {
                let at = JOINT_FEEDBACK_HEAD_LEN + i * JOINT_FEEDBACK_RECORD_LEN;
                let r = &mut out[at..at + JOINT_FEEDBACK_RECORD_LEN];
                put_f32(r, 0, j.q_rad);
                put_f32(r, 4, j.dq_rad_s);
                put_f32(r, 8, j.tau_nm);
                r[12] = j.temperature_c.to_le_bytes()[0];
                r[13] = j.motor_error;
                r[14] = j.flags;
                r[15] = j.mode as u8;
            }
        }
        Message::BoardInfo(b) => {
            out[0] = b.protocol_version;
            out[1] = b.joint_count;
            out[2..5].copy_from_slice(&b.firmware_version);
            out[5] = 0;
            out[6..8].copy_from_slice(&b.command_timeout_ms.to_le_bytes());
            out[8..12].copy_from_slice(&b.rx_crc_errors.to_le_bytes());
            out[12..16].copy_from_slice(&b.rx_framing_errors.to_le_bytes());
        }
    }
    Ok(())
}

/// The unstuffed body of a frame (header, payload, CRC) with protocol version `version`.
/// Public for the protocol document's examples and for tests that need a foreign version.
pub fn encode_body(
    version: u8,
    seq: u16,
    msg: &Message,
    out: &mut [u8; MAX_BODY_LEN],
) -> Result<usize, EncodeError> {
    let ty = msg.message_type();
    let payload_end = HEADER_LEN + ty.payload_len();
    out[0] = version;
    out[1] = ty as u8;
    out[2..4].copy_from_slice(&seq.to_le_bytes());
    write_payload(msg, &mut out[HEADER_LEN..payload_end])?;
    let crc = crc32c(&out[..payload_end]);
    out[payload_end..payload_end + CRC_LEN].copy_from_slice(&crc.to_le_bytes());
    Ok(payload_end + CRC_LEN)
}

/// Encode `msg` with sequence number `seq` into `out`: COBS-stuffed body and the 0x00
/// delimiter. Returns the number of bytes to send.
pub fn encode_frame(
    seq: u16,
    msg: &Message,
    out: &mut [u8; MAX_FRAME_LEN],
) -> Result<usize, EncodeError> {
    let mut body = [0u8; MAX_BODY_LEN];
    let n = encode_body(PROTOCOL_VERSION, seq, msg, &mut body)?;
    Ok(stuff(&body[..n], out))
}

/// COBS-stuff a body and append the delimiter.
pub fn stuff(body: &[u8], out: &mut [u8; MAX_FRAME_LEN]) -> usize {
    debug_assert!(body.len() <= MAX_BODY_LEN);
    let body = &body[..body.len().min(MAX_BODY_LEN)];
    // Cannot fail: `out` holds max_encoded_len(MAX_BODY_LEN) + 1 bytes.
    let n = cobs::encode(body, &mut out[..MAX_FRAME_LEN - 1]).unwrap_or(0);
    out[n] = 0;
    n + 1
}

/// An encoder that numbers its frames. A refused message does not use up a number.
#[derive(Debug, Clone, Default)]
pub struct Encoder {
    next_seq: u16,
}

impl Encoder {
    /// Numbering from 0.
    pub fn new() -> Self {
        Self::default()
    }

    /// The number the next frame will carry.
    pub fn next_seq(&self) -> u16 {
        self.next_seq
    }

    /// Encode `msg`; returns its sequence number and the byte count to send.
    pub fn encode(
        &mut self,
        msg: &Message,
        out: &mut [u8; MAX_FRAME_LEN],
    ) -> Result<(u16, usize), EncodeError> {
        let seq = self.next_seq;
        let n = encode_frame(seq, msg, out)?;
        self.next_seq = seq.wrapping_add(1);
        Ok((seq, n))
    }
}

/// What the decoder has seen since it was created.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DecoderStats {
    /// Frames returned.
    pub frames: u64,
    /// Frames whose CRC-32C did not match.
    pub crc_errors: u64,
    /// Frames with bad COBS, too long, too short, or of the wrong length for their type.
    pub framing_errors: u64,
    /// CRC-valid frames of another protocol version.
    pub version_errors: u64,
    /// CRC-valid frames of an unknown type.
    pub unknown_messages: u64,
    /// CRC-valid frames with a non-finite float, a negative gain or an invalid mode byte.
    pub invalid_values: u64,
    /// Sequence numbers skipped by the sender's frames that arrived.
    pub lost: u64,
    /// Bytes of every dropped frame.
    pub discarded_bytes: u64,
}

/// Streaming decoder: push bytes, get frames. Memory is one maximum-size frame.
#[derive(Debug, Clone)]
pub struct Decoder {
    buf: [u8; MAX_FRAME_LEN],
    len: usize,
    overflow: bool,
    last_seq: Option<u16>,
    stats: DecoderStats,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

enum Reject {
    Framing,
    Crc,
    Version,
    Unknown,
    Invalid,
}

impl Decoder {
    /// An empty decoder.
    pub fn new() -> Self {
        Self {
            buf: [0; MAX_FRAME_LEN],
            len: 0,
            overflow: false,
            last_seq: None,
            stats: DecoderStats::default(),
        }
    }

    /// Counters since creation.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Feed one byte; returns a frame when this byte completed a valid one.
    pub fn push(&mut self, byte: u8) -> Option<Frame> {
        if byte != 0 {
            if self.len < self.buf.len() {
                self.buf[self.len] = byte;
                self.len += 1;
            } else {
                self.overflow = true;
                self.stats.discarded_bytes += 1;
            }
            return None;
        }
        let len = core::mem::take(&mut self.len);
        if core::mem::take(&mut self.overflow) {
            self.stats.framing_errors += 1;
            self.stats.discarded_bytes += len as u64 + 1;
            return None;
        }
        if len == 0 {
            // Idle delimiters separate nothing; senders use them to flush.
            return None;
        }
        match self.parse(len) {
            Ok(frame) => {
                self.stats.frames += 1;
                if let Some(last) = self.last_seq {
                    let gap = frame.seq.wrapping_sub(last).wrapping_sub(1);
                    // A huge "gap" is a restarted sender, not 60000 lost frames.
                    if gap < 0x8000 {
                        self.stats.lost += u64::from(gap);
                    }
                }
                self.last_seq = Some(frame.seq);
                Some(frame)
            }
            Err(reject) => {
                let counter = match reject {
                    Reject::Framing => &mut self.stats.framing_errors,
                    Reject::Crc => &mut self.stats.crc_errors,
                    Reject::Version => &mut self.stats.version_errors,
                    Reject::Unknown => &mut self.stats.unknown_messages,
                    Reject::Invalid => &mut self.stats.invalid_values,
                };
                *counter += 1;
                self.stats.discarded_bytes += len as u64 + 1;
                None
            }
        }
    }

    /// Feed all of `input`, calling `on_frame` for each frame it completes.
    pub fn decode(&mut self, input: &[u8], mut on_frame: impl FnMut(Frame)) {
        for &b in input {
            if let Some(f) = self.push(b) {
                on_frame(f);
            }
        }
    }

    fn parse(&self, len: usize) -> Result<Frame, Reject> {
        let mut body = [0u8; MAX_BODY_LEN];
        let n = cobs::decode(&self.buf[..len], &mut body).map_err(|_| Reject::Framing)?;
        if n < HEADER_LEN + CRC_LEN {
            return Err(Reject::Framing);
        }
        let (covered, crc) = body[..n].split_at(n - CRC_LEN);
        if crc32c(covered) != get_u32(crc, 0) {
            return Err(Reject::Crc);
        }
        let version = covered[0];
        let seq = get_u16(covered, 2);
        let payload = &covered[HEADER_LEN..];
        let ty = MessageType::from_u8(covered[1]);
        // The handshake is frozen (an empty InfoRequest, BoardInfo's layout) so a host can
        // always learn what a board speaks.
        let version_free = matches!(ty, Some(MessageType::BoardInfo | MessageType::InfoRequest));
        if version != PROTOCOL_VERSION && !version_free {
            return Err(Reject::Version);
        }
        let ty = ty.ok_or(Reject::Unknown)?;
        if payload.len() != ty.payload_len() {
            return Err(Reject::Framing);
        }
        let message = match ty {
            MessageType::JointCommand => Message::JointCommand(parse_command(payload)?),
            MessageType::InfoRequest => Message::InfoRequest,
            MessageType::ZeroRequest => {
                if payload[0] & !ZeroRequest::ALL_JOINTS != 0 || payload[1..4] != [0, 0, 0] {
                    return Err(Reject::Invalid);
                }
                Message::ZeroRequest(ZeroRequest { joints: payload[0] })
            }
            MessageType::JointFeedback => Message::JointFeedback(parse_feedback(payload)?),
            MessageType::BoardInfo => Message::BoardInfo(BoardInfo {
                protocol_version: payload[0],
                joint_count: payload[1],
                firmware_version: [payload[2], payload[3], payload[4]],
                command_timeout_ms: get_u16(payload, 6),
                rx_crc_errors: get_u32(payload, 8),
                rx_framing_errors: get_u32(payload, 12),
            }),
        };
        Ok(Frame { seq, message })
    }
}

fn parse_command(p: &[u8]) -> Result<JointCommandFrame, Reject> {
    let mut frame = JointCommandFrame::default();
    for (i, j) in frame.joints.iter_mut().enumerate() {
        let r = &p[i * JOINT_COMMAND_RECORD_LEN..(i + 1) * JOINT_COMMAND_RECORD_LEN];
        *j = JointCommand {
            q_des_rad: get_f32(r, 0),
            dq_des_rad_s: get_f32(r, 4),
            kp_nm_per_rad: get_f32(r, 8),
            kd_nm_s_per_rad: get_f32(r, 12),
            tau_ff_nm: get_f32(r, 16),
            mode: JointMode::from_u8(r[20]).ok_or(Reject::Invalid)?,
        };
    }
    frame.validate().map_err(|_| Reject::Invalid)?;
    Ok(frame)
}

fn parse_feedback(p: &[u8]) -> Result<JointFeedbackFrame, Reject> {
    let mut frame = JointFeedbackFrame {
        board_time_us: u64::from(get_u32(p, 0)) | (u64::from(get_u32(p, 4)) << 32),
        command_seq: get_u16(p, 8),
        status: get_u16(p, 10),
        joints: [JointFeedback::default(); JOINT_COUNT],
    };
    for (i, j) in frame.joints.iter_mut().enumerate() {
        let at = JOINT_FEEDBACK_HEAD_LEN + i * JOINT_FEEDBACK_RECORD_LEN;
        let r = &p[at..at + JOINT_FEEDBACK_RECORD_LEN];
        *j = JointFeedback {
            q_rad: get_f32(r, 0),
            dq_rad_s: get_f32(r, 4),
            tau_nm: get_f32(r, 8),
            temperature_c: i8::from_le_bytes([r[12]]),
            motor_error: r[13],
            flags: r[14],
            mode: JointMode::from_u8(r[15]).ok_or(Reject::Invalid)?,
        };
    }
    frame.validate().map_err(|_| Reject::Invalid)?;
    Ok(frame)
}

#[cfg(test)]
mod tests;
