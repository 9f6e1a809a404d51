use super::*;
use crate::mit::{ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO, decode_command, encode_feedback};
use crate::protocol::{Frame, JointCommandFrame, encode_frame};
use proptest::prelude::*;

const L: MotorLimits = MotorLimits::EC_A8112;

/// Two buses, three motors each, ids 1..3 on each (as the real robot could be wired).
fn config() -> BoardConfig {
    let slot = |bus, id| MotorSlot { bus, id, limits: L };
    BoardConfig {
        motors: [
            slot(0, 1),
            slot(0, 2),
            slot(0, 3),
            slot(1, 1),
            slot(1, 2),
            slot(1, 3),
        ],
        firmware_version: [0, 4, 0],
        reply_timeout_us: 1_000,
        idle_cycle_us: 10_000,
    }
}

/// Six MIT motors and the host's end of the USB stream.
#[derive(Debug, Default)]
struct Bench {
    /// Frames each joint's motor received, in order.
    sent: [Vec<MotorCommand>; JOINT_COUNT],
    /// Raw CAN frames, in order.
    raw: Vec<CanFrame>,
    /// Replies owed to the board (delivered by `answer`).
    replies: Vec<CanFrame>,
    /// Motors that say nothing.
    mute: [bool; JOINT_COUNT],
    /// Error code each motor reports.
    error: [u8; JOINT_COUNT],
    /// Position each motor measures (before its zero offset).
    q: [f32; JOINT_COUNT],
    /// Zero offsets the set-zero frames made.
    offset: [f32; JOINT_COUNT],
    /// `can_send` refuses this many frames.
    refuse: usize,
    host: Decoder,
    got: Vec<Frame>,
}

impl Bench {
    fn joint_of(frame: &CanFrame) -> usize {
        usize::from(frame.bus) * 3 + usize::from(frame.id) - 1
    }

    fn feedback(&mut self) -> Vec<JointFeedbackFrame> {
        core::mem::take(&mut self.got)
            .into_iter()
            .filter_map(|f| match f.message {
                Message::JointFeedback(fb) => Some(fb),
                _ => None,
            })
            .collect()
    }

    fn last(&self, j: usize) -> MotorCommand {
        *self.sent[j].last().expect("motor got nothing")
    }
}

impl BoardIo for Bench {
    fn can_send(&mut self, frame: &CanFrame) -> bool {
        if self.refuse > 0 {
            self.refuse -= 1;
            return false;
        }
        self.raw.push(*frame);
        let j = Bench::joint_of(frame);
        let cmd = decode_command(frame.payload(), &L).unwrap();
        if self.mute[j] {
            return true;
        }
        if cmd == MotorCommand::SetZero {
            self.offset[j] = self.q[j];
        }
        self.sent[j].push(cmd);
        let reply = MitFeedback {
            motor_id: frame.id as u8,
            q_rad: self.q[j] - self.offset[j],
            dq_rad_s: 0.5,
            tau_nm: -2.0,
            temperature_c: 41,
            error: self.error[j],
        };
        let data = encode_feedback(&reply, &L).unwrap();
        self.replies.push(CanFrame::new(frame.bus, 0, data));
        true
    }

    fn host_send(&mut self, bytes: &[u8]) {
        let got = &mut self.got;
        self.host.decode(bytes, |f| got.push(f));
    }
}

/// Poll, deliver the motors' replies, poll again (what a firmware loop does within one
/// microsecond of CAN time here).
fn step(b: &mut Board, bench: &mut Bench, now_us: u64) {
    b.poll(now_us, bench);
    for r in core::mem::take(&mut bench.replies) {
        b.on_can_frame(&r, now_us);
    }
    b.poll(now_us, bench);
}

fn host(b: &mut Board, seq: u16, msg: &Message, now_us: u64) {
    let mut out = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(seq, msg, &mut out).unwrap();
    b.on_host_bytes(&out[..n], now_us);
}

fn pd(q: f32) -> JointCommandFrame {
    JointCommandFrame {
        joints: [JointCommand {
            q_des_rad: q,
            kp_nm_per_rad: 30.0,
            kd_nm_s_per_rad: 1.0,
            tau_ff_nm: 0.5,
            mode: JointMode::Enabled,
            ..JointCommand::default()
        }; JOINT_COUNT],
    }
}

