//! The DM-MC02 board's state machine: what the firmware does between the host's USB stream
//! and the motors' CAN buses, as pure logic. Bytes, CAN frames and times go in; CAN frames and
//! host frames come out through [`BoardIo`]. The firmware (`services/hardware/lower_board/firmware`)
//! drives it from its USB, FDCAN and timer interrupts; the simulator drives it with simulated
//! motors (`sim::board`), so every simulated run goes through this code.
//!
//! # A cycle
//!
//! The board works in *cycles*. A cycle sends each motor one CAN frame and collects the
//! replies; it ends when every motor that was sent a frame has answered, or after
//! [`BoardConfig::reply_timeout_us`]. A cycle starts:
//!
//! - on the first [`Board::poll`] after a valid `JointCommand` (one JointFeedback answers it
//!   when the cycle ends, `command_seq` echoing it);
//! - otherwise every [`BoardConfig::idle_cycle_us`] (while timed out or before the first
//!   command), so the motors keep being commanded damping and their silence is noticed; these
//!   cycles answer nothing, and the host hears the board through a heartbeat JointFeedback
//!   every [`HEARTBEAT_PERIOD_MS`].
//!
//! Commands that arrive while a cycle is in flight replace the setpoints the next cycle sends
//! (the newest wins); each is owed a feedback frame, at most [`MAX_FEEDBACK_PER_CYCLE`] per
//! cycle.
//!
//! # What each motor is sent
//!
//! | the joint's mode | motor mode off | motor mode on |
//! | --- | --- | --- |
//! | Disabled | exit motor mode (or set zero, once, if asked) | exit motor mode |
//! | Damping (kd) | enter motor mode | MIT with `kd` only: `tau = kd (0 - dq)` |
//! | Enabled | enter motor mode | MIT with all five fields |
//!
//! A joint that leaves Disabled spends one cycle entering motor mode before its first MIT
//! frame. On a command timeout (more than [`COMMAND_TIMEOUT_MS`] since the last valid
//! command) and at boot every joint is Damping with [`TIMEOUT_DAMPING_KD`], Disabled ones
//! included.
//!
//! # Faults
//!
//! A motor that has not answered for [`MOTOR_SILENCE_MS`] is flagged `SILENT` and raises
//! `MOTOR_FAULT` in the status, as does a non-zero error code in its reply; the board keeps
//! commanding it and the others (the host decides what a fault means: control damps). A CAN
//! frame the controller refused to queue, or a controller error the firmware reports through
//! [`Board::can_error`], raises `CAN_ERROR` in the next feedback. Replies from unknown motors
//! and malformed CAN frames are counted and dropped.

use crate::mit::{
    MitCommand, MitFeedback, MotorCommand, MotorLimits, decode_feedback, encode_command,
};
use crate::protocol::{
    BoardInfo, COMMAND_TIMEOUT_MS, Decoder, DecoderStats, Encoder, HEARTBEAT_PERIOD_MS,
    JOINT_COUNT, JointCommand, JointFeedback, JointFeedbackFrame, JointMode, MAX_FRAME_LEN,
    MOTOR_SILENCE_MS, Message, PROTOCOL_VERSION, TIMEOUT_DAMPING_KD, ZeroRequest, board_status,
    joint_flags,
};

/// Feedback frames sent at most when a cycle ends (a burst of commands is answered, not
/// queued forever).
pub const MAX_FEEDBACK_PER_CYCLE: u32 = 4;

/// One classic CAN frame, as the board sends it to a motor or receives a reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CanFrame {
    /// Which of the board's CAN buses (0-based; the DM-MC02 has three).
    pub bus: u8,
    /// Standard (11-bit) identifier.
    pub id: u16,
    /// Data length, 0 to 8.
    pub len: u8,
    /// Data; bytes past `len` are zero.
    pub data: [u8; 8],
}

impl CanFrame {
    /// An 8-byte frame.
    pub fn new(bus: u8, id: u16, data: [u8; 8]) -> CanFrame {
        CanFrame {
            bus,
            id,
            len: 8,
            data,
        }
    }

    /// The data bytes.
    pub fn payload(&self) -> &[u8] {
        &self.data[..usize::from(self.len.min(8))]
    }
}

