//! The joint bus trait (all six joints behind one link), the host driver for the DM-MC02 lower
//! board, the board side of the same link (for the simulator's board emulation and for tests),
//! and a scripted fake.

use std::io::{self, Read, Write};
use std::time::{Duration, Instant};

use crate::error::{DeviceError, ErrorKind};
use crate::link::{BurstStamps, LinkFault, LinkStats, ReadStep, read_step, write_all_step};
use crate::lower_board::{
    self, BoardInfo, Decoder, EncodeError, Encoder, Frame, JointCommandFrame, JointFeedbackFrame,
    MAX_FRAME_LEN, Message, PROTOCOL_VERSION,
};
use crate::serial::{SerialOpenError, TTYPort, open_serial};
use crate::{Clock, MonotonicClock};

/// A feedback frame and when it arrived.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeedbackReading {
    /// The board's sequence number of this frame.
    pub seq: u16,
    /// What the board reported.
    pub feedback: JointFeedbackFrame,
    /// `CLOCK_MONOTONIC` ns when the read that completed the frame returned.
    pub host_time_ns: u64,
}

/// The six joints, commanded and read through one link.
pub trait JointBus {
    /// The driver's error.
    type Error: DeviceError;
    /// Send setpoints for all joints; returns the frame's sequence number (echoed back in
    /// [`JointFeedbackFrame::command_seq`]). A command with a non-finite value or a negative
    /// gain fails with [`ErrorKind::InvalidCommand`] and nothing is sent.
    fn send_command(&mut self, command: &JointCommandFrame) -> Result<u16, Self::Error>;
    /// Block until the next valid feedback frame, or fail with [`ErrorKind::Timeout`].
    fn receive_feedback(&mut self) -> Result<FeedbackReading, Self::Error>;
    /// Link counters since the driver was created.
    fn link_stats(&self) -> LinkStats;
}

/// Error from a [`JointBus`] operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum JointBusError {
    /// Nothing valid within the timeout.
    #[error("no joint feedback within {timeout_ms} ms")]
    Timeout {
        /// The driver's timeout.
        timeout_ms: u64,
    },
    /// The board went away; reopen it.
    #[error("lower-board link disconnected")]
    Disconnected,
    /// Refused before sending.
    #[error("joint command refused: {0}")]
    InvalidCommand(EncodeError),
    /// The board speaks another protocol version.
    #[error("lower board speaks protocol version {board}, this host speaks {PROTOCOL_VERSION}")]
    VersionMismatch {
        /// The board's version.
        board: u8,
    },
    /// Any other transport failure.
    #[error("lower-board link I/O error: {0:?}")]
    Io(io::ErrorKind),
}

impl DeviceError for JointBusError {
    fn kind(&self) -> ErrorKind {
        match self {
            Self::Timeout { .. } => ErrorKind::Timeout,
            Self::Disconnected => ErrorKind::Disconnected,
            Self::InvalidCommand(_) => ErrorKind::InvalidCommand,
            // Talking on would be talking past each other: the link is unusable.
            Self::VersionMismatch { .. } => ErrorKind::Disconnected,
            Self::Io(_) => ErrorKind::Io,
        }
    }
}

impl From<LinkFault> for JointBusError {
    fn from(f: LinkFault) -> Self {
        match f {
            LinkFault::Disconnected => Self::Disconnected,
            LinkFault::Io(kind) => Self::Io(kind),
        }
    }
}

/// Bytes read but not yet pushed through the decoder.
#[derive(Debug)]
struct RxBuffer {
    buf: [u8; 256],
    at: usize,
    len: usize,
}

impl RxBuffer {
    fn new() -> Self {
        Self {
            buf: [0; 256],
            at: 0,
            len: 0,
        }
    }

    /// Push buffered bytes until one completes a frame.
    fn next_frame(&mut self, decoder: &mut Decoder) -> Option<Frame> {
        while self.at < self.len {
            let b = self.buf[self.at];
            self.at += 1;
            if let Some(f) = decoder.push(b) {
                return Some(f);
            }
        }
        None
    }

