//! The DM-MC02 lower board as the firmware behaves (protocol in
//! `services/devices/src/lower_board.rs`): it decodes the host's joint commands, passes every
//! joint's command through the MIT CAN codec to its motor (so the motor sees exactly the
//! quantised values the real one would), and answers each command with a feedback frame whose
//! values went through the CAN feedback codec too. Without commands it keeps sending feedback
//! every [`HEARTBEAT_PERIOD_MS`]; after [`COMMAND_TIMEOUT_MS`] without a valid command every
//! motor is put in damping with [`TIMEOUT_DAMPING_KD`] and the status says so.
//!
//! Pure logic, no I/O: bytes in, frames out through a callback, no allocation.

use devices::can_mit::{
    MitCommand, MitFeedback, MotorCommand, MotorLimits, decode_command, decode_feedback,
    encode_command, encode_feedback,
};
use devices::lower_board::{
    self, BoardInfo, COMMAND_TIMEOUT_MS, Decoder, Encoder, HEARTBEAT_PERIOD_MS, JOINT_COUNT,
    JointCommand, JointFeedback, JointFeedbackFrame, JointMode, MAX_FRAME_LEN, Message,
    PROTOCOL_VERSION, TIMEOUT_DAMPING_KD, board_status, joint_flags,
};

use crate::config::BoardParams;
use crate::faults::DeadMotor;
use crate::joint::{ActuatorCommand, ActuatorMode, JointState};

/// Feedback frames owed at most per tick (a burst of commands is answered, not queued forever).
const MAX_FEEDBACK_PER_TICK: u32 = 4;

/// What the board did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BoardStats {
    /// Valid joint commands applied.
    pub commands: u64,
    /// Info requests answered.
    pub info_requests: u64,
    /// Feedback frames sent (answers and heartbeats).
    pub feedback_sent: u64,
    /// Heartbeat feedback frames (no command to answer).
    pub heartbeats: u64,
    /// Times the command timeout started.
    pub timeouts: u64,
    /// Joint commands not delivered because the motor is dead.
    pub ignored_joint_commands: u64,
}

/// The emulated board.
#[derive(Debug, Clone)]
pub struct Board {
    params: BoardParams,
    limits: MotorLimits,
    dead: Option<DeadMotor>,
    decoder: Decoder,
    encoder: Encoder,
    /// What each motor executes (its last command as it decoded it from CAN).
    motor: [ActuatorCommand; JOINT_COUNT],
    modes: [JointMode; JOINT_COUNT],
    last_command_ns: Option<u64>,
    command_seq: u16,
    timed_out: bool,
    feedback_due: u32,
    info_due: bool,
    last_sent_ns: u64,
    rx_errors_reported: u64,
    last_record: [JointFeedback; JOINT_COUNT],
    start_ns: u64,
    stats: BoardStats,
}

/// What a motor does after decoding `cmd` from its CAN frame.
fn through_can(cmd: &JointCommand, limits: &MotorLimits) -> ActuatorCommand {
    let mit = match cmd.mode {
        // Motor mode off (EXIT_MOTOR_MODE on the bus).
        JointMode::Disabled => return ActuatorCommand::default(),
        JointMode::Damping => MitCommand {
            kd_nm_s_per_rad: cmd.kd_nm_s_per_rad,
            ..MitCommand::default()
        },
        JointMode::Enabled => MitCommand {
            q_des_rad: cmd.q_des_rad,
            dq_des_rad_s: cmd.dq_des_rad_s,
            kp_nm_per_rad: cmd.kp_nm_per_rad,
            kd_nm_s_per_rad: cmd.kd_nm_s_per_rad,
            tau_ff_nm: cmd.tau_ff_nm,
        },
    };
    let frame = match encode_command(&MotorCommand::Mit(mit), limits) {
        Ok(f) => f,
        // The lower-board decoder already refused non-finite values; nothing else fails.
        Err(_) => return ActuatorCommand::default(),
    };
    match decode_command(&frame, limits) {
        Ok(MotorCommand::Mit(m)) => ActuatorCommand {
            mode: if cmd.mode == JointMode::Damping {
                ActuatorMode::Damping
            } else {
                ActuatorMode::Impedance
            },
            q_des_rad: f64::from(m.q_des_rad),
            dq_des_rad_s: f64::from(m.dq_des_rad_s),
            kp_nm_per_rad: f64::from(m.kp_nm_per_rad),
            kd_nms_per_rad: f64::from(m.kd_nm_s_per_rad),
            tau_ff_nm: f64::from(m.tau_ff_nm),
        },
        _ => ActuatorCommand::default(),
    }
}