/// Where the board's output goes: the firmware's FDCAN and USB drivers, or the simulator.
pub trait BoardIo {
    /// Queue `frame` on its bus. `false`: the controller could not take it (queue full, bus
    /// off); the board counts it and reports `CAN_ERROR`.
    fn can_send(&mut self, frame: &CanFrame) -> bool;
    /// Send one complete host frame (COBS-stuffed, delimiter included).
    fn host_send(&mut self, bytes: &[u8]);
}

/// What one joint is wired to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorSlot {
    /// The CAN bus it is on.
    pub bus: u8,
    /// Its CAN id (commands go to this id; its replies carry it in byte 0).
    pub id: u8,
    /// Its MIT packing ranges.
    pub limits: MotorLimits,
}

/// The board's configuration: fixed in the firmware, read from `sim.toml` in the simulator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardConfig {
    /// The six motors in the project's joint order.
    pub motors: [MotorSlot; JOINT_COUNT],
    /// Firmware version reported in BoardInfo.
    pub firmware_version: [u8; 3],
    /// How long a cycle waits for the motors' replies, µs.
    pub reply_timeout_us: u32,
    /// Cycle period without host commands, µs.
    pub idle_cycle_us: u32,
}

/// Why a [`BoardConfig`] was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ConfigError {
    /// A motor's packing range is not a positive finite number.
    #[error("joint {joint}: motor limit {field} must be finite and > 0")]
    Limits {
        /// The joint.
        joint: u8,
        /// The field.
        field: &'static str,
    },
    /// Two joints name the same motor on the same bus.
    #[error("joints {a} and {b} are both motor {id} on bus {bus}")]
    DuplicateMotor {
        /// First joint.
        a: u8,
        /// Second joint.
        b: u8,
        /// The bus.
        bus: u8,
        /// The id.
        id: u8,
    },
    /// A motor id outside 1..=127 (0 is the CAN master's id the motors answer on; the reply
    /// names its motor in one byte, and this board keeps the upper half free).
    #[error("joint {joint}: motor id {id} not in 1..=127")]
    BadId {
        /// The joint.
        joint: u8,
        /// The id.
        id: u8,
    },
    /// A zero period or timeout.
    #[error("{field} must be > 0")]
    ZeroPeriod {
        /// The field.
        field: &'static str,
    },
}

impl BoardConfig {
    /// Check every field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (j, m) in self.motors.iter().enumerate() {
            m.limits.validate().map_err(|e| ConfigError::Limits {
                joint: j as u8,
                field: e.field,
            })?;
            if m.id == 0 || m.id > 0x7F {
                return Err(ConfigError::BadId {
                    joint: j as u8,
                    id: m.id,
                });
            }
            for (k, other) in self.motors.iter().enumerate().skip(j + 1) {
                if other.bus == m.bus && other.id == m.id {
                    return Err(ConfigError::DuplicateMotor {
                        a: j as u8,
                        b: k as u8,
                        bus: m.bus,
                        id: m.id,
                    });
                }
            }
        }
        for (field, v) in [
            ("reply_timeout_us", self.reply_timeout_us),
            ("idle_cycle_us", self.idle_cycle_us),
        ] {
            if v == 0 {
                return Err(ConfigError::ZeroPeriod { field });
            }
        }
        Ok(())
    }
}

/// What the board has done since boot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BoardStats {
    /// Valid joint commands applied.
    pub commands: u64,
    /// Info requests answered.
    pub info_requests: u64,
    /// Zero requests received.
    pub zero_requests: u64,
    /// Set-zero frames sent (joints of a zero request that were Disabled).
    pub zeroed: u64,
    /// Joints of a zero request refused because they were not Disabled.
    pub zero_refused: u64,
    /// Cycles started.
    pub cycles: u64,
    /// Cycles that ended on the reply timeout with some motor not answering.
    pub incomplete_cycles: u64,
    /// Feedback frames sent (answers and heartbeats).
    pub feedback_sent: u64,
    /// Heartbeat feedback frames (no command to answer).
    pub heartbeats: u64,
    /// Times the command timeout started.
    pub timeouts: u64,
    /// CAN frames sent.
    pub can_sent: u64,
    /// CAN frames the controller refused.
    pub can_tx_errors: u64,
    /// Controller errors the firmware reported.
    pub can_controller_errors: u64,
    /// Motor replies accepted.
    pub can_replies: u64,
    /// CAN frames received that are no reply of a known motor (other ids, wrong lengths).
    pub can_unknown: u64,
    /// Commands the motors were sent that had to be saturated to their MIT ranges (counted
    /// per joint and cycle).
    pub saturated: u64,
}