    /// Read once into the (empty) buffer.
    fn fill<T: Read>(&mut self, t: &mut T) -> Result<ReadStep, LinkFault> {
        let step = read_step(t, &mut self.buf)?;
        if let ReadStep::Data(n) = step {
            self.at = 0;
            self.len = n;
        }
        Ok(step)
    }
}

fn stats_of(decoder: &Decoder, unexpected: u64) -> LinkStats {
    let s = decoder.stats();
    LinkStats {
        frames: s.frames - unexpected,
        crc_errors: s.crc_errors,
        framing_errors: s.framing_errors,
        unknown: s.unknown_messages + unexpected,
        rejected: s.version_errors + s.invalid_values,
        lost: s.lost,
        discarded_bytes: s.discarded_bytes,
    }
}

/// Feedback frames one poll stamps together (more in one read are handed out in groups).
const FEEDBACK_BATCH: usize = 8;

/// Host side of the lower-board link over any byte transport (USB CDC `/dev/ttyACM0`, a pty).
#[derive(Debug)]
pub struct LowerBoardHost<T, C = MonotonicClock> {
    transport: T,
    clock: C,
    encoder: Encoder,
    decoder: Decoder,
    rx: RxBuffer,
    timeout: Duration,
    last_read_ns: u64,
    /// Stamps of the feedback frames polls hand out (see `poll_feedback_each`).
    stamps: BurstStamps,
    /// Frames that were valid but not for a host (a command echoed back, ...).
    unexpected: u64,
    last_info: Option<BoardInfo>,
    failed: Option<JointBusError>,
}

impl LowerBoardHost<TTYPort> {
    /// Open the board's serial device (e.g. `/dev/ttyACM0` or a simulator's pty).
    pub fn open(path: &str, timeout: Duration) -> Result<Self, SerialOpenError> {
        // USB CDC ignores the baud rate; 921600 suits a USB-serial adapter in between.
        let port = open_serial(path, 921_600, timeout)?;
        Ok(Self::new(port, timeout))
    }
}

impl<T: Read + Write> LowerBoardHost<T> {
    /// A driver that owns `transport`, stamping arrivals on `CLOCK_MONOTONIC`.
    pub fn new(transport: T, timeout: Duration) -> Self {
        Self::with_clock(transport, timeout, MonotonicClock)
    }
}

impl<T: Read + Write, C: Clock> LowerBoardHost<T, C> {
    /// A driver with an injected clock.
    pub fn with_clock(transport: T, timeout: Duration, clock: C) -> Self {
        Self {
            transport,
            clock,
            encoder: Encoder::new(),
            decoder: Decoder::new(),
            rx: RxBuffer::new(),
            timeout,
            last_read_ns: 0,
            stamps: BurstStamps::default(),
            unexpected: 0,
            last_info: None,
            failed: None,
        }
    }

    /// The last [`BoardInfo`] the board sent, if any.
    pub fn board_info(&self) -> Option<BoardInfo> {
        self.last_info
    }

    /// Ask the board to zero the joints of `joints` (bit `i` = joint `i`) at their current
    /// position (PROTOCOL.md section 6.5: only joints it holds Disabled; its next feedback
    /// flags each zeroed joint `ZEROED`). Returns the frame's `seq`.
    pub fn request_zero(&mut self, joints: u8) -> Result<u16, JointBusError> {
        self.send(&Message::ZeroRequest(crate::lower_board::ZeroRequest {
            joints,
        }))
    }

    /// Ask the board who it is and wait for the answer (feedback frames arriving meanwhile
    /// are dropped: call this at start-up, before the control loop).
    pub fn request_info(&mut self) -> Result<BoardInfo, JointBusError> {
        self.send(&Message::InfoRequest)?;
        let started = Instant::now();
        loop {
            let (frame, _) = self.next_frame(started)?;
            if let Message::BoardInfo(info) = frame.message {
                return Ok(info);
            }
        }
    }

    /// The newest feedback frame among the bytes available now, without waiting: reads until
    /// the transport has nothing more (so it returns at once only when the transport's reads
    /// do: a serial port opened with a zero read timeout, a non-blocking pty), decodes
    /// everything, and keeps the last feedback. `Ok(None)` when no complete feedback frame
    /// arrived. For a real-time loop that must not block on the link.
    pub fn poll_feedback(&mut self) -> Result<Option<FeedbackReading>, JointBusError> {
        self.poll_feedback_each(|_| {})
    }

