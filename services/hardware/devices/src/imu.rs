//! The IMU driver trait, the HiPNUC serial driver behind it, and a scripted fake.

use std::io::{self, Read};
use std::time::{Duration, Instant};

use crate::error::{DeviceError, ErrorKind};
use crate::hipnuc::{Decoder, Packet};
use crate::link::{BurstStamps, LinkFault, LinkStats, ReadStep, read_step};
pub use crate::measurement::ImuMeasurement;
use crate::serial::{SerialOpenError, TTYPort, open_serial};
use crate::{Clock, MonotonicClock};

/// A sample and the host time it arrived.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ImuReading {
    /// The measurement.
    pub sample: ImuMeasurement,
    /// `CLOCK_MONOTONIC` ns: when the read that completed the frame returned; for a frame
    /// that read completed together with later ones, earlier by the device clock's difference
    /// to the newest of them (the frames arrived spaced, only the read saw them at once).
    /// Never repeats, never goes back.
    pub host_time_ns: u64,
}

/// An inertial measurement unit.
pub trait Imu {
    /// The driver's error.
    type Error: DeviceError;
    /// Block until the next valid sample, or fail with [`ErrorKind::Timeout`] when none came
    /// within the driver's timeout. Corrupt input is counted and skipped, never returned.
    fn read_sample(&mut self) -> Result<ImuReading, Self::Error>;
    /// Link counters since the driver was created.
    fn link_stats(&self) -> LinkStats;
}

/// Error from [`Imu::read_sample`].
///
/// The same shape as `JoystickReadError` on purpose: each driver owns its error type, whose
/// messages name its device and which its callers match alone; what the two share, the
/// meaning of each variant, is [`DeviceError::kind`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ImuReadError {
    /// No valid frame within the timeout.
    #[error("no valid IMU sample within {timeout_ms} ms")]
    Timeout {
        /// The driver's timeout.
        timeout_ms: u64,
    },
    /// The device went away; reopen it.
    #[error("IMU link disconnected")]
    Disconnected,
    /// Any other transport failure.
    #[error("IMU link I/O error: {0:?}")]
    Io(io::ErrorKind),
}

impl DeviceError for ImuReadError {
    fn kind(&self) -> ErrorKind {
        match self {
            Self::Timeout { .. } => ErrorKind::Timeout,
            Self::Disconnected => ErrorKind::Disconnected,
            Self::Io(_) => ErrorKind::Io,
        }
    }
}

/// HiPNUC IMU (HI14M0) on any byte transport: a serial port, a pty, a file.
///
/// The transport should return from `read` within its own timeout (serial ports and ptys
/// opened with [`open_serial`] do); the driver's timeout is checked between reads.
#[derive(Debug)]
pub struct HipnucImu<T, C = MonotonicClock> {
    transport: T,
    clock: C,
    decoder: Decoder,
    timeout: Duration,
    last_read_ns: u64,
    stamps: BurstStamps,
    /// Frames decoded and stamped, not yet returned: `ready[ready_at..ready_len]`.
    ready: [ImuReading; IMU_BURST],
    ready_at: usize,
    ready_len: usize,
    disconnected: bool,
}

/// Frames stamped together at most (a 256-byte read completes at most three 82-byte frames;
/// more left in the decoder form the next burst).
const IMU_BURST: usize = 8;

/// HI14M0 default baud rate (ignored by USB CDC and ptys).
pub const HIPNUC_DEFAULT_BAUD: u32 = 921_600;

impl HipnucImu<TTYPort> {
    /// Open the serial device at `path` (e.g. `/dev/ttyUSB0` or a simulator's pty).
    pub fn open(path: &str, timeout: Duration) -> Result<Self, SerialOpenError> {
        let port = open_serial(path, HIPNUC_DEFAULT_BAUD, timeout)?;
        Ok(Self::new(port, timeout))
    }
}