/// What the status LED shows, in order of precedence (the firmware maps it to colours; see
/// the firmware README).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LedState {
    /// A motor is silent or reports an error, or CAN failed.
    Fault,
    /// No valid command for [`COMMAND_TIMEOUT_MS`]: every joint damping (also after boot).
    TimedOut,
    /// Commands arrive; every joint Disabled.
    Disabled,
    /// Commands arrive; some joint Damping or Enabled.
    Active,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum MotorMode {
    /// Exit motor mode was sent last (or at boot: unknown, treated as off).
    Off,
    /// Enter motor mode was sent.
    On,
}

#[derive(Debug, Clone, Copy)]
struct Joint {
    /// What the joint is to do (the host's command, or damping on timeout).
    target: JointCommand,
    motor_mode: MotorMode,
    zero_pending: bool,
    zeroed: bool,
    /// Sent a frame in the current cycle and not yet answered.
    awaiting: bool,
    answered: bool,
    last: JointFeedback,
    last_reply_us: Option<u64>,
    error: u8,
}

/// The board.
#[derive(Debug, Clone)]
pub struct Board {
    config: BoardConfig,
    decoder: Decoder,
    encoder: Encoder,
    joints: [Joint; JOINT_COUNT],
    boot_us: u64,
    last_command_us: Option<u64>,
    /// `seq` of the newest valid command received.
    received_seq: u16,
    /// `seq` of the command whose setpoints the motors were last sent (the echo).
    applied_seq: u16,
    timed_out: bool,
    /// Valid commands received since the last cycle started.
    commands_since_cycle: u32,
    /// When the current cycle started, if one is in flight.
    cycle_started_us: Option<u64>,
    /// Feedback frames the current cycle owes (the commands it applies).
    cycle_owed: u32,
    /// When the last cycle started (`None`: one is due now).
    last_cycle_us: Option<u64>,
    info_due: bool,
    last_feedback_us: u64,
    can_error: bool,
    rx_errors_reported: u64,
    stats: BoardStats,
}

fn damping() -> JointCommand {
    JointCommand {
        kd_nm_s_per_rad: TIMEOUT_DAMPING_KD,
        mode: JointMode::Damping,
        ..JointCommand::default()
    }
}

fn rx_error_total(rx: &DecoderStats) -> u64 {
    rx.crc_errors + rx.framing_errors + rx.version_errors + rx.unknown_messages + rx.invalid_values
}

fn saturate_u32(v: u64) -> u32 {
    u32::try_from(v).unwrap_or(u32::MAX)
}

/// Whether a MIT command lies outside the motor's ranges (the codec saturates it).
fn outside(c: &MitCommand, l: &MotorLimits) -> bool {
    c.q_des_rad.abs() > l.p_max_rad
        || c.dq_des_rad_s.abs() > l.v_max_rad_s
        || c.kp_nm_per_rad > l.kp_max_nm_per_rad
        || c.kd_nm_s_per_rad > l.kd_max_nm_s_per_rad
        || c.tau_ff_nm.abs() > l.t_max_nm
}

impl Board {
    /// A board that booted at `now_us` on its own clock: every joint damping (timed out),
    /// the first idle cycle due at once.
    pub fn new(config: BoardConfig, now_us: u64) -> Result<Board, ConfigError> {
        config.validate()?;
        let joint = Joint {
            target: damping(),
            motor_mode: MotorMode::Off,
            zero_pending: false,
            zeroed: false,
            awaiting: false,
            answered: false,
            last: JointFeedback::default(),
            last_reply_us: None,
            error: 0,
        };
        Ok(Board {
            config,
            decoder: Decoder::new(),
            encoder: Encoder::new(),
            joints: [joint; JOINT_COUNT],
            boot_us: now_us,
            last_command_us: None,
            received_seq: 0,
            applied_seq: 0,
            timed_out: true,
            commands_since_cycle: 0,
            cycle_started_us: None,
            cycle_owed: 0,
            last_cycle_us: None,
            info_due: false,
            last_feedback_us: now_us,
            can_error: false,
            rx_errors_reported: 0,
            stats: BoardStats::default(),
        })
    }

    /// The configuration it runs.
    pub fn config(&self) -> &BoardConfig {
        &self.config
    }

    /// Counters since boot.
    pub fn stats(&self) -> BoardStats {
        self.stats
    }

    /// What the host's frames looked like.
    pub fn rx_stats(&self) -> DecoderStats {
        self.decoder.stats()
    }