impl Board {
    /// A board that booted at `start_ns`, every motor damping until the first command.
    pub fn new(
        params: BoardParams,
        limits: MotorLimits,
        dead: Option<DeadMotor>,
        start_ns: u64,
    ) -> Board {
        let damping = JointCommand {
            kd_nm_s_per_rad: TIMEOUT_DAMPING_KD,
            mode: JointMode::Damping,
            ..JointCommand::default()
        };
        Board {
            params,
            limits,
            dead,
            decoder: Decoder::new(),
            encoder: Encoder::new(),
            motor: [through_can(&damping, &limits); JOINT_COUNT],
            modes: [JointMode::Damping; JOINT_COUNT],
            last_command_ns: None,
            command_seq: 0,
            timed_out: true,
            feedback_due: 0,
            info_due: false,
            last_sent_ns: start_ns,
            rx_errors_reported: 0,
            last_record: [JointFeedback::default(); JOINT_COUNT],
            start_ns,
            stats: BoardStats::default(),
        }
    }

    /// Counters.
    pub fn stats(&self) -> BoardStats {
        self.stats
    }

    /// What the host's frames looked like.
    pub fn rx_stats(&self) -> lower_board::DecoderStats {
        self.decoder.stats()
    }

    /// Whether the command timeout holds the motors in damping.
    pub fn timed_out(&self) -> bool {
        self.timed_out
    }

    fn dead_joint(&self, t_s: f64) -> Option<usize> {
        self.dead.filter(|d| t_s >= d.from_s).map(|d| d.joint)
    }

    fn apply(&mut self, joints: &[JointCommand; JOINT_COUNT], t_s: f64) {
        let dead = self.dead_joint(t_s);
        for (j, cmd) in joints.iter().enumerate() {
            if dead == Some(j) {
                self.stats.ignored_joint_commands += 1;
                continue;
            }
            self.motor[j] = through_can(cmd, &self.limits);
            self.modes[j] = cmd.mode;
        }
    }

    /// Bytes from the host, arrived at `now_ns` (simulated time `t_s`).
    pub fn receive(&mut self, bytes: &[u8], now_ns: u64, t_s: f64) {
        for &b in bytes {
            let Some(frame) = self.decoder.push(b) else {
                continue;
            };
            match frame.message {
                Message::JointCommand(c) => {
                    self.apply(&c.joints, t_s);
                    self.command_seq = frame.seq;
                    self.last_command_ns = Some(now_ns);
                    self.timed_out = false;
                    self.feedback_due = (self.feedback_due + 1).min(MAX_FEEDBACK_PER_TICK);
                    self.stats.commands += 1;
                }
                Message::InfoRequest => {
                    self.info_due = true;
                    self.stats.info_requests += 1;
                }
                // Board → host messages from a host are nonsense: ignored.
                Message::JointFeedback(_) | Message::BoardInfo(_) => {}
            }
        }
    }

    /// The commands the motors execute at `now_ns`, after the command timeout.
    pub fn motor_commands(&mut self, now_ns: u64, t_s: f64) -> [ActuatorCommand; JOINT_COUNT] {
        let timeout_ns = u64::from(COMMAND_TIMEOUT_MS) * 1_000_000;
        let expired = self
            .last_command_ns
            .is_some_and(|t| now_ns.saturating_sub(t) > timeout_ns);
        if expired && !self.timed_out {
            self.timed_out = true;
            self.stats.timeouts += 1;
            let damping = JointCommand {
                kd_nm_s_per_rad: TIMEOUT_DAMPING_KD,
                mode: JointMode::Damping,
                ..JointCommand::default()
            };
            self.apply(&[damping; JOINT_COUNT], t_s);
        }
        self.motor
    }

    /// Send what is owed at `now_ns`: one feedback per command received since the last call,
    /// a heartbeat feedback if nothing was sent for [`HEARTBEAT_PERIOD_MS`], the board info if
    /// asked. `state` is what the motors measure now.
    pub fn emit(
        &mut self,
        state: &[JointState; JOINT_COUNT],
        now_ns: u64,
        t_s: f64,
        mut out: impl FnMut(&[u8]),
    ) {
        let mut buf = [0u8; MAX_FRAME_LEN];
        if std::mem::take(&mut self.info_due) {
            let rx = self.decoder.stats();
            let info = BoardInfo {
                protocol_version: PROTOCOL_VERSION,
                joint_count: JOINT_COUNT as u8,
                firmware_version: self.params.firmware_version,
                command_timeout_ms: COMMAND_TIMEOUT_MS,
                rx_crc_errors: rx.crc_errors.min(u64::from(u32::MAX)) as u32,
                rx_framing_errors: (rx.framing_errors
                    + rx.version_errors
                    + rx.unknown_messages
                    + rx.invalid_values)
                    .min(u64::from(u32::MAX)) as u32,
            };
            if let Ok((_, n)) = self.encoder.encode(&Message::BoardInfo(info), &mut buf) {
                out(&buf[..n]);
            }
        }
        let heartbeat_ns = u64::from(HEARTBEAT_PERIOD_MS) * 1_000_000;
        let mut count = std::mem::take(&mut self.feedback_due);
        if count == 0 && now_ns.saturating_sub(self.last_sent_ns) >= heartbeat_ns {
            count = 1;
            self.stats.heartbeats += 1;
        }
        if count == 0 {
            return;
        }
        let feedback = self.feedback(state, now_ns, t_s);
        for _ in 0..count {
            if let Ok((_, n)) = self
                .encoder
                .encode(&Message::JointFeedback(feedback), &mut buf)
            {
                out(&buf[..n]);
                self.stats.feedback_sent += 1;
            }
        }
        self.last_sent_ns = now_ns;
    }

