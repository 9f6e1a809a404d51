//! Each driver trait's conformance suite, run against the scripted fake and against the real
//! driver talking over a real pseudo-terminal to a device played by the test with the crate's
//! encoders. The MotorBus suite runs against the fake, and against socketcan where the kernel
//! has CAN and a `vcan0` exists (skipped with a message otherwise).

use std::io::Write;
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::Duration;

use devices::can_mit::{
    self, MotorBusStep, MotorLimits, MotorTable, ScriptedMotorBus, SocketCanBus,
};
use devices::conformance::{self, BoardStep, ImuDeviceStep, MotorStep, PadStep};
use devices::hipnuc::{HI91_FRAME_LEN, encode_hi91_frame};
use devices::imu::{HipnucImu, ImuStep, ScriptedImu};
use devices::joint_bus::{BoardEndpoint, JointBusStep, LowerBoardHost, ScriptedJointBus};
use devices::joystick::{JS_EVENT_LEN, JoystickStep, LinuxJoystick, PolledFile, ScriptedJoystick};
use devices::lower_board::{self, MAX_FRAME_LEN, Message};
use devices::serial::{TTYPort, pty_pair};

/// How long a test-played device waits for the driver before declaring the test hung.
const WATCHDOG: Duration = Duration::from_secs(10);

/// The device side of a pty rig: a thread playing a script on the pty master.
struct Device {
    resume: mpsc::Sender<()>,
    thread: Option<JoinHandle<()>>,
}

impl Device {
    fn spawn(
        play: impl FnOnce(TTYPort, mpsc::Receiver<()>) + Send + 'static,
        master: TTYPort,
    ) -> Self {
        let (resume, rx) = mpsc::channel();
        let thread = std::thread::spawn(move || play(master, rx));
        Self {
            resume,
            thread: Some(thread),
        }
    }

    fn resume(&self) {
        // The thread may already have ended on a failed assertion; join reports that.
        let _ = self.resume.send(());
    }

    fn finish(mut self) {
        let _ = self.resume.send(());
        if let Some(t) = self.thread.take()
            && let Err(panic) = t.join()
        {
            std::panic::resume_unwind(panic);
        }
    }
}

fn wait(rx: &mpsc::Receiver<()>) {
    rx.recv_timeout(WATCHDOG)
        .expect("watchdog: the suite never resumed the device");
}

// ---------------------------------------------------------------------------------------- IMU

struct ScriptedImuRig;

impl conformance::ImuRig for ScriptedImuRig {
    type Imu = ScriptedImu;
    fn start(&mut self, script: Vec<ImuDeviceStep>) -> ScriptedImu {
        ScriptedImu::new(script.into_iter().map(|s| match s {
            ImuDeviceStep::Frame(p) => ImuStep::Sample(p.to_sample()),
            ImuDeviceStep::CorruptFrame(_) => ImuStep::CorruptFrame,
            ImuDeviceStep::Garbage(g) => ImuStep::Garbage(g.len() as u64),
            ImuDeviceStep::Pause => ImuStep::Timeout,
            ImuDeviceStep::Hangup => ImuStep::Disconnect,
        }))
    }
    fn resume(&mut self) {}
    fn finish(&mut self, mut imu: ScriptedImu) {
        imu.done();
    }
}

#[derive(Default)]
struct PtyImuRig {
    device: Option<Device>,
}

impl conformance::ImuRig for PtyImuRig {
    type Imu = HipnucImu<TTYPort>;
    fn start(&mut self, script: Vec<ImuDeviceStep>) -> Self::Imu {
        let (master, path, slave) = pty_pair().unwrap();
        // Opened by path, exactly like /dev/ttyUSB0.
        let imu = HipnucImu::open(&path, Duration::from_millis(60)).unwrap();
        drop(slave);
        let play = move |mut master: TTYPort, rx: mpsc::Receiver<()>| {
            for step in script {
                match step {
                    ImuDeviceStep::Frame(p) => master.write_all(&encode_hi91_frame(&p)).unwrap(),
                    ImuDeviceStep::CorruptFrame(p) => {
                        let mut f = encode_hi91_frame(&p);
                        f[HI91_FRAME_LEN / 2] ^= 0x10;
                        master.write_all(&f).unwrap();
                    }
                    ImuDeviceStep::Garbage(g) => master.write_all(&g).unwrap(),
                    ImuDeviceStep::Pause => wait(&rx),
                    ImuDeviceStep::Hangup => {
                        wait(&rx);
                        drop(master);
                        return;
                    }
                }
            }
            // Keep the line open until the scenario ends.
            wait(&rx);
        };
        self.device = Some(Device::spawn(play, master));
        imu
    }
    fn resume(&mut self) {
        self.device.as_ref().unwrap().resume();
    }
    fn finish(&mut self, imu: Self::Imu) {
        drop(imu);
        self.device.take().unwrap().finish();
    }
}

