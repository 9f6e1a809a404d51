//! End-to-end: the real `apf-sim-mujoco` binary, its ptys opened by path with the real drivers
//! (`HipnucImu`, `LowerBoardHost`), as sensing and control open them. Every wait has a
//! watchdog; nothing asserts a wall-clock maximum.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use devices::imu::{HipnucImu, Imu, ImuMeasurement};
use devices::joint_bus::{FeedbackReading, JointBus, LowerBoardHost};
use devices::lower_board::{JointCommand, JointCommandFrame, JointMode, PROTOCOL_VERSION};
use devices::{DeviceError, ErrorKind};

const WATCHDOG: Duration = Duration::from_secs(30);
const STAND: [f32; 6] = [0.0, 0.8, 1.6, 0.0, 0.8, 1.6];

/// A running `apf-sim-mujoco`, stopped with SIGTERM on drop.
struct Sim {
    child: Child,
    dir: tempfile::TempDir,
}

impl Sim {
    fn start(extra: &[&str]) -> Sim {
        let dir = tempfile::tempdir().unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_apf-sim-mujoco"))
            .arg("--dev-dir")
            .arg(dir.path().join("dev"))
            .arg("--summary")
            .arg(dir.path().join("summary.json"))
            .args(extra)
            .stdout(Stdio::null())
            .env("RUST_LOG", "warn")
            .spawn()
            .unwrap();
        let ready = dir.path().join("dev/ready");
        let started = Instant::now();
        while !ready.exists() {
            assert!(
                started.elapsed() < WATCHDOG,
                "watchdog: apf-sim-mujoco never became ready"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        Sim { child, dir }
    }

    fn dev(&self, name: &str) -> String {
        self.dir.path().join("dev").join(name).display().to_string()
    }

    fn summary_path(&self) -> PathBuf {
        self.dir.path().join("summary.json")
    }

    /// Waits for the process to end (SIGTERM first if `term`); returns its summary.
    fn finish(&mut self, term: bool) -> serde_json::Value {
        if term {
            // SAFETY: kill(2) on our own child's pid.
            unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        }
        let started = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                assert!(status.success(), "apf-sim-mujoco exited with {status}");
                break;
            }
            if started.elapsed() > WATCHDOG {
                let _ = self.child.kill();
                panic!("watchdog: apf-sim-mujoco did not stop");
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let text = std::fs::read_to_string(self.summary_path()).unwrap();
        serde_json::from_str(&text).unwrap()
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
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

/// Sends `cmd` at every feedback for `seconds` of board time; returns the feedback.
fn drive(
    bus: &mut LowerBoardHost<devices::serial::TTYPort>,
    cmd: &JointCommandFrame,
    seconds: f64,
) -> Vec<FeedbackReading> {
    bus.send_command(cmd).unwrap();
    let mut out: Vec<FeedbackReading> = Vec::new();
    let started = Instant::now();
    loop {
        assert!(started.elapsed() < WATCHDOG, "watchdog: feedback stalled");
        match bus.receive_feedback() {
            Ok(r) => {
                let t = r.feedback.board_time_us;
                out.push(r);
                if t - out[0].feedback.board_time_us >= (seconds * 1e6) as u64 {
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
fn on_the_hoist_the_drivers_read_a_level_base_and_pd_holds_the_stand_pose() {
    let mut sim = Sim::start(&["--no-release", "--duration", "60"]);
    // The IMU is read while the board holds the stand pose.
    let imu_path = sim.dev("imu");
    let reader = std::thread::spawn(move || {
        let mut imu = HipnucImu::open(&imu_path, Duration::from_millis(200)).unwrap();
        let samples = read_samples(&mut imu, 600);
        (samples, imu.link_stats())
    });

    let mut bus = LowerBoardHost::open(&sim.dev("board"), Duration::from_millis(200)).unwrap();
    let info = bus.request_info().unwrap();
    assert_eq!(info.protocol_version, PROTOCOL_VERSION);
    let cmd = JointCommandFrame {
        joints: STAND.map(|q| JointCommand {
            q_des_rad: q,
            kp_nm_per_rad: 30.0,
            kd_nm_s_per_rad: 1.5,
            mode: JointMode::Enabled,
            ..JointCommand::default()
        }),
    };
    let fb = drive(&mut bus, &cmd, 1.5);
    let last = fb.last().unwrap();
    for (i, j) in last.feedback.joints.iter().enumerate() {
        assert!(
            (j.q_rad - STAND[i]).abs() < 0.06,
            "joint {i} at {} rad, commanded {}",
            j.q_rad,
            STAND[i]
        );
    }
    let (samples, stats) = reader.join().unwrap();
    assert_eq!(
        (stats.crc_errors, stats.framing_errors),
        (0, 0),
        "{stats:?}"
    );
    // The last half second: the stand pose is held, the base hangs level on the hoist.
    for s in &samples[samples.len() - 250..] {
        let a = s.accel_mps2;
        let norm = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        assert!((norm - 9.81).abs() < 0.3, "accel {a:?}");
        assert!((s.quat_wxyz[0] - 1.0).abs() < 0.01, "{:?}", s.quat_wxyz);
        assert!(
            s.gyro_radps.iter().all(|w| w.abs() < 0.1),
            "{:?}",
            s.gyro_radps
        );
    }
    let summary = sim.finish(true);
    assert_eq!(summary["fell"], false, "{summary}");
    assert!(summary["released_at_s"].is_null(), "{summary}");
}

#[test]
fn released_with_nobody_commanding_the_robot_collapses_and_the_summary_says_it_fell() {
    // No host: the board damps every joint; the hoist lets go at 0.3 s, a kick at 0.5 s.
    let trace = tempfile::NamedTempFile::new().unwrap();
    let mut sim = Sim::start(&[
        "--release-at",
        "0.3",
        "--push",
        "0.5:0.8,0,0",
        "--duration",
        "2",
        "--trace",
        trace.path().to_str().unwrap(),
    ]);
    let summary = sim.finish(false);
    assert_eq!(summary["pushes_applied"], 1, "{summary}");
    // The trace: 100 Hz rows, hoisted until the release, the base lower at the end.
    let text = std::fs::read_to_string(trace.path()).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    // At most 2 s of 100 Hz rows; fewer when a loaded machine kept the loop behind real time
    // (not a timing assertion: enough rows to see the release and the fall).
    assert!(
        rows.len() >= 100 && rows.len() <= 201,
        "{} rows",
        rows.len()
    );
    // t, position, world and heading-frame velocity, yaw rate, hoisted, command, driving.
    assert!(rows.iter().all(|r| r.len() == 14));
    for r in &rows {
        if r[0] < 0.295 {
            assert_eq!(r[10], 1.0, "{r:?}");
        } else if r[0] > 0.305 {
            assert_eq!(r[10], 0.0, "{r:?}");
        }
        // No command script: zero command; released and never stopped by control: driving.
        assert_eq!((r[11], r[12]), (0.0, 0.0), "{r:?}");
        assert_eq!(r[13], 1.0 - r[10], "{r:?}");
    }
    assert!(rows.last().unwrap()[3] < rows[0][3] - 0.05, "did not drop");
    assert_eq!(summary["fell"], true, "{summary}");
    let at = summary["released_at_s"].as_f64().unwrap();
    assert!((at - 0.3).abs() < 0.01, "{summary}");
    assert!(summary["fell_at_s"].as_f64().unwrap() > at, "{summary}");
    assert!(summary["sim_time_s"].as_f64().unwrap() >= 1.99, "{summary}");
}