impl<T: Read> HipnucImu<T> {
    /// A driver that owns `transport` and stamps arrivals on `CLOCK_MONOTONIC`.
    pub fn new(transport: T, timeout: Duration) -> Self {
        Self::with_clock(transport, timeout, MonotonicClock)
    }
}

impl<T: Read, C: Clock> HipnucImu<T, C> {
    /// A driver with an injected clock.
    pub fn with_clock(transport: T, timeout: Duration, clock: C) -> Self {
        Self {
            transport,
            clock,
            decoder: Decoder::new(),
            timeout,
            last_read_ns: 0,
            stamps: BurstStamps::default(),
            ready: [ImuReading::default(); IMU_BURST],
            ready_at: 0,
            ready_len: 0,
            disconnected: false,
        }
    }

    /// Decodes the frames waiting in the decoder (all arrived by the last read) and stamps
    /// them as one burst; `false` when there were none.
    fn stamp_decoded(&mut self) -> bool {
        let mut n = 0;
        while n < IMU_BURST {
            let Some(Packet::Hi91(p)) = self.decoder.next_packet() else {
                break;
            };
            self.ready[n].sample = p.to_sample();
            n += 1;
        }
        if n == 0 {
            return false;
        }
        let newest_us = u64::from(self.ready[n - 1].sample.device_time_ms) * 1_000;
        for r in &mut self.ready[..n] {
            r.host_time_ns = self.stamps.stamp(
                self.last_read_ns,
                newest_us,
                u64::from(r.sample.device_time_ms) * 1_000,
            );
        }
        self.ready_at = 0;
        self.ready_len = n;
        true
    }

    /// Give the transport back.
    pub fn release(self) -> T {
        self.transport
    }

    fn timeout_error(&self) -> ImuReadError {
        ImuReadError::Timeout {
            timeout_ms: self.timeout.as_millis().try_into().unwrap_or(u64::MAX),
        }
    }
}

impl<T: Read, C: Clock> Imu for HipnucImu<T, C> {
    type Error = ImuReadError;

    fn read_sample(&mut self) -> Result<ImuReading, ImuReadError> {
        if self.disconnected {
            return Err(ImuReadError::Disconnected);
        }
        let started = Instant::now();
        // 256 bytes: three frames, well below the 512 the drained decoder always accepts.
        let mut chunk = [0u8; 256];
        loop {
            if self.ready_at < self.ready_len {
                self.ready_at += 1;
                return Ok(self.ready[self.ready_at - 1]);
            }
            if self.stamp_decoded() {
                continue;
            }
            if started.elapsed() >= self.timeout {
                return Err(self.timeout_error());
            }
            match read_step(&mut self.transport, &mut chunk) {
                Ok(ReadStep::Data(n)) => {
                    self.last_read_ns = self.clock.now_ns();
                    let taken = self.decoder.feed(&chunk[..n]);
                    debug_assert_eq!(taken, n, "a drained decoder takes 512 bytes");
                }
                Ok(ReadStep::NoData) => {}
                Err(LinkFault::Disconnected) => {
                    self.disconnected = true;
                    return Err(ImuReadError::Disconnected);
                }
                Err(LinkFault::Io(kind)) => return Err(ImuReadError::Io(kind)),
            }
        }
    }

    fn link_stats(&self) -> LinkStats {
        let s = self.decoder.stats();
        LinkStats {
            frames: s.packets,
            crc_errors: s.crc_errors,
            framing_errors: s.framing_errors,
            unknown: s.unknown_packets,
            rejected: 0,
            lost: 0,
            discarded_bytes: s.discarded_bytes,
        }
    }
}

/// One step of a [`ScriptedImu`].
#[cfg(any(test, feature = "test-support"))]
#[derive(Debug, Clone, PartialEq)]
pub enum ImuStep {
    /// The next read returns this sample.
    Sample(ImuMeasurement),
    /// A corrupt frame arrives: counted as a CRC error, skipped.
    CorruptFrame,
    /// `n` garbage bytes arrive: counted as discarded, skipped.
    Garbage(u64),
    /// The next read times out.
    Timeout,
    /// The device goes away; this and every later read fail with `Disconnected`.
    Disconnect,
}