fn mit_of(c: MotorCommand) -> MitCommand {
    match c {
        MotorCommand::Mit(m) => m,
        other => panic!("not an MIT command: {other:?}"),
    }
}

fn booted() -> (Board, Bench) {
    let b = Board::new(config(), 5_000).unwrap();
    (b, Bench::default())
}

#[test]
fn boot_enters_motor_mode_and_damps_then_heartbeats() {
    let (mut b, mut bench) = booted();
    step(&mut b, &mut bench, 5_000);
    assert_eq!(bench.raw.len(), 6);
    for (j, f) in bench.raw.iter().enumerate() {
        let m = config().motors[j];
        assert_eq!((f.bus, f.id, f.len), (m.bus, u16::from(m.id), 8));
        assert_eq!(f.data, ENTER_MOTOR_MODE);
    }
    // Idle cycles every 10 ms, damping with the timeout gain, nothing to the host yet.
    step(&mut b, &mut bench, 14_999);
    assert_eq!(bench.raw.len(), 6);
    step(&mut b, &mut bench, 15_000);
    for j in 0..JOINT_COUNT {
        let m = mit_of(bench.last(j));
        assert_eq!(m.kp_nm_per_rad, 0.0);
        assert!((m.kd_nm_s_per_rad - TIMEOUT_DAMPING_KD).abs() < 2e-3);
    }
    assert!(bench.feedback().is_empty());
    assert_eq!(b.led(15_000), LedState::TimedOut);
    let mut t = 15_000;
    while t < 105_000 {
        t += 1_000;
        step(&mut b, &mut bench, t);
    }
    let fb = bench.feedback();
    assert_eq!(fb.len(), 1, "one heartbeat 100 ms after boot");
    let f = fb[0];
    assert_eq!(f.board_time_us, 100_000);
    assert_eq!(f.command_seq, 0);
    assert_eq!(f.status, board_status::COMMAND_TIMEOUT);
    assert!(f.joints.iter().all(|j| j.mode == JointMode::Damping
        && j.answered()
        && j.flags & joint_flags::SILENT == 0));
    assert_eq!(b.stats().heartbeats, 1);
    assert_eq!(b.stats().cycles, 11);
}

#[test]
fn a_command_goes_out_quantised_and_is_answered_once_after_the_replies() {
    let (mut b, mut bench) = booted();
    step(&mut b, &mut bench, 5_000);
    bench.q = [0.25; 6];
    host(&mut b, 7, &Message::JointCommand(pd(0.123_456)), 6_000);
    assert_eq!(b.next_deadline_us(), 0, "a command wants a poll at once");
    b.poll(6_000, &mut bench);
    // The cycle is in flight: no answer before the replies.
    assert!(bench.feedback().is_empty());
    let r = L.resolution();
    for j in 0..JOINT_COUNT {
        let m = mit_of(bench.last(j));
        assert!((m.q_des_rad - 0.123_456).abs() <= r[0] / 2.0 + 1e-6);
        assert_ne!(m.q_des_rad, 0.123_456, "no quantisation happened");
        assert!((m.kp_nm_per_rad - 30.0).abs() <= r[2]);
        assert!((m.tau_ff_nm - 0.5).abs() <= r[4]);
    }
    let replies = core::mem::take(&mut bench.replies);
    for r in &replies[..5] {
        b.on_can_frame(r, 6_300);
    }
    b.poll(6_300, &mut bench);
    assert!(
        bench.feedback().is_empty(),
        "one motor still owes its reply"
    );
    b.on_can_frame(&replies[5], 6_400);
    b.poll(6_450, &mut bench);
    let fb = bench.feedback();
    assert_eq!(fb.len(), 1);
    let f = fb[0];
    assert_eq!((f.command_seq, f.status, f.board_time_us), (7, 0, 1_450));
    for j in f.joints {
        assert!(j.answered() && j.mode == JointMode::Enabled);
        assert!((j.q_rad - 0.25).abs() < 2e-4 && (j.tau_nm + 2.0).abs() < 0.05);
        assert_eq!((j.temperature_c, j.motor_error), (41, 0));
    }
    assert_eq!(b.led(6_450), LedState::Active);
    // Nothing more until the heartbeat.
    step(&mut b, &mut bench, 7_000);
    assert!(bench.feedback().is_empty());
}

