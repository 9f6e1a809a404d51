//! One conformance suite per driver trait, generic over the implementation: the same checks
//! run against the scripted fakes, against the real drivers talking to a test-played device
//! over a real pseudo-terminal (`tests/conformance.rs`), and against any other backend a
//! crate wires up (the simulator's ptys, a real CAN bus).
//!
//! A backend is a *rig*: it turns a device-side script into a driver under test, lets the
//! device go on past a [`ImuDeviceStep::Pause`] when the suite says so, and checks at the end
//! that the device saw what it expected. The suites panic on the first violation, like any
//! test.

use crate::can_mit::{MitCommand, MitFeedback, MotorBus, MotorCommand, MotorLimits};
use crate::error::{DeviceError, ErrorKind};
use crate::hipnuc::Hi91;
use crate::imu::Imu;
use crate::joint_bus::JointBus;
use crate::joystick::{Joystick, JoystickMapping, JoystickState, JsEvent, JsEventKind};
use crate::lower_board::{
    JointCommand, JointCommandFrame, JointFeedback, JointFeedbackFrame, JointMode, board_status,
    joint_flags,
};
use crate::monotonic_ns;

/// What the IMU device does, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum ImuDeviceStep {
    /// Send this packet in a valid frame.
    Frame(Hi91),
    /// Send this packet in a frame with a flipped payload bit.
    CorruptFrame(Hi91),
    /// Send these bytes (the suite never puts a sync byte in them).
    Garbage(Vec<u8>),
    /// Send nothing until the suite calls [`ImuRig::resume`].
    Pause,
    /// Wait for [`ImuRig::resume`], then hang up.
    Hangup,
}

/// A backend for [`imu_suite`].
pub trait ImuRig {
    /// The driver under test.
    type Imu: Imu;
    /// A driver whose device plays `script`.
    fn start(&mut self, script: Vec<ImuDeviceStep>) -> Self::Imu;
    /// Let the device go on past a `Pause` or `Hangup`.
    fn resume(&mut self);
    /// End the scenario: the device must have played its whole script.
    fn finish(&mut self, imu: Self::Imu);
}

/// A packet with every field distinct, so a swapped or shifted field shows.
pub fn test_packet(i: u32) -> Hi91 {
    let f = i as f32;
    Hi91 {
        main_status: 0x0100 | i as u16,
        temperature_c: 20 + (i % 30) as i8,
        pressure_pa: 100_000.0 + f,
        system_time_ms: 10_000 + 2 * i,
        acc_g: [0.01 * f, -0.02 * f, 1.0 + 0.001 * f],
        gyr_dps: [1.5 + f, -2.5, 30.0 - f],
        mag_ut: [21.0, -32.0, 43.0 + f],
        roll_deg: 1.0 + f,
        pitch_deg: -2.0,
        yaw_deg: 170.0 + f,
        quat_wxyz: [0.5, 0.5, -0.5, 0.5],
    }
}

fn expect_kind<T: std::fmt::Debug, E: DeviceError>(r: Result<T, E>, kind: ErrorKind, what: &str) {
    match r {
        Err(e) => assert_eq!(e.kind(), kind, "{what}: wrong error {e}"),
        Ok(v) => panic!("{what}: expected a {kind:?} error, got {v:?}"),
    }
}

