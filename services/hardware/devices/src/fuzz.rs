//! Wire decoders under abuse: a deterministic, fuzz-style harness on stable Rust (no
//! cargo-fuzz, no nightly). Each target gets a stream of cases drawn from a seeded generator:
//! valid frames from the crate's own encoders, mutated valid frames (bit flips, replaced,
//! inserted and deleted bytes, truncation), and random garbage. It checks what a driver
//! relies on, and returns a [`Report`] or the first violation:
//!
//! - no panic (a panic fails the caller: the test or `decoder_fuzz` binary);
//! - every frame is accounted for: each one the decoder drops raises one of its counters;
//! - resynchronisation: a valid frame that follows garbage is decoded within a bounded number
//!   of bytes (the lower board: the first frame after its delimiter; HiPNUC: every valid frame
//!   that was not itself damaged, in order; the joystick: whole events out of reads split
//!   anywhere);
//! - what is decoded is what was sent (valid frames), and every decoded value stays in range
//!   (MIT CAN).
//!
//! `cargo test -p devices fuzz` runs a short version (thousands of frames per target);
//! `cargo run --release -p apf-benches --bin decoder_fuzz -- --frames 10000000` the full one.

use crate::can_mit::{self, MitCommand, MotorCommand, MotorLimits};
use crate::hipnuc::{self, Hi91};
use crate::joystick::{JS_EVENT_LEN, Joystick};
use crate::joystick::{JoystickMapping, JoystickState, JsEvent, JsEventKind, LinuxJoystick};
use crate::lower_board::{self, MAX_FRAME_LEN, Message};
use rand::{Rng as _, SeedableRng as _};
use rand_xoshiro::SplitMix64;
use std::collections::VecDeque;
use std::time::Duration;

/// A decoder the harness drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// The HiPNUC IMU stream decoder (`hipnuc::Decoder`).
    Hipnuc,
    /// The DM-MC02 lower-board COBS/CRC-32C decoder (`lower_board::Decoder`).
    LowerBoard,
    /// MIT-protocol CAN payloads (`can_mit::decode_command` / `decode_feedback`).
    MitCan,
    /// Linux joystick events (`LinuxJoystick` over reads split anywhere, `JoystickState`).
    Joystick,
}

impl Target {
    /// Every target.
    pub const ALL: [Target; 4] = [
        Target::Hipnuc,
        Target::LowerBoard,
        Target::MitCan,
        Target::Joystick,
    ];

    /// Its name on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Target::Hipnuc => "hipnuc",
            Target::LowerBoard => "lower_board",
            Target::MitCan => "mit_can",
            Target::Joystick => "joystick",
        }
    }
}

/// What one run did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Report {
    /// Cases fed (valid, mutated and garbage).
    pub frames: u64,
    /// Valid frames among them.
    pub valid: u64,
    /// Mutated valid frames among them.
    pub mutated: u64,
    /// Garbage blocks among them.
    pub garbage: u64,
    /// Bytes fed.
    pub bytes: u64,
    /// Frames (or payloads, events) the decoder returned.
    pub decoded: u64,
    /// Frames the decoder dropped and counted (CRC, framing, unknown, refused values, wrong
    /// length).
    pub rejected: u64,
    /// Mutated frames that still decoded (a CRC collision, or a mutation that left a valid
    /// frame; the MIT payload has no checksum of its own, CAN's is in the controller).
    pub mutated_accepted: u64,
    /// Valid frames lost: swallowed by a damaged frame whose checksum passed by chance (the
    /// HiPNUC envelope has a CRC-16: about 1 in 65 536 damaged headers), so consumed whole.
    pub valid_lost: u64,
    /// Largest number of bytes between the end of a garbage block and the next frame decoded.
    pub max_resync_bytes: u64,
}

/// `rand_xoshiro`'s SplitMix64: small, fast, deterministic. Drawn as the hand-written
/// generator it replaced (one 64-bit draw per byte, per `below`, per `unit`), so a seed gives
/// the same cases as before; `rand`'s `random_range` and `fill` would give others.
#[derive(Debug, Clone)]
struct Rng(SplitMix64);