#[test]
fn commands_during_a_cycle_wait_for_the_next_and_each_is_answered() {
    let (mut b, mut bench) = booted();
    step(&mut b, &mut bench, 5_000);
    host(&mut b, 1, &Message::JointCommand(pd(0.1)), 6_000);
    b.poll(6_000, &mut bench);
    host(&mut b, 2, &Message::JointCommand(pd(0.2)), 6_100);
    host(&mut b, 3, &Message::JointCommand(pd(0.3)), 6_200);
    b.poll(6_200, &mut bench);
    assert_eq!(
        bench.sent[0].len(),
        2,
        "a cycle in flight is not interrupted"
    );
    for r in core::mem::take(&mut bench.replies) {
        b.on_can_frame(&r, 6_300);
    }
    b.poll(6_300, &mut bench);
    let fb = bench.feedback();
    assert_eq!(fb.len(), 1);
    assert_eq!(
        fb[0].command_seq, 1,
        "the echo names what the motors were sent"
    );
    // The same poll started the next cycle with the newest setpoints.
    assert!((mit_of(bench.last(0)).q_des_rad - 0.3).abs() < 1e-3);
    for r in core::mem::take(&mut bench.replies) {
        b.on_can_frame(&r, 6_500);
    }
    b.poll(6_500, &mut bench);
    let fb = bench.feedback();
    assert_eq!(fb.len(), 2, "two commands, two answers");
    assert!(fb.iter().all(|f| f.command_seq == 3));
    assert_eq!(b.stats().commands, 3);
}

#[test]
fn silence_times_out_to_damping_strictly_after_20_ms() {
    let (mut b, mut bench) = booted();
    step(&mut b, &mut bench, 5_000);
    let mut c = pd(0.3);
    c.joints[4].mode = JointMode::Disabled;
    host(&mut b, 1, &Message::JointCommand(c), 10_000);
    step(&mut b, &mut bench, 10_000);
    assert_eq!(bench.last(4), MotorCommand::ExitMotorMode);
    // Joint 0 was in motor mode since boot: its setpoint went out at once.
    assert!((mit_of(bench.last(0)).q_des_rad - 0.3).abs() < 1e-3);
    // Without commands the setpoints are sent again every idle cycle, until the timeout.
    assert_eq!(b.next_deadline_us(), 20_000);
    step(&mut b, &mut bench, 20_000);
    assert_eq!(bench.sent[0].len(), 3);
    assert_eq!(b.next_deadline_us(), 30_000);
    step(&mut b, &mut bench, 30_000);
    assert_eq!(b.next_deadline_us(), 30_001);
    assert!(!b.timed_out(), "at exactly 20 ms the board still obeys");
    assert!((mit_of(bench.last(0)).q_des_rad - 0.3).abs() < 1e-3);
    step(&mut b, &mut bench, 30_001);
    assert!(b.timed_out());
    assert_eq!(b.stats().timeouts, 1);
    // Damping goes out at once, the Disabled joint included (it enters motor mode first).
    assert_eq!(bench.last(4), MotorCommand::EnterMotorMode);
    for j in [0, 1, 2, 3, 5] {
        let m = mit_of(bench.last(j));
        assert_eq!((m.kp_nm_per_rad, m.q_des_rad.abs() < 1e-3), (0.0, true));
        assert!((m.kd_nm_s_per_rad - TIMEOUT_DAMPING_KD).abs() < 2e-3);
    }
    step(&mut b, &mut bench, 40_001);
    assert!(matches!(bench.last(4), MotorCommand::Mit(m) if m.kp_nm_per_rad == 0.0));
    let mut t = 40_001;
    while t < 130_000 {
        t += 1_000;
        step(&mut b, &mut bench, t);
    }
    let fb = bench.feedback();
    let last = fb.last().expect("heartbeat during the timeout");
    assert_ne!(last.status & board_status::COMMAND_TIMEOUT, 0);
    assert!(last.joints.iter().all(|j| j.mode == JointMode::Damping));
    // The next command ends it.
    host(&mut b, 2, &Message::JointCommand(pd(0.0)), 131_000);
    step(&mut b, &mut bench, 131_000);
    assert!(!b.timed_out());
    assert_eq!(
        bench.feedback()[0].status & board_status::COMMAND_TIMEOUT,
        0
    );
}