/// Every [`Imu`] must: deliver samples in order converted to SI units, stamp each with its
/// host arrival time (never later than the call's end, never going back; frames that one
/// read completed together may be back-dated by the device clock, by under a second, see
/// [`crate::imu::ImuReading::host_time_ns`]), skip and count corrupt frames and garbage, time out when
/// the device is silent and recover when it speaks again, and report a hang-up as a sticky
/// disconnection.
pub fn imu_suite<R: ImuRig>(rig: &mut R) {
    // 1. In order, converted, stamped.
    let packets: Vec<Hi91> = (0..10).map(test_packet).collect();
    let mut imu = rig.start(packets.iter().copied().map(ImuDeviceStep::Frame).collect());
    let mut last_host = 0;
    for p in &packets {
        let before = monotonic_ns();
        let r = imu.read_sample().expect("a sample");
        let after = monotonic_ns();
        assert_eq!(r.sample, p.to_sample(), "sample {}", p.system_time_ms);
        assert!(r.host_time_ns >= last_host, "host time went back");
        assert!(r.host_time_ns <= after, "host time from the future");
        // A sample buffered by an earlier read carries that read's time, or earlier by the
        // device clock: never by a second or more.
        assert!(r.host_time_ns + 1_000_000_000 >= before, "stale host time");
        last_host = r.host_time_ns;
    }
    assert_eq!(imu.link_stats().frames, 10);
    assert_eq!(imu.link_stats().crc_errors, 0);
    rig.finish(imu);

    // 2. Corrupt frames and garbage are skipped and counted; silence is a timeout.
    let garbage: Vec<u8> = (0..37u8)
        .map(|b| b.wrapping_mul(7) | 0x01)
        .filter(|b| *b != 0x5A)
        .collect();
    let mut imu = rig.start(vec![
        ImuDeviceStep::Frame(test_packet(0)),
        ImuDeviceStep::CorruptFrame(test_packet(1)),
        ImuDeviceStep::Garbage(garbage.clone()),
        ImuDeviceStep::Frame(test_packet(2)),
        ImuDeviceStep::Garbage(garbage.clone()),
        ImuDeviceStep::Pause,
        ImuDeviceStep::Frame(test_packet(3)),
    ]);
    assert_eq!(
        imu.read_sample().expect("sample 0").sample,
        test_packet(0).to_sample()
    );
    assert_eq!(
        imu.read_sample().expect("sample 2").sample,
        test_packet(2).to_sample()
    );
    expect_kind(
        imu.read_sample(),
        ErrorKind::Timeout,
        "garbage then silence",
    );
    rig.resume();
    assert_eq!(
        imu.read_sample().expect("sample 3 after silence").sample,
        test_packet(3).to_sample()
    );
    let s = imu.link_stats();
    assert_eq!(s.frames, 3);
    assert!(s.crc_errors >= 1, "corrupt frame not counted: {s:?}");
    assert!(
        s.discarded_bytes >= 2 * garbage.len() as u64,
        "garbage not counted: {s:?}"
    );
    rig.finish(imu);

    // 3. Hang-up.
    let mut imu = rig.start(vec![
        ImuDeviceStep::Frame(test_packet(5)),
        ImuDeviceStep::Hangup,
    ]);
    assert_eq!(
        imu.read_sample().expect("sample before hang-up").sample,
        test_packet(5).to_sample()
    );
    rig.resume();
    expect_kind(imu.read_sample(), ErrorKind::Disconnected, "after hang-up");
    expect_kind(
        imu.read_sample(),
        ErrorKind::Disconnected,
        "still after hang-up",
    );
    rig.finish(imu);
}

/// What the lower board does, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum BoardStep {
    /// Wait for the next frame from the host; it must be exactly this command.
    ExpectCommand(JointCommandFrame),
    /// Send this feedback, its `command_seq` set to the last command's sequence number.
    Feedback(JointFeedbackFrame),
    /// Send this feedback with a damaged byte.
    CorruptFeedback(JointFeedbackFrame),
    /// Send nothing until the suite calls [`JointBusRig::resume`].
    Pause,
    /// Wait for [`JointBusRig::resume`], then hang up.
    Hangup,
}

/// A backend for [`joint_bus_suite`].
pub trait JointBusRig {
    /// The driver under test.
    type Bus: JointBus;
    /// A driver whose board plays `script`.
    fn start(&mut self, script: Vec<BoardStep>) -> Self::Bus;
    /// Let the board go on past a `Pause` or `Hangup`.
    fn resume(&mut self);
    /// End the scenario: the board must have played its script and received nothing else.
    fn finish(&mut self, bus: Self::Bus);
}

/// A command with every field distinct.
pub fn test_command(k: u32) -> JointCommandFrame {
    let mut c = JointCommandFrame::default();
    for (i, j) in c.joints.iter_mut().enumerate() {
        let f = i as f32 + 0.1 * k as f32;
        *j = JointCommand {
            q_des_rad: 0.1 * f,
            dq_des_rad_s: -0.2 * f,
            kp_nm_per_rad: 30.0 + f,
            kd_nm_s_per_rad: 1.5 + 0.01 * f,
            tau_ff_nm: f - 3.0,
            mode: [JointMode::Enabled, JointMode::Damping, JointMode::Disabled][i % 3],
        };
    }
    c
}