impl Rng {
    /// A generator whose SplitMix64 state is `state`.
    fn new(state: u64) -> Rng {
        Rng(SplitMix64::seed_from_u64(state))
    }
    fn next(&mut self) -> u64 {
        self.0.next_u64()
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
    fn byte(&mut self) -> u8 {
        self.next() as u8
    }
    fn fill(&mut self, out: &mut [u8]) {
        for b in out {
            *b = self.byte();
        }
    }
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// What a case is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Case {
    Valid,
    Mutated,
    Garbage,
}

fn pick(rng: &mut Rng) -> Case {
    match rng.below(100) {
        0..50 => Case::Valid,
        50..85 => Case::Mutated,
        _ => Case::Garbage,
    }
}

/// Applies 1 to 3 random mutations to `frame` (never leaves it empty).
fn mutate(rng: &mut Rng, frame: &mut Vec<u8>) {
    for _ in 0..1 + rng.below(3) {
        let n = frame.len().max(1) as u64;
        let at = rng.below(n) as usize;
        match rng.below(5) {
            0 if !frame.is_empty() => frame[at] ^= 1 << rng.below(8),
            1 if !frame.is_empty() => frame[at] = rng.byte(),
            2 => frame.insert(at.min(frame.len()), rng.byte()),
            3 if frame.len() > 1 => {
                frame.remove(at);
            }
            _ if frame.len() > 1 => frame.truncate(1 + rng.below(n - 1) as usize),
            _ => frame.push(rng.byte()),
        }
    }
}

/// Runs `frames` cases against `target` from `seed`. `Err` names the first broken invariant.
pub fn run(target: Target, frames: u64, seed: u64) -> Result<Report, String> {
    let mut rng = Rng::new(seed ^ 0xD1CE_F00D_0000_0000 ^ target as u64);
    match target {
        Target::Hipnuc => hipnuc_run(&mut rng, frames),
        Target::LowerBoard => lower_board_run(&mut rng, frames),
        Target::MitCan => mit_run(&mut rng, frames),
        Target::Joystick => joystick_run(&mut rng, frames),
    }
}

fn random_hi91(rng: &mut Rng) -> Hi91 {
    let mut p = [0u8; hipnuc::HI91_LEN];
    rng.fill(&mut p);
    Hi91::from_payload(&p)
}

fn hipnuc_run(rng: &mut Rng, frames: u64) -> Result<Report, String> {
    let mut run = HipnucRun::new();
    for _ in 0..frames {
        run.case(rng)?;
    }
    run.flush(rng)?;
    run.finish()
}

/// The HiPNUC target's state from case to case.
struct HipnucRun {
    r: Report,
    d: hipnuc::Decoder,
    /// Payloads of the valid frames not yet decoded, oldest first; the decoder must return
    /// each (possibly after packets from damaged frames that still passed).
    expected: VecDeque<[u8; hipnuc::HI91_LEN]>,
    /// Bytes fed since the last garbage block, until a packet is decoded.
    since_garbage: Option<u64>,
    /// The current case's bytes.
    frame: Vec<u8>,
}

impl HipnucRun {
    /// Nothing fed yet.
    fn new() -> HipnucRun {
        HipnucRun {
            r: Report::default(),
            d: hipnuc::Decoder::new(),
            expected: VecDeque::new(),
            since_garbage: None,
            frame: Vec::with_capacity(2 * hipnuc::MAX_FRAME_LEN),
        }
    }