#[test]
fn leaving_disabled_enters_motor_mode_for_one_cycle_first() {
    let (mut b, mut bench) = booted();
    step(&mut b, &mut bench, 5_000);
    host(
        &mut b,
        1,
        &Message::JointCommand(JointCommandFrame::all(JointMode::Disabled)),
        6_000,
    );
    step(&mut b, &mut bench, 6_000);
    assert!((0..6).all(|j| bench.last(j) == MotorCommand::ExitMotorMode));
    assert_eq!(b.led(6_000), LedState::Disabled);
    host(&mut b, 2, &Message::JointCommand(pd(0.2)), 8_000);
    step(&mut b, &mut bench, 8_000);
    assert!((0..6).all(|j| bench.last(j) == MotorCommand::EnterMotorMode));
    let f = bench.feedback().pop().unwrap();
    assert!(f.joints.iter().all(|j| j.mode == JointMode::Enabled));
    host(&mut b, 3, &Message::JointCommand(pd(0.2)), 10_000);
    step(&mut b, &mut bench, 10_000);
    assert!((mit_of(bench.last(0)).q_des_rad - 0.2).abs() < 1e-3);
    // Damping is the MIT law with kd only.
    let mut d = pd(0.2);
    d.joints[1] = JointCommand {
        q_des_rad: 5.0,
        kp_nm_per_rad: 99.0,
        kd_nm_s_per_rad: 2.5,
        tau_ff_nm: 7.0,
        mode: JointMode::Damping,
        ..JointCommand::default()
    };
    host(&mut b, 4, &Message::JointCommand(d), 12_000);
    step(&mut b, &mut bench, 12_000);
    let m = mit_of(bench.last(1));
    assert_eq!(m.kp_nm_per_rad, 0.0);
    assert!((m.kd_nm_s_per_rad - 2.5).abs() < 2e-3);
    assert!(m.tau_ff_nm.abs() < 0.05 && m.q_des_rad.abs() < 1e-3);
}

