//! The DM-MC02 lower board in the simulator: the firmware's own logic
//! ([`lower_board::board::Board`], the code the real board runs) between the host's byte
//! stream and six simulated MIT motors on its CAN bus. Every command goes out as the MIT CAN
//! frame the real board would send, every motor decodes it as a real motor would (motor mode,
//! set zero, the quantised MIT fields), and answers with the MIT reply the board then decodes.
//!
//! Per simulator tick: [`SimBoard::receive`] the host's bytes, [`SimBoard::command`] (the
//! board polls: cycles start, frames reach the motors), [`SimBoard::motor_commands`] for the
//! plant, advance the plant, then [`SimBoard::answer`] with the state after it (the motors
//! reply, the board ends its cycle and sends feedback).
//!
//! Pure logic, no I/O: bytes in, frames out through a callback, no allocation.

use devices::can_mit::{
    MitCommand, MitFeedback, MotorCommand, MotorLimits, decode_command, encode_feedback,
};
use devices::lower_board::{DecoderStats, JOINT_COUNT};
use lower_board::board::{Board, BoardConfig, BoardIo, BoardStats, CanFrame, MotorSlot};

use crate::config::BoardParams;
use crate::faults::DeadMotor;
use crate::joint::{ActuatorCommand, ActuatorMode, JointState};

/// The board's reply timeout in the simulator, µs: the simulated motors answer within the
/// tick, so this only matters for a dead motor (the firmware uses the same value).
pub const REPLY_TIMEOUT_US: u32 = 1_000;
/// Cycle period without host commands, µs (as the firmware).
pub const IDLE_CYCLE_US: u32 = 10_000;

/// What the simulated motors did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MotorStats {
    /// CAN frames a dead motor ignored.
    pub ignored_frames: u64,
    /// MIT commands a motor ignored because it was not in motor mode.
    pub ignored_outside_motor_mode: u64,
    /// Set-zero frames executed.
    pub zeroed: u64,
}

/// One simulated MIT motor: what it executes and what it owes the bus.
#[derive(Debug, Clone, Copy, Default)]
struct SimMotor {
    motor_mode: bool,
    /// The last MIT command it decoded (zeros on entering motor mode).
    mit: MitCommand,
    /// Position the last set-zero declared zero, in the plant's coordinates.
    zero_rad: f64,
    /// Replies owed (one per frame received).
    owed: u32,
    /// A set-zero to execute at the next reply (needs the measured position).
    zero_pending: bool,
}

impl SimMotor {
    fn command(&self) -> ActuatorCommand {
        if !self.motor_mode {
            return ActuatorCommand::default();
        }
        let m = self.mit;
        ActuatorCommand {
            mode: ActuatorMode::Impedance,
            q_des_rad: f64::from(m.q_des_rad) + self.zero_rad,
            dq_des_rad_s: f64::from(m.dq_des_rad_s),
            kp_nm_per_rad: f64::from(m.kp_nm_per_rad),
            kd_nms_per_rad: f64::from(m.kd_nm_s_per_rad),
            tau_ff_nm: f64::from(m.tau_ff_nm),
        }
    }
}

/// The board's CAN bus: six motors, and where host frames go this call.
struct Bus<'a, F: FnMut(&[u8])> {
    motors: &'a mut [SimMotor; JOINT_COUNT],
    ids: [u8; JOINT_COUNT],
    limits: MotorLimits,
    dead: Option<usize>,
    stats: &'a mut MotorStats,
    out: F,
}