    /// Whether the command timeout holds every joint in damping.
    pub fn timed_out(&self) -> bool {
        self.timed_out
    }

    /// The mode joint `j` is in now, as the feedback reports it.
    pub fn joint_mode(&self, j: usize) -> JointMode {
        self.joints[j % JOINT_COUNT].target.mode
    }

    /// What the LED should show.
    pub fn led(&self, now_us: u64) -> LedState {
        if self.can_error || (0..JOINT_COUNT).any(|j| self.joint_fault(j, now_us)) {
            LedState::Fault
        } else if self.timed_out {
            LedState::TimedOut
        } else if self
            .joints
            .iter()
            .all(|j| j.target.mode == JointMode::Disabled)
        {
            LedState::Disabled
        } else {
            LedState::Active
        }
    }

    /// Bytes from the host, arrived at `now_us`. Frames are applied as they complete.
    pub fn on_host_bytes(&mut self, bytes: &[u8], now_us: u64) {
        for &b in bytes {
            let Some(frame) = self.decoder.push(b) else {
                continue;
            };
            match frame.message {
                Message::JointCommand(c) => {
                    for (joint, cmd) in self.joints.iter_mut().zip(c.joints.iter()) {
                        joint.target = *cmd;
                        if cmd.mode != JointMode::Disabled {
                            // A zero is only done on a joint held Disabled.
                            joint.zero_pending = false;
                        }
                    }
                    self.received_seq = frame.seq;
                    self.last_command_us = Some(now_us);
                    self.timed_out = false;
                    self.commands_since_cycle = self.commands_since_cycle.saturating_add(1);
                    self.stats.commands += 1;
                }
                Message::InfoRequest => {
                    self.info_due = true;
                    self.stats.info_requests += 1;
                }
                Message::ZeroRequest(z) => self.zero(z),
                // Board → host messages from a host are nonsense: ignored.
                Message::JointFeedback(_) | Message::BoardInfo(_) => {}
            }
        }
    }

    fn zero(&mut self, z: ZeroRequest) {
        self.stats.zero_requests += 1;
        let timed_out = self.timed_out;
        for (j, joint) in self.joints.iter_mut().enumerate() {
            if !z.includes(j) {
                continue;
            }
            if !timed_out && joint.target.mode == JointMode::Disabled {
                joint.zero_pending = true;
            } else {
                self.stats.zero_refused += 1;
            }
        }
    }

    /// A CAN frame received on `frame.bus` at `now_us`: a motor's reply, or something to
    /// count and drop.
    pub fn on_can_frame(&mut self, frame: &CanFrame, now_us: u64) {
        let data = frame.payload();
        let Some(&motor_id) = data.first() else {
            self.stats.can_unknown += 1;
            return;
        };
        let Some(j) = self
            .config
            .motors
            .iter()
            .position(|m| m.bus == frame.bus && m.id == motor_id)
        else {
            self.stats.can_unknown += 1;
            return;
        };
        let Ok(reply) = decode_feedback(data, &self.config.motors[j].limits) else {
            self.stats.can_unknown += 1;
            return;
        };
        self.accept_reply(j, &reply, now_us);
    }

    fn accept_reply(&mut self, j: usize, reply: &MitFeedback, now_us: u64) {
        let joint = &mut self.joints[j];
        joint.awaiting = false;
        joint.answered = true;
        joint.last_reply_us = Some(now_us);
        joint.error = reply.error;
        joint.last = JointFeedback {
            q_rad: reply.q_rad,
            dq_rad_s: reply.dq_rad_s,
            tau_nm: reply.tau_nm,
            temperature_c: reply.temperature_c,
            motor_error: reply.error,
            flags: 0,
            mode: joint.target.mode,
        };
        self.stats.can_replies += 1;
    }

    /// The CAN controller reported an error (error passive, bus off) at some point.
    pub fn can_error(&mut self) {
        self.can_error = true;
        self.stats.can_controller_errors += 1;
    }

    /// When the board next needs a [`Board::poll`] without new input, on its clock: the end of
    /// the cycle in flight, the next idle cycle, the command timeout or the heartbeat.
    pub fn next_deadline_us(&self) -> u64 {
        let mut t = self.last_feedback_us + u64::from(HEARTBEAT_PERIOD_MS) * 1000;
        if let Some(start) = self.cycle_started_us {
            t = t.min(start + u64::from(self.config.reply_timeout_us));
        } else if self.commands_since_cycle > 0 || self.info_due {
            return 0;
        } else {
            match self.last_cycle_us {
                Some(c) => t = t.min(c + u64::from(self.config.idle_cycle_us)),
                None => return 0,
            }
        }
        if let Some(c) = self.last_command_us.filter(|_| !self.timed_out) {
            t = t.min(c + u64::from(COMMAND_TIMEOUT_MS) * 1000 + 1);
        }
        t
    }