#[test]
fn zeroing_happens_once_and_only_on_a_joint_held_disabled() {
    let (mut b, mut bench) = booted();
    step(&mut b, &mut bench, 5_000);
    bench.q = [1.5; 6];
    // During the boot timeout nothing is zeroed.
    host(
        &mut b,
        0,
        &Message::ZeroRequest(ZeroRequest { joints: 0b1 }),
        5_500,
    );
    assert_eq!(b.stats().zero_refused, 1);
    let mut c = pd(0.0);
    c.joints[2].mode = JointMode::Disabled;
    c.joints[3].mode = JointMode::Disabled;
    host(&mut b, 1, &Message::JointCommand(c), 6_000);
    step(&mut b, &mut bench, 6_000);
    // Joints 2 and 3 asked; 0 is Enabled: refused.
    host(
        &mut b,
        2,
        &Message::ZeroRequest(ZeroRequest { joints: 0b1101 }),
        6_500,
    );
    assert_eq!(b.stats().zero_refused, 2);
    host(&mut b, 3, &Message::JointCommand(c), 7_000);
    step(&mut b, &mut bench, 7_000);
    assert_eq!(bench.last(2), MotorCommand::SetZero);
    assert_eq!(bench.last(3), MotorCommand::SetZero);
    let f1 = bench.feedback().pop().unwrap();
    host(&mut b, 4, &Message::JointCommand(c), 8_000);
    step(&mut b, &mut bench, 8_000);
    let f2 = bench.feedback().pop().unwrap();
    let zeros: Vec<usize> = (0..6)
        .filter(|&j| bench.sent[j].contains(&MotorCommand::SetZero))
        .collect();
    assert_eq!(zeros, [2, 3]);
    assert_eq!(b.stats().zeroed, 2);
    // Reported once, and the position now counts from there.
    let zeroed = (0..6).filter(|&j| f1.joints[j].flags & joint_flags::ZEROED != 0);
    assert_eq!(zeroed.collect::<Vec<_>>(), [2, 3]);
    assert!(f2.joints.iter().all(|j| j.flags & joint_flags::ZEROED == 0));
    assert!(f2.joints[2].q_rad.abs() < 2e-4 && (f2.joints[0].q_rad - 1.5).abs() < 2e-4);
    assert_eq!(bench.raw.iter().filter(|f| f.data == SET_ZERO).count(), 2);
    // A joint in motor mode that is disabled and zeroed in one go leaves motor mode first.
    c.joints[5].mode = JointMode::Disabled;
    host(&mut b, 5, &Message::JointCommand(c), 9_000);
    host(
        &mut b,
        6,
        &Message::ZeroRequest(ZeroRequest { joints: 0b10_0000 }),
        9_000,
    );
    step(&mut b, &mut bench, 9_000);
    assert_eq!(bench.last(5), MotorCommand::ExitMotorMode);
    host(&mut b, 7, &Message::JointCommand(c), 9_200);
    step(&mut b, &mut bench, 9_200);
    assert_eq!(bench.last(5), MotorCommand::SetZero);
    assert_eq!(b.stats().zeroed, 3);
    // A pending zero is dropped when the joint is enabled before it went out.
    host(
        &mut b,
        8,
        &Message::ZeroRequest(ZeroRequest { joints: 0b1000 }),
        9_500,
    );
    host(&mut b, 9, &Message::JointCommand(pd(0.0)), 9_600);
    step(&mut b, &mut bench, 10_000);
    assert_eq!(b.stats().zeroed, 3);
}

#[test]
fn a_silent_motor_is_flagged_and_the_others_carry_on() {
    let (mut b, mut bench) = booted();
    step(&mut b, &mut bench, 5_000);
    bench.q = [0.4; 6];
    let mut t = 6_000;
    host(&mut b, 1, &Message::JointCommand(pd(0.1)), t);
    step(&mut b, &mut bench, t);
    bench.feedback();
    bench.mute[2] = true;
    bench.q = [-0.6; 6];
    for seq in 2..10u16 {
        t += 2_000;
        host(&mut b, seq, &Message::JointCommand(pd(0.1)), t);
        step(&mut b, &mut bench, t);
        // The cycle waits for joint 2 until the reply timeout.
        assert!(bench.feedback().is_empty());
        step(&mut b, &mut bench, t + 1_000);
        let f = bench
            .feedback()
            .pop()
            .expect("answered at the reply timeout");
        assert_eq!(f.command_seq, seq);
        assert!(!f.joints[2].answered());
        assert!((f.joints[2].q_rad - 0.4).abs() < 2e-4, "its last values");
        assert!(f.joints[1].answered() && (f.joints[1].q_rad + 0.6).abs() < 2e-4);
        let silent = f.joints[2].flags & joint_flags::SILENT != 0;
        // Last reply at 6 ms; silent from 16 ms on.
        assert_eq!(silent, t + 1_000 >= 16_000, "at {t}");
        assert_eq!(f.status & board_status::MOTOR_FAULT != 0, silent);
        assert!(
            f.joints
                .iter()
                .enumerate()
                .all(|(j, r)| j == 2 || r.flags & joint_flags::SILENT == 0)
        );
    }
    assert_eq!(b.led(t + 1_000), LedState::Fault);
    assert_eq!(b.stats().incomplete_cycles, 8);
    // It comes back.
    bench.mute[2] = false;
    t += 2_000;
    host(&mut b, 20, &Message::JointCommand(pd(0.1)), t);
    step(&mut b, &mut bench, t);
    let f = bench.feedback().pop().unwrap();
    assert!(f.joints[2].answered() && f.status & board_status::MOTOR_FAULT == 0);
}