/// A feedback with every field distinct.
pub fn test_feedback(k: u32) -> JointFeedbackFrame {
    let mut f = JointFeedbackFrame {
        board_time_us: 1_000_000 + 2_000 * u64::from(k),
        command_seq: 0,
        status: if k.is_multiple_of(2) {
            0
        } else {
            board_status::CAN_ERROR
        },
        joints: [JointFeedback::default(); 6],
    };
    for (i, j) in f.joints.iter_mut().enumerate() {
        let x = i as f32 + 0.01 * k as f32;
        *j = JointFeedback {
            q_rad: 0.3 * x,
            dq_rad_s: -x,
            tau_nm: 2.0 * x - 1.0,
            temperature_c: 30 + i as i8,
            motor_error: (k as u8).wrapping_add(i as u8) % 3,
            flags: if i == 5 { 0 } else { joint_flags::ANSWERED },
            mode: JointMode::Enabled,
        };
    }
    f
}

/// Every [`JointBus`] must: send commands with consecutive sequence numbers and return the
/// board's feedback with that number echoed, never let a non-finite or negative-gain command
/// reach the board (nor use up a sequence number), skip and count corrupt feedback, time out
/// on a silent board and recover, and report a hang-up as a sticky disconnection.
pub fn joint_bus_suite<R: JointBusRig>(rig: &mut R) {
    joint_bus_control_loop(rig);
    joint_bus_invalid_commands(rig);
    joint_bus_corrupt_and_silent(rig);
    joint_bus_hangup(rig);
}

/// The control loop: ten commands with consecutive sequence numbers, each answered by its
/// feedback with the number echoed and a host time within the call.
fn joint_bus_control_loop<R: JointBusRig>(rig: &mut R) {
    let mut script = Vec::new();
    for k in 0..10 {
        script.push(BoardStep::ExpectCommand(test_command(k)));
        script.push(BoardStep::Feedback(test_feedback(k)));
    }
    let mut bus = rig.start(script);
    let mut first_seq = None;
    for k in 0..10u32 {
        let seq = bus.send_command(&test_command(k)).expect("send");
        let first = *first_seq.get_or_insert(seq);
        assert_eq!(
            seq,
            first.wrapping_add(k as u16),
            "sequence numbers must be consecutive"
        );
        let before = monotonic_ns();
        let r = bus.receive_feedback().expect("feedback");
        let after = monotonic_ns();
        let mut expected = test_feedback(k);
        expected.command_seq = seq;
        assert_eq!(r.feedback, expected, "feedback {k}");
        assert!(
            r.host_time_ns <= after && r.host_time_ns + 1_000_000_000 >= before,
            "host time off"
        );
    }
    let s = bus.link_stats();
    assert_eq!(
        (s.frames, s.crc_errors, s.framing_errors, s.lost),
        (10, 0, 0, 0),
        "{s:?}"
    );
    rig.finish(bus);
}

/// Invalid commands (NaN, infinity, negative gain) never leave the host nor use up a
/// sequence number.
fn joint_bus_invalid_commands<R: JointBusRig>(rig: &mut R) {
    let mut bus = rig.start(vec![
        BoardStep::ExpectCommand(test_command(1)),
        BoardStep::Feedback(test_feedback(1)),
    ]);
    let mut nan = test_command(1);
    nan.joints[2].tau_ff_nm = f32::NAN;
    expect_kind(
        bus.send_command(&nan),
        ErrorKind::InvalidCommand,
        "NaN torque",
    );
    let mut inf = test_command(1);
    inf.joints[0].q_des_rad = f32::INFINITY;
    expect_kind(
        bus.send_command(&inf),
        ErrorKind::InvalidCommand,
        "infinite position",
    );
    let mut neg = test_command(1);
    neg.joints[4].kp_nm_per_rad = -1.0;
    expect_kind(
        bus.send_command(&neg),
        ErrorKind::InvalidCommand,
        "negative kp",
    );
    let seq = bus
        .send_command(&test_command(1))
        .expect("valid command after refusals");
    assert_eq!(
        bus.receive_feedback()
            .expect("feedback")
            .feedback
            .command_seq,
        seq
    );
    rig.finish(bus);
}

