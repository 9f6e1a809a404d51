//! The real `apf-sensing` binary against an IMU played by the test on a real pseudo-terminal
//! (opened through a symlink, the way the simulator exposes `DIR/imu`), read back from real
//! iceoryx2 shared memory: values, counters, corrupt input, link loss, stop, the joystick.

use devices::hipnuc::{Decoder, Hi91, Packet, encode_frame, encode_hi91_frame};
use devices::joystick::{JsEvent, JsEventKind};
use devices::serial::{TTYPort, pty_pair};
use sensing::heartbeat_state;
use serialport::SerialPort as _;
use shm_types::*;
use std::io::Write;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

const SENSING: &str = env!("CARGO_BIN_EXE_apf-sensing");
/// How long anything may take before the test declares a hang (never a speed limit).
const WATCHDOG: Duration = Duration::from_secs(30);

fn unique_root(tag: &str) -> String {
    use std::sync::atomic::AtomicU32;
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "apf-sensing-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// The process under test, killed on drop so a failed assertion leaves nothing running.
struct Sensing(Option<Child>);

impl Sensing {
    fn spawn(root: &str, args: &[&str]) -> Sensing {
        let child = Command::new(SENSING)
            .env("APF_BUS", root)
            .env("RUST_LOG", "info")
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn apf-sensing");
        Sensing(Some(child))
    }

    fn alive(&mut self) -> bool {
        self.0.as_mut().unwrap().try_wait().unwrap().is_none()
    }

    /// SIGTERM, then the exit status and stderr (watchdog: killed if it does not stop).
    fn terminate(self) -> (std::process::ExitStatus, String) {
        let pid = self.0.as_ref().unwrap().id() as libc::pid_t;
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(pid, libc::SIGTERM) };
        self.wait()
    }

    fn wait(mut self) -> (std::process::ExitStatus, String) {
        let mut child = self.0.take().unwrap();
        let deadline = Instant::now() + WATCHDOG;
        while child.try_wait().unwrap().is_none() {
            if Instant::now() > deadline {
                let _ = child.kill();
                let out = child.wait_with_output().unwrap();
                panic!(
                    "watchdog: apf-sensing did not exit; stderr:\n{}",
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let out = child.wait_with_output().unwrap();
        (
            out.status,
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    }
}

impl Drop for Sensing {
    fn drop(&mut self) {
        if let Some(c) = self.0.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Polls `f` until it returns `Some`; panics naming `what` when the watchdog fires.
fn wait_for<T>(what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + WATCHDOG;
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(Instant::now() < deadline, "watchdog: {what}");
        std::thread::sleep(Duration::from_micros(200));
    }
}

/// A pty whose slave is reached through `dir/name` (a symlink, as the simulator makes them).
/// The test keeps the slave open so writes never see a hung-up line before sensing opens it.
struct Pty {
    master: TTYPort,
    _slave: TTYPort,
}

/// `pty_pair` leaves both ends inheritable: without this, the spawned apf-sensing would hold
/// a copy of the master and never see the device hang up.
fn close_on_exec(port: &TTYPort) {
    use std::os::fd::AsRawFd;
    // SAFETY: fcntl on a file descriptor owned by `port`, alive for the call.
    let rc = unsafe { libc::fcntl(port.as_raw_fd(), libc::F_SETFD, libc::FD_CLOEXEC) };
    assert_eq!(rc, 0, "fcntl(FD_CLOEXEC)");
}

fn pty_at(link: &Path) -> Pty {
    let (mut master, path, slave) = pty_pair().unwrap();
    close_on_exec(&master);
    close_on_exec(&slave);
    master.set_timeout(Duration::from_secs(2)).unwrap();
    let tmp = link.with_extension("new");
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(&path, &tmp).unwrap();
    std::fs::rename(&tmp, link).unwrap();
    Pty {
        master,
        _slave: slave,
    }
}

/// IMU frame with device time `ms`; every field depends on `ms`, so a published sample
/// identifies its frame.
fn frame(ms: u32) -> Hi91 {
    let f = (ms % 997) as f32;
    Hi91 {
        main_status: 0x0100,
        temperature_c: 31,
        pressure_pa: 101_000.0,
        system_time_ms: ms,
        acc_g: [0.001 * f, -0.25, 1.0],
        gyr_dps: [90.0, -0.01 * f, 0.5],
        mag_ut: [10.0, 20.0, 30.0],
        roll_deg: 1.0,
        pitch_deg: -2.0,
        yaw_deg: 0.1 * f,
        quat_wxyz: [0.5, 0.5, -0.5, 0.001 * f],
    }
}

/// The IMU device: writes `frame(first_ms + 2 k)` every 2 ms until stopped, then hands the pty
/// back. A write that times out (nobody reads yet) drops that frame, as a device would.
struct Streamer {
    stop: Arc<AtomicBool>,
    thread: JoinHandle<(Pty, u32)>,
}

fn stream(mut pty: Pty, first_ms: u32) -> Streamer {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    let thread = std::thread::spawn(move || {
        let mut ms = first_ms;
        while !s.load(Ordering::Relaxed) {
            let _ = pty.master.write_all(&encode_hi91_frame(&frame(ms)));
            ms += 2;
            std::thread::sleep(Duration::from_millis(2));
        }
        (pty, ms)
    });
    Streamer { stop, thread }
}

impl Streamer {
    fn finish(self) -> (Pty, u32) {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.join().unwrap()
    }
}

struct Rx {
    imu: Subscriber<ImuSample>,
    heartbeat: Subscriber<Heartbeat>,
    latency: Subscriber<LatencySnapshot>,
    _bus: Bus,
}

impl Rx {
    fn new(root: &str) -> Rx {
        let bus = Bus::new(root, "sensing-test").unwrap();
        Rx {
            imu: bus.imu().unwrap().subscriber(512).unwrap(),
            heartbeat: bus.heartbeat().unwrap().subscriber(512).unwrap(),
            latency: bus.latency().unwrap().subscriber(512).unwrap(),
            _bus: bus,
        }
    }

    fn samples(&self, n: usize) -> Vec<ImuSample> {
        let mut got = Vec::new();
        wait_for(&format!("{n} IMU samples"), || {
            while let Some(m) = self.imu.recv().unwrap() {
                got.push(m);
            }
            (got.len() >= n).then_some(())
        });
        got
    }

    fn drain_imu(&self) -> Vec<ImuSample> {
        let mut got = Vec::new();
        while let Some(m) = self.imu.recv().unwrap() {
            got.push(m);
        }
        got
    }

    /// Waits for a heartbeat of the sensing process in `state`.
    fn heartbeat_state(&self, state: u32) -> Heartbeat {
        wait_for(
            &format!("heartbeat {}", heartbeat_state::name(state)),
            || {
                while let Some(h) = self.heartbeat.recv().unwrap() {
                    if h.process_name() == "sensing" && h.state == state {
                        return Some(h);
                    }
                }
                None
            },
        )
    }
}

fn expected(ms: u32) -> devices::imu::ImuMeasurement {
    frame(ms).to_sample()
}

fn ms_of(s: &ImuSample) -> u32 {
    assert_eq!(s.device_time_us % 1000, 0);
    (s.device_time_us / 1000) as u32
}

fn assert_matches_frame(s: &ImuSample) {
    let e = expected(ms_of(s));
    assert_eq!(s.accel_m_s2, e.accel_mps2, "{s:?}");
    assert_eq!(s.gyro_rad_s, e.gyro_radps, "{s:?}");
    assert_eq!(s.quat_wxyz, e.quat_wxyz, "{s:?}");
}

fn dir() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

#[test]
fn frames_at_500_hz_arrive_in_shared_memory_with_their_values_and_stamps() {
    let root = unique_root("values");
    let rx = Rx::new(&root);
    let d = dir();
    let link = d.path().join("imu");
    let device = stream(pty_at(&link), 1000);
    let started = monotonic_ns();
    let sensing = Sensing::spawn(&root, &["--imu", link.to_str().unwrap()]);

    let got = rx.samples(300);
    let (_pty, _) = device.finish();
    let first = ms_of(&got[0]);
    for (k, s) in got.iter().enumerate() {
        // Every frame, in order, none lost, none invented.
        assert_eq!(ms_of(s), first + 2 * k as u32, "sample {k}");
        assert_matches_frame(s);
        assert_eq!((s.crc_errors, s.framing_errors), (0, 0));
        let h = s.header;
        assert_eq!(h.publisher, PublisherId::SENSING);
        assert_eq!(h.layout_version, LAYOUT_VERSION);
        assert_eq!(h.seq, got[0].header.seq + k as u64);
        assert!(started <= h.sample_time_ns && h.sample_time_ns <= h.publish_time_ns);
    }
    // SI units, checked by hand once: 1 G = 9.8 m/s², 90 °/s = π/2 rad/s.
    assert_eq!(got[0].accel_m_s2[2], 9.8);
    assert!((got[0].gyro_rad_s[0] - std::f32::consts::FRAC_PI_2).abs() < 1e-6);

    rx.heartbeat_state(heartbeat_state::RUNNING);
    let snap = wait_for("an imu_publish latency snapshot", || {
        while let Some(l) = rx.latency.recv().unwrap() {
            if l.stage_name() == sensing::stages::IMU_PUBLISH && l.count > 0 {
                return Some(l);
            }
        }
        None
    });
    assert!(snap.min_ns <= snap.p50_ns && snap.p50_ns <= snap.max_ns);
    assert_eq!(snap.header.publisher, PublisherId::SENSING);

    let (status, stderr) = sensing.terminate();
    assert!(status.success(), "{status:?}\n{stderr}");
    assert!(stderr.contains("IMU samples published"), "{stderr}");
    rx.heartbeat_state(heartbeat_state::STOPPING);
}

/// The scripted stretch of the corrupt-input test, with what the driver's decoder makes of it.
struct Script {
    /// Byte chunks, written 2 ms apart.
    chunks: Vec<Vec<u8>>,
    valid_ms: Vec<u32>,
    injected_crc: u64,
    injected_framing: u64,
}

fn corrupt_script() -> Script {
    let mut chunks = Vec::new();
    let mut ms = 100_000u32;
    let mut next = || {
        ms += 2;
        ms
    };
    let mut rng = 0x1234_5678u32;
    let mut garbage = |n: usize| -> Vec<u8> {
        (0..n)
            .map(|_| {
                rng = rng.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (rng >> 24) as u8
            })
            .collect()
    };
    let (mut injected_crc, mut injected_framing) = (0, 0);
    for round in 0..20u32 {
        chunks.push(encode_hi91_frame(&frame(next())).to_vec());
        // A CRC error: one payload bit flipped.
        let mut bad = encode_hi91_frame(&frame(next()));
        bad[6 + 20 + (round as usize % 40)] ^= 0x04;
        chunks.push(bad.to_vec());
        injected_crc += 1;
        chunks.push(garbage(1 + round as usize * 7));
        // A framing error: an impossible length.
        let mut long = encode_hi91_frame(&frame(next())).to_vec();
        long[2..4].copy_from_slice(&600u16.to_le_bytes());
        chunks.push(long);
        injected_framing += 1;
        // A frame cut short, then a valid one right behind it.
        let cut = encode_hi91_frame(&frame(next()));
        let mut c = cut[..30].to_vec();
        c.extend_from_slice(&encode_hi91_frame(&frame(next())));
        chunks.push(c);
        // An unknown (CRC-valid) packet and a CRC-valid 0x91 with a NaN: never published.
        let mut unknown = [0u8; 40];
        let n = encode_frame(&[0x81; 12], &mut unknown).unwrap();
        chunks.push(unknown[..n].to_vec());
        let mut nan = frame(next());
        nan.gyr_dps[1] = f32::NAN;
        chunks.push(encode_hi91_frame(&nan).to_vec());
    }
    for _ in 0..5 {
        chunks.push(encode_hi91_frame(&frame(next())).to_vec());
    }
    let mut dec = Decoder::new();
    let mut valid_ms = Vec::new();
    for c in &chunks {
        dec.decode(c, |Packet::Hi91(p)| {
            if p.gyr_dps.iter().all(|v| v.is_finite()) {
                valid_ms.push(p.system_time_ms)
            }
        });
    }
    Script {
        chunks,
        valid_ms,
        injected_crc,
        injected_framing,
    }
}

#[test]
fn corrupt_frames_and_garbage_are_counted_and_dropped_never_published() {
    let root = unique_root("corrupt");
    let rx = Rx::new(&root);
    let d = dir();
    let link = d.path().join("imu");
    let device = stream(pty_at(&link), 1000);
    let sensing = Sensing::spawn(&root, &["--imu", link.to_str().unwrap()]);
    rx.samples(1);
    let (mut pty, _) = device.finish();
    rx.drain_imu();
    let script = corrupt_script();
    for c in &script.chunks {
        pty.master.write_all(c).unwrap();
        std::thread::sleep(Duration::from_millis(2));
    }
    let n = script.valid_ms.len();
    let mut got = Vec::new();
    wait_for("every valid frame of the script", || {
        got.extend(rx.drain_imu().into_iter().filter(|s| ms_of(s) >= 100_000));
        (got.len() >= n).then_some(())
    });
    let ms: Vec<u32> = got.iter().map(ms_of).collect();
    assert_eq!(ms, script.valid_ms, "exactly the valid frames, in order");
    for s in &got {
        assert_matches_frame(s);
        assert!(s.gyro_rad_s.iter().all(|v| v.is_finite()));
    }
    // The counters the driver keeps, as published with the last sample.
    let mut dec = Decoder::new();
    for c in &script.chunks {
        dec.decode(c, |_| {});
    }
    let st = dec.stats();
    let last = got.last().unwrap();
    assert_eq!(u64::from(last.crc_errors), st.crc_errors);
    assert_eq!(
        u64::from(last.framing_errors),
        st.framing_errors + st.unknown_packets
    );
    assert!(st.crc_errors >= script.injected_crc);
    assert!(st.framing_errors >= script.injected_framing);
    // Counters only grow along the stream.
    for w in got.windows(2) {
        assert!(w[0].crc_errors <= w[1].crc_errors);
        assert!(w[0].framing_errors <= w[1].framing_errors);
    }
    let (status, stderr) = sensing.terminate();
    assert!(status.success(), "{stderr}");
    assert!(stderr.contains("non-finite"), "{stderr}");
}

#[test]
fn a_lost_link_stops_publishing_and_a_new_device_at_the_path_is_picked_up() {
    let root = unique_root("reopen");
    let rx = Rx::new(&root);
    let d = dir();
    let link = d.path().join("imu");
    let device = stream(pty_at(&link), 1000);
    let mut sensing = Sensing::spawn(&root, &["--imu", link.to_str().unwrap()]);
    rx.samples(20);
    // The device goes away: both ends of its pty close, the path dangles.
    let (pty, _) = device.finish();
    drop(pty);
    std::fs::remove_file(&link).unwrap();
    rx.heartbeat_state(heartbeat_state::IMU_LINK_LOST);
    let before = rx.drain_imu();
    assert!(before.iter().all(|s| ms_of(s) < 50_000));
    // While it is gone (observed over three heartbeats), nothing is published.
    for _ in 0..3 {
        rx.heartbeat_state(heartbeat_state::IMU_LINK_LOST);
    }
    assert!(
        rx.drain_imu().is_empty(),
        "published while the link was down"
    );
    assert!(sensing.alive());
    // A restarted device (its clock from zero) appears at the same path.
    let device = stream(pty_at(&link), 50_000);
    let after = rx.samples(20);
    let first = ms_of(&after[0]);
    assert!(first >= 50_000, "{first}");
    for (k, s) in after.iter().enumerate() {
        assert_eq!(ms_of(s), first + 2 * k as u32);
        assert_matches_frame(s);
    }
    rx.heartbeat_state(heartbeat_state::RUNNING);
    let _ = device.finish();
    let (status, stderr) = sensing.terminate();
    assert!(status.success(), "{stderr}");
    assert!(stderr.contains("link lost"), "{stderr}");
}

#[test]
fn a_device_that_never_appears_is_a_clear_error() {
    let root = unique_root("missing");
    let d = dir();
    let path = d.path().join("imu");
    let sensing = Sensing::spawn(
        &root,
        &["--imu", path.to_str().unwrap(), "--imu-wait", "0.2"],
    );
    let (status, stderr) = sensing.wait();
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert!(stderr.contains(path.to_str().unwrap()), "{stderr}");
    assert!(stderr.contains("does not exist"), "{stderr}");
}

#[test]
fn a_bad_joystick_mapping_names_its_file() {
    let root = unique_root("badmap");
    let d = dir();
    let map = d.path().join("pad.toml");
    std::fs::write(&map, "[vx]\naxis = 1\n").unwrap();
    let sensing = Sensing::spawn(
        &root,
        &[
            "--imu",
            "/dev/null",
            "--joystick",
            "/dev/null",
            "--joystick-map",
            map.to_str().unwrap(),
        ],
    );
    let (status, stderr) = sensing.wait();
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("pad.toml"), "{stderr}");
}

fn js(kind: JsEventKind, number: u8, value: i16, init: bool) -> [u8; 8] {
    JsEvent {
        time_ms: 7,
        value,
        kind,
        init,
        number,
    }
    .to_bytes()
}

#[test]
fn joystick_events_are_mapped_and_published_and_a_lost_pad_reads_disconnected() {
    let root = unique_root("joy");
    let bus = Bus::new(&root, "sensing-test").unwrap();
    let joy = bus.joystick().unwrap().subscriber(512).unwrap();
    let d = dir();
    let imu_link = d.path().join("imu");
    let pad_link = d.path().join("joystick");
    let map = d.path().join("pad.toml");
    std::fs::write(
        &map,
        "[vx]\naxis = 4\nscale = 2.0\ninvert = true\ndeadzone = 0.0\n\
         [vy]\naxis = 0\nscale = 0.5\n\
         [yaw_rate]\naxis = 3\nscale = 1.0\n\
         [buttons]\nenable = 5\nestop = 6\nmode = 7\n",
    )
    .unwrap();
    let device = stream(pty_at(&imu_link), 1000);
    let mut pad = pty_at(&pad_link);
    let sensing = Sensing::spawn(
        &root,
        &[
            "--imu",
            imu_link.to_str().unwrap(),
            "--joystick",
            pad_link.to_str().unwrap(),
            "--joystick-map",
            map.to_str().unwrap(),
        ],
    );
    let next = |pred: &dyn Fn(&JoystickState) -> bool, what: &str| {
        wait_for(what, || {
            while let Some(s) = joy.recv().unwrap() {
                if pred(&s) {
                    return Some(s);
                }
            }
            None
        })
    };
    next(&|s| s.connected == 1, "a connected joystick state");
    // Initial state (e-stop held at open), then a stick and the enable button.
    pad.master
        .write_all(&js(JsEventKind::Button, 6, 1, true))
        .unwrap();
    next(&|s| s.buttons == buttons::ESTOP, "e-stop held at open");
    let mut events = Vec::new();
    events.extend(js(JsEventKind::Button, 6, 0, false));
    events.extend(js(JsEventKind::Axis, 4, -16384, false));
    events.extend(js(JsEventKind::Button, 5, 1, false));
    pad.master.write_all(&events).unwrap();
    let s = next(
        &|s| s.buttons == buttons::ENABLE && s.vx_m_s != 0.0,
        "stick and enable",
    );
    // Inverted axis 4, half deflection (16384 / 32767), scale 2 m/s.
    assert!((s.vx_m_s - 2.0 * 16384.0 / 32767.0).abs() < 1e-5, "{s:?}");
    assert_eq!((s.vy_m_s, s.yaw_rate_rad_s, s.connected), (0.0, 0.0, 1));
    assert_eq!(s.header.publisher, PublisherId::SENSING);
    // The pad goes away.
    drop(pad);
    std::fs::remove_file(&pad_link).unwrap();
    let s = next(&|s| s.connected == 0, "a disconnected joystick state");
    assert_eq!((s.vx_m_s, s.buttons), (0.0, 0));
    let _ = device.finish();
    let (status, stderr) = sensing.terminate();
    assert!(status.success(), "{stderr}");
}
