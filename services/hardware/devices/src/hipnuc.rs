//! HiPNUC binary protocol (HI14M0 and the other HiPNUC IMUs): frame encoder, the 0x91 "IMUSOL"
//! packet, and a streaming decoder that resynchronises after garbage.
//!
//! Layout taken from HiPNUC's public decoder, `c/hipnuc/hipnuc_dec.c` / `hipnuc_dec.h` in
//! `github.com/hipnuc/products` (Apache-2.0; firmware 1.6.9 and later):
//!
//! ```text
//! frame   = 0x5A 0xA5 | len: u16 LE | crc: u16 LE | payload[len]         (HIPNUC_HEADER_SIZE 6)
//! crc     = CRC-16/XMODEM over frame[0..4] then the payload (the crc field itself excluded)
//! len     = 1..=506 (HIPNUC_MAX_PAYLOAD_SIZE); one sub-packet per frame
//! 0x91    = 76 bytes, little endian, packed (parse_hi91):
//!   0 tag u8 (0x91)   1 main_status u16   3 temp i8 (degC)   4 air_pressure f32 (Pa)
//!   8 system_time u32 (ms)   12 acc[3] f32 (G, 1 G = 9.8 m/s^2)   24 gyr[3] f32 (deg/s)
//!   36 mag[3] f32 (uT)   48 roll f32   52 pitch f32   56 yaw f32 (deg)   60 quat[4] f32 (w x y z)
//! ```
//!
//! The vendor decoder converts to SI with `HIPNUC_GRAVITY = 9.8` and `HIPNUC_DEG2RAD`; so do we.
//! Where the vendor decoder loses frames swallowed by a damaged length field, ours rescans the
//! buffered bytes and recovers them.

use crate::crc::crc16_xmodem;
use crate::measurement::ImuMeasurement;

/// First sync byte.
pub const SYNC1: u8 = 0x5A;
/// Second sync byte.
pub const SYNC2: u8 = 0xA5;
/// Sync (2) + length (2) + CRC (2).
pub const HEADER_LEN: usize = 6;
/// Largest payload a HiPNUC frame may announce.
pub const MAX_PAYLOAD_LEN: usize = 506;
/// Largest frame on the wire.
pub const MAX_FRAME_LEN: usize = HEADER_LEN + MAX_PAYLOAD_LEN;
/// Tag of the IMUSOL packet.
pub const TAG_HI91: u8 = 0x91;
/// Payload length of a frame carrying one IMUSOL packet.
pub const HI91_LEN: usize = 76;
/// Length of a frame carrying one IMUSOL packet.
pub const HI91_FRAME_LEN: usize = HEADER_LEN + HI91_LEN;
/// What the device calls 1 G.
pub const GRAVITY_MPS2: f32 = 9.8;

/// One 0x91 IMUSOL packet, in the units of the wire.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Hi91 {
    /// `HIPNUC_STATUS_*` bits.
    pub main_status: u16,
    /// Sensor temperature.
    pub temperature_c: i8,
    /// Barometric pressure.
    pub pressure_pa: f32,
    /// Device time: uptime, or UTC time of day once synchronised. Wraps after 49.7 days.
    pub system_time_ms: u32,
    /// Specific force in G.
    pub acc_g: [f32; 3],
    /// Angular rate in degrees per second.
    pub gyr_dps: [f32; 3],
    /// Magnetic field in microtesla.
    pub mag_ut: [f32; 3],
    /// Roll.
    pub roll_deg: f32,
    /// Pitch.
    pub pitch_deg: f32,
    /// Yaw.
    pub yaw_deg: f32,
    /// Orientation quaternion w, x, y, z, body to navigation frame.
    pub quat_wxyz: [f32; 4],
}

fn put_f32s(out: &mut [u8], at: usize, values: &[f32]) {
    for (i, v) in values.iter().enumerate() {
        out[at + 4 * i..at + 4 * i + 4].copy_from_slice(&v.to_le_bytes());
    }
}

fn get_f32(p: &[u8; HI91_LEN], at: usize) -> f32 {
    f32::from_le_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]])
}

fn get_f32s<const N: usize>(p: &[u8; HI91_LEN], at: usize) -> [f32; N] {
    std::array::from_fn(|i| get_f32(p, at + 4 * i))
}