#[test]
fn motor_errors_and_can_faults_reach_the_status() {
    let (mut b, mut bench) = booted();
    step(&mut b, &mut bench, 5_000);
    bench.error[5] = 0x0B;
    host(&mut b, 1, &Message::JointCommand(pd(0.0)), 6_000);
    step(&mut b, &mut bench, 6_000);
    let f = bench.feedback().pop().unwrap();
    assert_eq!(f.joints[5].motor_error, 0x0B);
    assert_eq!(f.status, board_status::MOTOR_FAULT);
    bench.error[5] = 0;
    // The controller refuses two frames: reported once, the cycle still ends.
    bench.refuse = 2;
    host(&mut b, 2, &Message::JointCommand(pd(0.0)), 8_000);
    step(&mut b, &mut bench, 8_000);
    step(&mut b, &mut bench, 9_000);
    let f = bench.feedback().pop().unwrap();
    assert_eq!(f.status, board_status::CAN_ERROR);
    assert_eq!(b.stats().can_tx_errors, 2);
    host(&mut b, 3, &Message::JointCommand(pd(0.0)), 10_000);
    step(&mut b, &mut bench, 10_000);
    assert_eq!(bench.feedback().pop().unwrap().status, 0);
    b.can_error();
    assert_eq!(b.led(10_000), LedState::Fault);
    host(&mut b, 4, &Message::JointCommand(pd(0.0)), 12_000);
    step(&mut b, &mut bench, 12_000);
    assert_eq!(
        bench.feedback().pop().unwrap().status,
        board_status::CAN_ERROR
    );
    // Nothing on CAN refused at all: the cycle ends at once with nothing to wait for.
    bench.refuse = 6;
    host(&mut b, 5, &Message::JointCommand(pd(0.0)), 14_000);
    b.poll(14_000, &mut bench);
    assert_eq!(bench.feedback().len(), 1);
}

#[test]
fn foreign_and_malformed_can_frames_are_counted_and_dropped() {
    let (mut b, mut bench) = booted();
    step(&mut b, &mut bench, 5_000);
    let reply = encode_feedback(
        &MitFeedback {
            motor_id: 2,
            q_rad: 3.0,
            ..MitFeedback::default()
        },
        &L,
    )
    .unwrap();
    let before = b.stats().can_replies;
    // Motor 2 exists on buses 0 and 1; on bus 2 nothing is wired.
    b.on_can_frame(&CanFrame::new(2, 0, reply), 6_000);
    let mut id9 = reply;
    id9[0] = 9;
    b.on_can_frame(&CanFrame::new(0, 0, id9), 6_000);
    let mut short = CanFrame::new(0, 0, reply);
    short.len = 5;
    b.on_can_frame(&short, 6_000);
    short.len = 0;
    b.on_can_frame(&short, 6_000);
    assert_eq!(b.stats().can_unknown, 4);
    assert_eq!(b.stats().can_replies, before);
    // A six-byte reply (no temperature, no error) is a reply.
    let mut six = CanFrame::new(1, 0, reply);
    six.len = 6;
    b.on_can_frame(&six, 6_000);
    assert_eq!(b.stats().can_replies, before + 1);
}