#[test]
fn imu_suite_scripted_fake() {
    conformance::imu_suite(&mut ScriptedImuRig);
}

#[test]
fn imu_suite_hipnuc_driver_over_a_pty() {
    conformance::imu_suite(&mut PtyImuRig::default());
}

// ------------------------------------------------------------------------------- lower board

struct ScriptedJointBusRig;

impl conformance::JointBusRig for ScriptedJointBusRig {
    type Bus = ScriptedJointBus;
    fn start(&mut self, script: Vec<BoardStep>) -> ScriptedJointBus {
        ScriptedJointBus::new(script.into_iter().map(|s| match s {
            BoardStep::ExpectCommand(c) => JointBusStep::ExpectCommand(c),
            BoardStep::Feedback(f) => JointBusStep::Feedback(f),
            BoardStep::CorruptFeedback(_) => JointBusStep::CorruptFrame,
            BoardStep::Pause => JointBusStep::Timeout,
            BoardStep::Hangup => JointBusStep::Disconnect,
        }))
    }
    fn resume(&mut self) {}
    fn finish(&mut self, mut bus: ScriptedJointBus) {
        bus.done();
    }
}

/// The lower-board driver over a pty, on the port `open` makes of the pty's path.
struct PtyJointBusRig<B> {
    open: fn(&str) -> B,
    device: Option<Device>,
}

impl PtyJointBusRig<LowerBoardHost<TTYPort>> {
    /// The driver's own `open` (a port with a read timeout).
    fn plain() -> Self {
        PtyJointBusRig {
            open: |path| LowerBoardHost::open(path, Duration::from_millis(60)).unwrap(),
            device: None,
        }
    }
}

impl PtyJointBusRig<LowerBoardHost<devices::serial::NoWaitTty<TTYPort>>> {
    /// The port control uses: non-blocking, never waiting for the tty worker.
    fn no_wait() -> Self {
        PtyJointBusRig {
            open: |path| {
                let port = devices::serial::open_serial(path, 921_600, Duration::ZERO).unwrap();
                let port = devices::serial::NoWaitTty::new(port).unwrap();
                LowerBoardHost::new(port, Duration::from_millis(60))
            },
            device: None,
        }
    }
}

/// Play the board: expect commands exactly, answer with the command's sequence number echoed.
fn play_board(script: Vec<BoardStep>, master: TTYPort, rx: mpsc::Receiver<()>) {
    let expected_commands = script
        .iter()
        .filter(|s| matches!(s, BoardStep::ExpectCommand(_)))
        .count() as u64;
    let mut board = BoardEndpoint::new(master);
    let mut last_seq = 0u16;
    for step in script {
        match step {
            BoardStep::ExpectCommand(c) => {
                let started = std::time::Instant::now();
                let frame = loop {
                    if let Some(f) = board.poll().unwrap() {
                        break f;
                    }
                    assert!(
                        started.elapsed() < WATCHDOG,
                        "watchdog: no command from the host"
                    );
                };
                assert_eq!(
                    frame.message,
                    Message::JointCommand(c),
                    "board received the wrong command"
                );
                last_seq = frame.seq;
            }
            BoardStep::Feedback(mut f) => {
                f.command_seq = last_seq;
                board.send(&Message::JointFeedback(f)).unwrap();
            }
            BoardStep::CorruptFeedback(mut f) => {
                f.command_seq = last_seq;
                let mut out = [0u8; MAX_FRAME_LEN];
                let n = lower_board::encode_frame(7, &Message::JointFeedback(f), &mut out).unwrap();
                out[n / 2] ^= 0x04;
                board.send_raw(&out[..n]).unwrap();
            }
            BoardStep::Pause => wait(&rx),
            BoardStep::Hangup => {
                wait(&rx);
                drop(board.release());
                return;
            }
        }
    }
    wait(&rx);
    // Nothing but the expected commands ever reached the board: no refused command leaked.
    let s = board.rx_stats();
    assert_eq!(s.frames, expected_commands, "board saw extra frames: {s:?}");
    assert_eq!(
        (s.crc_errors, s.framing_errors, s.invalid_values),
        (0, 0, 0),
        "{s:?}"
    );
}