    /// Draws one case, feeds it and checks that no undamaged frame is overdue.
    fn case(&mut self, rng: &mut Rng) -> Result<(), String> {
        self.r.frames += 1;
        let case = self.draw(rng);
        self.r.bytes += self.frame.len() as u64;
        self.decode_frame();
        if let Some(n) = self.since_garbage.as_mut()
            && case != Case::Garbage
        {
            *n += self.frame.len() as u64;
        }
        // Every undamaged frame comes out within two maximum frames of bytes after it.
        if self.expected.len() > 8 {
            return Err(format!(
                "{} valid frames are still undecoded at case {} (pending {} bytes)",
                self.expected.len(),
                self.r.frames,
                self.d.pending()
            ));
        }
        Ok(())
    }

    /// Puts the next case's bytes in `frame` and counts it; a valid frame's payload joins
    /// `expected`.
    fn draw(&mut self, rng: &mut Rng) -> Case {
        self.frame.clear();
        let case = pick(rng);
        match case {
            Case::Valid | Case::Mutated => {
                let p = random_hi91(rng);
                self.frame.extend_from_slice(&hipnuc::encode_hi91_frame(&p));
                if case == Case::Valid {
                    self.r.valid += 1;
                    self.expected.push_back(p.to_payload());
                } else {
                    self.r.mutated += 1;
                    mutate(rng, &mut self.frame);
                }
            }
            Case::Garbage => {
                self.r.garbage += 1;
                self.frame
                    .resize(1 + rng.below(2 * hipnuc::MAX_FRAME_LEN as u64) as usize, 0);
                rng.fill(&mut self.frame);
                self.since_garbage = Some(0);
            }
        }
        case
    }

    /// Feeds `frame`, matching what comes out against `expected`.
    fn decode_frame(&mut self) {
        let r = &mut self.r;
        let expected = &mut self.expected;
        let since_garbage = &mut self.since_garbage;
        self.d.decode(&self.frame, |packet| {
            let hipnuc::Packet::Hi91(h) = packet;
            let got = h.to_payload();
            r.decoded += 1;
            if let Some(n) = since_garbage.take() {
                r.max_resync_bytes = r.max_resync_bytes.max(n);
            }
            // Damaged frames may pass or make stray packets; the valid ones come in order, and
            // one skipped was swallowed by a damaged frame that passed its CRC by chance.
            if let Some(k) = expected.iter().position(|e| *e == got) {
                r.valid_lost += k as u64;
                expected.drain(..=k);
            } else {
                r.mutated_accepted += 1;
            }
        });
    }

    /// Flush: valid frames until the expected ones came out.
    fn flush(&mut self, rng: &mut Rng) -> Result<(), String> {
        for _ in 0..16 {
            if self.expected.is_empty() {
                break;
            }
            let p = random_hi91(rng);
            let f = hipnuc::encode_hi91_frame(&p);
            self.expected.push_back(p.to_payload());
            let expected = &mut self.expected;
            self.d.decode(&f, |hipnuc::Packet::Hi91(h)| {
                if expected.front() == Some(&h.to_payload()) {
                    expected.pop_front();
                }
            });
        }
        if !self.expected.is_empty() {
            return Err(format!(
                "{} valid frames never decoded",
                self.expected.len()
            ));
        }
        Ok(())
    }