impl<F: FnMut(&[u8])> BoardIo for Bus<'_, F> {
    fn can_send(&mut self, frame: &CanFrame) -> bool {
        let Some(j) = self
            .ids
            .iter()
            .position(|&id| frame.bus == 0 && u16::from(id) == frame.id)
        else {
            // Nobody on the bus has that id: the frame goes unacknowledged, like on CAN.
            return true;
        };
        if self.dead == Some(j) {
            self.stats.ignored_frames += 1;
            return true;
        }
        let motor = &mut self.motors[j];
        match decode_command(frame.payload(), &self.limits) {
            Ok(MotorCommand::EnterMotorMode) => {
                motor.motor_mode = true;
                motor.mit = MitCommand::default();
            }
            Ok(MotorCommand::ExitMotorMode) => motor.motor_mode = false,
            Ok(MotorCommand::SetZero) if !motor.motor_mode => motor.zero_pending = true,
            Ok(MotorCommand::SetZero) => {}
            Ok(MotorCommand::Mit(m)) if motor.motor_mode => motor.mit = m,
            Ok(MotorCommand::Mit(_)) => self.stats.ignored_outside_motor_mode += 1,
            // Not eight bytes: a real motor would not answer it either.
            Err(_) => return true,
        }
        motor.owed += 1;
        true
    }

    fn host_send(&mut self, bytes: &[u8]) {
        (self.out)(bytes)
    }
}

/// The emulated board with its motors.
#[derive(Debug, Clone)]
pub struct SimBoard {
    board: Board,
    params: BoardParams,
    limits: MotorLimits,
    dead: Option<DeadMotor>,
    motors: [SimMotor; JOINT_COUNT],
    motor_stats: MotorStats,
    start_ns: u64,
    encoder_offsets_rad: [f64; JOINT_COUNT],
}

impl SimBoard {
    /// A board that booted at `start_ns` (wall clock), every motor damping until the first
    /// command. Fails on motor ids the firmware would refuse.
    pub fn new(
        params: BoardParams,
        limits: MotorLimits,
        dead: Option<DeadMotor>,
        start_ns: u64,
    ) -> anyhow::Result<SimBoard> {
        let config = BoardConfig {
            motors: params.motor_ids.map(|id| MotorSlot { bus: 0, id, limits }),
            firmware_version: params.firmware_version,
            reply_timeout_us: REPLY_TIMEOUT_US,
            idle_cycle_us: IDLE_CYCLE_US,
        };
        let board = Board::new(config, 0).map_err(|e| anyhow::anyhow!("[board]: {e}"))?;
        Ok(SimBoard {
            board,
            params,
            limits,
            dead,
            motors: [SimMotor::default(); JOINT_COUNT],
            motor_stats: MotorStats::default(),
            start_ns,
            encoder_offsets_rad: [0.0; JOINT_COUNT],
        })
    }

    /// Each motor's encoder reads `offsets[j]` above its joint's angle (sim.toml's
    /// `[joints.<name>] offset_rad`); the motor's own PD regulates the true angle.
    pub fn with_encoder_offsets(mut self, offsets_rad: [f64; JOINT_COUNT]) -> SimBoard {
        self.encoder_offsets_rad = offsets_rad;
        self
    }

    /// The board's counters.
    pub fn stats(&self) -> BoardStats {
        self.board.stats()
    }

    /// The motors' counters.
    pub fn motor_stats(&self) -> MotorStats {
        self.motor_stats
    }

    /// What the host's frames looked like.
    pub fn rx_stats(&self) -> DecoderStats {
        self.board.rx_stats()
    }

    /// Whether the command timeout holds the motors in damping.
    pub fn timed_out(&self) -> bool {
        self.board.timed_out()
    }

    fn us(&self, now_ns: u64) -> u64 {
        now_ns.saturating_sub(self.start_ns) / 1000
    }

    fn dead_joint(&self, t_s: f64) -> Option<usize> {
        self.dead.filter(|d| t_s >= d.from_s).map(|d| d.joint)
    }

    fn bus<F: FnMut(&[u8])>(&mut self, t_s: f64, out: F) -> (&mut Board, Bus<'_, F>) {
        let dead = self.dead_joint(t_s);
        (
            &mut self.board,
            Bus {
                motors: &mut self.motors,
                ids: self.params.motor_ids,
                limits: self.limits,
                dead,
                stats: &mut self.motor_stats,
                out,
            },
        )
    }