    /// Like [`poll_feedback`](Self::poll_feedback), and calls `each` with every feedback frame
    /// among those bytes, oldest first (two arrive together when the previous poll came before
    /// the kernel had passed one on): for a publisher that must not drop any.
    ///
    /// Frames completed by one read all arrived by that read's return; the newest is stamped
    /// with it, the older ones earlier by the board's own clock (`board_time_us` differences),
    /// so no two frames share a stamp and stamps strictly increase across polls.
    pub fn poll_feedback_each(
        &mut self,
        mut each: impl FnMut(&FeedbackReading),
    ) -> Result<Option<FeedbackReading>, JointBusError> {
        if let Some(e) = self.failed {
            return Err(e);
        }
        let mut newest = None;
        let mut batch = [None; FEEDBACK_BATCH];
        let mut n = 0;
        // Bounded: a link that never runs dry (a babbling peer) cannot hold the caller.
        for _ in 0..64 {
            while let Some(frame) = self.rx.next_frame(&mut self.decoder) {
                match frame.message {
                    Message::JointFeedback(feedback) => {
                        if n == FEEDBACK_BATCH {
                            newest = self.hand_out(&mut batch[..n], &mut each).or(newest);
                            n = 0;
                        }
                        batch[n] = Some(FeedbackReading {
                            seq: frame.seq,
                            feedback,
                            host_time_ns: self.last_read_ns,
                        });
                        n += 1;
                    }
                    Message::BoardInfo(info) => {
                        self.last_info = Some(info);
                        if info.protocol_version != PROTOCOL_VERSION {
                            return Err(self.fail(JointBusError::VersionMismatch {
                                board: info.protocol_version,
                            }));
                        }
                    }
                    Message::JointCommand(_) | Message::InfoRequest | Message::ZeroRequest(_) => {
                        self.unexpected += 1
                    }
                }
            }
            // Everything decoded since the last read was completed by that read.
            newest = self.hand_out(&mut batch[..n], &mut each).or(newest);
            n = 0;
            match self.rx.fill(&mut self.transport) {
                Ok(ReadStep::Data(_)) => self.last_read_ns = self.clock.now_ns(),
                Ok(ReadStep::NoData) => break,
                Err(f) => return Err(self.fail(f.into())),
            }
        }
        Ok(newest)
    }

    /// Stamps frames completed by one read (see [`poll_feedback_each`](Self::poll_feedback_each))
    /// and hands them to `each`, oldest first; returns the newest.
    fn hand_out(
        &mut self,
        batch: &mut [Option<FeedbackReading>],
        each: &mut impl FnMut(&FeedbackReading),
    ) -> Option<FeedbackReading> {
        let last = (*batch.last()?)?;
        let mut newest = None;
        for slot in batch.iter_mut() {
            let Some(mut r) = slot.take() else { continue };
            r.host_time_ns = self.stamps.stamp(
                last.host_time_ns,
                last.feedback.board_time_us,
                r.feedback.board_time_us,
            );
            each(&r);
            newest = Some(r);
        }
        newest
    }

    /// Give the transport back.
    pub fn release(self) -> T {
        self.transport
    }

    fn timeout_error(&self) -> JointBusError {
        JointBusError::Timeout {
            timeout_ms: self.timeout.as_millis().try_into().unwrap_or(u64::MAX),
        }
    }

    fn fail(&mut self, e: JointBusError) -> JointBusError {
        if e.kind() == ErrorKind::Disconnected {
            self.failed = Some(e);
        }
        e
    }

    fn send(&mut self, msg: &Message) -> Result<u16, JointBusError> {
        if let Some(e) = self.failed {
            return Err(e);
        }
        let mut out = [0u8; MAX_FRAME_LEN];
        let (seq, n) = self
            .encoder
            .encode(msg, &mut out)
            .map_err(JointBusError::InvalidCommand)?;
        write_all_step(&mut self.transport, &out[..n]).map_err(|f| self.fail(f.into()))?;
        Ok(seq)
    }