#[cfg(any(test, feature = "test-support"))]
impl crate::script::Step for ImuStep {
    fn is_disconnect(&self) -> bool {
        *self == ImuStep::Disconnect
    }
}

/// A scripted IMU peer on [`crate::script`]: each read plays the next steps of the script.
#[cfg(any(test, feature = "test-support"))]
#[derive(Debug)]
pub struct ScriptedImu<C = MonotonicClock> {
    script: crate::script::Script<ImuStep>,
    clock: C,
}

#[cfg(any(test, feature = "test-support"))]
impl ScriptedImu {
    /// A fake that plays `steps`, stamping on `CLOCK_MONOTONIC`.
    pub fn new(steps: impl IntoIterator<Item = ImuStep>) -> Self {
        Self::with_clock(steps, MonotonicClock)
    }
}

#[cfg(any(test, feature = "test-support"))]
impl<C: Clock> ScriptedImu<C> {
    /// A fake with an injected clock.
    pub fn with_clock(steps: impl IntoIterator<Item = ImuStep>, clock: C) -> Self {
        Self {
            script: crate::script::Script::new("ScriptedImu", steps),
            clock,
        }
    }

    /// Assert that the whole script was played.
    pub fn done(&mut self) {
        self.script.done();
    }
}

#[cfg(any(test, feature = "test-support"))]
impl<C: Clock> Imu for ScriptedImu<C> {
    type Error = ImuReadError;

    fn read_sample(&mut self) -> Result<ImuReading, ImuReadError> {
        use crate::script::Play;
        let clock = &self.clock;
        self.script.call(
            "read_sample",
            || ImuReadError::Disconnected,
            |step, stats| match step {
                ImuStep::Sample(sample) => {
                    stats.frames += 1;
                    Play::Return(Ok(ImuReading {
                        sample,
                        host_time_ns: clock.now_ns(),
                    }))
                }
                ImuStep::CorruptFrame => {
                    stats.crc_errors += 1;
                    Play::Skip
                }
                ImuStep::Garbage(n) => {
                    stats.discarded_bytes += n;
                    Play::Skip
                }
                ImuStep::Timeout => Play::Return(Err(ImuReadError::Timeout { timeout_ms: 0 })),
                ImuStep::Disconnect => unreachable!("the script plays Disconnect itself"),
            },
        )
    }

    fn link_stats(&self) -> LinkStats {
        self.script.stats()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hipnuc::{Hi91, encode_hi91_frame};
    use std::cell::Cell;
    use std::collections::VecDeque;

    /// A mock clock that advances 1 µs per reading.
    struct StepClock(Cell<u64>);
    impl Clock for StepClock {
        fn now_ns(&self) -> u64 {
            self.0.set(self.0.get() + 1000);
            self.0.get()
        }
        fn sleep_until(&self, deadline_ns: u64) {
            self.0.set(self.0.get().max(deadline_ns));
        }
    }

    /// A reader that hands out its bytes in fixed pieces, then reports a timeout forever.
    struct Pieces {
        data: Vec<u8>,
        at: usize,
        piece: usize,
    }
    impl Read for Pieces {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            if self.at >= self.data.len() {
                return Err(io::ErrorKind::TimedOut.into());
            }
            let n = self.piece.min(buf.len()).min(self.data.len() - self.at);
            buf[..n].copy_from_slice(&self.data[self.at..self.at + n]);
            self.at += n;
            Ok(n)
        }
    }

