//! The IMU side: open the serial device (waiting for it to appear), read frames with the
//! driver, turn each valid one into a [`shm_types::ImuSample`] and publish it; on link loss
//! stop publishing and keep reopening.
//!
//! The link ([`ImuStage`], a stage of the `rt` harness) runs on the real-time thread: after start-up it does not allocate,
//! lock or log. What happens is reported through the atomics of [`ImuStatus`], which the main
//! thread reads, logs and publishes.

use anyhow::Context as _;
use devices::imu::{HipnucImu, Imu, ImuReading};
use devices::serial::{TTYPort, open_serial};
use devices::{DeviceError as _, ErrorKind, LinkStats};
use rt::clock::Clock;
use rt::latency::StageRecorder;
use rt::stage::{Flow, Stage, Tick};
use shm_types::{ImuSample, Publisher};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use crate::heartbeat_state;

/// How the IMU link is run.
#[derive(Debug, Clone)]
pub struct ImuLinkOptions {
    /// Serial device (`/dev/ttyUSB0`, a simulator's `DIR/imu`).
    pub path: PathBuf,
    /// Baud rate (ignored by USB CDC and ptys).
    pub baud: u32,
    /// The driver's read timeout: the longest the loop blocks before it looks at the stop
    /// flag and the stale limit again.
    pub read_timeout: Duration,
    /// No valid frame for this long: [`heartbeat_state::IMU_STALE`].
    pub stale_after: Duration,
    /// Pause between reopen attempts after the link was lost.
    pub reopen_every: Duration,
}

impl ImuLinkOptions {
    /// Defaults for `path`: 921600 baud, 20 ms read timeout, stale after 50 ms, reopen every
    /// 100 ms.
    pub fn new(path: impl Into<PathBuf>) -> Self {
        ImuLinkOptions {
            path: path.into(),
            baud: devices::imu::HIPNUC_DEFAULT_BAUD,
            read_timeout: Duration::from_millis(20),
            stale_after: Duration::from_millis(50),
            reopen_every: Duration::from_millis(100),
        }
    }

    /// Opens the device once.
    pub fn open(&self) -> anyhow::Result<HipnucImu<TTYPort>> {
        let path = self.path.to_str().with_context(|| {
            format!("IMU device path {} is not valid UTF-8", self.path.display())
        })?;
        let port = open_serial(path, self.baud, self.read_timeout)?;
        Ok(HipnucImu::new(port, self.read_timeout))
    }