    /// The run's totals checked against the decoder's counters.
    fn finish(mut self) -> Result<Report, String> {
        let r = &mut self.r;
        // A CRC-16 passes one damaged header in 65 536; each such pass may swallow a neighbour.
        // Far more losses than that would be the decoder's own.
        let damaged = r.mutated + r.garbage;
        if r.valid_lost > 8 + 8 * damaged / 65_536 {
            return Err(format!(
                "{} valid frames lost among {damaged} damaged cases: more than CRC-16 collisions explain",
                r.valid_lost
            ));
        }
        let s = self.d.stats();
        r.rejected = s.crc_errors + s.framing_errors + s.unknown_packets;
        if s.packets < r.decoded {
            return Err(format!(
                "the decoder counted {} packets but returned {}",
                s.packets, r.decoded
            ));
        }
        if r.mutated > 0 && r.rejected == 0 {
            return Err("no damaged frame was ever counted".into());
        }
        Ok(self.r)
    }
}

fn random_board_message(rng: &mut Rng) -> Message {
    match rng.below(4) {
        0 => {
            let mut f = lower_board::JointCommandFrame::default();
            for j in f.joints.iter_mut() {
                j.q_des_rad = rng.unit() * 6.0 - 3.0;
                j.dq_des_rad_s = rng.unit() * 20.0 - 10.0;
                j.kp_nm_per_rad = rng.unit() * 100.0;
                j.kd_nm_s_per_rad = rng.unit() * 5.0;
                j.tau_ff_nm = rng.unit() * 20.0 - 10.0;
                j.mode = match rng.below(3) {
                    0 => lower_board::JointMode::Disabled,
                    1 => lower_board::JointMode::Damping,
                    _ => lower_board::JointMode::Enabled,
                };
            }
            Message::JointCommand(f)
        }
        1 => Message::InfoRequest,
        2 => {
            let mut f = lower_board::JointFeedbackFrame {
                board_time_us: rng.next(),
                command_seq: rng.next() as u16,
                status: rng.next() as u16 & 0x7,
                ..Default::default()
            };
            for j in f.joints.iter_mut() {
                j.q_rad = rng.unit() * 6.0 - 3.0;
                j.dq_rad_s = rng.unit() * 20.0 - 10.0;
                j.tau_nm = rng.unit() * 90.0 - 45.0;
                j.temperature_c = rng.byte() as i8;
                j.motor_error = rng.byte();
                j.flags = rng.byte() & 0x3;
                j.mode = lower_board::JointMode::Damping;
            }
            Message::JointFeedback(f)
        }
        _ => Message::BoardInfo(lower_board::BoardInfo {
            protocol_version: lower_board::PROTOCOL_VERSION,
            ..Default::default()
        }),
    }
}

fn lower_board_run(rng: &mut Rng, frames: u64) -> Result<Report, String> {
    let mut run = LowerBoardRun::new();
    for _ in 0..frames {
        run.case(rng)?;
    }
    run.finish()
}

/// The lower-board target's state from case to case.
struct LowerBoardRun {
    r: Report,
    d: lower_board::Decoder,
    enc: lower_board::Encoder,
    out: [u8; MAX_FRAME_LEN],
    /// The current case's bytes.
    frame: Vec<u8>,
    /// Whether the bytes fed so far end on a delimiter (a frame boundary).
    at_boundary: bool,
    /// Delimited, non-empty chunks fed: each is a frame or one counted error.
    chunks: u64,
    /// Bytes of the chunk being fed so far.
    chunk_len: usize,
    /// Bytes fed since the last garbage block, until a frame is decoded.
    since_garbage: Option<u64>,
}

impl LowerBoardRun {
    /// Nothing fed yet.
    fn new() -> LowerBoardRun {
        LowerBoardRun {
            r: Report::default(),
            d: lower_board::Decoder::new(),
            enc: lower_board::Encoder::new(),
            out: [0u8; MAX_FRAME_LEN],
            frame: Vec::with_capacity(2 * MAX_FRAME_LEN),
            at_boundary: true,
            chunks: 0,
            chunk_len: 0,
            since_garbage: None,
        }
    }

    /// Draws one case, feeds it and checks that a valid frame after a delimiter came out as
    /// sent.
    fn case(&mut self, rng: &mut Rng) -> Result<(), String> {
        self.r.frames += 1;
        let (case, sent) = self.draw(rng)?;
        self.r.bytes += self.frame.len() as u64;
        let boundary_before = self.at_boundary;
        let got = self.feed();
        self.at_boundary = self.frame.last() == Some(&0);
        if let Some(n) = self.since_garbage.as_mut()
            && case != Case::Garbage
        {
            *n += self.frame.len() as u64;
        }
        if got.is_some()
            && let Some(n) = self.since_garbage.take()
        {
            self.r.max_resync_bytes = self.r.max_resync_bytes.max(n);
        }
        match (case, sent, got) {
            (Case::Valid, Some((seq, msg)), got) if boundary_before => match got {
                Some(f) if f.seq == seq && f.message == msg => {}
                Some(f) => {
                    return Err(format!(
                        "case {}: sent seq {seq} {msg:?}, decoded seq {} {:?}",
                        self.r.frames, f.seq, f.message
                    ));
                }
                None => {
                    return Err(format!(
                        "case {}: a valid frame after a delimiter was not decoded ({:?})",
                        self.r.frames,
                        self.d.stats()
                    ));
                }
            },
            (Case::Mutated, _, Some(_)) => self.r.mutated_accepted += 1,
            _ => {}
        }
        Ok(())
    }