#[test]
fn info_requests_are_answered_and_corrupt_frames_reported() {
    let (mut b, mut bench) = booted();
    let mut out = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(1, &Message::JointCommand(pd(0.1)), &mut out).unwrap();
    let mut bad = out[..n].to_vec();
    bad[10] ^= 0x40;
    b.on_host_bytes(&bad, 5_000);
    host(&mut b, 0, &Message::InfoRequest, 5_000);
    b.poll(5_000, &mut bench);
    let Some(Message::BoardInfo(info)) = bench.got.first().map(|f| f.message) else {
        panic!("{:?}", bench.got)
    };
    assert_eq!(info.protocol_version, PROTOCOL_VERSION);
    assert_eq!(info.firmware_version, [0, 4, 0]);
    assert_eq!(info.command_timeout_ms, COMMAND_TIMEOUT_MS);
    assert_eq!(info.rx_crc_errors + info.rx_framing_errors, 1);
    assert_eq!(
        b.stats().commands,
        0,
        "the corrupt command was never applied"
    );
    assert!(b.timed_out());
    // The next feedback says something was dropped.
    host(&mut b, 2, &Message::JointCommand(pd(0.0)), 6_000);
    step(&mut b, &mut bench, 6_000);
    let f = bench.feedback().pop().unwrap();
    assert_eq!(f.status, board_status::RX_ERROR);
    // An invalid zero request is a dropped frame too.
    let mut body = [0u8; crate::protocol::MAX_BODY_LEN];
    let m = crate::protocol::encode_body(
        PROTOCOL_VERSION,
        3,
        &Message::ZeroRequest(ZeroRequest { joints: 1 }),
        &mut body,
    )
    .unwrap();
    body[5] = 1; // a reserved byte
    let crc = crate::crc::crc32c(&body[..m - 4]);
    body[m - 4..m].copy_from_slice(&crc.to_le_bytes());
    let n = crate::protocol::stuff(&body[..m], &mut out);
    b.on_host_bytes(&out[..n], 7_000);
    assert_eq!(b.rx_stats().invalid_values, 1);
    assert_eq!(b.stats().zero_requests, 0);
}

#[test]
fn configurations_are_validated() {
    assert!(Board::new(config(), 0).is_ok());
    let mut c = config();
    c.motors[4].bus = 0;
    c.motors[4].id = 2;
    assert_eq!(
        Board::new(c, 0).unwrap_err(),
        ConfigError::DuplicateMotor {
            a: 1,
            b: 4,
            bus: 0,
            id: 2
        }
    );
    let mut c = config();
    c.motors[0].id = 0;
    assert!(matches!(
        Board::new(c, 0),
        Err(ConfigError::BadId { joint: 0, .. })
    ));
    let mut c = config();
    c.motors[3].limits.t_max_nm = f32::NAN;
    assert!(matches!(
        Board::new(c, 0),
        Err(ConfigError::Limits {
            joint: 3,
            field: "t_max_nm"
        })
    ));
    let mut c = config();
    c.idle_cycle_us = 0;
    assert!(Board::new(c, 0).is_err());
}

#[test]
fn polled_only_at_its_deadlines_it_keeps_its_timing() {
    let (mut b, mut bench) = booted();
    host(&mut b, 1, &Message::JointCommand(pd(0.1)), 5_000);
    let mut now = 5_000;
    let mut timed_out_at = None;
    for _ in 0..200 {
        step(&mut b, &mut bench, now);
        if b.timed_out() && timed_out_at.is_none() && b.stats().commands > 0 {
            timed_out_at = Some(now);
        }
        let next = b.next_deadline_us();
        assert!(next > now, "deadline {next} not after {now}");
        now = next;
        if now > 400_000 {
            break;
        }
    }
    assert_eq!(timed_out_at, Some(25_001));
    let fb = bench.feedback();
    // The answer, then heartbeats every 100 ms.
    let times: Vec<u64> = fb.iter().map(|f| f.board_time_us).collect();
    assert_eq!(times, [0, 100_000, 200_000, 300_000]);
}

/// Something that can happen to a board.
#[derive(Debug, Clone)]
enum Event {
    Command(JointCommandFrame),
    Zero(u8),
    Info,
    Noise(Vec<u8>),
    Can(u8, Vec<u8>),
    Mute(usize, bool),
    Wait(u32),
}

fn arb_value() -> impl Strategy<Value = f32> {
    prop_oneof![
        8 => -200.0f32..200.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(-1.0e30f32),
    ]
}

fn arb_command() -> impl Strategy<Value = JointCommandFrame> {
    proptest::array::uniform6(
        (
            arb_value(),
            arb_value(),
            arb_value(),
            arb_value(),
            arb_value(),
            0u8..3,
        )
            .prop_map(|(q, dq, kp, kd, t, mode)| JointCommand {
                q_des_rad: q,
                dq_des_rad_s: dq,
                kp_nm_per_rad: kp.abs(),
                kd_nm_s_per_rad: kd.abs(),
                tau_ff_nm: t,
                mode: JointMode::from_u8(mode).unwrap(),
            }),
    )
    .prop_map(|joints| JointCommandFrame { joints })
}