impl<B: devices::joint_bus::JointBus> conformance::JointBusRig for PtyJointBusRig<B> {
    type Bus = B;
    fn start(&mut self, script: Vec<BoardStep>) -> Self::Bus {
        let (master, path, slave) = pty_pair().unwrap();
        let bus = (self.open)(&path);
        drop(slave);
        self.device = Some(Device::spawn(
            move |m, rx| play_board(script, m, rx),
            master,
        ));
        bus
    }
    fn resume(&mut self) {
        self.device.as_ref().unwrap().resume();
    }
    fn finish(&mut self, bus: Self::Bus) {
        drop(bus);
        self.device.take().unwrap().finish();
    }
}

#[test]
fn joint_bus_suite_scripted_fake() {
    conformance::joint_bus_suite(&mut ScriptedJointBusRig);
}

#[test]
fn joint_bus_suite_lower_board_driver_over_a_pty() {
    conformance::joint_bus_suite(&mut PtyJointBusRig::plain());
}

#[test]
fn joint_bus_suite_lower_board_driver_over_a_non_blocking_pty_as_control_opens_it() {
    conformance::joint_bus_suite(&mut PtyJointBusRig::no_wait());
}

/// The host learns the board's version, and refuses a board of another version clearly.
#[test]
fn board_info_and_version_mismatch_over_a_pty() {
    use devices::ErrorKind;
    use devices::lower_board::BoardInfo;
    for board_version in [lower_board::PROTOCOL_VERSION, 9] {
        let (master, path, slave) = pty_pair().unwrap();
        let mut host = LowerBoardHost::open(&path, Duration::from_millis(200)).unwrap();
        drop(slave);
        let info = BoardInfo {
            protocol_version: board_version,
            joint_count: 6,
            firmware_version: [0, 1, 0],
            command_timeout_ms: lower_board::COMMAND_TIMEOUT_MS,
            rx_crc_errors: 0,
            rx_framing_errors: 0,
        };
        let board = std::thread::spawn(move || {
            let mut board = BoardEndpoint::new(master);
            let started = std::time::Instant::now();
            loop {
                if let Some(f) = board.poll().unwrap() {
                    assert_eq!(f.message, Message::InfoRequest);
                    break;
                }
                assert!(started.elapsed() < WATCHDOG);
            }
            // A board of another version still answers in the frozen BoardInfo layout.
            let mut body = [0u8; lower_board::MAX_BODY_LEN];
            let n =
                lower_board::encode_body(board_version, 0, &Message::BoardInfo(info), &mut body)
                    .unwrap();
            let mut out = [0u8; MAX_FRAME_LEN];
            let len = lower_board::stuff(&body[..n], &mut out);
            board.send_raw(&out[..len]).unwrap();
            board
        });
        let r = host.request_info();
        let _board = board.join().unwrap();
        if board_version == lower_board::PROTOCOL_VERSION {
            assert_eq!(r.unwrap(), info);
        } else {
            let e = r.unwrap_err();
            assert_eq!(
                e,
                devices::joint_bus::JointBusError::VersionMismatch { board: 9 }
            );
            assert_eq!(devices::DeviceError::kind(&e), ErrorKind::Disconnected);
            assert!(e.to_string().contains("version 9"));
            assert_eq!(host.board_info().unwrap().protocol_version, 9);
        }
    }
}

/// `poll_feedback` never waits: nothing → `None` at once; after the board sent two feedback
/// frames and some garbage, it returns the newer one and counts the garbage.
#[test]
fn poll_feedback_returns_the_newest_frame_without_waiting() {
    use devices::lower_board::{JointFeedbackFrame, Message};
    let (master, path, slave) = pty_pair().unwrap();
    let port = devices::serial::open_serial(&path, 921_600, Duration::ZERO).unwrap();
    drop(slave);
    let mut host = LowerBoardHost::new(port, Duration::from_millis(200));
    assert_eq!(host.poll_feedback().unwrap(), None);
    let mut board = BoardEndpoint::new(master);
    let a = JointFeedbackFrame {
        board_time_us: 1_000,
        ..Default::default()
    };
    let b = JointFeedbackFrame {
        board_time_us: 2_000,
        ..a
    };
    board.send(&Message::JointFeedback(a)).unwrap();
    board.send_raw(&[0x55, 0x13, 0x00]).unwrap();
    board.send(&Message::JointFeedback(b)).unwrap();
    let started = std::time::Instant::now();
    let newest = loop {
        if let Some(r) = host.poll_feedback().unwrap() {
            break r;
        }
        assert!(started.elapsed() < WATCHDOG, "no feedback arrived");
    };
    // Both frames may arrive in one read or in two; the poll that sees the second returns it.
    let newest = if newest.feedback.board_time_us == 1_000 {
        loop {
            if let Some(r) = host.poll_feedback().unwrap() {
                break r;
            }
            assert!(
                started.elapsed() < WATCHDOG,
                "second feedback never arrived"
            );
        }
    } else {
        newest
    };
    assert_eq!(newest.feedback.board_time_us, 2_000);
    assert!(newest.host_time_ns > 0);
    let stats = devices::joint_bus::JointBus::link_stats(&host);
    assert_eq!(stats.frames, 2);
    assert!(stats.framing_errors + stats.crc_errors + stats.discarded_bytes > 0);
    assert_eq!(host.poll_feedback().unwrap(), None);
}