    /// Bytes from the host, arrived at `now_ns`.
    pub fn receive(&mut self, bytes: &[u8], now_ns: u64) {
        let now_us = self.us(now_ns);
        self.board.on_host_bytes(bytes, now_us);
    }

    /// The board's turn before the plant moves (simulated time `t_s`): the command timeout,
    /// a new cycle's frames to the motors, any info answer or heartbeat to `out`.
    pub fn command(&mut self, now_ns: u64, t_s: f64, out: impl FnMut(&[u8])) {
        let now_us = self.us(now_ns);
        let (board, mut bus) = self.bus(t_s, out);
        board.poll(now_us, &mut bus);
    }

    /// What each motor executes now.
    pub fn motor_commands(&self) -> [ActuatorCommand; JOINT_COUNT] {
        self.motors.map(|m| m.command())
    }

    /// The motors answer with `state` (measured after the plant moved), the board ends its
    /// cycle and sends what it owes to `out`.
    pub fn answer(
        &mut self,
        state: &[JointState; JOINT_COUNT],
        now_ns: u64,
        t_s: f64,
        mut out: impl FnMut(&[u8]),
    ) {
        let now_us = self.us(now_ns);
        // Frames sent by the poll below (an idle cycle) are answered in the same call; two
        // rounds cover it, the bound keeps a misbehaving board from looping.
        for _ in 0..4 {
            if !self.deliver_replies(state, now_us) {
                break;
            }
            let (board, mut bus) = self.bus(t_s, &mut out);
            board.poll(now_us, &mut bus);
        }
        let (board, mut bus) = self.bus(t_s, &mut out);
        board.poll(now_us, &mut bus);
    }