/// Corrupt feedback is dropped and counted; silence is a timeout, and the bus recovers.
fn joint_bus_corrupt_and_silent<R: JointBusRig>(rig: &mut R) {
    let mut bus = rig.start(vec![
        BoardStep::ExpectCommand(test_command(2)),
        BoardStep::CorruptFeedback(test_feedback(2)),
        BoardStep::Feedback(test_feedback(3)),
        BoardStep::ExpectCommand(test_command(4)),
        BoardStep::Pause,
        BoardStep::Feedback(test_feedback(4)),
    ]);
    let seq = bus.send_command(&test_command(2)).expect("send");
    let r = bus
        .receive_feedback()
        .expect("the good frame after the corrupt one");
    let mut expected = test_feedback(3);
    expected.command_seq = seq;
    assert_eq!(r.feedback, expected);
    let s = bus.link_stats();
    assert!(
        s.crc_errors + s.framing_errors >= 1,
        "corrupt frame not counted: {s:?}"
    );
    let seq = bus.send_command(&test_command(4)).expect("send");
    expect_kind(bus.receive_feedback(), ErrorKind::Timeout, "silent board");
    rig.resume();
    assert_eq!(
        bus.receive_feedback()
            .expect("feedback after silence")
            .feedback
            .command_seq,
        seq
    );
    rig.finish(bus);
}

/// Hang-up: a sticky disconnection for both receiving and sending.
fn joint_bus_hangup<R: JointBusRig>(rig: &mut R) {
    let mut bus = rig.start(vec![
        BoardStep::Feedback(test_feedback(9)),
        BoardStep::Hangup,
    ]);
    bus.receive_feedback().expect("feedback before hang-up");
    rig.resume();
    expect_kind(
        bus.receive_feedback(),
        ErrorKind::Disconnected,
        "receive after hang-up",
    );
    expect_kind(
        bus.send_command(&test_command(0)),
        ErrorKind::Disconnected,
        "send after hang-up",
    );
    rig.finish(bus);
}

/// What the joystick does, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum PadStep {
    /// Send this event.
    Event(JsEvent),
    /// Send this event in two writes.
    SplitEvent(JsEvent),
    /// Send an event with an unknown type byte.
    BadEvent,
    /// Send nothing until [`JoystickRig::resume`].
    Pause,
    /// Wait for [`JoystickRig::resume`], then hang up.
    Hangup,
}

/// A backend for [`joystick_suite`].
pub trait JoystickRig {
    /// The driver under test.
    type Pad: Joystick;
    /// A driver whose pad plays `script`.
    fn start(&mut self, script: Vec<PadStep>) -> Self::Pad;
    /// Let the pad go on past a `Pause` or `Hangup`.
    fn resume(&mut self);
    /// End the scenario.
    fn finish(&mut self, pad: Self::Pad);
}

fn ev(time_ms: u32, kind: JsEventKind, number: u8, value: i16, init: bool) -> JsEvent {
    JsEvent {
        time_ms,
        value,
        kind,
        init,
        number,
    }
}

/// Every [`Joystick`] must: deliver events in order whatever the write boundaries, skip and
/// count events of unknown type, time out when the pad is quiet and recover, report a hang-up
/// as a sticky disconnection; and its events must drive a [`JoystickState`] to the command the
/// operator meant.
pub fn joystick_suite<R: JoystickRig>(rig: &mut R) {
    let m = JoystickMapping::default();
    let events = [
        ev(1, JsEventKind::Button, m.buttons.enable, 0, true),
        ev(1, JsEventKind::Axis, m.vx.axis, 0, true),
        ev(20, JsEventKind::Button, m.buttons.enable, 1, false),
        ev(25, JsEventKind::Axis, m.vx.axis, -32767, false),
        ev(30, JsEventKind::Axis, m.yaw_rate.axis, 16384, false),
    ];
    let mut pad = rig.start(vec![
        PadStep::Event(events[0]),
        PadStep::Event(events[1]),
        PadStep::SplitEvent(events[2]),
        PadStep::BadEvent,
        PadStep::Event(events[3]),
        PadStep::SplitEvent(events[4]),
        PadStep::Pause,
        PadStep::Event(ev(40, JsEventKind::Button, m.buttons.estop, 1, false)),
        PadStep::Hangup,
    ]);
    let mut state = JoystickState::new(m);
    for e in &events {
        let got = pad.read_event().expect("event");
        assert_eq!(got, *e);
        state.apply(&got);
    }
    let c = state.command();
    assert!(c.enabled && !c.estop);
    assert_eq!(c.vx_mps, m.vx.scale, "full forward stick");
    assert!(c.yaw_rate_radps < 0.0, "inverted yaw axis");
    assert_eq!(c.last_event_ms, 30);
    let s = pad.link_stats();
    assert_eq!((s.frames, s.rejected), (5, 1), "{s:?}");
    expect_kind(pad.read_event(), ErrorKind::Timeout, "quiet pad");
    rig.resume();
    state.apply(&pad.read_event().expect("e-stop after the pause"));
    assert!(state.command().estop && !state.command().enabled);
    assert_eq!(state.command().vx_mps, 0.0);
    rig.resume();
    expect_kind(pad.read_event(), ErrorKind::Disconnected, "after hang-up");
    expect_kind(
        pad.read_event(),
        ErrorKind::Disconnected,
        "still after hang-up",
    );
    rig.finish(pad);
}

