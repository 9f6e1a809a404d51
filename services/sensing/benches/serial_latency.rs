//! Latency of the serial IMU path at 500 Hz: a device played by this process writes HiPNUC
//! frames into a real pty, `apf-sensing` (another process) reads them with the real driver and
//! publishes them on real iceoryx2 shared memory, a subscriber here receives them.
//!
//! Stamps, all `CLOCK_MONOTONIC` (one clock across processes): `write` just before the
//! device's `write(2)`; the sample's header `sample_time_ns` (the driver's read returned in
//! apf-sensing) and `publish_time_ns` (handed to shared memory); `receive` when the
//! subscriber here got it (it polls every ~20 µs, so this adds the polling delay). Each frame
//! carries its index as the device time, which is how a sample finds its write stamp.
//!
//! Baseline in the same run: the same frames through a pty to a plain reader thread opened
//! like the driver opens a device (raw, blocking read with a timeout), no decoder, no shared
//! memory: the kernel's pty write → read latency on this machine right now.
//!
//! Each path also records how contended the machine was while it ran (steal, and CPU used
//! outside this process and apf-sensing, [`rt::host::Contention`]), printed under the table.
//!
//! `cargo bench -p sensing --bench serial_latency -- [--frames N] [--cpu C] [--priority P]`
//! (`--cpu`/`--priority` go to apf-sensing's IMU thread).

use devices::hipnuc::{HI91_FRAME_LEN, Hi91, encode_hi91_frame};
use devices::serial::{TTYPort, open_serial, pty_pair};
use hdrhistogram::Histogram;
use rt::clock::MonotonicClock;
use rt::host::{Contention, Machine};
use rt::periodic::PeriodicLoop;
use serialport::SerialPort as _;
use shm_types::{Bus, monotonic_ns};
use std::io::{Read, Write};
use std::os::fd::AsRawFd;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// What to run.
#[derive(Debug, Clone)]
pub struct Options {
    /// Frames measured per path (500 per second).
    pub frames: usize,
    /// apf-sensing's IMU thread CPU.
    pub cpu: Option<usize>,
    /// apf-sensing's IMU thread SCHED_FIFO priority.
    pub priority: Option<u8>,
}

/// Histograms of one run, ns.
#[derive(Debug)]
pub struct Results {
    /// Baseline: device write → reader's read returned, raw pty.
    pub pty_baseline: Histogram<u64>,
    /// Device write → the driver's read returned (sample_time_ns).
    pub arrival: Histogram<u64>,
    /// Device write → published in shared memory (publish_time_ns).
    pub published: Histogram<u64>,
    /// Device write → received by the subscriber here.
    pub received: Histogram<u64>,
    /// Frames written but never received on the sensing path.
    pub missing: usize,
    /// How contended the machine was during the baseline (`None`: `/proc` unreadable).
    pub baseline_contention: Option<Contention>,
    /// How contended the machine was during the sensing path, apf-sensing's start to its
    /// exit (`None`: `/proc` unreadable).
    pub sensing_contention: Option<Contention>,
}

const PERIOD_NS: u64 = 2_000_000;
const WATCHDOG: Duration = Duration::from_secs(60);
/// Device times of the warm-up frames (written until apf-sensing reads): never measured.
const WARMUP_MS: u32 = 1 << 30;

fn frame(index: u32) -> [u8; HI91_FRAME_LEN] {
    encode_hi91_frame(&Hi91 {
        system_time_ms: index,
        acc_g: [0.0, 0.0, 1.0],
        quat_wxyz: [1.0, 0.0, 0.0, 0.0],
        ..Hi91::default()
    })
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("static bounds")
}

fn close_on_exec(port: &TTYPort) {
    // SAFETY: fcntl on a file descriptor owned by `port`, alive for the call.
    unsafe { libc::fcntl(port.as_raw_fd(), libc::F_SETFD, libc::FD_CLOEXEC) };
}