    /// The next frame meant for a host, with its arrival time.
    fn next_frame(&mut self, started: Instant) -> Result<(Frame, u64), JointBusError> {
        if let Some(e) = self.failed {
            return Err(e);
        }
        loop {
            while let Some(frame) = self.rx.next_frame(&mut self.decoder) {
                match frame.message {
                    Message::JointFeedback(_) => return Ok((frame, self.last_read_ns)),
                    Message::BoardInfo(info) => {
                        self.last_info = Some(info);
                        if info.protocol_version != PROTOCOL_VERSION {
                            return Err(self.fail(JointBusError::VersionMismatch {
                                board: info.protocol_version,
                            }));
                        }
                        return Ok((frame, self.last_read_ns));
                    }
                    Message::JointCommand(_) | Message::InfoRequest | Message::ZeroRequest(_) => {
                        self.unexpected += 1
                    }
                }
            }
            if started.elapsed() >= self.timeout {
                return Err(self.timeout_error());
            }
            match self.rx.fill(&mut self.transport) {
                Ok(ReadStep::Data(_)) => self.last_read_ns = self.clock.now_ns(),
                Ok(ReadStep::NoData) => {}
                Err(f) => return Err(self.fail(f.into())),
            }
        }
    }
}

impl<T: Read + Write, C: Clock> JointBus for LowerBoardHost<T, C> {
    type Error = JointBusError;

    fn send_command(&mut self, command: &JointCommandFrame) -> Result<u16, JointBusError> {
        self.send(&Message::JointCommand(*command))
    }

    fn receive_feedback(&mut self) -> Result<FeedbackReading, JointBusError> {
        let started = Instant::now();
        loop {
            let (frame, host_time_ns) = self.next_frame(started)?;
            if let Message::JointFeedback(feedback) = frame.message {
                return Ok(FeedbackReading {
                    seq: frame.seq,
                    feedback,
                    host_time_ns,
                });
            }
        }
    }

    fn link_stats(&self) -> LinkStats {
        stats_of(&self.decoder, self.unexpected)
    }
}

/// Board side of the link: what the DM-MC02 firmware does, for the simulator's board
/// emulation and for tests that play the board.
#[derive(Debug)]
pub struct BoardEndpoint<T> {
    transport: T,
    encoder: Encoder,
    decoder: Decoder,
    rx: RxBuffer,
}

impl<T: Read + Write> BoardEndpoint<T> {
    /// A board endpoint owning `transport` (a pty master in the simulator).
    pub fn new(transport: T) -> Self {
        Self {
            transport,
            encoder: Encoder::new(),
            decoder: Decoder::new(),
            rx: RxBuffer::new(),
        }
    }

    /// Read at most once from the transport and return the next complete frame from the
    /// host, if any. Frames meant for a board only (commands, info requests) are returned.
    pub fn poll(&mut self) -> Result<Option<Frame>, BoardLinkError> {
        if let Some(f) = self.rx.next_frame(&mut self.decoder) {
            return Ok(Some(f));
        }
        match self.rx.fill(&mut self.transport)? {
            ReadStep::Data(_) => Ok(self.rx.next_frame(&mut self.decoder)),
            ReadStep::NoData => Ok(None),
        }
    }

    /// Send a message to the host; returns its sequence number.
    pub fn send(&mut self, msg: &Message) -> Result<u16, BoardLinkError> {
        let mut out = [0u8; MAX_FRAME_LEN];
        let (seq, n) = self
            .encoder
            .encode(msg, &mut out)
            .map_err(BoardLinkError::Encode)?;
        write_all_step(&mut self.transport, &out[..n])?;
        Ok(seq)
    }

    /// Write raw bytes (fault injection: corrupt frames, garbage).
    pub fn send_raw(&mut self, bytes: &[u8]) -> Result<(), BoardLinkError> {
        Ok(write_all_step(&mut self.transport, bytes)?)
    }

    /// Counters of what the host sent.
    pub fn rx_stats(&self) -> lower_board::DecoderStats {
        self.decoder.stats()
    }