    /// Opens the device, retrying until it appears and opens or `wait` has passed (or `stop`
    /// is set). The error names the device and says what was tried.
    pub fn open_waiting(
        &self,
        wait: Duration,
        stop: &AtomicBool,
    ) -> anyhow::Result<HipnucImu<TTYPort>> {
        let started = Instant::now();
        loop {
            let err = match self.open() {
                Ok(imu) => return Ok(imu),
                Err(e) => e,
            };
            if stop.load(Ordering::Relaxed) {
                anyhow::bail!(
                    "stopped while waiting for the IMU device {}",
                    self.path.display()
                );
            }
            if started.elapsed() >= wait {
                let why = if exists(&self.path) {
                    format!("it exists but does not open: {err:#}")
                } else {
                    "it does not exist (is the USB IMU plugged in, or the simulator running?)"
                        .to_string()
                };
                anyhow::bail!(
                    "IMU device {} not ready within {:.1} s (--imu-wait): {why}",
                    self.path.display(),
                    wait.as_secs_f64()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// Follows symlinks: a dangling `DIR/imu` link does not exist.
fn exists(path: &Path) -> bool {
    std::fs::metadata(path).is_ok()
}

/// What the IMU thread reports, for the main thread's log, heartbeat and tests.
#[derive(Debug, Default)]
pub struct ImuStatus {
    /// A [`heartbeat_state`] code.
    pub state: AtomicU32,
    /// Valid frames decoded, since start (all links).
    pub frames: AtomicU64,
    /// Samples published.
    pub published: AtomicU64,
    /// Frames dropped for a bad CRC.
    pub crc_errors: AtomicU64,
    /// Frames dropped for impossible framing (length) or of an unhandled packet type.
    pub framing_errors: AtomicU64,
    /// Bytes skipped while looking for a frame start.
    pub discarded_bytes: AtomicU64,
    /// CRC-valid frames dropped because a value was not finite.
    pub non_finite: AtomicU64,
    /// Samples that could not be handed to shared memory.
    pub publish_errors: AtomicU64,
    /// Times the link was lost.
    pub link_losses: AtomicU64,
}

impl ImuStatus {
    /// The current [`heartbeat_state`] code.
    pub fn state(&self) -> u32 {
        self.state.load(Ordering::Relaxed)
    }

    fn set_counters(&self, s: &LinkStats) {
        self.frames.store(s.frames, Ordering::Relaxed);
        self.crc_errors.store(s.crc_errors, Ordering::Relaxed);
        self.framing_errors
            .store(s.framing_errors + s.unknown, Ordering::Relaxed);
        self.discarded_bytes
            .store(s.discarded_bytes, Ordering::Relaxed);
    }
}

/// Link counters summed over every driver instance (a reopen starts a new driver at zero), so
/// the published counts only grow.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkTotals {
    closed: LinkStats,
}

impl LinkTotals {
    /// Adds the final counters of a driver that is being dropped.
    pub fn absorb(&mut self, s: LinkStats) {
        self.closed = self.with(s);
    }

    /// The totals including the live driver's counters `s`.
    pub fn with(&self, s: LinkStats) -> LinkStats {
        let c = &self.closed;
        LinkStats {
            frames: c.frames + s.frames,
            crc_errors: c.crc_errors + s.crc_errors,
            framing_errors: c.framing_errors + s.framing_errors,
            unknown: c.unknown + s.unknown,
            rejected: c.rejected + s.rejected,
            lost: c.lost + s.lost,
            discarded_bytes: c.discarded_bytes + s.discarded_bytes,
        }
    }
}

/// Extends the device's 32-bit millisecond clock (it wraps after 49.7 days) to microseconds
/// that keep counting. A backwards step of less than half the range is the device restarting
/// or re-synchronising, not a wrap, and is passed through.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeviceClock {
    last_ms: Option<u32>,
    wraps: u64,
}

impl DeviceClock {
    /// The extended device time of a frame stamped `ms`, in microseconds.
    pub fn extend(&mut self, ms: u32) -> u64 {
        if let Some(last) = self.last_ms
            && ms < last
            && last - ms > u32::MAX / 2
        {
            self.wraps += 1;
        }
        self.last_ms = Some(ms);
        ((self.wraps << 32) + u64::from(ms)) * 1000
    }

    /// Forget the history (a new device or a restarted one).
    pub fn reset(&mut self) {
        *self = DeviceClock::default();
    }
}

/// The bus message for one reading, or `None` if a value is not finite (such a frame passed
/// its CRC, so the device itself sent it; it is dropped all the same).
pub fn to_message(
    reading: &ImuReading,
    device_time_us: u64,
    totals: &LinkStats,
) -> Option<ImuSample> {
    let s = &reading.sample;
    let finite = s
        .quat_wxyz
        .iter()
        .chain(&s.gyro_radps)
        .chain(&s.accel_mps2)
        .all(|v| v.is_finite());
    if !finite {
        return None;
    }
    Some(ImuSample {
        quat_wxyz: s.quat_wxyz,
        gyro_rad_s: s.gyro_radps,
        accel_m_s2: s.accel_mps2,
        device_time_us,
        crc_errors: saturate(totals.crc_errors),
        framing_errors: saturate(totals.framing_errors + totals.unknown),
        ..Default::default()
    })
}

fn saturate(v: u64) -> u32 {
    u32::try_from(v).unwrap_or(u32::MAX)
}

/// The IMU link as a [`Stage`]: each tick one read with the driver (blocking up to the read
/// timeout), a valid sample published at once with frame arrival → publish recorded into the
/// latency stage; when the link is lost, each tick one pause of `opts.reopen_every` and one
/// call of `reopen`, until it returns a driver again. Run it free-running
/// ([`rt::stage::Driver::free_running`]): the device paces it. It ends at the first tick
/// after a stop request. Never allocates, locks or logs (as long as `reopen` does not while
/// the link is up, which it is not called for).
pub struct ImuStage<I, R> {
    opts: ImuLinkOptions,
    imu: Option<I>,
    reopen: R,
    publisher: Publisher<ImuSample>,
    latency: StageRecorder,
    status: Arc<ImuStatus>,
    totals: LinkTotals,
    clock: DeviceClock,
    last_valid_ns: u64,
    stale_ns: u64,
}

impl<I, R> core::fmt::Debug for ImuStage<I, R> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("ImuStage")
            .field("path", &self.opts.path)
            .field("open", &self.imu.is_some())
            .field("totals", &self.totals)
            .finish_non_exhaustive()
    }
}

impl<I: Imu, R: FnMut() -> Option<I>> ImuStage<I, R> {
    /// The stage over the open driver `imu` (`None`: the link is down, reopen first),
    /// publishing with `publisher`, reporting through `status`.
    pub fn new(
        opts: ImuLinkOptions,
        imu: Option<I>,
        reopen: R,
        publisher: Publisher<ImuSample>,
        latency: StageRecorder,
        status: Arc<ImuStatus>,
    ) -> Self {
        let stale_ns = opts.stale_after.as_nanos().min(u128::from(u64::MAX)) as u64;
        ImuStage {
            opts,
            imu,
            reopen,
            publisher,
            latency,
            status,
            totals: LinkTotals::default(),
            clock: DeviceClock::default(),
            last_valid_ns: 0,
            stale_ns,
        }
    }