    fn feedback(
        &mut self,
        state: &[JointState; JOINT_COUNT],
        now_ns: u64,
        t_s: f64,
    ) -> JointFeedbackFrame {
        let dead = self.dead_joint(t_s);
        let mut joints = [JointFeedback::default(); JOINT_COUNT];
        for j in 0..JOINT_COUNT {
            if dead == Some(j) {
                // Nothing heard on CAN: the last record, flagged stale.
                joints[j] = JointFeedback {
                    flags: self.last_record[j].flags & !joint_flags::ANSWERED,
                    ..self.last_record[j]
                };
                continue;
            }
            let s = &state[j];
            let reply = MitFeedback {
                motor_id: self.params.motor_ids[j],
                q_rad: s.q_rad as f32,
                dq_rad_s: s.dq_rad_s as f32,
                tau_nm: s.tau_nm as f32,
                temperature_c: self.params.motor_temperature_c,
                error: 0,
            };
            let decoded = encode_feedback(&reply, &self.limits)
                .ok()
                .and_then(|f| decode_feedback(&f, &self.limits).ok());
            joints[j] = match decoded {
                Some(m) => JointFeedback {
                    q_rad: m.q_rad,
                    dq_rad_s: m.dq_rad_s,
                    tau_nm: m.tau_nm,
                    temperature_c: m.temperature_c,
                    motor_error: m.error,
                    flags: joint_flags::ANSWERED,
                    mode: self.modes[j],
                },
                // A non-finite state cannot go on CAN: the motor says nothing.
                None => JointFeedback {
                    flags: 0,
                    ..self.last_record[j]
                },
            };
            self.last_record[j] = joints[j];
        }
        let rx = self.decoder.stats();
        let rx_errors = rx.crc_errors
            + rx.framing_errors
            + rx.version_errors
            + rx.unknown_messages
            + rx.invalid_values;
        let mut status = 0;
        if self.timed_out {
            status |= board_status::COMMAND_TIMEOUT;
        }
        if rx_errors > self.rx_errors_reported {
            status |= board_status::RX_ERROR;
            self.rx_errors_reported = rx_errors;
        }
        JointFeedbackFrame {
            board_time_us: now_ns.saturating_sub(self.start_ns) / 1000,
            command_seq: self.command_seq,
            status,
            joints,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use devices::lower_board::{JointCommandFrame, encode_frame};

    fn board(dead: Option<DeadMotor>) -> Board {
        let c = SimConfig::shipped();
        Board::new(c.board, c.motor, dead, 1_000)
    }

    fn command_bytes(seq: u16, c: &JointCommandFrame) -> Vec<u8> {
        let mut out = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(seq, &Message::JointCommand(*c), &mut out).unwrap();
        out[..n].to_vec()
    }

    fn frames(b: &mut Board, state: &[JointState; 6], now_ns: u64) -> Vec<Message> {
        let mut d = Decoder::new();
        let mut got = Vec::new();
        b.emit(state, now_ns, 0.0, |bytes| {
            d.decode(bytes, |f| got.push(f.message));
        });
        got
    }

    fn pd_frame(q: f32) -> JointCommandFrame {
        JointCommandFrame {
            joints: [JointCommand {
                q_des_rad: q,
                kp_nm_per_rad: 30.0,
                kd_nm_s_per_rad: 1.0,
                mode: JointMode::Enabled,
                ..JointCommand::default()
            }; 6],
        }
    }

    #[test]
    fn a_command_reaches_the_motors_quantised_and_is_answered_once() {
        let mut b = board(None);
        b.receive(&command_bytes(7, &pd_frame(0.123_456)), 2_000_000, 0.001);
        let m = b.motor_commands(2_000_000, 0.001);
        let r = SimConfig::shipped().motor.resolution();
        assert_eq!(m[0].mode, ActuatorMode::Impedance);
        assert!((m[0].q_des_rad - 0.123_456).abs() <= f64::from(r[0]) / 2.0 + 1e-7);
        assert_ne!(
            m[0].q_des_rad,
            f64::from(0.123_456f32),
            "no quantisation happened"
        );
        let state = [JointState::at(0.5); 6];
        let got = frames(&mut b, &state, 2_100_000);
        assert_eq!(got.len(), 1);
        let Message::JointFeedback(f) = got[0] else {
            panic!("{got:?}")
        };
        assert_eq!(f.command_seq, 7);
        assert_eq!(f.status, 0);
        assert_eq!(f.board_time_us, 2_099);
        assert!(
            f.joints
                .iter()
                .all(|j| j.answered() && j.mode == JointMode::Enabled)
        );
        assert!((f.joints[3].q_rad - 0.5).abs() < 2e-4);
        // Nothing more is owed until the heartbeat.
        assert!(frames(&mut b, &state, 3_000_000).is_empty());
    }

    #[test]
    fn silence_times_out_to_damping_and_heartbeats_continue() {
        let mut b = board(None);
        b.receive(&command_bytes(1, &pd_frame(0.3)), 1_000_000, 0.0);
        let state = [JointState::default(); 6];
        frames(&mut b, &state, 1_000_000);
        let m = b.motor_commands(20_000_000, 0.02);
        assert_eq!(m[0].mode, ActuatorMode::Impedance, "20 ms is still in time");
        let m = b.motor_commands(21_500_000, 0.0215);
        assert_eq!(m[0].mode, ActuatorMode::Damping);
        assert!((m[0].kd_nms_per_rad - f64::from(TIMEOUT_DAMPING_KD)).abs() < 2e-3);
        assert!(b.timed_out());
        let got = frames(&mut b, &state, 101_000_000);
        let Some(Message::JointFeedback(f)) = got.first() else {
            panic!("no heartbeat: {got:?}")
        };
        assert_ne!(f.status & board_status::COMMAND_TIMEOUT, 0);
        assert!(f.joints.iter().all(|j| j.mode == JointMode::Damping));
        assert_eq!(b.stats().heartbeats, 1);
        assert_eq!(b.stats().timeouts, 1);
    }

    #[test]
    fn a_dead_motor_goes_stale_and_ignores_commands() {
        let mut b = board(Some(DeadMotor {
            joint: 2,
            from_s: 1.0,
        }));
        b.receive(&command_bytes(1, &pd_frame(0.3)), 1_000_000, 0.5);
        let state = [JointState::at(0.25); 6];
        frames(&mut b, &state, 1_000_000);
        b.receive(&command_bytes(2, &pd_frame(-0.7)), 2_000_000, 1.5);
        let m = b.motor_commands(2_000_000, 1.5);
        assert!(
            (m[2].q_des_rad - 0.3).abs() < 1e-3,
            "dead motor took a command"
        );
        assert!((m[1].q_des_rad + 0.7).abs() < 1e-3);
        let moved = [JointState::at(-0.5); 6];
        let mut d = Decoder::new();
        let mut fb = None;
        b.emit(&moved, 2_000_000, 1.5, |bytes| {
            d.decode(bytes, |f| fb = Some(f.message))
        });
        let Some(Message::JointFeedback(f)) = fb else {
            panic!()
        };
        assert!(!f.joints[2].answered());
        assert!(
            (f.joints[2].q_rad - 0.25).abs() < 2e-4,
            "stale value expected"
        );
        assert!(f.joints[1].answered() && (f.joints[1].q_rad + 0.5).abs() < 2e-4);
        assert_eq!(b.stats().ignored_joint_commands, 1);
    }

    #[test]
    fn info_requests_are_answered_and_corrupt_frames_reported() {
        let mut b = board(None);
        let mut out = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(0, &Message::InfoRequest, &mut out).unwrap();
        let mut bad = command_bytes(1, &pd_frame(0.1));
        bad[10] ^= 0x40;
        b.receive(&bad, 0, 0.0);
        b.receive(&out[..n], 0, 0.0);
        let got = frames(&mut b, &[JointState::default(); 6], 1_000);
        let Some(Message::BoardInfo(info)) = got.first() else {
            panic!("{got:?}")
        };
        assert_eq!(info.protocol_version, PROTOCOL_VERSION);
        assert_eq!(info.command_timeout_ms, COMMAND_TIMEOUT_MS);
        assert_eq!(info.rx_crc_errors + info.rx_framing_errors, 1);
        // The corrupt command was never applied.
        assert_eq!(b.stats().commands, 0);
        assert!(
            b.motor_commands(1_000, 0.0)
                .iter()
                .all(|m| m.mode == ActuatorMode::Damping)
        );
    }
}