    /// Do what is due at `now_us`: the command timeout, the board info, ending the cycle in
    /// flight (feedback), starting the next one (CAN frames), the heartbeat. Call it after
    /// each input and at [`Board::next_deadline_us`]; calling it more often is harmless.
    pub fn poll(&mut self, now_us: u64, io: &mut impl BoardIo) {
        self.check_timeout(now_us);
        if core::mem::take(&mut self.info_due) {
            self.send_info(io);
        }
        if let Some(start) = self.cycle_started_us {
            let all_in = self.joints.iter().all(|j| !j.awaiting);
            let late = now_us.saturating_sub(start) >= u64::from(self.config.reply_timeout_us);
            if all_in || late {
                self.end_cycle(now_us, !all_in, io);
            }
        }
        if self.cycle_started_us.is_none() {
            let idle_due = self
                .last_cycle_us
                .is_none_or(|c| now_us.saturating_sub(c) >= u64::from(self.config.idle_cycle_us));
            if self.commands_since_cycle > 0 || idle_due {
                self.start_cycle(now_us, io);
            }
        }
        let heartbeat_us = u64::from(HEARTBEAT_PERIOD_MS) * 1000;
        if self.cycle_started_us.is_none()
            && now_us.saturating_sub(self.last_feedback_us) >= heartbeat_us
        {
            self.stats.heartbeats += 1;
            self.send_feedback(now_us, 1, io);
        }
    }

    fn check_timeout(&mut self, now_us: u64) {
        let timeout_us = u64::from(COMMAND_TIMEOUT_MS) * 1000;
        let expired = self
            .last_command_us
            .is_some_and(|t| now_us.saturating_sub(t) > timeout_us);
        if expired && !self.timed_out {
            self.timed_out = true;
            self.stats.timeouts += 1;
            for joint in &mut self.joints {
                joint.target = damping();
                joint.zero_pending = false;
            }
            // The damping goes out in the next cycle, now.
            self.last_cycle_us = None;
        }
    }

    fn start_cycle(&mut self, now_us: u64, io: &mut impl BoardIo) {
        self.cycle_owed =
            core::mem::take(&mut self.commands_since_cycle).min(MAX_FEEDBACK_PER_CYCLE);
        self.applied_seq = self.received_seq;
        self.last_cycle_us = Some(now_us);
        self.stats.cycles += 1;
        let mut any = false;
        for j in 0..JOINT_COUNT {
            let slot = self.config.motors[j];
            let command = self.next_motor_command(j);
            let data = match encode_command(&command, &slot.limits) {
                Ok(d) => d,
                // The protocol decoder refused non-finite values; nothing else fails. Should
                // it, the motor is told to stop rather than sent nothing.
                Err(_) => crate::mit::EXIT_MOTOR_MODE,
            };
            let frame = CanFrame::new(slot.bus, u16::from(slot.id), data);
            if io.can_send(&frame) {
                self.stats.can_sent += 1;
                self.joints[j].awaiting = true;
                any = true;
            } else {
                self.stats.can_tx_errors += 1;
                self.can_error = true;
            }
        }
        self.cycle_started_us = Some(now_us);
        if !any {
            // Nothing went out: nothing to wait for.
            self.end_cycle(now_us, true, io);
        }
    }

    /// The frame joint `j`'s motor gets this cycle, and the motor-mode bookkeeping.
    fn next_motor_command(&mut self, j: usize) -> MotorCommand {
        let limits = self.config.motors[j].limits;
        let joint = &mut self.joints[j];
        let target = joint.target;
        match target.mode {
            JointMode::Disabled => {
                if joint.motor_mode == MotorMode::Off && core::mem::take(&mut joint.zero_pending) {
                    joint.zeroed = true;
                    self.stats.zeroed += 1;
                    return MotorCommand::SetZero;
                }
                joint.motor_mode = MotorMode::Off;
                MotorCommand::ExitMotorMode
            }
            JointMode::Damping | JointMode::Enabled if joint.motor_mode == MotorMode::Off => {
                joint.motor_mode = MotorMode::On;
                MotorCommand::EnterMotorMode
            }
            JointMode::Damping => MotorCommand::Mit(MitCommand {
                kd_nm_s_per_rad: target.kd_nm_s_per_rad,
                ..MitCommand::default()
            }),
            JointMode::Enabled => {
                let c = MitCommand {
                    q_des_rad: target.q_des_rad,
                    dq_des_rad_s: target.dq_des_rad_s,
                    kp_nm_per_rad: target.kp_nm_per_rad,
                    kd_nm_s_per_rad: target.kd_nm_s_per_rad,
                    tau_ff_nm: target.tau_ff_nm,
                };
                if outside(&c, &limits) {
                    self.stats.saturated += 1;
                }
                MotorCommand::Mit(c)
            }
        }
    }