    fn set_state(&self, state: u32) {
        self.status.state.store(state, Ordering::Relaxed);
    }

    /// The link is down: wait, try once to reopen.
    fn reopen_step<C: Clock>(&mut self, clock: &C) {
        let pause = self.opts.reopen_every.as_nanos().min(u128::from(u64::MAX)) as u64;
        clock.sleep_until(clock.now_ns().saturating_add(pause));
        if let Some(d) = (self.reopen)() {
            self.imu = Some(d);
            self.clock.reset();
            self.last_valid_ns = clock.now_ns();
            self.set_state(heartbeat_state::WAITING_FOR_IMU);
        }
    }

    /// One valid reading: published unless a value is not finite.
    fn publish(&mut self, reading: &ImuReading, stats: &LinkStats, now_ns: u64) {
        let device_us = self.clock.extend(reading.sample.device_time_ms);
        let Some(msg) = to_message(reading, device_us, stats) else {
            self.status.non_finite.fetch_add(1, Ordering::Relaxed);
            return;
        };
        match self.publisher.publish(msg, reading.host_time_ns) {
            Ok(h) => {
                self.latency
                    .record(h.publish_time_ns.saturating_sub(reading.host_time_ns));
                self.status.published.fetch_add(1, Ordering::Relaxed);
                self.last_valid_ns = now_ns;
                self.set_state(heartbeat_state::RUNNING);
            }
            Err(_) => {
                self.status.publish_errors.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// A read that failed: a quiet link may turn stale, a lost one is dropped.
    fn read_failed(&mut self, kind: ErrorKind, stats: LinkStats, now_ns: u64) {
        match kind {
            ErrorKind::Timeout | ErrorKind::InvalidCommand => {
                self.status.set_counters(&self.totals.with(stats));
                if now_ns.saturating_sub(self.last_valid_ns) > self.stale_ns
                    && self.status.state() == heartbeat_state::RUNNING
                {
                    self.set_state(heartbeat_state::IMU_STALE);
                }
            }
            ErrorKind::Disconnected | ErrorKind::Io => {
                self.totals.absorb(stats);
                self.status
                    .set_counters(&self.totals.with(LinkStats::default()));
                self.status.link_losses.fetch_add(1, Ordering::Relaxed);
                self.set_state(heartbeat_state::IMU_LINK_LOST);
                self.imu = None;
            }
        }
    }
}

impl<I: Imu, R: FnMut() -> Option<I>, C: Clock> Stage<C> for ImuStage<I, R> {
    fn start(&mut self, clock: &C) -> anyhow::Result<()> {
        self.last_valid_ns = clock.now_ns();
        self.set_state(if self.imu.is_some() {
            heartbeat_state::WAITING_FOR_IMU
        } else {
            heartbeat_state::IMU_LINK_LOST
        });
        Ok(())
    }

    fn process(&mut self, tick: &Tick<'_, C>) -> Flow {
        if tick.stop_requested {
            return Flow::Stop;
        }
        let Some(driver) = self.imu.as_mut() else {
            self.reopen_step(tick.clock);
            return Flow::Continue;
        };
        let read = driver.read_sample();
        let stats = driver.link_stats();
        let now_ns = tick.clock.now_ns();
        match read {
            Ok(reading) => {
                let stats = self.totals.with(stats);
                self.status.set_counters(&stats);
                self.publish(&reading, &stats, now_ns);
            }
            Err(e) => self.read_failed(e.kind(), stats, now_ns),
        }
        Flow::Continue
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use devices::imu::{ImuStep, ScriptedImu};
    use rt::clock::MockClock;
    use rt::stage::Driver;
    use shm_types::Subscriber;

    #[test]
    fn device_time_keeps_counting_across_the_32_bit_wrap() {
        let mut c = DeviceClock::default();
        assert_eq!(c.extend(u32::MAX - 1), (u64::from(u32::MAX) - 1) * 1000);
        assert_eq!(c.extend(1), ((1u64 << 32) + 1) * 1000);
        assert_eq!(c.extend(3), ((1u64 << 32) + 3) * 1000);
        // A device restart (small step back) is not a wrap.
        assert_eq!(c.extend(2), ((1u64 << 32) + 2) * 1000);
        c.reset();
        assert_eq!(c.extend(7), 7000);
    }

    #[test]
    fn totals_only_grow_across_reopens() {
        let mut t = LinkTotals::default();
        let a = LinkStats {
            frames: 10,
            crc_errors: 2,
            framing_errors: 1,
            ..Default::default()
        };
        t.absorb(a);
        let b = LinkStats {
            frames: 3,
            crc_errors: 1,
            ..Default::default()
        };
        let now = t.with(b);
        assert_eq!((now.frames, now.crc_errors, now.framing_errors), (13, 3, 1));
    }

    #[test]
    fn non_finite_readings_are_refused_and_units_pass_through() {
        let mut r = ImuReading {
            sample: devices::imu::ImuMeasurement {
                accel_mps2: [0.0, 0.0, 9.8],
                gyro_radps: [0.1, -0.2, 0.3],
                quat_wxyz: [1.0, 0.0, 0.0, 0.0],
                ..Default::default()
            },
            host_time_ns: 5,
        };
        let stats = LinkStats {
            crc_errors: 4,
            framing_errors: 2,
            unknown: 1,
            ..Default::default()
        };
        let m = to_message(&r, 1234, &stats).unwrap();
        assert_eq!(m.accel_m_s2, [0.0, 0.0, 9.8]);
        assert_eq!(m.gyro_rad_s, [0.1, -0.2, 0.3]);
        assert_eq!(m.quat_wxyz, [1.0, 0.0, 0.0, 0.0]);
        assert_eq!(
            (m.device_time_us, m.crc_errors, m.framing_errors),
            (1234, 4, 3)
        );
        r.sample.gyro_radps[1] = f32::NAN;
        assert!(to_message(&r, 0, &stats).is_none());
        r.sample.gyro_radps[1] = 0.0;
        r.sample.quat_wxyz[0] = f32::INFINITY;
        assert!(to_message(&r, 0, &stats).is_none());
    }

    fn sample(ms: u32) -> devices::imu::ImuMeasurement {
        devices::imu::ImuMeasurement {
            device_time_ms: ms,
            quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            ..Default::default()
        }
    }

    /// The scripted fake, ending the loop after its last read (the fake panics on a read
    /// past its script); each read takes `read_ns` on the mock clock.
    struct Ending<'a> {
        inner: ScriptedImu,
        reads_left: usize,
        stop: &'a AtomicBool,
        clock: MockClock,
        read_ns: u64,
    }

    impl Imu for Ending<'_> {
        type Error = devices::imu::ImuReadError;
        fn read_sample(&mut self) -> Result<ImuReading, Self::Error> {
            let r = self.inner.read_sample();
            self.clock.advance(self.read_ns);
            self.reads_left -= 1;
            if self.reads_left == 0 {
                self.inner.done();
                self.stop.store(true, Ordering::Relaxed);
            }
            r
        }
        fn link_stats(&self) -> LinkStats {
            self.inner.link_stats()
        }
    }

    /// A bus of its own, with the IMU topic's publisher and a subscriber to it.
    fn bus(name: &str) -> (shm_types::Bus, Publisher<ImuSample>, Subscriber<ImuSample>) {
        let root = format!("apf-sensing-unit-{name}-{}", std::process::id());
        let bus = shm_types::Bus::new(&root, "sensing-unit").unwrap();
        let service = bus.imu().unwrap();
        let sub = service.subscriber(64).unwrap();
        let publisher = service.publisher(shm_types::PublisherId::SENSING).unwrap();
        (bus, publisher, sub)
    }

    /// The stage over the scripted fake and a real bus, driven under a mock clock: corrupt
    /// input is counted, never published; a lost link stops publishing, is reopened, and the
    /// counters keep growing.
    #[test]
    fn the_stage_publishes_valid_samples_only_and_survives_a_reopen() {
        let (_bus, publisher, sub) = bus("reopen");
        let mut agg = rt::latency::LatencyAggregator::new();
        let rec = agg.stage(crate::stages::IMU_PUBLISH, 64);
        let status = Arc::new(ImuStatus::default());
        let stop = AtomicBool::new(false);
        let clock = MockClock::new(0);

        let first = ScriptedImu::new([
            ImuStep::Sample(sample(10)),
            ImuStep::CorruptFrame,
            ImuStep::Garbage(5),
            ImuStep::Sample(sample(12)),
            ImuStep::Timeout,
            ImuStep::Disconnect,
        ]);
        let first = Ending {
            inner: first,
            reads_left: usize::MAX,
            stop: &stop,
            clock: clock.clone(),
            read_ns: 0,
        };
        let mut second = Some(Ending {
            inner: ScriptedImu::new([ImuStep::CorruptFrame, ImuStep::Sample(sample(3))]),
            reads_left: 1,
            stop: &stop,
            clock: clock.clone(),
            read_ns: 0,
        });
        let opts = ImuLinkOptions::new("/dev/null");
        let mut stage = ImuStage::new(
            opts,
            Some(first),
            || second.take(),
            publisher,
            rec,
            status.clone(),
        );
        let report = Driver::free_running(clock.clone())
            .run(&mut stage, &stop)
            .unwrap();
        let mut got = Vec::new();
        while let Some(m) = sub.recv().unwrap() {
            got.push(m);
        }
        let times: Vec<u64> = got.iter().map(|m| m.device_time_us).collect();
        assert_eq!(times, [10_000, 12_000, 3_000]);
        let crc: Vec<u32> = got.iter().map(|m| m.crc_errors).collect();
        assert_eq!(crc, [0, 1, 2], "counts continue after the reopen");
        assert!(
            got.iter()
                .all(|m| m.header.sample_time_ns <= m.header.publish_time_ns)
        );
        assert_eq!(status.link_losses.load(Ordering::Relaxed), 1);
        assert_eq!(status.published.load(Ordering::Relaxed), 3);
        assert_eq!(status.crc_errors.load(Ordering::Relaxed), 2);
        assert_eq!(status.discarded_bytes.load(Ordering::Relaxed), 5);
        assert_eq!(status.state(), heartbeat_state::RUNNING);
        assert_eq!(agg.snapshots(1)[0].count, 3);
        // Ticks: 4 reads on the first link (two samples, a timeout, the disconnect), one
        // pause of 100 ms with the reopen, one read on the second, then the one that stops.
        assert_eq!(report.ticks, 7);
        assert_eq!(
            clock.now_ns(),
            100_000_000,
            "the reopen pause, on the mock clock"
        );
    }

    /// Quiet reads past the stale limit turn a running link stale; the next sample makes it
    /// run again. Time is the mock clock's: 20 ms a read, stale after 50 ms.
    #[test]
    fn a_link_without_valid_frames_past_the_limit_is_stale() {
        let (_bus, publisher, _sub) = bus("stale");
        let mut agg = rt::latency::LatencyAggregator::new();
        let status = Arc::new(ImuStatus::default());
        let stop = AtomicBool::new(false);
        let clock = MockClock::new(0);
        let imu = Ending {
            inner: ScriptedImu::new([
                ImuStep::Sample(sample(1)),
                ImuStep::Timeout,
                ImuStep::Timeout,
                ImuStep::Timeout,
                ImuStep::Sample(sample(2)),
            ]),
            reads_left: 5,
            stop: &stop,
            clock: clock.clone(),
            read_ns: 20_000_000,
        };
        let mut stage = ImuStage::new(
            ImuLinkOptions::new("/dev/null"),
            Some(imu),
            || None,
            publisher,
            agg.stage(crate::stages::IMU_PUBLISH, 64),
            status.clone(),
        );
        let mut driver = Driver::free_running(clock.clone());
        Stage::<MockClock>::start(&mut stage, driver.clock()).unwrap();
        assert_eq!(status.state(), heartbeat_state::WAITING_FOR_IMU);
        let mut states = Vec::new();
        let never = AtomicBool::new(false);
        for _ in 0..5 {
            let mut one = OneTick(&mut stage);
            driver.run_started(&mut one, &never);
            states.push(status.state());
        }
        use heartbeat_state::{IMU_STALE, RUNNING};
        // Last valid at 20 ms: 40 ms quiet at 60 ms, 60 ms at 80 ms (stale), then a sample.
        assert_eq!(states, [RUNNING, RUNNING, RUNNING, IMU_STALE, RUNNING]);
    }

    /// Runs the inner stage for one tick.
    struct OneTick<'a, S>(&'a mut S);

    impl<C: Clock, S: Stage<C>> Stage<C> for OneTick<'_, S> {
        fn process(&mut self, tick: &Tick<'_, C>) -> Flow {
            self.0.process(tick);
            Flow::Stop
        }
    }
}