/// The live suites against the scripted fakes, scripted as a healthy device behaves.
#[test]
fn live_suites_pass_against_the_scripted_fakes() {
    use devices::imu::ImuMeasurement;
    use devices::lower_board::{JointCommand, JointCommandFrame, JointFeedbackFrame, JointMode};
    let mut imu = ScriptedImu::new((0..50u32).map(|k| {
        ImuStep::Sample(ImuMeasurement {
            accel_mps2: [0.0, 0.0, 9.81],
            quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            device_time_ms: 1000 + 2 * k,
            ..Default::default()
        })
    }));
    conformance::imu_live_suite(&mut imu, 50, 2);
    imu.done();

    let damping = JointCommandFrame {
        joints: [JointCommand {
            kd_nm_s_per_rad: 1.0,
            mode: JointMode::Damping,
            ..Default::default()
        }; 6],
    };
    let mut bus = ScriptedJointBus::new((0..20u64).flat_map(|k| {
        [
            JointBusStep::ExpectCommand(damping),
            JointBusStep::Feedback(JointFeedbackFrame {
                board_time_us: 1000 * (k + 1),
                ..Default::default()
            }),
        ]
    }));
    conformance::joint_bus_live_suite(&mut bus, 20);
    bus.done();
}

// ---------------------------------------------------------------------------------- joystick

struct ScriptedJoystickRig;

impl conformance::JoystickRig for ScriptedJoystickRig {
    type Pad = ScriptedJoystick;
    fn start(&mut self, script: Vec<PadStep>) -> ScriptedJoystick {
        ScriptedJoystick::new(script.into_iter().map(|s| match s {
            PadStep::Event(e) | PadStep::SplitEvent(e) => JoystickStep::Event(e),
            PadStep::BadEvent => JoystickStep::BadEvent,
            PadStep::Pause => JoystickStep::Timeout,
            PadStep::Hangup => JoystickStep::Disconnect,
        }))
    }
    fn resume(&mut self) {}
    fn finish(&mut self, mut pad: ScriptedJoystick) {
        pad.done();
    }
}

#[derive(Default)]
struct PtyJoystickRig {
    device: Option<Device>,
}

impl conformance::JoystickRig for PtyJoystickRig {
    type Pad = LinuxJoystick<PolledFile>;
    fn start(&mut self, script: Vec<PadStep>) -> Self::Pad {
        let (master, path, slave) = pty_pair().unwrap();
        // Opened the way /dev/input/js0 is: a plain file with poll(2) for the timeout.
        let pad = LinuxJoystick::open(&path, Duration::from_millis(60)).unwrap();
        drop(slave);
        let play = move |mut master: TTYPort, rx: mpsc::Receiver<()>| {
            for step in script {
                match step {
                    PadStep::Event(e) => master.write_all(&e.to_bytes()).unwrap(),
                    PadStep::SplitEvent(e) => {
                        let b = e.to_bytes();
                        master.write_all(&b[..3]).unwrap();
                        master.flush().unwrap();
                        master.write_all(&b[3..]).unwrap();
                    }
                    PadStep::BadEvent => {
                        let mut b = [0u8; JS_EVENT_LEN];
                        b[6] = 0x04;
                        master.write_all(&b).unwrap();
                    }
                    PadStep::Pause => wait(&rx),
                    PadStep::Hangup => {
                        wait(&rx);
                        drop(master);
                        return;
                    }
                }
            }
            wait(&rx);
        };
        self.device = Some(Device::spawn(play, master));
        pad
    }
    fn resume(&mut self) {
        self.device.as_ref().unwrap().resume();
    }
    fn finish(&mut self, pad: Self::Pad) {
        drop(pad);
        self.device.take().unwrap().finish();
    }
}

