//! Device level, end to end, as separate processes: `apf-sim` exposes the robot's devices on
//! pseudo-terminals; `apf-sensing` opens `DIR/imu` the way it opens `/dev/ttyUSB0` and
//! publishes over iceoryx2; this test is the motor-bus host, talking the lower-board protocol
//! on `DIR/board` through the real `LowerBoardHost` driver. Nothing is mocked.
//!
//! The services run through `apf-e2e-service` (this package's binary, built by cargo before
//! these tests), which calls each service crate's `main_from_args`.

use apf_tests::*;
use devices::joint_bus::{FeedbackReading, JointBus, LowerBoardHost};
use devices::lower_board::{JointCommand, JointCommandFrame, JointMode, PROTOCOL_VERSION};
use devices::serial::TTYPort;
use devices::{DeviceError as _, ErrorKind};
use shm_types::*;
use sim::config::SimConfig;
use sim::joint::ActuatorCommand;
use sim::robot::Robot;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const SERVICE: &str = env!("CARGO_BIN_EXE_apf-e2e-service");
/// Longest any step may take before the test declares a hang (never a speed limit).
const WATCHDOG: Duration = Duration::from_secs(30);

/// sim + sensing on one bus root and one device folder.
struct DeviceSet {
    root: String,
    dir: tempfile::TempDir,
    sim: ChildGuard,
    sensing: ChildGuard,
}

impl DeviceSet {
    fn start(tag: &str) -> DeviceSet {
        Self::start_with(tag, &[], false)
    }

    /// With extra arguments for the simulator; sensing also reads `DIR/joystick` if asked.
    fn start_with(tag: &str, sim_args: &[&str], joystick: bool) -> DeviceSet {
        let root = unique_root(tag);
        let dir = tempfile::tempdir().unwrap();
        let sim = ChildGuard::spawn(
            Command::new(SERVICE)
                .env("APF_BUS", &root)
                .env("RUST_LOG", "warn")
                .arg("sim")
                .arg("--dev-dir")
                .arg(dir.path())
                // A safety net should the test die without stopping it.
                .args(["--duration", "120"])
                .args(sim_args),
        )
        .unwrap();
        let ready = dir.path().join("ready");
        wait_for(WATCHDOG, || ready.exists().then_some(()))
            .expect("watchdog: apf-sim never wrote DIR/ready");
        let mut cmd = Command::new(SERVICE);
        cmd.env("APF_BUS", &root)
            .env("RUST_LOG", "warn")
            .arg("sensing")
            .arg("--imu")
            .arg(dir.path().join("imu"))
            .args(["--duration", "120"]);
        if joystick {
            cmd.arg("--joystick").arg(dir.path().join("joystick"));
        }
        let sensing = ChildGuard::spawn(&mut cmd).unwrap();
        DeviceSet {
            root,
            dir,
            sim,
            sensing,
        }
    }