    /// Give the transport back (drop it to hang up).
    pub fn release(self) -> T {
        self.transport
    }
}

/// Error from a [`BoardEndpoint`] operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum BoardLinkError {
    /// The host side went away.
    #[error("host side of the lower-board link closed")]
    Disconnected,
    /// A feedback frame with a non-finite value.
    #[error("refused to send: {0}")]
    Encode(EncodeError),
    /// Any other transport failure.
    #[error("lower-board link I/O error: {0:?}")]
    Io(io::ErrorKind),
}

impl From<LinkFault> for BoardLinkError {
    fn from(f: LinkFault) -> Self {
        match f {
            LinkFault::Disconnected => Self::Disconnected,
            LinkFault::Io(kind) => Self::Io(kind),
        }
    }
}

/// One step of a [`ScriptedJointBus`].
#[cfg(any(test, feature = "test-support"))]
#[derive(Debug, Clone, PartialEq)]
pub enum JointBusStep {
    /// The next `send_command` must carry exactly this command.
    ExpectCommand(JointCommandFrame),
    /// The next `receive_feedback` returns this feedback; its `command_seq` is replaced by the
    /// sequence number of the last command sent, as the board does.
    Feedback(JointFeedbackFrame),
    /// A corrupt frame arrives (counted as a CRC error, skipped).
    CorruptFrame,
    /// The next `receive_feedback` times out.
    Timeout,
    /// The board goes away: this and every later call fail with `Disconnected`.
    Disconnect,
}

#[cfg(any(test, feature = "test-support"))]
impl crate::script::Step for JointBusStep {
    fn is_disconnect(&self) -> bool {
        *self == JointBusStep::Disconnect
    }
}

/// A scripted lower board on [`crate::script`]: checks every command against the script and
/// plays feedback. Validates commands exactly like the real driver; panics on a mismatch.
#[cfg(any(test, feature = "test-support"))]
#[derive(Debug)]
pub struct ScriptedJointBus<C = MonotonicClock> {
    script: crate::script::Script<JointBusStep>,
    clock: C,
    next_seq: u16,
    board_seq: u16,
    last_command_seq: u16,
}

#[cfg(any(test, feature = "test-support"))]
impl ScriptedJointBus {
    /// A fake board playing `steps`, stamping on `CLOCK_MONOTONIC`.
    pub fn new(steps: impl IntoIterator<Item = JointBusStep>) -> Self {
        Self::with_clock(steps, MonotonicClock)
    }
}

#[cfg(any(test, feature = "test-support"))]
impl<C: Clock> ScriptedJointBus<C> {
    /// A fake with an injected clock.
    pub fn with_clock(steps: impl IntoIterator<Item = JointBusStep>, clock: C) -> Self {
        Self {
            script: crate::script::Script::new("ScriptedJointBus", steps),
            clock,
            next_seq: 0,
            board_seq: 0,
            last_command_seq: 0,
        }
    }

    /// Assert that the whole script was played.
    pub fn done(&mut self) {
        self.script.done();
    }
}

#[cfg(any(test, feature = "test-support"))]
impl<C: Clock> JointBus for ScriptedJointBus<C> {
    type Error = JointBusError;

    fn send_command(&mut self, command: &JointCommandFrame) -> Result<u16, JointBusError> {
        use crate::script::Play;
        // Like the real driver: a gone board says so first, an invalid command is refused
        // without reaching the board (no step played).
        if self.script.disconnected() {
            return Err(JointBusError::Disconnected);
        }
        command.validate().map_err(JointBusError::InvalidCommand)?;
        let (next_seq, last_command_seq) = (&mut self.next_seq, &mut self.last_command_seq);
        self.script.call(
            "send_command",
            || JointBusError::Disconnected,
            |step, _| match step {
                JointBusStep::ExpectCommand(expected) => {
                    assert_eq!(*command, expected, "ScriptedJointBus: unexpected command");
                    let seq = *next_seq;
                    *next_seq = seq.wrapping_add(1);
                    *last_command_seq = seq;
                    Play::Return(Ok(seq))
                }
                other => {
                    panic!("ScriptedJointBus: send_command({command:?}), script says {other:?}")
                }
            },
        )
    }