    /// Puts the next case's bytes in `frame` and counts it; returns it with, for a valid
    /// frame, the sequence number and message it carries.
    fn draw(&mut self, rng: &mut Rng) -> Result<(Case, Option<(u16, Message)>), String> {
        self.frame.clear();
        let case = pick(rng);
        let mut sent = None;
        match case {
            Case::Valid | Case::Mutated => {
                let msg = random_board_message(rng);
                let (seq, n) = self
                    .enc
                    .encode(&msg, &mut self.out)
                    .map_err(|e| format!("the encoder refused a valid message: {e}"))?;
                self.frame.extend_from_slice(&self.out[..n]);
                if case == Case::Valid {
                    self.r.valid += 1;
                    sent = Some((seq, msg));
                } else {
                    self.r.mutated += 1;
                    mutate(rng, &mut self.frame);
                }
            }
            Case::Garbage => {
                self.r.garbage += 1;
                self.frame
                    .resize(1 + rng.below(2 * MAX_FRAME_LEN as u64) as usize, 0);
                rng.fill(&mut self.frame);
                self.since_garbage = Some(0);
            }
        }
        Ok((case, sent))
    }

    /// Feeds `frame` byte by byte, counting delimited chunks; returns the last frame decoded.
    fn feed(&mut self) -> Option<lower_board::Frame> {
        let mut got = None;
        for &b in &self.frame {
            if b == 0 {
                if self.chunk_len > 0 {
                    self.chunks += 1;
                }
                self.chunk_len = 0;
            } else {
                self.chunk_len += 1;
            }
            if let Some(f) = self.d.push(b) {
                self.r.decoded += 1;
                got = Some(f);
            }
        }
        got
    }