/// What the motors on the bus do, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum MotorStep {
    /// The next frame on the bus must be this command to this motor (within quantisation).
    ExpectSend(u8, MotorCommand),
    /// A motor replies.
    Reply(MitFeedback),
    /// A frame that is no reply of a known motor.
    Stray,
    /// Nothing until [`MotorBusRig::resume`].
    Pause,
}

/// A backend for [`motor_bus_suite`]. The motors are ids 1 and 2 with
/// [`MotorLimits::EC_A8112`].
pub trait MotorBusRig {
    /// The bus under test.
    type Bus: MotorBus;
    /// A bus whose motors play `script`.
    fn start(&mut self, script: Vec<MotorStep>) -> Self::Bus;
    /// Let the motors go on past a `Pause`.
    fn resume(&mut self);
    /// End the scenario.
    fn finish(&mut self, bus: Self::Bus);
}

/// Every [`MotorBus`] must: put mode changes and MIT commands on the bus for the addressed
/// motor, refuse non-finite commands and unknown motors without sending, return replies
/// within quantisation, skip and count stray frames, and time out on a silent bus.
pub fn motor_bus_suite<R: MotorBusRig>(rig: &mut R) {
    let l = MotorLimits::EC_A8112;
    let cmd = MotorCommand::Mit(MitCommand {
        q_des_rad: 0.75,
        dq_des_rad_s: -1.25,
        kp_nm_per_rad: 30.0,
        kd_nm_s_per_rad: 1.5,
        tau_ff_nm: 4.0,
    });
    let reply = MitFeedback {
        motor_id: 2,
        q_rad: 0.7,
        dq_rad_s: -1.2,
        tau_nm: 3.9,
        temperature_c: 41,
        error: 0,
    };
    let mut bus = rig.start(vec![
        MotorStep::ExpectSend(1, MotorCommand::EnterMotorMode),
        MotorStep::ExpectSend(2, cmd),
        MotorStep::Stray,
        MotorStep::Reply(reply),
        MotorStep::Pause,
        MotorStep::Reply(reply),
    ]);
    bus.send(1, &MotorCommand::EnterMotorMode)
        .expect("enter motor mode");
    let bad = MotorCommand::Mit(MitCommand {
        kd_nm_s_per_rad: f32::NAN,
        ..MitCommand::default()
    });
    expect_kind(bus.send(2, &bad), ErrorKind::InvalidCommand, "NaN kd");
    expect_kind(
        bus.send(99, &MotorCommand::SetZero),
        ErrorKind::InvalidCommand,
        "unknown motor",
    );
    bus.send(2, &cmd).expect("MIT command");
    let got = bus.receive_feedback().expect("reply");
    let r = l.resolution();
    assert_eq!((got.motor_id, got.temperature_c, got.error), (2, 41, 0));
    assert!((got.q_rad - reply.q_rad).abs() <= r[0]);
    assert!((got.dq_rad_s - reply.dq_rad_s).abs() <= r[1]);
    assert!((got.tau_nm - reply.tau_nm).abs() <= r[4]);
    assert!(bus.link_stats().unknown >= 1, "stray frame not counted");
    expect_kind(bus.receive_feedback(), ErrorKind::Timeout, "silent bus");
    rig.resume();
    bus.receive_feedback().expect("reply after silence");
    rig.finish(bus);
}