    fn dev(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    /// SIGTERM both; each must exit successfully; the simulator removes its device links.
    fn stop(self) {
        for (name, child) in [("sensing", self.sensing), ("sim", self.sim)] {
            let pid = child.0.as_ref().unwrap().id() as libc::pid_t;
            // SAFETY: kill(2) on our own child's pid.
            unsafe { libc::kill(pid, libc::SIGTERM) };
            let out = child.wait_output(WATCHDOG).unwrap();
            assert!(
                out.status.success(),
                "{name} did not stop cleanly: {:?}\n{}",
                out.status,
                String::from_utf8_lossy(&out.stderr)
            );
        }
        for name in ["imu", "board", "joystick", "ready"] {
            assert!(!exists(&self.dir.path().join(name)), "{name} left behind");
        }
    }
}

fn exists(p: &Path) -> bool {
    std::fs::symlink_metadata(p).is_ok()
}

fn imu_samples(sub: &Subscriber<ImuSample>, n: usize) -> Vec<ImuSample> {
    let mut got = Vec::new();
    wait_for(WATCHDOG, || {
        while let Some(m) = sub.recv().unwrap() {
            got.push(m);
        }
        (got.len() >= n).then_some(())
    })
    .unwrap_or_else(|| panic!("watchdog: {n} IMU samples never arrived"));
    got
}

/// A level base at rest, as the simulator's HI14M0 reports it through sensing.
fn assert_level_at_rest(s: &ImuSample) {
    let a = s.accel_m_s2;
    let norm = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    assert!((norm - 9.81).abs() < 0.3, "|accel| {norm}: {s:?}");
    assert!(
        a[2] > 9.0,
        "specific force points up on a level base: {s:?}"
    );
    assert!(s.quat_wxyz[0].abs() > 0.999, "level orientation: {s:?}");
    assert!(
        s.gyro_rad_s.iter().all(|w| w.abs() < 0.05),
        "at rest: {s:?}"
    );
    assert_eq!((s.crc_errors, s.framing_errors), (0, 0));
    assert_eq!(s.header.publisher, PublisherId::SENSING);
    assert!(s.header.sample_time_ns <= s.header.publish_time_ns);
}

#[test]
fn imu_samples_from_the_simulator_flow_through_sensing_over_shared_memory() {
    let set = DeviceSet::start("dev-imu");
    let bus = Bus::new(&set.root, "e2e-devices").unwrap();
    let imu = bus.imu().unwrap().subscriber(512).unwrap();
    let latency = bus.latency().unwrap().subscriber(512).unwrap();
    let got = imu_samples(&imu, 250);
    for s in &got {
        assert_level_at_rest(s);
    }
    // The device clock in the samples advances by the IMU period (500 Hz).
    let steps: Vec<u64> = got
        .windows(2)
        .map(|w| w[1].device_time_us - w[0].device_time_us)
        .collect();
    assert!(steps.iter().all(|&d| d > 0), "device time must increase");
    let mut sorted = steps.clone();
    sorted.sort_unstable();
    assert_eq!(sorted[sorted.len() / 2], 2000, "median device-time step");
    for w in got.windows(2) {
        assert_eq!(
            w[1].header.seq,
            w[0].header.seq + 1,
            "no sample lost on shm"
        );
    }
    let snap = wait_for(WATCHDOG, || {
        while let Some(l) = latency.recv().unwrap() {
            if l.stage_name() == sensing::stages::IMU_PUBLISH && l.count > 0 {
                return Some(l);
            }
        }
        None
    })
    .expect("watchdog: no imu_publish latency snapshot");
    assert_eq!(snap.header.publisher, PublisherId::SENSING);
    set.stop();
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

/// Sends `cmd` after every feedback (the board answers each command) for `seconds` of board
/// time, counted from the first feedback that answers this command; returns those readings.
fn drive(
    board: &mut LowerBoardHost<TTYPort>,
    cmd: &JointCommandFrame,
    seconds: f64,
) -> Vec<FeedbackReading> {
    let first = board.send_command(cmd).unwrap();
    let mut out: Vec<FeedbackReading> = Vec::new();
    let started = Instant::now();
    loop {
        assert!(started.elapsed() < WATCHDOG, "watchdog: feedback stalled");
        match board.receive_feedback() {
            Ok(r) => {
                let answers_ours = r.feedback.command_seq.wrapping_sub(first) < 0x8000;
                if answers_ours || !out.is_empty() {
                    let t0 = out.first().unwrap_or(&r).feedback.board_time_us;
                    let done = r.feedback.board_time_us - t0 >= (seconds * 1e6) as u64;
                    out.push(r);
                    if done {
                        return out;
                    }
                }
            }
            Err(e) if e.kind() == ErrorKind::Timeout => {}
            Err(e) => panic!("board link failed: {e}"),
        }
        board.send_command(cmd).unwrap();
    }
}

/// `(t_s, q_rad)` of joint `j`, time from the first reading.
fn series(fb: &[FeedbackReading], j: usize) -> Vec<(f64, f64)> {
    let t0 = fb[0].feedback.board_time_us;
    fb.iter()
        .map(|r| {
            (
                (r.feedback.board_time_us - t0) as f64 * 1e-6,
                f64::from(r.feedback.joints[j].q_rad),
            )
        })
        .collect()
}

/// First time `q` crosses `level` (in the direction of the step).
fn crossing(s: &[(f64, f64)], level: f64) -> f64 {
    s.iter()
        .find(|&&(_, q)| q >= level)
        .map(|&(t, _)| t)
        .unwrap_or_else(|| panic!("never reached {level}"))
}

fn peak(s: &[(f64, f64)]) -> f64 {
    s.iter().map(|&(_, q)| q).fold(f64::MIN, f64::max)
}

#[test]
fn a_commanded_knee_step_comes_back_in_the_joint_feedback_with_the_modelled_dynamics() {
    let set = DeviceSet::start("dev-knee");
    let bus = Bus::new(&set.root, "e2e-devices").unwrap();
    let imu = bus.imu().unwrap().subscriber(512).unwrap();
    imu_samples(&imu, 1);

    let path = set.dev("board");
    let mut board = LowerBoardHost::open(path.to_str().unwrap(), Duration::from_millis(200))
        .unwrap_or_else(|e| panic!("{e}"));
    let info = board.request_info().unwrap();
    assert_eq!(
        (info.protocol_version, info.joint_count),
        (PROTOCOL_VERSION, 6)
    );

    // Hold every joint at zero (hanging straight down), then step both knees, by different
    // amounts, from there.
    let (kp_hold, kd_hold) = (40.0, 1.0);
    let hold = pd(0.0, kp_hold, kd_hold);
    let rest = drive(&mut board, &JointCommandFrame { joints: [hold; 6] }, 0.2);
    let at_rest = rest.last().unwrap().feedback;
    for (j, s) in at_rest.joints.iter().enumerate() {
        assert!(s.q_rad.abs() < 0.01, "joint {j} not at rest: {s:?}");
        assert!(
            s.answered() && s.mode == JointMode::Enabled,
            "joint {j}: {s:?}"
        );
    }
    let (kp, kd) = (25.0, 1.2);
    let (left, right) = (0.8, 0.4);
    let step = JointCommandFrame {
        joints: [hold, hold, pd(left, kp, kd), hold, hold, pd(right, kp, kd)],
    };
    let imu_before = imu.latest().unwrap();
    let fb = drive(&mut board, &step, 1.5);

    // The same commands on the library model, from rest, 1 ms per command.
    let mut robot = Robot::new(SimConfig::shipped().robot()).unwrap();
    let cmds: [ActuatorCommand; 6] = std::array::from_fn(|i| {
        let c = &step.joints[i];
        ActuatorCommand::pd(
            f64::from(c.q_des_rad),
            f64::from(c.kp_nm_per_rad),
            f64::from(c.kd_nm_s_per_rad),
        )
    });
    let mut model: [Vec<(f64, f64)>; 2] = [Vec::new(), Vec::new()];
    for k in 0..1500 {
        robot.step(0.001, &cmds);
        let st = robot.state();
        model[0].push(((k + 1) as f64 * 1e-3, st[2].q_rad));
        model[1].push(((k + 1) as f64 * 1e-3, st[5].q_rad));
    }

    for (leg, (j, target)) in [(2usize, left), (5usize, right)].into_iter().enumerate() {
        let wire = series(&fb, j);
        let target = f64::from(target);
        // Moves the right way, rises like the model, overshoots like an underdamped PD on
        // the armature-dominated inertia (zeta ~ 0.5), and settles just short of the target
        // (gravity pulls the shank back towards hanging).
        let half_wire = crossing(&wire, 0.5 * target);
        let half_model = crossing(&model[leg], 0.5 * target);
        assert!(
            (half_wire - half_model).abs() < 0.015,
            "joint {j}: half-step at {half_wire} s over the wire, {half_model} s in the model"
        );
        let (p_wire, p_model) = (peak(&wire), peak(&model[leg]));
        assert!(
            (p_wire - p_model).abs() < 0.03 * target.max(0.5),
            "joint {j}: peak {p_wire} over the wire, {p_model} in the model"
        );
        assert!(
            p_wire > 1.05 * target && p_wire < 1.5 * target,
            "joint {j}: overshoot {p_wire} for {target}"
        );
        let end = wire.last().unwrap().1;
        assert!(
            end < target && end > target - 0.03,
            "joint {j}: settled at {end} for {target}"
        );
        assert!(
            (end - model[leg].last().unwrap().1).abs() < 0.01,
            "joint {j}: end {end} vs model"
        );
        let settled: Vec<f64> = wire
            .iter()
            .filter(|&&(t, _)| t > 1.3)
            .map(|&(_, q)| q)
            .collect();
        assert!(
            settled.iter().all(|q| (q - end).abs() < 0.02),
            "joint {j}: still moving after 1.3 s"
        );
        // The torque answers the step with about kp * step before the velocity builds up.
        let first_tau = fb
            .iter()
            .filter(|r| r.feedback.board_time_us - fb[0].feedback.board_time_us < 30_000)
            .map(|r| f64::from(r.feedback.joints[j].tau_nm))
            .fold(f64::MIN, f64::max);
        let expect = f64::from(kp) * target;
        assert!(
            first_tau > 0.85 * expect && first_tau < 1.03 * expect,
            "joint {j}: initial torque {first_tau} N·m, kp·step = {expect}"
        );
    }
    // The held joints barely move while the knees swing.
    for j in [0, 1, 3, 4] {
        let worst = series(&fb, j)
            .iter()
            .map(|&(_, q)| q.abs())
            .fold(0.0, f64::max);
        assert!(worst < 0.05, "held joint {j} moved {worst} rad");
    }
    let s = board.link_stats();
    assert_eq!((s.crc_errors, s.framing_errors), (0, 0), "{s:?}");

    // IMU samples kept flowing over shared memory while the board link was busy.
    let imu_after = imu.latest().unwrap().expect("IMU samples during the step");
    assert_level_at_rest(&imu_after);
    let before = imu_before.map_or(0, |s| s.header.seq);
    assert!(
        imu_after.header.seq > before + 250,
        "IMU samples stopped: seq {before} -> {}",
        imu_after.header.seq
    );
    drop(board);
    set.stop();
}

#[test]
fn joystick_events_scripted_in_the_simulator_are_published_by_sensing() {
    // The shipped simulator config with its joystick on: enable pressed at 0.3 s, the left
    // stick pushed fully forward at 0.4 s (default mapping: button 0, axis 1 inverted).
    let shipped = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../tools/sim/sim.toml"
    ))
    .unwrap();
    let events = "[[joystick.events]]\nt_s = 0.3\nkind = \"button\"\nnumber = 0\nvalue = 1\n\
                  [[joystick.events]]\nt_s = 0.4\nkind = \"axis\"\nnumber = 1\nvalue = -32767\n\n";
    let config = shipped
        .replacen(
            "[joystick]\nenabled = false",
            "[joystick]\nenabled = true",
            1,
        )
        .replacen("\n[faults]", &format!("\n{events}[faults]"), 1);
    assert!(config.contains("enabled = true") && config.contains("t_s = 0.4"));
    let cfg_dir = tempfile::tempdir().unwrap();
    let cfg = cfg_dir.path().join("sim.toml");
    std::fs::write(&cfg, config).unwrap();
    let set = DeviceSet::start_with("dev-joy", &["--config", cfg.to_str().unwrap()], true);
    assert!(exists(&set.dev("joystick")), "apf-sim made no DIR/joystick");
    let bus = Bus::new(&set.root, "e2e-devices").unwrap();
    let joy = bus.joystick().unwrap().subscriber(512).unwrap();
    let s = wait_for(WATCHDOG, || {
        while let Some(s) = joy.recv().unwrap() {
            if s.connected == 1 && s.buttons & buttons::ENABLE != 0 && s.vx_m_s > 0.9 {
                return Some(s);
            }
        }
        None
    })
    .expect("watchdog: enable held and full forward never published");
    assert!((s.vx_m_s - 1.0).abs() < 1e-6, "{s:?}");
    assert_eq!((s.vy_m_s, s.yaw_rate_rad_s), (0.0, 0.0));
    assert_eq!(s.header.publisher, PublisherId::SENSING);
    set.stop();
}
