//! End-to-end: the real `apf-sim` binary, its ptys opened by path with the real drivers
//! (`HipnucImu`, `LowerBoardHost`, `LinuxJoystick`), as sensing and control open them.
//! Every wait has a watchdog; nothing asserts a wall-clock maximum.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use devices::imu::{HipnucImu, Imu, ImuMeasurement};
use devices::joint_bus::{FeedbackReading, JointBus, LowerBoardHost};
use devices::joystick::{Joystick, JsEventKind, LinuxJoystick};
use devices::lower_board::{
    JointCommand, JointCommandFrame, JointMode, PROTOCOL_VERSION, board_status,
};
use devices::{DeviceError, ErrorKind};
use sim::config::SimConfig;
use sim::joint::ActuatorCommand;
use sim::robot::Robot;

const WATCHDOG: Duration = Duration::from_secs(30);

/// A running `apf-sim`, stopped with SIGTERM on drop.
struct Sim {
    child: Child,
    dir: tempfile::TempDir,
}

impl Sim {
    fn start(extra: &[&str]) -> Sim {
        let dir = tempfile::tempdir().unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_apf-sim"))
            .arg("--dev-dir")
            .arg(dir.path())
            // A safety net if the test dies without stopping it.
            .args(["--duration", "60"])
            .args(extra)
            .stdout(Stdio::null())
            .env("RUST_LOG", "warn")
            .spawn()
            .unwrap();
        let ready = dir.path().join("ready");
        let started = Instant::now();
        while !ready.exists() {
            assert!(
                started.elapsed() < WATCHDOG,
                "watchdog: apf-sim never became ready"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        Sim { child, dir }
    }

    fn dev(&self, name: &str) -> String {
        self.dir.path().join(name).display().to_string()
    }

    fn imu(&self) -> HipnucImu<devices::serial::TTYPort> {
        HipnucImu::open(&self.dev("imu"), Duration::from_millis(200)).unwrap()
    }

    fn board(&self) -> LowerBoardHost<devices::serial::TTYPort> {
        LowerBoardHost::open(&self.dev("board"), Duration::from_millis(200)).unwrap()
    }

    /// SIGTERM and wait; returns whether it exited successfully.
    fn stop(&mut self) -> bool {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let started = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status.success();
            }
            if started.elapsed() > WATCHDOG {
                let _ = self.child.kill();
                panic!("watchdog: apf-sim ignored SIGTERM");
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            self.stop();
        }
    }
}

fn sane(s: &ImuMeasurement) {
    let a = s.accel_mps2;
    let norm = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    assert!((norm - 9.81).abs() < 0.2, "accel {a:?}");
    assert!(
        s.gyro_radps.iter().all(|w| w.abs() < 0.05),
        "gyro {:?}",
        s.gyro_radps
    );
    let q = s.quat_wxyz;
    assert!(
        (q[0] - 1.0).abs() < 1e-6 && q[1..].iter().all(|v| v.abs() < 1e-6),
        "{q:?}"
    );
}

fn read_samples(imu: &mut impl Imu, n: usize) -> Vec<ImuMeasurement> {
    let mut out = Vec::with_capacity(n);
    let started = Instant::now();
    while out.len() < n {
        assert!(
            started.elapsed() < WATCHDOG,
            "watchdog: {} of {n} IMU samples",
            out.len()
        );
        match imu.read_sample() {
            Ok(r) => out.push(r.sample),
            Err(e) if e.kind() == ErrorKind::Timeout => {}
            Err(e) => panic!("IMU read failed: {e}"),
        }
    }
    out
}

#[test]
fn the_imu_pty_streams_500_hz_hipnuc_samples_of_a_level_base_at_rest() {
    let sim = Sim::start(&[]);
    let mut imu = sim.imu();
    let samples = read_samples(&mut imu, 400);
    for s in &samples {
        sane(s);
    }
    // Rate from the device's clock: consecutive samples 2 ms apart.
    let gaps: Vec<u32> = samples
        .windows(2)
        .map(|w| w[1].device_time_ms.wrapping_sub(w[0].device_time_ms))
        .collect();
    let two = gaps.iter().filter(|&&g| g == 2).count();
    assert!(two * 10 >= gaps.len() * 9, "gaps {gaps:?}");
    let s = imu.link_stats();
    assert_eq!((s.crc_errors, s.framing_errors), (0, 0), "{s:?}");
}

fn pd(q: f32, kp: f32, kd: f32) -> JointCommand {
    JointCommand {
        q_des_rad: q,
        kp_nm_per_rad: kp,
        kd_nm_s_per_rad: kd,
        mode: JointMode::Enabled,
        ..JointCommand::default()
    }
}

/// Send `cmd` at every feedback (and at least every 2 ms) for `seconds` of board time after
/// the first answered command; returns the feedback readings.
fn drive(
    bus: &mut LowerBoardHost<devices::serial::TTYPort>,
    cmd: &JointCommandFrame,
    seconds: f64,
) -> Vec<FeedbackReading> {
    let first = bus.send_command(cmd).unwrap();
    let mut out: Vec<FeedbackReading> = Vec::new();
    let started = Instant::now();
    let mut t0 = None;
    loop {
        assert!(started.elapsed() < WATCHDOG, "watchdog: feedback stalled");
        match bus.receive_feedback() {
            Ok(r) => {
                if r.feedback.command_seq.wrapping_sub(first) < 0x8000 && t0.is_none() {
                    t0 = Some(r.feedback.board_time_us);
                }
                let done =
                    t0.is_some_and(|t| r.feedback.board_time_us - t >= (seconds * 1e6) as u64);
                if t0.is_some() {
                    out.push(r);
                }
                if done {
                    return out;
                }
            }
            Err(e) if e.kind() == ErrorKind::Timeout => {}
            Err(e) => panic!("board link failed: {e}"),
        }
        bus.send_command(cmd).unwrap();
    }
}

#[test]
fn pd_commands_move_the_knee_with_the_modelled_dynamics() {
    let sim = Sim::start(&[]);
    let mut bus = sim.board();
    let info = bus.request_info().unwrap();
    assert_eq!(info.protocol_version, PROTOCOL_VERSION);
    assert_eq!(info.joint_count, 6);
    let hold = pd(0.0, 400.0, 8.0);
    let knee = pd(0.6, 30.0, 1.5);
    let cmd = JointCommandFrame {
        joints: [hold, hold, knee, hold, hold, knee],
    };
    let fb = drive(&mut bus, &cmd, 1.0);
    let timeouts = fb
        .iter()
        .filter(|r| r.feedback.status & board_status::COMMAND_TIMEOUT != 0)
        .count();
    assert!(
        timeouts <= 2,
        "{timeouts} feedback frames in command timeout: host starved?"
    );

    // The same commands on the library model, from rest.
    let config = SimConfig::shipped();
    let mut robot = Robot::new(config.robot()).unwrap();
    let a = |c: &JointCommand| {
        ActuatorCommand::pd(
            f64::from(c.q_des_rad),
            f64::from(c.kp_nm_per_rad),
            f64::from(c.kd_nm_s_per_rad),
        )
    };
    let cmds: [ActuatorCommand; 6] = std::array::from_fn(|i| a(&cmd.joints[i]));
    let mut reference = Vec::new();
    for _ in 0..1000 {
        robot.step(0.001, &cmds);
        reference.push(robot.state()[2].q_rad);
    }
    let t0 = fb[0].feedback.board_time_us;
    let rise = |series: Vec<(f64, f64)>| {
        series
            .into_iter()
            .find(|&(_, q)| q >= 0.3)
            .map(|(t, _)| t)
            .expect("never reached half the step")
    };
    let t_sim = rise(
        fb.iter()
            .map(|r| {
                (
                    (r.feedback.board_time_us - t0) as f64 * 1e-6,
                    f64::from(r.feedback.joints[2].q_rad),
                )
            })
            .collect(),
    );
    let t_ref = rise(
        reference
            .iter()
            .enumerate()
            .map(|(k, &q)| ((k + 1) as f64 * 1e-3, q))
            .collect(),
    );
    assert!(
        (t_sim - t_ref).abs() < 0.015,
        "half-step time over the wire {t_sim} s, model {t_ref} s"
    );
    let last = fb.last().unwrap().feedback;
    let q_end = f64::from(last.joints[2].q_rad);
    assert!(
        (q_end - reference[999]).abs() < 0.01,
        "end {q_end} vs model {}",
        reference[999]
    );
    assert!(
        (f64::from(last.joints[5].q_rad) - q_end).abs() < 0.01,
        "legs disagree"
    );
    assert!(
        last.joints
            .iter()
            .all(|j| j.answered() && j.mode == JointMode::Enabled)
    );
    // Held joints stay near zero, the knee holds the shank's weight (~0.14 N·m at 0.55 rad).
    assert!(f64::from(last.joints[1].q_rad).abs() < 0.01);
    assert!(last.joints[2].tau_nm > 0.0 && last.joints[2].tau_nm < 0.5);
    let s = bus.link_stats();
    assert_eq!((s.crc_errors, s.framing_errors), (0, 0), "{s:?}");
}

#[test]
fn corruption_on_both_links_raises_crc_counters_and_never_yields_a_bad_sample() {
    let sim = Sim::start(&[
        "--imu-corrupt-rate",
        "0.002",
        "--board-corrupt-rate",
        "0.002",
        "--fault-seed",
        "5",
    ]);
    let mut imu = sim.imu();
    let samples = read_samples(&mut imu, 600);
    samples.iter().for_each(sane);
    assert!(
        samples
            .windows(2)
            .all(|w| w[1].device_time_ms > w[0].device_time_ms),
        "device time went back"
    );
    let s = imu.link_stats();
    assert!(
        s.crc_errors + s.framing_errors > 0,
        "no corruption seen: {s:?}"
    );

    let mut bus = sim.board();
    let cmd = JointCommandFrame {
        joints: [pd(0.0, 50.0, 2.0); 6],
    };
    let fb = drive(&mut bus, &cmd, 0.6);
    // Whatever pose the legs are in, a delivered record is physically possible and frames
    // arrive in board-time order.
    for r in &fb {
        for j in &r.feedback.joints {
            let possible = j.q_rad > -2.2
                && j.q_rad < 2.6
                && j.dq_rad_s.abs() <= 15.01
                && j.tau_nm.abs() <= 90.0;
            assert!(possible, "bad feedback {j:?}");
            assert_eq!((j.temperature_c, j.motor_error), (35, 0), "{j:?}");
        }
    }
    assert!(
        fb.windows(2)
            .all(|w| w[1].feedback.board_time_us >= w[0].feedback.board_time_us)
    );
    let s = bus.link_stats();
    assert!(
        s.crc_errors + s.framing_errors > 0,
        "no corruption seen: {s:?}"
    );
}

#[test]
fn an_imu_dropout_silences_the_stream_for_its_window() {
    let sim = Sim::start(&["--imu-dropout", "0.3:0.6"]);
    let mut imu = sim.imu();
    let mut timeouts = 0;
    let mut times = Vec::new();
    let started = Instant::now();
    while times.last().is_none_or(|&t| t < 800) {
        assert!(started.elapsed() < WATCHDOG, "watchdog");
        match imu.read_sample() {
            Ok(r) => times.push(r.sample.device_time_ms),
            Err(e) if e.kind() == ErrorKind::Timeout => timeouts += 1,
            Err(e) => panic!("{e}"),
        }
    }
    let biggest = times.windows(2).map(|w| w[1] - w[0]).max().unwrap();
    assert!((295..=305).contains(&biggest), "largest gap {biggest} ms");
    assert!(
        timeouts >= 1,
        "the driver never timed out during the dropout"
    );
    assert!(
        !times.iter().any(|&t| (302..598).contains(&t)),
        "samples inside the dropout"
    );
}

#[test]
fn a_dead_motor_goes_stale_and_stops_following_commands() {
    let sim = Sim::start(&["--dead-motor", "2@0.6"]);
    let mut bus = sim.board();
    let first = JointCommandFrame {
        joints: [pd(0.3, 40.0, 1.5); 6],
    };
    // The motor is alive for a while, then dies; then the target changes.
    let before = drive(&mut bus, &first, 0.8);
    let alive = before
        .iter()
        .find(|r| r.feedback.board_time_us < 500_000)
        .expect("no feedback before the motor died");
    assert!(alive.feedback.joints[2].answered());
    let dead_at = before.last().unwrap().feedback;
    assert!(!dead_at.joints[2].answered() && dead_at.joints[1].answered());
    let second = JointCommandFrame {
        joints: [pd(1.0, 40.0, 1.5); 6],
    };
    let after = drive(&mut bus, &second, 0.5);
    let last = after.last().unwrap().feedback;
    assert!(!last.joints[2].answered());
    assert_eq!(
        last.joints[2].q_rad, dead_at.joints[2].q_rad,
        "a stale record must not change"
    );
    assert!(
        last.joints[5].q_rad > 0.8,
        "the live knee did not follow: {:?}",
        last.joints[5]
    );
}

#[test]
fn added_board_latency_delays_every_answer_and_drops_show_as_lost_frames() {
    let sim = Sim::start(&["--board-latency-ms", "25", "--board-drop-rate", "0.2"]);
    let mut bus = sim.board();
    let cmd = JointCommandFrame {
        joints: [pd(0.0, 20.0, 1.0); 6],
    };
    let mut delays = Vec::new();
    let started = Instant::now();
    while delays.len() < 20 {
        assert!(started.elapsed() < WATCHDOG, "watchdog");
        let sent = Instant::now();
        let seq = bus.send_command(&cmd).unwrap();
        // Keep the board out of its command timeout while waiting: resend every 5 ms.
        loop {
            assert!(started.elapsed() < WATCHDOG, "watchdog");
            match bus.receive_feedback() {
                Ok(r) if r.feedback.command_seq == seq => {
                    delays.push(sent.elapsed());
                    break;
                }
                Ok(_) => {}
                Err(e) if e.kind() == ErrorKind::Timeout => break,
                Err(e) => panic!("{e}"),
            }
        }
    }
    // A lower bound only: the injected latency can never be beaten.
    assert!(
        delays.iter().all(|d| *d >= Duration::from_millis(25)),
        "{delays:?}"
    );
    assert!(bus.link_stats().lost > 0, "{:?}", bus.link_stats());
}

#[test]
fn the_scripted_joystick_presses_enable_and_sigterm_cleans_up() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("sim.toml");
    let text = sim::config::SHIPPED_TOML.to_owned()
        + "\n[[joystick.events]]\nt_s = 0.3\nkind = \"button\"\nnumber = 0\nvalue = 1\n\
           [[joystick.events]]\nt_s = 0.4\nkind = \"axis\"\nnumber = 1\nvalue = -20000\n";
    std::fs::write(&config, text).unwrap();
    let mut sim = Sim::start(&["--config", config.to_str().unwrap(), "--joystick"]);
    let mut pad = LinuxJoystick::open(sim.dev("joystick"), Duration::from_millis(100)).unwrap();
    let mut events = Vec::new();
    let started = Instant::now();
    while events.len() < 11 + 8 + 2 {
        assert!(started.elapsed() < WATCHDOG, "watchdog: {events:?}");
        match pad.read_event() {
            Ok(e) => events.push(e),
            Err(e) if e.kind() == ErrorKind::Timeout => {}
            Err(e) => panic!("{e}"),
        }
    }
    assert!(events[..19].iter().all(|e| e.init), "{events:?}");
    let press = events[19];
    assert!(!press.init && press.kind == JsEventKind::Button && press.number == 0);
    assert_eq!(press.value, 1);
    assert!((300..310).contains(&press.time_ms), "{press:?}");
    assert_eq!(
        (events[20].kind, events[20].value),
        (JsEventKind::Axis, -20000)
    );

    let dev: PathBuf = sim.dir.path().to_owned();
    assert!(sim.stop(), "apf-sim did not exit cleanly on SIGTERM");
    for name in ["imu", "board", "joystick", "ready"] {
        assert!(!Path::exists(&dev.join(name)), "{name} left behind");
    }
    // The line hung up: the driver says so.
    let mut seen = None;
    for _ in 0..20 {
        match pad.read_event() {
            Err(e) if e.kind() == ErrorKind::Disconnected => {
                seen = Some(());
                break;
            }
            _ => {}
        }
    }
    assert!(seen.is_some(), "no hang-up after the sim exited");
}

/// The live conformance suites (what any real IMU and lower board must do) against the
/// sim-backed devices, through the real drivers.
#[test]
fn live_conformance_suites_pass_against_the_sim() {
    let sim = Sim::start(&[]);
    let mut imu = sim.imu();
    devices::conformance::imu_live_suite(&mut imu, 200, 2);
    let mut board = sim.board();
    devices::conformance::joint_bus_live_suite(&mut board, 40);
}