impl Hi91 {
    /// The packet's 76 payload bytes.
    pub fn to_payload(&self) -> [u8; HI91_LEN] {
        let mut p = [0u8; HI91_LEN];
        p[0] = TAG_HI91;
        p[1..3].copy_from_slice(&self.main_status.to_le_bytes());
        p[3] = self.temperature_c.to_le_bytes()[0];
        put_f32s(&mut p, 4, &[self.pressure_pa]);
        p[8..12].copy_from_slice(&self.system_time_ms.to_le_bytes());
        put_f32s(&mut p, 12, &self.acc_g);
        put_f32s(&mut p, 24, &self.gyr_dps);
        put_f32s(&mut p, 36, &self.mag_ut);
        put_f32s(&mut p, 48, &[self.roll_deg, self.pitch_deg, self.yaw_deg]);
        put_f32s(&mut p, 60, &self.quat_wxyz);
        p
    }

    /// Parse a 76-byte payload. The tag byte is not checked here (the decoder dispatches on it).
    pub fn from_payload(p: &[u8; HI91_LEN]) -> Self {
        Self {
            main_status: u16::from_le_bytes([p[1], p[2]]),
            temperature_c: i8::from_le_bytes([p[3]]),
            pressure_pa: get_f32(p, 4),
            system_time_ms: u32::from_le_bytes([p[8], p[9], p[10], p[11]]),
            acc_g: get_f32s(p, 12),
            gyr_dps: get_f32s(p, 24),
            mag_ut: get_f32s(p, 36),
            roll_deg: get_f32(p, 48),
            pitch_deg: get_f32(p, 52),
            yaw_deg: get_f32(p, 56),
            quat_wxyz: get_f32s(p, 60),
        }
    }

    /// Convert to SI units (the vendor's `hipnuc_sample_from_hi91`).
    pub fn to_sample(&self) -> ImuMeasurement {
        let rad = |deg: f32| deg.to_radians();
        ImuMeasurement {
            accel_mps2: self.acc_g.map(|g| g * GRAVITY_MPS2),
            gyro_radps: self.gyr_dps.map(rad),
            mag_ut: self.mag_ut,
            euler_rad: [rad(self.roll_deg), rad(self.pitch_deg), rad(self.yaw_deg)],
            quat_wxyz: self.quat_wxyz,
            temperature_c: f32::from(self.temperature_c),
            pressure_pa: self.pressure_pa,
            device_time_ms: self.system_time_ms,
            status: self.main_status,
        }
    }

    /// The packet a device measuring `s` would send (the simulator's encoder). Temperature is
    /// rounded and saturated to the wire's whole degrees.
    pub fn from_sample(s: &ImuMeasurement) -> Self {
        let deg = |r: f32| r.to_degrees();
        Self {
            main_status: s.status,
            // `as` saturates and maps NaN to 0: the wire has no room for anything else.
            temperature_c: s.temperature_c.round() as i8,
            pressure_pa: s.pressure_pa,
            system_time_ms: s.device_time_ms,
            acc_g: s.accel_mps2.map(|a| a / GRAVITY_MPS2),
            gyr_dps: s.gyro_radps.map(deg),
            mag_ut: s.mag_ut,
            roll_deg: deg(s.euler_rad[0]),
            pitch_deg: deg(s.euler_rad[1]),
            yaw_deg: deg(s.euler_rad[2]),
            quat_wxyz: s.quat_wxyz,
        }
    }
}

/// Error from [`encode_frame`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameEncodeError {
    /// The payload is empty or longer than [`MAX_PAYLOAD_LEN`].
    #[error("HiPNUC payload of {0} bytes: must be 1..=506")]
    PayloadLength(usize),
    /// The output buffer cannot hold the frame.
    #[error("output buffer of {have} bytes, frame needs {need}")]
    BufferTooSmall {
        /// Bytes the frame needs.
        need: usize,
        /// Bytes the buffer has.
        have: usize,
    },
}