fn arb_event() -> impl Strategy<Value = Event> {
    prop_oneof![
        6 => arb_command().prop_map(Event::Command),
        1 => any::<u8>().prop_map(Event::Zero),
        1 => Just(Event::Info),
        1 => proptest::collection::vec(any::<u8>(), 0..200).prop_map(Event::Noise),
        1 => (0u8..3, proptest::collection::vec(any::<u8>(), 0..9)).prop_map(|(b, d)| Event::Can(b, d)),
        1 => (0usize..6, any::<bool>()).prop_map(|(j, m)| Event::Mute(j, m)),
        6 => (0u32..30_000).prop_map(Event::Wait),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    /// Whatever the host and the buses do: no panic; every CAN frame decodes; a joint the
    /// host holds Disabled gets no torque; after more than 20 ms without a valid command
    /// every MIT frame is pure damping; every feedback frame decodes with only defined bits.
    #[test]
    fn invariants_hold_for_any_input(events in proptest::collection::vec(arb_event(), 1..80)) {
        let (mut b, mut bench) = booted();
        let mut now = 5_000u64;
        let mut seq = 0u16;
        let mut last_valid: Option<u64> = None;
        let mut held: Option<JointCommandFrame> = None;
        for e in events {
            match e {
                Event::Command(c) => {
                    let mut out = [0u8; MAX_FRAME_LEN];
                    if let Ok(n) = encode_frame(seq, &Message::JointCommand(c), &mut out) {
                        b.on_host_bytes(&out[..n], now);
                        last_valid = Some(now);
                        held = Some(c);
                        seq = seq.wrapping_add(1);
                    }
                }
                Event::Zero(mask) => {
                    let mut out = [0u8; MAX_FRAME_LEN];
                    if let Ok(n) = encode_frame(seq, &Message::ZeroRequest(ZeroRequest { joints: mask }), &mut out) {
                        b.on_host_bytes(&out[..n], now);
                        seq = seq.wrapping_add(1);
                    }
                }
                Event::Info => host(&mut b, 0, &Message::InfoRequest, now),
                Event::Noise(bytes) => {
                    // Ended by a delimiter, so it cannot swallow the next frame (it may still
                    // complete one: noise is noise).
                    b.on_host_bytes(&bytes, now);
                    b.on_host_bytes(&[0], now);
                }
                Event::Can(bus, data) => {
                    let mut f = CanFrame { bus, id: 0, len: data.len() as u8, data: [0; 8] };
                    f.data[..data.len()].copy_from_slice(&data);
                    b.on_can_frame(&f, now);
                }
                Event::Mute(j, m) => bench.mute[j] = m,
                Event::Wait(us) => now += u64::from(us),
            }
            let before = bench.raw.len();
            step(&mut b, &mut bench, now);
            let timed_out = last_valid.is_none_or(|t| now - t > 20_000);
            prop_assert_eq!(b.timed_out(), timed_out);
            for f in &bench.raw[before..] {
                let j = Bench::joint_of(f);
                let cmd = decode_command(f.payload(), &L).unwrap();
                let disabled = !timed_out
                    && held.is_some_and(|h| h.joints[j].mode == JointMode::Disabled);
                if disabled {
                    prop_assert!(f.data == EXIT_MOTOR_MODE || f.data == SET_ZERO, "{:?}", cmd);
                }
                if let MotorCommand::Mit(m) = cmd {
                    prop_assert!(!disabled);
                    if timed_out {
                        prop_assert_eq!(m.kp_nm_per_rad, 0.0);
                        prop_assert!((m.kd_nm_s_per_rad - TIMEOUT_DAMPING_KD).abs() < 2e-3);
                    }
                }
            }
            for f in core::mem::take(&mut bench.got) {
                if let Message::JointFeedback(fb) = f.message {
                    prop_assert_eq!(fb.status & !board_status::ALL, 0);
                    prop_assert!(fb.joints.iter().all(|j| j.flags & !joint_flags::ALL == 0));
                    prop_assert_eq!(fb.status & board_status::COMMAND_TIMEOUT != 0, timed_out);
                }
            }
        }
    }
}