    fn end_cycle(&mut self, now_us: u64, incomplete: bool, io: &mut impl BoardIo) {
        self.cycle_started_us = None;
        if incomplete {
            self.stats.incomplete_cycles += 1;
        }
        for joint in &mut self.joints {
            joint.awaiting = false;
        }
        let owed = core::mem::take(&mut self.cycle_owed);
        if owed > 0 {
            self.send_feedback(now_us, owed, io);
        }
    }

    fn joint_fault(&self, j: usize, now_us: u64) -> bool {
        let joint = &self.joints[j];
        joint.error != 0 || self.silent(j, now_us)
    }

    fn silent(&self, j: usize, now_us: u64) -> bool {
        let since = self.joints[j].last_reply_us.unwrap_or(self.boot_us);
        now_us.saturating_sub(since) >= u64::from(MOTOR_SILENCE_MS) * 1000
    }

    fn send_feedback(&mut self, now_us: u64, count: u32, io: &mut impl BoardIo) {
        let mut joints = [JointFeedback::default(); JOINT_COUNT];
        let mut fault = false;
        for j in 0..JOINT_COUNT {
            let silent = self.silent(j, now_us);
            fault |= self.joint_fault(j, now_us);
            let joint = &mut self.joints[j];
            let mut flags = 0;
            if core::mem::take(&mut joint.answered) {
                flags |= joint_flags::ANSWERED;
            }
            if silent {
                flags |= joint_flags::SILENT;
            }
            if core::mem::take(&mut joint.zeroed) {
                flags |= joint_flags::ZEROED;
            }
            joints[j] = JointFeedback {
                flags,
                mode: joint.target.mode,
                ..joint.last
            };
        }
        let rx_errors = rx_error_total(&self.decoder.stats());
        let mut status = 0;
        if self.timed_out {
            status |= board_status::COMMAND_TIMEOUT;
        }
        if core::mem::take(&mut self.can_error) {
            status |= board_status::CAN_ERROR;
        }
        if rx_errors > self.rx_errors_reported {
            status |= board_status::RX_ERROR;
            self.rx_errors_reported = rx_errors;
        }
        if fault {
            status |= board_status::MOTOR_FAULT;
        }
        let frame = JointFeedbackFrame {
            board_time_us: now_us.saturating_sub(self.boot_us),
            command_seq: self.applied_seq,
            status,
            joints,
        };
        let mut buf = [0u8; MAX_FRAME_LEN];
        for _ in 0..count {
            // Motor replies are decoded from 16/12-bit codes: always finite, so this encodes.
            if let Ok((_, n)) = self
                .encoder
                .encode(&Message::JointFeedback(frame), &mut buf)
            {
                io.host_send(&buf[..n]);
                self.stats.feedback_sent += 1;
            }
        }
        self.last_feedback_us = now_us;
    }

    fn send_info(&mut self, io: &mut impl BoardIo) {
        let rx = self.decoder.stats();
        let info = BoardInfo {
            protocol_version: PROTOCOL_VERSION,
            joint_count: JOINT_COUNT as u8,
            firmware_version: self.config.firmware_version,
            command_timeout_ms: COMMAND_TIMEOUT_MS,
            rx_crc_errors: saturate_u32(rx.crc_errors),
            rx_framing_errors: saturate_u32(
                rx.framing_errors + rx.version_errors + rx.unknown_messages + rx.invalid_values,
            ),
        };
        let mut buf = [0u8; MAX_FRAME_LEN];
        if let Ok((_, n)) = self.encoder.encode(&Message::BoardInfo(info), &mut buf) {
            io.host_send(&buf[..n]);
        }
    }
}

#[cfg(test)]
mod tests;
