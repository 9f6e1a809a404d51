//! The two payloads the benchmark sends, and the byte views the socket transports need.

use iceoryx2::prelude::ZeroCopySend;
use shm_types::{Header, JOINT_COUNT, JointSample, JointState, LAYOUT_VERSION, PublisherId};

/// Bytes of [`Blob4k`] after its stamps.
pub const BLOB_DATA_BYTES: usize = 4096 - 16;

/// A 4 KiB payload (a small image tile, a batch of samples): two stamps and filler bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("apf_bench::Blob4k")]
pub struct Blob4k {
    /// Sequence number, starting at 1.
    pub seq: u64,
    /// Monotonic time just before the send call.
    pub send_time_ns: u64,
    /// Filler, written by the sender and copied out by the receiver.
    pub data: [u8; BLOB_DATA_BYTES],
}
const _: () = assert!(core::mem::size_of::<Blob4k>() == 4096);

// `as_bytes` below reads whole messages as bytes, which is only sound without padding: the
// field sizes must add up to the struct size. If shm_types changes JointState, update this.
const _: () = assert!(core::mem::size_of::<Header>() == 3 * 8 + 4 + 4);
const _: () = assert!(core::mem::size_of::<JointSample>() == 6 * 4);
const _: () = assert!(
    core::mem::size_of::<JointState>()
        == core::mem::size_of::<Header>() + JOINT_COUNT * core::mem::size_of::<JointSample>() + 16
);

/// A message the benchmark can send over every transport.
///
/// # Safety
/// Implementors are `#[repr(C)]` plain old data without padding, for which every bit pattern
/// is a valid value (integers and floats only): the socket transports send and receive them as
/// raw bytes.
pub unsafe trait BenchMessage: Copy + core::fmt::Debug + ZeroCopySend + 'static {
    /// Name in the results table.
    const NAME: &'static str;
    /// A representative message (the sender's template).
    fn template() -> Self;
    /// Sequence number, starting at 1.
    fn seq(&self) -> u64;
    /// Monotonic time the sender stamped just before sending.
    fn send_time_ns(&self) -> u64;
    /// Stamps sequence number and send time (socket transports; iceoryx2 joint state is
    /// stamped by `shm_types::Publisher`).
    fn stamp(&mut self, seq: u64, send_time_ns: u64);
}

// SAFETY: repr(C), only u32/u64/f32 fields, no padding (asserted above).
unsafe impl BenchMessage for JointState {
    const NAME: &'static str = "joint_state";

    fn template() -> Self {
        let mut m = JointState::default();
        for (i, j) in m.joints.iter_mut().enumerate() {
            let i = i as f32;
            *j = JointSample {
                q_rad: 0.1 * i,
                dq_rad_s: -0.2 * i,
                torque_nm: 1.5 + i,
                temperature_c: 38.0 + i,
                status: shm_types::joint_status::ANSWERED | shm_types::joint_status::ENABLED,
                error_code: 0,
            };
        }
        m.board_time_us = 123_456;
        m
    }

    fn seq(&self) -> u64 {
        self.header.seq
    }

    fn send_time_ns(&self) -> u64 {
        self.header.publish_time_ns
    }

    fn stamp(&mut self, seq: u64, send_time_ns: u64) {
        self.header = Header {
            seq,
            sample_time_ns: send_time_ns,
            publish_time_ns: send_time_ns,
            publisher: PublisherId::TOOL,
            layout_version: LAYOUT_VERSION,
        };
    }
}

// SAFETY: repr(C), u64 and u8 fields only, no padding (size asserted above).
unsafe impl BenchMessage for Blob4k {
    const NAME: &'static str = "blob_4k";

    fn template() -> Self {
        let mut data = [0u8; BLOB_DATA_BYTES];
        for (i, b) in data.iter_mut().enumerate() {
            *b = (i % 251) as u8;
        }
        Blob4k {
            seq: 0,
            send_time_ns: 0,
            data,
        }
    }

    fn seq(&self) -> u64 {
        self.seq
    }

    fn send_time_ns(&self) -> u64 {
        self.send_time_ns
    }

    fn stamp(&mut self, seq: u64, send_time_ns: u64) {
        self.seq = seq;
        self.send_time_ns = send_time_ns;
    }
}

/// The message as bytes.
pub fn as_bytes<M: BenchMessage>(m: &M) -> &[u8] {
    // SAFETY: BenchMessage guarantees no padding, so every byte is initialised.
    unsafe { core::slice::from_raw_parts((m as *const M).cast::<u8>(), core::mem::size_of::<M>()) }
}

/// The message as writable bytes (a receive buffer).
pub fn as_bytes_mut<M: BenchMessage>(m: &mut M) -> &mut [u8] {
    // SAFETY: BenchMessage guarantees every bit pattern is a valid M, so any bytes written
    // through the slice leave a valid value.
    unsafe {
        core::slice::from_raw_parts_mut((m as *mut M).cast::<u8>(), core::mem::size_of::<M>())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip<M: BenchMessage>() {
        let mut a = M::template();
        a.stamp(42, 1_000_000_007);
        let mut b = M::template();
        as_bytes_mut(&mut b).copy_from_slice(as_bytes(&a));
        assert_eq!(b.seq(), 42);
        assert_eq!(b.send_time_ns(), 1_000_000_007);
        assert_eq!(as_bytes(&a), as_bytes(&b));
    }

    #[test]
    fn both_payloads_survive_a_byte_round_trip_with_their_stamps() {
        round_trip::<JointState>();
        round_trip::<Blob4k>();
    }

    #[test]
    fn joint_state_stamps_are_the_bus_header_fields() {
        let mut m = JointState::template();
        m.stamp(7, 99);
        assert_eq!(m.header.seq, 7);
        assert_eq!(m.header.publish_time_ns, 99);
        assert_eq!(m.header.layout_version, LAYOUT_VERSION);
    }
}