    /// Every reply the motors owe, into the board. Whether there were any.
    fn deliver_replies(&mut self, state: &[JointState; JOINT_COUNT], now_us: u64) -> bool {
        let mut any = false;
        for j in 0..JOINT_COUNT {
            let motor = &mut self.motors[j];
            if motor.owed == 0 {
                continue;
            }
            let s = &state[j];
            // What the motor's encoder reads: the joint angle plus its calibration offset.
            let reading = s.q_rad + self.encoder_offsets_rad[j];
            if std::mem::take(&mut motor.zero_pending) {
                motor.zero_rad = reading;
                self.motor_stats.zeroed += 1;
            }
            let reply = MitFeedback {
                motor_id: self.params.motor_ids[j],
                q_rad: (reading - motor.zero_rad) as f32,
                dq_rad_s: s.dq_rad_s as f32,
                tau_nm: s.tau_nm as f32,
                temperature_c: self.params.motor_temperature_c,
                error: 0,
            };
            let owed = std::mem::take(&mut motor.owed);
            // A non-finite state cannot go on CAN: the motor says nothing.
            let Ok(data) = encode_feedback(&reply, &self.limits) else {
                continue;
            };
            for _ in 0..owed {
                self.board.on_can_frame(&CanFrame::new(0, 0, data), now_us);
            }
            any = true;
        }
        any
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use devices::lower_board::{
        Decoder, JointCommand, JointCommandFrame, JointMode, MAX_FRAME_LEN, Message,
        TIMEOUT_DAMPING_KD, ZeroRequest, board_status, encode_frame, joint_flags,
    };

    /// A board after its boot tick (motor mode entered), booted at 1 µs of wall time.
    fn board(dead: Option<DeadMotor>) -> SimBoard {
        let c = SimConfig::shipped();
        let mut b = SimBoard::new(c.board, c.motor, dead, 1_000).unwrap();
        tick(&mut b, &[], &[JointState::default(); 6], 1_000, 0.0);
        b
    }

    fn bytes(seq: u16, m: &Message) -> Vec<u8> {
        let mut out = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(seq, m, &mut out).unwrap();
        out[..n].to_vec()
    }

    /// One simulator tick: the host's bytes, the board's turn, the plant "moves" to `state`,
    /// the answer. Returns the commands the motors executed and what the host received.
    fn tick(
        b: &mut SimBoard,
        input: &[u8],
        state: &[JointState; 6],
        now_ns: u64,
        t_s: f64,
    ) -> ([ActuatorCommand; 6], Vec<Message>) {
        let mut d = Decoder::new();
        let mut got = Vec::new();
        b.receive(input, now_ns);
        b.command(now_ns, t_s, |x| d.decode(x, |f| got.push(f.message)));
        let commands = b.motor_commands();
        b.answer(state, now_ns, t_s, |x| d.decode(x, |f| got.push(f.message)));
        (commands, got)
    }

    fn pd(q: f32) -> Message {
        Message::JointCommand(JointCommandFrame {
            joints: [JointCommand {
                q_des_rad: q,
                kp_nm_per_rad: 30.0,
                kd_nm_s_per_rad: 1.0,
                mode: JointMode::Enabled,
                ..JointCommand::default()
            }; 6],
        })
    }

    #[test]
    fn a_command_reaches_the_motors_over_can_quantised_and_is_answered_in_the_tick() {
        let mut b = board(None);
        let state = [JointState::at(0.5); 6];
        // Booted: motor mode on, nothing commanded yet (the damping comes with the next
        // idle cycle).
        assert!(
            b.motor_commands()
                .iter()
                .all(|m| m.mode == ActuatorMode::Impedance && m.kp_nm_per_rad == 0.0)
        );
        let (m, got) = tick(&mut b, &bytes(7, &pd(0.123_456)), &state, 2_001_000, 0.002);
        let r = SimConfig::shipped().motor.resolution();
        assert_eq!(m[0].mode, ActuatorMode::Impedance);
        assert!((m[0].q_des_rad - 0.123_456).abs() <= f64::from(r[0]) / 2.0 + 1e-7);
        assert_ne!(m[0].q_des_rad, f64::from(0.123_456f32), "not quantised");
        assert_eq!(got.len(), 1, "{got:?}");
        let Message::JointFeedback(f) = got[0] else {
            panic!("{got:?}")
        };
        assert_eq!((f.command_seq, f.status, f.board_time_us), (7, 0, 2_000));
        assert!(
            f.joints
                .iter()
                .all(|j| j.answered() && j.mode == JointMode::Enabled)
        );
        assert!((f.joints[3].q_rad - 0.5).abs() < 2e-4);
        // Nothing more is owed until the heartbeat.
        let (_, got) = tick(&mut b, &[], &state, 3_001_000, 0.003);
        assert!(got.is_empty(), "{got:?}");
    }

    #[test]
    fn an_encoder_offset_shifts_the_feedback_not_the_command() {
        let c = SimConfig::shipped();
        let mut offsets = [0.0; JOINT_COUNT];
        offsets[2] = 0.01;
        let mut b = SimBoard::new(c.board, c.motor, None, 1_000)
            .unwrap()
            .with_encoder_offsets(offsets);
        tick(&mut b, &[], &[JointState::default(); 6], 1_000, 0.0);
        let state = [JointState::at(0.5); 6];
        let (m, got) = tick(&mut b, &bytes(3, &pd(0.2)), &state, 2_001_000, 0.002);
        assert!(
            (m[2].q_des_rad - 0.2).abs() < 1e-3,
            "the command is the host's"
        );
        let Message::JointFeedback(f) = got[0] else {
            panic!("{got:?}")
        };
        assert!(
            (f.joints[2].q_rad - 0.51).abs() < 2e-4,
            "{}",
            f.joints[2].q_rad
        );
        assert!((f.joints[1].q_rad - 0.5).abs() < 2e-4);
    }

    #[test]
    fn silence_times_out_to_damping_and_heartbeats_continue() {
        let mut b = board(None);
        let state = [JointState::default(); 6];
        tick(&mut b, &bytes(1, &pd(0.3)), &state, 1_001_000, 0.0);
        let (m, _) = tick(&mut b, &[], &state, 21_001_000, 0.02);
        assert!(
            (m[0].q_des_rad - 0.3).abs() < 1e-3,
            "20 ms is still in time"
        );
        let (m, _) = tick(&mut b, &[], &state, 21_502_000, 0.0215);
        assert!(b.timed_out());
        assert_eq!(m[0].kp_nm_per_rad, 0.0);
        assert!((m[0].kd_nms_per_rad - f64::from(TIMEOUT_DAMPING_KD)).abs() < 2e-3);
        let mut heartbeat = None;
        for k in 22..=130 {
            let (_, got) = tick(&mut b, &[], &state, k * 1_000_000 + 1_000, k as f64 * 1e-3);
            if let Some(Message::JointFeedback(f)) = got.first() {
                heartbeat = Some(*f);
            }
        }
        let f = heartbeat.expect("no heartbeat");
        assert_ne!(f.status & board_status::COMMAND_TIMEOUT, 0);
        assert!(f.joints.iter().all(|j| j.mode == JointMode::Damping));
        assert_eq!(b.stats().timeouts, 1);
    }

    #[test]
    fn a_dead_motor_goes_silent_and_ignores_commands() {
        let mut b = board(Some(DeadMotor {
            joint: 2,
            from_s: 1.0,
        }));
        let state = [JointState::at(0.25); 6];
        tick(&mut b, &bytes(1, &pd(0.3)), &state, 1_001_000, 0.5);
        let moved = [JointState::at(-0.5); 6];
        let mut last = None;
        for k in 0..20u64 {
            let now = 3_001_000 + k * 2_000_000;
            let (m, got) = tick(&mut b, &bytes(2 + k as u16, &pd(-0.7)), &moved, now, 1.5);
            assert!(
                (m[2].q_des_rad - 0.3).abs() < 1e-3,
                "dead motor took a command"
            );
            assert!((m[1].q_des_rad + 0.7).abs() < 1e-3);
            last = got.into_iter().rev().find_map(|g| match g {
                Message::JointFeedback(f) => Some(f),
                _ => None,
            });
        }
        let f = last.expect("feedback");
        assert!(!f.joints[2].answered());
        assert!(
            (f.joints[2].q_rad - 0.25).abs() < 2e-4,
            "stale value expected"
        );
        assert_ne!(f.joints[2].flags & joint_flags::SILENT, 0);
        assert_ne!(f.status & board_status::MOTOR_FAULT, 0);
        assert!(f.joints[1].answered() && (f.joints[1].q_rad + 0.5).abs() < 2e-4);
        assert!(b.motor_stats().ignored_frames >= 19);
        assert!(b.stats().incomplete_cycles >= 19);
    }

    #[test]
    fn a_zeroed_motor_reports_from_its_new_zero_and_holds_there() {
        let mut b = board(None);
        let at = [JointState::at(0.8); 6];
        let disabled = Message::JointCommand(JointCommandFrame::all(JointMode::Disabled));
        let (m, _) = tick(&mut b, &bytes(1, &disabled), &at, 1_001_000, 0.0);
        assert!(m.iter().all(|c| c.mode == ActuatorMode::Off));
        tick(
            &mut b,
            &bytes(2, &Message::ZeroRequest(ZeroRequest { joints: 0b1 })),
            &at,
            2_001_000,
            0.0,
        );
        let (_, got) = tick(&mut b, &bytes(3, &disabled), &at, 3_001_000, 0.0);
        let Some(Message::JointFeedback(f)) = got.last() else {
            panic!("{got:?}")
        };
        assert_ne!(f.joints[0].flags & joint_flags::ZEROED, 0);
        assert!(f.joints[0].q_rad.abs() < 2e-4 && (f.joints[1].q_rad - 0.8).abs() < 2e-4);
        // Holding its new zero is holding the plant at 0.8.
        tick(&mut b, &bytes(4, &pd(0.0)), &at, 4_001_000, 0.0);
        let (m, _) = tick(&mut b, &bytes(5, &pd(0.0)), &at, 5_001_000, 0.0);
        assert!((m[0].q_des_rad - 0.8).abs() < 1e-3 && m[1].q_des_rad.abs() < 1e-3);
        assert_eq!(b.motor_stats().zeroed, 1);
    }
}