/// Wrap `payload` in a HiPNUC frame written to `out`; returns the frame length.
pub fn encode_frame(payload: &[u8], out: &mut [u8]) -> Result<usize, FrameEncodeError> {
    if payload.is_empty() || payload.len() > MAX_PAYLOAD_LEN {
        return Err(FrameEncodeError::PayloadLength(payload.len()));
    }
    let need = HEADER_LEN + payload.len();
    if out.len() < need {
        return Err(FrameEncodeError::BufferTooSmall {
            need,
            have: out.len(),
        });
    }
    out[0] = SYNC1;
    out[1] = SYNC2;
    // Cannot truncate: checked against MAX_PAYLOAD_LEN above.
    out[2..4].copy_from_slice(&(payload.len() as u16).to_le_bytes());
    let crc = crc16_xmodem(crc16_xmodem(0, &out[0..4]), payload);
    out[4..6].copy_from_slice(&crc.to_le_bytes());
    out[HEADER_LEN..need].copy_from_slice(payload);
    Ok(need)
}

/// The 82-byte frame carrying `packet`.
pub fn encode_hi91_frame(packet: &Hi91) -> [u8; HI91_FRAME_LEN] {
    let mut frame = [0u8; HI91_FRAME_LEN];
    // Infallible: the payload length and the buffer size are fixed and valid.
    let written = encode_frame(&packet.to_payload(), &mut frame);
    debug_assert_eq!(written, Ok(HI91_FRAME_LEN));
    frame
}

/// A packet the decoder understood.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Packet {
    /// 0x91 IMUSOL.
    Hi91(Hi91),
}

/// What the decoder has seen since it was created.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DecoderStats {
    /// Valid packets returned.
    pub packets: u64,
    /// Frames whose CRC did not match.
    pub crc_errors: u64,
    /// Frames with an impossible length (0, > 506, or a 0x91 packet of the wrong size).
    pub framing_errors: u64,
    /// CRC-valid frames with a tag this decoder does not handle (0x81, 0x83, ...).
    pub unknown_packets: u64,
    /// Bytes dropped while hunting for a frame start (garbage, and the first byte of every
    /// rejected frame).
    pub discarded_bytes: u64,
}

const BUF_LEN: usize = 2 * MAX_FRAME_LEN;