/// Writes `frames` frames at 500 Hz on absolute deadlines, stamping each just before its
/// write into `stamps[i]`.
fn play(master: &mut TTYPort, stamps: &[AtomicU64]) {
    let mut lp = PeriodicLoop::new(MonotonicClock, PERIOD_NS);
    for (i, stamp) in stamps.iter().enumerate() {
        lp.wait_next();
        let f = frame(i as u32);
        stamp.store(monotonic_ns(), Ordering::Release);
        master.write_all(&f).expect("device write");
    }
}

fn baseline(frames: usize) -> Histogram<u64> {
    let (mut master, path, slave) = pty_pair().expect("pty");
    master.set_timeout(Duration::from_secs(2)).unwrap();
    let mut port = open_serial(&path, 921_600, Duration::from_millis(20)).expect("open pty");
    drop(slave);
    let stamps: Arc<Vec<AtomicU64>> = Arc::new((0..frames).map(|_| AtomicU64::new(0)).collect());
    let s = stamps.clone();
    let reader = std::thread::spawn(move || {
        let mut h = histogram();
        let mut total = 0usize;
        let mut buf = [0u8; 256];
        let deadline = Instant::now() + WATCHDOG;
        while total < frames * HI91_FRAME_LEN && Instant::now() < deadline {
            match port.read(&mut buf) {
                Ok(n) => {
                    let now = monotonic_ns();
                    let before = total / HI91_FRAME_LEN;
                    total += n;
                    for i in before..total / HI91_FRAME_LEN {
                        let w = s[i].load(Ordering::Acquire);
                        h.record(now.saturating_sub(w).max(1)).unwrap();
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => panic!("baseline read: {e}"),
            }
        }
        h
    });
    play(&mut master, &stamps);
    reader.join().expect("baseline reader")
}

struct Guard(Child);
impl Drop for Guard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn sensing_path(
    opts: &Options,
    binary: &str,
) -> (Histogram<u64>, Histogram<u64>, Histogram<u64>, usize) {
    let (mut master, path, slave) = pty_pair().expect("pty");
    close_on_exec(&master);
    close_on_exec(&slave);
    master.set_timeout(Duration::from_secs(2)).unwrap();
    let root = format!("apf-bench-serial-{}", std::process::id());
    let bus = Bus::new(&root, "bench-sub").expect("bus");
    let sub = bus.imu().unwrap().subscriber(512).unwrap();
    let mut cmd = Command::new(binary);
    cmd.env("APF_BUS", &root)
        .env("RUST_LOG", "warn")
        .args(["--imu", &path])
        .stdout(Stdio::null())
        .stderr(Stdio::inherit());
    if let Some(c) = opts.cpu {
        cmd.args(["--cpu", &c.to_string()]);
    }
    if let Some(p) = opts.priority {
        cmd.args(["--priority", &p.to_string()]);
    }
    let _child = Guard(cmd.spawn().expect("spawn apf-sensing"));

    // Warm-up: frames until the first sample comes back (apf-sensing started and reads).
    let deadline = Instant::now() + WATCHDOG;
    let mut k = 0;
    loop {
        master.write_all(&frame(WARMUP_MS + k)).unwrap();
        k += 1;
        std::thread::sleep(Duration::from_millis(2));
        if sub.recv().unwrap().is_some() {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "watchdog: apf-sensing never published"
        );
    }
    let frames = opts.frames;
    let stamps: Arc<Vec<AtomicU64>> = Arc::new((0..frames).map(|_| AtomicU64::new(0)).collect());
    let done = Arc::new(AtomicBool::new(false));
    // The subscriber stays on this thread (iceoryx2 ports are not Send); the device plays on
    // another.
    let (s, d) = (stamps.clone(), done.clone());
    let player = std::thread::spawn(move || {
        play(&mut master, &s);
        d.store(true, Ordering::Relaxed);
        master
    });
    let (mut arrival, mut published, mut received) = (histogram(), histogram(), histogram());
    let mut seen = 0usize;
    let mut quiet_since: Option<Instant> = None;
    while seen < frames {
        match sub.recv().unwrap() {
            Some(m) => {
                let now = monotonic_ns();
                quiet_since = None;
                let i = (m.device_time_us / 1000) as usize;
                if i >= frames {
                    continue; // a warm-up frame
                }
                let w = stamps[i].load(Ordering::Acquire);
                let h = m.header;
                arrival
                    .record(h.sample_time_ns.saturating_sub(w).max(1))
                    .unwrap();
                published
                    .record(h.publish_time_ns.saturating_sub(w).max(1))
                    .unwrap();
                received.record(now.saturating_sub(w).max(1)).unwrap();
                seen += 1;
            }
            None => {
                // After the device finished, 1 s without a sample ends the wait.
                if done.load(Ordering::Relaxed) {
                    let q = *quiet_since.get_or_insert_with(Instant::now);
                    if q.elapsed() > Duration::from_secs(1) {
                        break;
                    }
                }
                std::thread::sleep(Duration::from_micros(20));
            }
        }
    }
    let _master = player.join().expect("device player");
    (arrival, published, received, frames - seen)
}

/// Runs the baseline, then the sensing path, with the apf-sensing binary at `binary`.
pub fn run(opts: &Options, binary: &str) -> Results {
    let (pty_baseline, baseline_contention) =
        rt::host::measured("serial_latency", || baseline(opts.frames));
    // apf-sensing is started and reaped inside, so the window holds its whole life.
    let ((arrival, published, received, missing), sensing_contention) =
        rt::host::measured("serial_latency", || sensing_path(opts, binary));
    Results {
        pty_baseline,
        arrival,
        published,
        received,
        missing,
        baseline_contention,
        sensing_contention,
    }
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1e3
}

/// The report table.
pub fn report(opts: &Options, r: &Results) -> String {
    let mut out = format!(
        "serial IMU path at 500 Hz, {} frames per path, apf-sensing cpu {:?} priority {:?}\n\
         machine: {}\n\
         {:<44} {:>7} {:>9} {:>9} {:>9} {:>9}\n",
        opts.frames,
        opts.cpu,
        opts.priority,
        Machine::describe(),
        "stage (from the device's write)",
        "count",
        "p50 µs",
        "p99 µs",
        "p99.9 µs",
        "max µs"
    );
    for (name, h) in [
        ("baseline: raw pty write -> read", &r.pty_baseline),
        ("driver read returned (sample_time)", &r.arrival),
        ("published in shm (publish_time)", &r.published),
        ("received by subscriber (20 us poll)", &r.received),
    ] {
        out += &format!(
            "{:<44} {:>7} {:>9.1} {:>9.1} {:>9.1} {:>9.1}\n",
            name,
            h.len(),
            us(h.value_at_quantile(0.5)),
            us(h.value_at_quantile(0.99)),
            us(h.value_at_quantile(0.999)),
            us(h.max())
        );
    }
    out += &format!("frames lost on the sensing path: {}\n", r.missing);
    for (path, c) in [
        ("baseline", &r.baseline_contention),
        ("sensing path", &r.sensing_contention),
    ] {
        out += &match c {
            Some(c) => format!("contention ({path}): {c}\n"),
            None => format!("contention ({path}): unknown (/proc/stat unreadable)\n"),
        };
    }
    if [&r.baseline_contention, &r.sensing_contention]
        .into_iter()
        .flatten()
        .any(|c| c.contended)
    {
        out += rt::host::CONTENDED_NOTE;
        out.push('\n');
    }
    out
}

fn parse_args() -> Options {
    let mut opts = Options {
        frames: 5000,
        cpu: None,
        priority: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{a} needs a value"));
        match a.as_str() {
            "--frames" => opts.frames = value().parse().expect("--frames N"),
            "--cpu" => opts.cpu = Some(value().parse().expect("--cpu N")),
            "--priority" => opts.priority = Some(value().parse().expect("--priority P")),
            // cargo bench passes --bench; other harness flags are ignored too.
            _ => {}
        }
    }
    opts
}

#[allow(dead_code)] // the smoke test includes this file and calls run() instead
fn main() {
    let opts = parse_args();
    let r = run(&opts, env!("CARGO_BIN_EXE_apf-sensing"));
    print!("{}", report(&opts, &r));
}