    /// The run's totals checked against the decoder's counters: every chunk is a frame or
    /// one counted error.
    fn finish(mut self) -> Result<Report, String> {
        let s = self.d.stats();
        self.r.rejected = s.crc_errors
            + s.framing_errors
            + s.version_errors
            + s.unknown_messages
            + s.invalid_values;
        if s.frames != self.r.decoded {
            return Err(format!(
                "counted {} frames, returned {}",
                s.frames, self.r.decoded
            ));
        }
        if s.frames + self.r.rejected != self.chunks {
            return Err(format!(
                "{} delimited chunks fed, but {} decoded + {} counted as bad ({s:?})",
                self.chunks, s.frames, self.r.rejected
            ));
        }
        Ok(self.r)
    }
}

fn mit_run(rng: &mut Rng, frames: u64) -> Result<Report, String> {
    let mut r = Report::default();
    let l = MotorLimits::EC_A8112;
    let within = |v: f32, max: f32| v.is_finite() && v.abs() <= max * (1.0 + 1e-6);
    let mut data = [0u8; 16];
    for _ in 0..frames {
        r.frames += 1;
        let case = pick(rng);
        let len = match case {
            Case::Garbage => rng.below(17) as usize,
            _ => 8,
        };
        match case {
            Case::Valid => {
                r.valid += 1;
                let c = MitCommand {
                    q_des_rad: rng.unit() * 25.0 - 12.5,
                    dq_des_rad_s: rng.unit() * 36.0 - 18.0,
                    kp_nm_per_rad: rng.unit() * 500.0,
                    kd_nm_s_per_rad: rng.unit() * 5.0,
                    tau_ff_nm: rng.unit() * 180.0 - 90.0,
                };
                let bytes = can_mit::encode_command(&MotorCommand::Mit(c), &l)
                    .map_err(|e| format!("encode refused a valid command: {e}"))?;
                data[..8].copy_from_slice(&bytes);
            }
            Case::Mutated => {
                r.mutated += 1;
                rng.fill(&mut data[..8]);
            }
            Case::Garbage => {
                r.garbage += 1;
                rng.fill(&mut data[..len]);
            }
        }
        r.bytes += len as u64;
        let payload = &data[..len];
        match can_mit::decode_command(payload, &l) {
            Ok(MotorCommand::Mit(c)) => {
                r.decoded += 1;
                let ok = within(c.q_des_rad, l.p_max_rad)
                    && within(c.dq_des_rad_s, l.v_max_rad_s)
                    && within(c.kp_nm_per_rad, l.kp_max_nm_per_rad)
                    && c.kp_nm_per_rad >= 0.0
                    && within(c.kd_nm_s_per_rad, l.kd_max_nm_s_per_rad)
                    && c.kd_nm_s_per_rad >= 0.0
                    && within(c.tau_ff_nm, l.t_max_nm);
                if !ok {
                    return Err(format!("{payload:02x?} decoded out of range: {c:?}"));
                }
                if case == Case::Mutated {
                    r.mutated_accepted += 1;
                }
            }
            Ok(_) => r.decoded += 1,
            Err(_) if len != 8 => r.rejected += 1,
            Err(e) => return Err(format!("an 8-byte command was refused: {e}")),
        }
        match can_mit::decode_feedback(payload, &l) {
            Ok(f) => {
                if len != 6 && len != 8 {
                    return Err(format!("a {len}-byte reply was accepted"));
                }
                if !(within(f.q_rad, l.p_max_rad)
                    && within(f.dq_rad_s, l.v_max_rad_s)
                    && within(f.tau_nm, l.t_max_nm))
                {
                    return Err(format!("{payload:02x?} decoded out of range: {f:?}"));
                }
            }
            Err(_) if len != 6 && len != 8 => r.rejected += 1,
            Err(e) => return Err(format!("a {len}-byte reply was refused: {e}")),
        }
    }
    Ok(r)
}

/// A reader that hands out its bytes in random small pieces (a tty read may return any part
/// of what arrived), then an end of file (the driver's "disconnected", which ends a batch
/// without waiting for a timeout).
struct Pieces<'a> {
    rng: &'a mut Rng,
    bytes: &'a [u8],
}

impl std::io::Read for Pieces<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if self.bytes.is_empty() {
            return Ok(0);
        }
        let n = (1 + self.rng.below(JS_EVENT_LEN as u64) as usize)
            .min(buf.len())
            .min(self.bytes.len());
        buf[..n].copy_from_slice(&self.bytes[..n]);
        self.bytes = &self.bytes[n..];
        Ok(n)
    }
}

fn joystick_run(rng: &mut Rng, frames: u64) -> Result<Report, String> {
    let mut r = Report::default();
    let mapping = JoystickMapping::default();
    let mut state = JoystickState::new(mapping);
    // Events in batches, each read back through a driver that sees them in random pieces.
    let batch = 4096u64;
    let mut done = 0u64;
    let mut stream = Vec::with_capacity(batch as usize * JS_EVENT_LEN);
    let mut sent: Vec<Option<JsEvent>> = Vec::with_capacity(batch as usize);
    while done < frames {
        stream.clear();
        sent.clear();
        for _ in 0..batch.min(frames - done) {
            let b = joystick_record(rng, &mut r);
            sent.push(JsEvent::parse(&b).ok());
            stream.extend_from_slice(&b);
        }
        done += sent.len() as u64;
        r.bytes += stream.len() as u64;
        let got = joystick_read_back(rng, &stream, &sent, &mut r)?;
        joystick_check_commands(&mut state, &got, &mapping)?;
    }
    Ok(r)
}