    fn receive_feedback(&mut self) -> Result<FeedbackReading, JointBusError> {
        use crate::script::Play;
        let (clock, board_seq, last) = (&self.clock, &mut self.board_seq, self.last_command_seq);
        self.script.call(
            "receive_feedback",
            || JointBusError::Disconnected,
            |step, stats| match step {
                JointBusStep::Feedback(mut feedback) => {
                    feedback.command_seq = last;
                    let seq = *board_seq;
                    *board_seq = seq.wrapping_add(1);
                    stats.frames += 1;
                    Play::Return(Ok(FeedbackReading {
                        seq,
                        feedback,
                        host_time_ns: clock.now_ns(),
                    }))
                }
                JointBusStep::CorruptFrame => {
                    stats.crc_errors += 1;
                    Play::Skip
                }
                JointBusStep::Timeout => {
                    Play::Return(Err(JointBusError::Timeout { timeout_ms: 0 }))
                }
                other => {
                    panic!("ScriptedJointBus: receive_feedback called, script says {other:?}")
                }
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
    use crate::lower_board::{MAX_FRAME_LEN, encode_frame};
    use std::cell::Cell;
    use std::collections::VecDeque;
    use std::rc::Rc;

    use crate::test_support::{Chunks, SetClock};
    impl Write for Chunks {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            Ok(buf.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    fn feedback_bytes(board_us: &[u64]) -> Vec<u8> {
        let mut bytes = Vec::new();
        for (k, us) in board_us.iter().enumerate() {
            let msg = Message::JointFeedback(JointFeedbackFrame {
                board_time_us: *us,
                ..Default::default()
            });
            let mut out = [0u8; MAX_FRAME_LEN];
            let n = encode_frame(k as u16, &msg, &mut out).unwrap();
            bytes.extend_from_slice(&out[..n]);
        }
        bytes
    }

    #[test]
    fn frames_read_together_are_stamped_apart_by_the_board_clock() {
        let now = Rc::new(Cell::new(10_000_000));
        // Two frames fit one read of the driver's buffer.
        let chunks = Chunks(VecDeque::from([feedback_bytes(&[2_000, 3_000])]));
        let mut host =
            LowerBoardHost::with_clock(chunks, Duration::from_millis(10), SetClock(now.clone()));
        let mut seen = Vec::new();
        let newest = host
            .poll_feedback_each(|r| seen.push((r.feedback.board_time_us, r.host_time_ns)))
            .unwrap()
            .unwrap();
        // The newest frame has the read's stamp; the older ones are earlier by board time.
        assert_eq!(seen, [(2_000, 9_000_000), (3_000, 10_000_000)]);
        assert_eq!(newest.host_time_ns, 10_000_000);

        // A later read whose frame claims to be older than the last stamp (the clocks
        // disagree) still gets a later stamp: stamps never repeat or go back.
        host.transport
            .0
            .push_back(feedback_bytes(&[3_200])[..].to_vec());
        now.set(9_500_000);
        let mut seen = Vec::new();
        host.poll_feedback_each(|r| seen.push(r.host_time_ns))
            .unwrap()
            .unwrap();
        assert_eq!(seen, [10_000_001]);

        // Nothing new: nothing handed out.
        assert_eq!(
            host.poll_feedback_each(|_| panic!("no frame")).unwrap(),
            None
        );
    }

    #[test]
    fn an_implausible_board_clock_falls_back_to_the_read_stamp() {
        let now = Rc::new(Cell::new(50_000_000));
        // The board rebooted between the two frames (its clock went back).
        let chunks = Chunks(VecDeque::from([feedback_bytes(&[9_000_000, 1_000])]));
        let mut host =
            LowerBoardHost::with_clock(chunks, Duration::from_millis(10), SetClock(now.clone()));
        let mut seen = Vec::new();
        host.poll_feedback_each(|r| seen.push(r.host_time_ns))
            .unwrap()
            .unwrap();
        assert_eq!(seen, [50_000_000, 50_000_001]);
    }
}