    #[test]
    fn samples_carry_the_arrival_time_of_their_last_byte() {
        let mut data = Vec::new();
        for t in [10u32, 12, 14] {
            data.extend_from_slice(&encode_hi91_frame(&Hi91 {
                system_time_ms: t,
                ..Hi91::default()
            }));
        }
        // 82-byte frames in 50-byte reads: frame 1 completes in read 2, frame 2 in read 4,
        // frame 3 in read 5 (the last, 46 bytes).
        let src = Pieces {
            data,
            at: 0,
            piece: 50,
        };
        let mut imu =
            HipnucImu::with_clock(src, Duration::from_millis(20), StepClock(Cell::new(0)));
        let a = imu.read_sample().unwrap();
        let b = imu.read_sample().unwrap();
        let c = imu.read_sample().unwrap();
        assert_eq!(
            [
                a.sample.device_time_ms,
                b.sample.device_time_ms,
                c.sample.device_time_ms
            ],
            [10, 12, 14]
        );
        assert_eq!(
            [a.host_time_ns, b.host_time_ns, c.host_time_ns],
            [2000, 4000, 5000]
        );
        let err = imu.read_sample().unwrap_err();
        assert_eq!(err.kind(), ErrorKind::Timeout);
        assert_eq!(imu.link_stats().frames, 3);
    }

    use crate::test_support::{Chunks, SetClock};

    fn frames(times_ms: &[u32]) -> Vec<u8> {
        times_ms
            .iter()
            .flat_map(|t| {
                encode_hi91_frame(&Hi91 {
                    system_time_ms: *t,
                    ..Hi91::default()
                })
            })
            .collect()
    }

    #[test]
    fn frames_one_read_completes_keep_their_device_spacing_and_never_share_a_stamp() {
        let now = std::rc::Rc::new(Cell::new(0));
        // Three frames 2 ms apart in one read; then one frame whose device clock went back
        // (a reset) alone; then two frames a whole second apart (implausible) in one read.
        let src = Chunks(VecDeque::from([
            frames(&[10, 12, 14]),
            frames(&[3]),
            frames(&[5000, 6000]),
        ]));
        let mut imu = HipnucImu::with_clock(src, Duration::from_millis(20), SetClock(now.clone()));
        now.set(1_000_000_000);
        let burst: Vec<u64> = (0..3)
            .map(|_| imu.read_sample().unwrap().host_time_ns)
            .collect();
        assert_eq!(burst, [996_000_000, 998_000_000, 1_000_000_000]);
        // The next read returns at the same instant: still a later stamp.
        let reset = imu.read_sample().unwrap();
        assert_eq!(reset.sample.device_time_ms, 3);
        assert_eq!(reset.host_time_ns, 1_000_000_001);
        now.set(2_000_000_000);
        let a = imu.read_sample().unwrap();
        let b = imu.read_sample().unwrap();
        assert_eq!(
            (a.host_time_ns, b.host_time_ns),
            (2_000_000_000, 2_000_000_001)
        );
        assert_eq!(imu.read_sample().unwrap_err().kind(), ErrorKind::Timeout);
        assert_eq!(imu.link_stats().frames, 6);
    }

    #[test]
    fn eof_is_a_sticky_disconnection() {
        let mut imu = HipnucImu::new(io::Cursor::new(vec![1u8, 2, 3]), Duration::from_millis(20));
        assert_eq!(imu.read_sample().unwrap_err(), ImuReadError::Disconnected);
        assert_eq!(imu.read_sample().unwrap_err(), ImuReadError::Disconnected);
        assert_eq!(imu.link_stats().discarded_bytes, 3);
    }

    #[test]
    #[should_panic(expected = "not played")]
    fn the_fake_complains_about_unplayed_steps() {
        let mut imu = ScriptedImu::new([ImuStep::Timeout]);
        imu.done();
    }

    #[test]
    #[should_panic(expected = "after the script ended")]
    fn the_fake_complains_about_unexpected_reads() {
        let mut imu = ScriptedImu::new([]);
        let _ = imu.read_sample();
    }
}