/// One drawn 8-byte record (a valid event, or random bytes for a mutated or garbage case),
/// counted in `r`.
fn joystick_record(rng: &mut Rng, r: &mut Report) -> [u8; JS_EVENT_LEN] {
    r.frames += 1;
    let mut b = [0u8; JS_EVENT_LEN];
    match pick(rng) {
        Case::Valid => {
            r.valid += 1;
            let e = JsEvent {
                time_ms: rng.next() as u32,
                value: rng.next() as i16,
                kind: if rng.below(2) == 0 {
                    JsEventKind::Button
                } else {
                    JsEventKind::Axis
                },
                init: rng.below(8) == 0,
                number: rng.byte() % 16,
            };
            b = e.to_bytes();
        }
        Case::Mutated => {
            r.mutated += 1;
            rng.fill(&mut b);
        }
        Case::Garbage => {
            r.garbage += 1;
            rng.fill(&mut b);
        }
    }
    b
}

/// Reads `stream` back through a [`LinuxJoystick`] that gets it in random pieces; the events
/// must be the valid ones of `sent`, in order, and every record an event or a counted
/// rejection. Adds the driver's counts to `r`.
fn joystick_read_back(
    rng: &mut Rng,
    stream: &[u8],
    sent: &[Option<JsEvent>],
    r: &mut Report,
) -> Result<Vec<JsEvent>, String> {
    let mut drv = LinuxJoystick::new(
        Pieces { rng, bytes: stream },
        // Never reached: every read returns data or the end at once.
        Duration::from_secs(60),
    );
    let mut got = Vec::with_capacity(sent.len());
    while let Ok(e) = drv.read_event() {
        got.push(e);
    }
    let stats = drv.link_stats();
    let want: Vec<JsEvent> = sent.iter().flatten().copied().collect();
    if got != want {
        return Err(format!(
            "events read back in pieces differ: {} sent valid, {} read",
            want.len(),
            got.len()
        ));
    }
    if stats.frames + stats.rejected != sent.len() as u64 {
        return Err(format!(
            "{} records fed, {} events + {} rejected counted",
            sent.len(),
            stats.frames,
            stats.rejected
        ));
    }
    r.decoded += stats.frames;
    r.rejected += stats.rejected;
    Ok(got)
}

/// Applies `events` to `state`: every command it gives stays finite and in a known mode.
fn joystick_check_commands(
    state: &mut JoystickState,
    events: &[JsEvent],
    mapping: &JoystickMapping,
) -> Result<(), String> {
    for e in events {
        state.apply(e);
        let c = state.command();
        for v in [c.vx_mps, c.vy_mps, c.yaw_rate_radps] {
            if !v.is_finite() {
                return Err(format!("a joystick command went non-finite: {c:?}"));
            }
        }
        if c.mode >= mapping.buttons.mode_count.max(1) {
            return Err(format!("mode {} out of range", c.mode));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The stream is the hand-written SplitMix64's this replaced (state as given, add φ, mix),
    /// so a seed's cases are unchanged.
    #[test]
    fn the_stream_is_the_one_seeds_always_gave() {
        for mut state in [0u64, 1, 0xD1CE_F00D_0000_0002, u64::MAX] {
            let mut got = Rng::new(state);
            for _ in 0..1000 {
                state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
                let mut z = state;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                assert_eq!(got.next(), z ^ (z >> 31));
            }
        }
    }

    #[test]
    fn every_decoder_survives_a_short_fuzz_run_and_counts_what_it_drops() {
        for t in Target::ALL {
            for seed in 0..3 {
                let r = run(t, 4_000, seed).unwrap_or_else(|e| panic!("{}: {e}", t.name()));
                assert_eq!(r.frames, 4_000);
                assert!(
                    r.valid > 1_000 && r.mutated > 500 && r.garbage > 200,
                    "{r:?}"
                );
                assert!(r.decoded > 0 && r.rejected > 0, "{}: {r:?}", t.name());
            }
        }
    }
}