// ------------------------------------------------------------------------------ live devices

/// What any live IMU must deliver, whatever it measures: the properties the scripted suites
/// cannot check because a live device (the simulator, the real HI14M0) cannot follow a
/// script. Reads `n` samples: every value finite, a unit quaternion, specific force of about
/// one g at rest, device time strictly increasing by about `period_ms`, host arrival times
/// increasing, no CRC or framing errors on a clean link. Returns the samples read.
pub fn imu_live_suite<I: Imu>(
    imu: &mut I,
    n: usize,
    period_ms: u32,
) -> Vec<crate::imu::ImuReading> {
    let mut got = Vec::with_capacity(n);
    for k in 0..n {
        let r = imu
            .read_sample()
            .unwrap_or_else(|e| panic!("sample {k}: {e}"));
        let s = &r.sample;
        let finite = s
            .accel_mps2
            .iter()
            .chain(&s.gyro_radps)
            .chain(&s.quat_wxyz)
            .all(|v| v.is_finite());
        assert!(finite, "sample {k} not finite: {s:?}");
        let norm = s.quat_wxyz.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-3, "sample {k}: |q| = {norm}");
        let g = s.accel_mps2.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((g - 9.81).abs() < 1.5, "sample {k}: |a| = {g} m/s² at rest");
        got.push(r);
    }
    for w in got.windows(2) {
        let dt = w[1]
            .sample
            .device_time_ms
            .wrapping_sub(w[0].sample.device_time_ms);
        assert!(
            dt >= 1 && dt <= 4 * period_ms.max(1),
            "device time step {dt} ms (period {period_ms} ms)"
        );
        assert!(
            w[1].host_time_ns >= w[0].host_time_ns,
            "host time went back"
        );
    }
    let s = imu.link_stats();
    assert_eq!((s.crc_errors, s.framing_errors), (0, 0), "{s:?}");
    assert!(s.frames >= n as u64, "{s:?}");
    got
}

/// What any live lower board must do: answer each command with feedback that echoes its
/// sequence number, with finite values and an increasing board clock; refuse (host-side)
/// commands with a NaN, an infinity or a negative gain without using up a sequence number.
/// Commands damping only (kp 0), so it is safe on a real robot hung on its gantry.
pub fn joint_bus_live_suite<B: JointBus>(bus: &mut B, rounds: usize) {
    let damping = JointCommandFrame {
        joints: [JointCommand {
            kd_nm_s_per_rad: 1.0,
            mode: JointMode::Damping,
            ..Default::default()
        }; crate::lower_board::JOINT_COUNT],
    };
    let mut last_seq = None;
    let mut last_board_us = None;
    for k in 0..rounds {
        if k == rounds / 2 {
            let mut nan = damping;
            nan.joints[1].kd_nm_s_per_rad = f32::NAN;
            expect_kind(bus.send_command(&nan), ErrorKind::InvalidCommand, "NaN kd");
            let mut neg = damping;
            neg.joints[3].kp_nm_per_rad = -2.0;
            expect_kind(
                bus.send_command(&neg),
                ErrorKind::InvalidCommand,
                "negative kp",
            );
        }
        let seq = bus.send_command(&damping).expect("send");
        if let Some(prev) = last_seq {
            assert_eq!(
                seq,
                u16::wrapping_add(prev, 1),
                "sequence numbers must be consecutive"
            );
        }
        last_seq = Some(seq);
        // The board may still send feedback for the previous command; wait for ours.
        let r = loop {
            let r = bus.receive_feedback().expect("feedback");
            if r.feedback.command_seq == seq {
                break r;
            }
        };
        for (j, f) in r.feedback.joints.iter().enumerate() {
            assert!(
                f.q_rad.is_finite() && f.dq_rad_s.is_finite() && f.tau_nm.is_finite(),
                "joint {j} not finite: {f:?}"
            );
        }
        if let Some(prev) = last_board_us {
            assert!(r.feedback.board_time_us > prev, "board clock went back");
        }
        last_board_us = Some(r.feedback.board_time_us);
    }
    let s = bus.link_stats();
    assert_eq!((s.crc_errors, s.framing_errors), (0, 0), "{s:?}");
}