/// Streaming HiPNUC decoder with a fixed 1 KiB buffer.
///
/// Feed byte chunks of any size with [`Decoder::feed`] and drain packets with
/// [`Decoder::next_packet`] until it returns `None`, or use [`Decoder::decode`] which does both.
/// After a rejected frame it resumes the search one byte after the rejected frame's start, so
/// frames hidden behind a corrupt length field are not lost.
#[derive(Debug, Clone)]
pub struct Decoder {
    buf: [u8; BUF_LEN],
    start: usize,
    end: usize,
    stats: DecoderStats,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Decoder {
    /// An empty decoder.
    pub fn new() -> Self {
        Self {
            buf: [0; BUF_LEN],
            start: 0,
            end: 0,
            stats: DecoderStats::default(),
        }
    }

    /// Counters since creation.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Bytes buffered and not yet resolved (an unfinished frame, at most one frame long once
    /// [`Decoder::next_packet`] has returned `None`).
    pub fn pending(&self) -> usize {
        self.end - self.start
    }

    /// Copy as much of `input` as fits into the buffer; returns how many bytes were taken.
    /// Always takes at least `min(input.len(), 512)` bytes if [`Decoder::next_packet`] was
    /// drained since the last call.
    pub fn feed(&mut self, input: &[u8]) -> usize {
        if self.start > 0 && self.end + input.len() > BUF_LEN {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        let n = input.len().min(BUF_LEN - self.end);
        self.buf[self.end..self.end + n].copy_from_slice(&input[..n]);
        self.end += n;
        n
    }

    /// The next packet in the buffered bytes, or `None` when more input is needed.
    pub fn next_packet(&mut self) -> Option<Packet> {
        loop {
            let avail = &self.buf[self.start..self.end];
            if avail.len() < 2 {
                if avail.len() == 1 && avail[0] != SYNC1 {
                    self.drop_bytes(1);
                }
                return None;
            }
            if avail[0] != SYNC1 || avail[1] != SYNC2 {
                // Skip to the next possible frame start in one step.
                let skip = avail[1..]
                    .iter()
                    .position(|&b| b == SYNC1)
                    .map_or(avail.len(), |i| i + 1);
                self.drop_bytes(skip);
                continue;
            }
            if avail.len() < HEADER_LEN {
                return None;
            }
            let len = usize::from(u16::from_le_bytes([avail[2], avail[3]]));
            if len == 0 || len > MAX_PAYLOAD_LEN {
                self.stats.framing_errors += 1;
                self.drop_bytes(1);
                continue;
            }
            if avail.len() < HEADER_LEN + len {
                return None;
            }
            let payload = &avail[HEADER_LEN..HEADER_LEN + len];
            let crc = crc16_xmodem(crc16_xmodem(0, &avail[0..4]), payload);
            if crc != u16::from_le_bytes([avail[4], avail[5]]) {
                self.stats.crc_errors += 1;
                self.drop_bytes(1);
                continue;
            }
            // A checksummed envelope is consumed whole, whatever it carries.
            let packet = match (payload[0], <&[u8; HI91_LEN]>::try_from(payload)) {
                (TAG_HI91, Ok(p)) => Some(Hi91::from_payload(p)),
                (TAG_HI91, Err(_)) => {
                    self.stats.framing_errors += 1;
                    None
                }
                _ => {
                    self.stats.unknown_packets += 1;
                    None
                }
            };
            self.start += HEADER_LEN + len;
            if let Some(p) = packet {
                self.stats.packets += 1;
                return Some(Packet::Hi91(p));
            }
        }
    }

    /// Feed all of `input`, calling `on_packet` for every packet completed by it.
    pub fn decode(&mut self, mut input: &[u8], mut on_packet: impl FnMut(Packet)) {
        while !input.is_empty() {
            let n = self.feed(input);
            input = &input[n..];
            while let Some(p) = self.next_packet() {
                on_packet(p);
            }
        }
    }

    fn drop_bytes(&mut self, n: usize) {
        self.start += n;
        self.stats.discarded_bytes += n as u64;
        if self.start == self.end {
            self.start = 0;
            self.end = 0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn packet(i: u32) -> Hi91 {
        let f = i as f32;
        Hi91 {
            main_status: 0x0102 + i as u16,
            temperature_c: -5 + (i % 50) as i8,
            pressure_pa: 101_325.0 + f,
            system_time_ms: 1000 + 2 * i,
            acc_g: [0.01 * f, -0.02 * f, 1.0],
            gyr_dps: [1.5, -2.5 * f, 360.0],
            mag_ut: [20.0, -30.0, 40.0 + f],
            roll_deg: 1.0,
            pitch_deg: -2.0,
            yaw_deg: 179.5,
            quat_wxyz: [0.5, 0.5, -0.5, 0.5],
        }
    }

    fn decode_all(d: &mut Decoder, bytes: &[u8]) -> Vec<Hi91> {
        let mut out = Vec::new();
        d.decode(bytes, |Packet::Hi91(p)| out.push(p));
        out
    }

    /// A frame built by hand from the vendor's byte table, so the encoder cannot be checked
    /// against itself only.
    #[test]
    fn layout_matches_the_vendor_table() {
        let p = Hi91 {
            main_status: 0xBEEF,
            temperature_c: -12,
            pressure_pa: 1.0,
            system_time_ms: 0x0403_0201,
            acc_g: [2.0, 3.0, 4.0],
            gyr_dps: [5.0, 6.0, 7.0],
            mag_ut: [8.0, 9.0, 10.0],
            roll_deg: 11.0,
            pitch_deg: 12.0,
            yaw_deg: 13.0,
            quat_wxyz: [14.0, 15.0, 16.0, 17.0],
        };
        let payload = p.to_payload();
        assert_eq!(&payload[0..4], &[0x91, 0xEF, 0xBE, (-12i8) as u8]);
        assert_eq!(&payload[4..8], &1.0f32.to_le_bytes());
        assert_eq!(&payload[8..12], &[1, 2, 3, 4]);
        for (k, at) in (2..=17).zip((12..76).step_by(4)) {
            assert_eq!(
                &payload[at..at + 4],
                &(k as f32).to_le_bytes(),
                "offset {at}"
            );
        }
        let frame = encode_hi91_frame(&p);
        assert_eq!(&frame[0..4], &[0x5A, 0xA5, 76, 0]);
        let crc = crc16_xmodem(crc16_xmodem(0, &frame[0..4]), &frame[6..]);
        assert_eq!(u16::from_le_bytes([frame[4], frame[5]]), crc);
        assert_eq!(Hi91::from_payload(&payload), p);
    }

    #[test]
    fn si_conversion_uses_the_vendor_constants() {
        let p = Hi91 {
            acc_g: [1.0, -0.5, 0.0],
            gyr_dps: [180.0, -90.0, 0.0],
            roll_deg: 90.0,
            pitch_deg: -45.0,
            yaw_deg: 180.0,
            temperature_c: 37,
            system_time_ms: 123_456,
            quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            ..Hi91::default()
        };
        let s = p.to_sample();
        assert_eq!(s.accel_mps2, [9.8, -4.9, 0.0]);
        assert!((s.gyro_radps[0] - std::f32::consts::PI).abs() < 1e-6);
        assert!((s.gyro_radps[1] + std::f32::consts::FRAC_PI_2).abs() < 1e-6);
        assert!((s.euler_rad[2] - std::f32::consts::PI).abs() < 1e-6);
        assert_eq!(s.temperature_c, 37.0);
        assert_eq!(s.device_time_ms, 123_456);
        let back = Hi91::from_sample(&s);
        assert!((back.gyr_dps[0] - 180.0).abs() < 1e-4);
        assert!((back.acc_g[1] + 0.5).abs() < 1e-6);
        assert_eq!(back.temperature_c, 37);
    }

    #[test]
    fn frames_in_one_chunk_or_byte_by_byte_give_the_same_packets() {
        let mut stream = Vec::new();
        for i in 0..10 {
            stream.extend_from_slice(&encode_hi91_frame(&packet(i)));
        }
        let whole = decode_all(&mut Decoder::new(), &stream);
        let mut d = Decoder::new();
        let mut bytewise = Vec::new();
        for b in &stream {
            bytewise.extend(decode_all(&mut d, std::slice::from_ref(b)));
        }
        let expected: Vec<Hi91> = (0..10).map(packet).collect();
        assert_eq!(whole, expected);
        assert_eq!(bytewise, expected);
        assert_eq!(d.stats().packets, 10);
        assert_eq!(d.stats().discarded_bytes, 0);
        assert_eq!(d.pending(), 0);
    }

    #[test]
    fn errors_are_counted_by_kind() {
        let mut d = Decoder::new();
        // Garbage without sync bytes.
        assert!(decode_all(&mut d, &[1, 2, 3, 4, 5]).is_empty());
        assert_eq!(d.stats().discarded_bytes, 5);
        // A corrupt 0x91 frame.
        let mut bad = encode_hi91_frame(&packet(1));
        bad[30] ^= 0x40;
        assert!(decode_all(&mut d, &bad).is_empty());
        assert_eq!(d.stats().crc_errors, 1);
        // Impossible length.
        assert!(decode_all(&mut d, &[0x5A, 0xA5, 0xFF, 0xFF, 0, 0]).is_empty());
        assert_eq!(d.stats().framing_errors, 1);
        // A CRC-valid frame with an unknown tag is consumed whole.
        let mut buf = [0u8; 64];
        let n = encode_frame(&[0x81; 20], &mut buf).unwrap();
        assert!(decode_all(&mut d, &buf[..n]).is_empty());
        assert_eq!(d.stats().unknown_packets, 1);
        // A 0x91 packet with the wrong length.
        let n = encode_frame(&[0x91; 40], &mut buf).unwrap();
        assert!(decode_all(&mut d, &buf[..n]).is_empty());
        assert_eq!(d.stats().framing_errors, 2);
        // And the decoder still works.
        assert_eq!(
            decode_all(&mut d, &encode_hi91_frame(&packet(7))),
            vec![packet(7)]
        );
    }

    /// A header whose length field got corrupted claims to be long and swallows the frames
    /// behind it; the vendor decoder drops those, ours recovers them after the CRC fails.
    #[test]
    fn frames_swallowed_by_a_corrupt_length_are_recovered() {
        let mut stream = encode_hi91_frame(&packet(0)).to_vec();
        stream[2] = 0xF0; // claims 240 bytes
        stream[3] = 0x00;
        for i in 1..4 {
            stream.extend_from_slice(&encode_hi91_frame(&packet(i)));
        }
        let mut d = Decoder::new();
        let got = decode_all(&mut d, &stream);
        assert_eq!(got, vec![packet(1), packet(2), packet(3)]);
        assert_eq!(d.stats().crc_errors, 1);
    }

    #[test]
    fn encoder_rejects_impossible_payloads() {
        let mut out = [0u8; 600];
        assert_eq!(
            encode_frame(&[], &mut out),
            Err(FrameEncodeError::PayloadLength(0))
        );
        assert_eq!(
            encode_frame(&[0; 507], &mut out),
            Err(FrameEncodeError::PayloadLength(507))
        );
        assert_eq!(
            encode_frame(&[0; 10], &mut out[..15]),
            Err(FrameEncodeError::BufferTooSmall { need: 16, have: 15 })
        );
        assert_eq!(encode_frame(&[0; 506], &mut out), Ok(512));
    }

    fn arb_packet() -> impl Strategy<Value = Hi91> {
        (
            any::<u32>(),
            any::<u16>(),
            any::<i8>(),
            proptest::array::uniform4(-1e3f32..1e3),
        )
            .prop_map(|(t, st, temp, q)| Hi91 {
                main_status: st,
                temperature_c: temp,
                system_time_ms: t,
                acc_g: [q[0], q[1], q[2]],
                quat_wxyz: q,
                ..Hi91::default()
            })
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_in_arbitrary_chunks_never_panic(
            bytes in proptest::collection::vec(any::<u8>(), 0..3000),
            cuts in proptest::collection::vec(1usize..700, 1..20),
        ) {
            let mut d = Decoder::new();
            let mut rest = &bytes[..];
            for c in cuts.iter().cycle() {
                if rest.is_empty() { break; }
                let n = (*c).min(rest.len());
                d.decode(&rest[..n], |_| {});
                rest = &rest[n..];
                prop_assert!(d.pending() < MAX_FRAME_LEN);
            }
        }

        /// Sync-heavy noise: the decoder's worst case for length/CRC rejections.
        #[test]
        fn sync_heavy_noise_never_panics(
            bytes in proptest::collection::vec(prop_oneof![Just(0x5Au8), Just(0xA5u8), any::<u8>()], 0..3000),
        ) {
            let mut d = Decoder::new();
            d.decode(&bytes, |_| {});
            prop_assert!(d.pending() < MAX_FRAME_LEN);
        }

        /// Every frame between garbage (here free of sync bytes) comes out, whatever the chunking.
        #[test]
        fn frames_between_garbage_are_all_recovered(
            packets in proptest::collection::vec(arb_packet(), 1..12),
            garbage in proptest::collection::vec(proptest::collection::vec(any::<u8>().prop_filter("no sync", |b| *b != SYNC1), 0..40), 12),
            chunk in 1usize..200,
        ) {
            let mut stream = Vec::new();
            for (p, g) in packets.iter().zip(&garbage) {
                stream.extend_from_slice(g);
                stream.extend_from_slice(&encode_hi91_frame(p));
            }
            let mut d = Decoder::new();
            let mut got = Vec::new();
            for c in stream.chunks(chunk) {
                got.extend(decode_all(&mut d, c));
            }
            prop_assert_eq!(got.len(), packets.len());
            for (g, p) in got.iter().zip(&packets) {
                // Compare bit patterns: NaN-safe.
                prop_assert_eq!(g.to_payload(), p.to_payload());
            }
        }

        /// A flipped bit anywhere in a frame never yields a different packet, and never costs
        /// the frames around it (a length made longer holds the following frames back until
        /// enough bytes arrived to disprove it, then they come out).
        #[test]
        fn a_corrupted_frame_is_dropped_and_its_neighbours_survive(
            at in 0usize..HI91_FRAME_LEN,
            bit in 0u8..8,
        ) {
            let mut stream = Vec::new();
            for i in 0..10 {
                stream.extend_from_slice(&encode_hi91_frame(&packet(i)));
            }
            stream[HI91_FRAME_LEN + at] ^= 1 << bit;
            let mut d = Decoder::new();
            let got = decode_all(&mut d, &stream);
            let expected: Vec<Hi91> = (0..10).filter(|i| *i != 1).map(packet).collect();
            prop_assert_eq!(got, expected);
            let s = d.stats();
            prop_assert!(s.crc_errors + s.framing_errors > 0 || s.discarded_bytes > 0);
        }
    }
}