#[test]
fn joystick_suite_scripted_fake() {
    conformance::joystick_suite(&mut ScriptedJoystickRig);
}

#[test]
fn joystick_suite_linux_driver_over_a_pty() {
    conformance::joystick_suite(&mut PtyJoystickRig::default());
}

// ----------------------------------------------------------------------------------- motors

fn motor_table() -> MotorTable {
    MotorTable::new([(1, MotorLimits::EC_A8112), (2, MotorLimits::EC_A8112)])
}

struct ScriptedMotorBusRig;

impl conformance::MotorBusRig for ScriptedMotorBusRig {
    type Bus = ScriptedMotorBus;
    fn start(&mut self, script: Vec<MotorStep>) -> ScriptedMotorBus {
        ScriptedMotorBus::new(
            motor_table(),
            script.into_iter().map(|s| match s {
                MotorStep::ExpectSend(id, c) => MotorBusStep::ExpectSend(id, c),
                MotorStep::Reply(fb) => MotorBusStep::Reply(fb),
                MotorStep::Stray => MotorBusStep::Stray,
                MotorStep::Pause => MotorBusStep::Timeout,
            }),
        )
    }
    fn resume(&mut self) {}
    fn finish(&mut self, mut bus: ScriptedMotorBus) {
        bus.done();
    }
}

#[test]
fn motor_bus_suite_scripted_fake() {
    conformance::motor_bus_suite(&mut ScriptedMotorBusRig);
}

/// Motors played by a second socket on `vcan0`.
struct VcanRig {
    device: Option<Device>,
}

impl conformance::MotorBusRig for VcanRig {
    type Bus = SocketCanBus;
    fn start(&mut self, script: Vec<MotorStep>) -> SocketCanBus {
        use socketcan::{CanSocket, EmbeddedFrame, Socket, StandardId};
        let bus = SocketCanBus::open("vcan0", motor_table(), Duration::from_millis(60)).unwrap();
        let motors = CanSocket::open("vcan0").unwrap();
        let (resume, rx) = mpsc::channel();
        let thread = std::thread::spawn(move || {
            let l = MotorLimits::EC_A8112;
            for step in script {
                match step {
                    MotorStep::ExpectSend(id, c) => {
                        let f = motors
                            .read_frame_timeout(WATCHDOG)
                            .expect("watchdog: no command on the bus");
                        let want = can_mit::encode_command(&c, &l).unwrap();
                        assert_eq!(f.data(), &want[..], "wrong command on the bus");
                        assert_eq!(
                            f.id(),
                            socketcan::Id::Standard(StandardId::new(u16::from(id)).unwrap())
                        );
                    }
                    MotorStep::Reply(fb) => {
                        let data = can_mit::encode_feedback(&fb, &l).unwrap();
                        let frame =
                            socketcan::CanFrame::new(StandardId::new(0).unwrap(), &data).unwrap();
                        motors.write_frame(&frame).unwrap();
                    }
                    MotorStep::Stray => {
                        let frame =
                            socketcan::CanFrame::new(StandardId::new(0x55).unwrap(), &[0x77; 8])
                                .unwrap();
                        motors.write_frame(&frame).unwrap();
                    }
                    MotorStep::Pause => wait(&rx),
                }
            }
            wait(&rx);
        });
        self.device = Some(Device {
            resume,
            thread: Some(thread),
        });
        bus
    }
    fn resume(&mut self) {
        self.device.as_ref().unwrap().resume();
    }
    fn finish(&mut self, bus: SocketCanBus) {
        drop(bus);
        self.device.take().unwrap().finish();
    }
}

/// Runs where `vcan0` exists (`ip link add vcan0 type vcan && ip link set up vcan0`); this
/// kernel has no CAN at all, which the test detects and reports.
#[test]
fn motor_bus_suite_socketcan_or_skip() {
    match SocketCanBus::open("vcan0", motor_table(), Duration::from_millis(10)) {
        Err(e)
            if matches!(
                e.raw_os_error(),
                Some(libc::ENODEV) | Some(libc::EAFNOSUPPORT)
            ) =>
        {
            eprintln!(
                "SKIPPED motor_bus_suite_socketcan: no vcan0 here ({e}; ENODEV = no such interface, \
                 EAFNOSUPPORT = kernel without CAN). The suite ran against the scripted fake only."
            );
        }
        Err(e) => panic!("opening vcan0 failed unexpectedly: {e}"),
        Ok(bus) => {
            drop(bus);
            conformance::motor_bus_suite(&mut VcanRig { device: None });
        }
    }
}
