//! What the serial drivers share: link counters and the read step with its error sorting.

use std::io::{self, Read};

use crate::error::{IoClass, classify};

/// Counters of one device link, the same shape for every driver so a service can publish them
/// uniformly. Counts only grow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LinkStats {
    /// Valid frames (samples, feedback frames, events) delivered.
    pub frames: u64,
    /// Frames dropped because their checksum did not match.
    pub crc_errors: u64,
    /// Frames dropped because their framing was impossible (length, COBS, truncation).
    pub framing_errors: u64,
    /// Well-formed frames of a kind this driver does not handle (dropped).
    pub unknown: u64,
    /// Well-formed frames refused for their content (wrong protocol version, NaN, bad enum).
    pub rejected: u64,
    /// Frames the peer sent that never arrived, from sequence-number gaps (0 if the protocol
    /// has no sequence numbers).
    pub lost: u64,
    /// Bytes skipped while looking for a frame start.
    pub discarded_bytes: u64,
}

/// Result of one read attempt on a transport.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ReadStep {
    /// `n` bytes arrived.
    Data(usize),
    /// Nothing for now (transport timeout, `WouldBlock`).
    NoData,
}

/// Why a link stopped working.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum LinkFault {
    Disconnected,
    Io(io::ErrorKind),
}

/// One read, with EINTR retried and the outcome sorted. EOF counts as a disconnection.
pub(crate) fn read_step<T: Read + ?Sized>(
    t: &mut T,
    buf: &mut [u8],
) -> Result<ReadStep, LinkFault> {
    loop {
        return match t.read(buf) {
            Ok(0) => Err(LinkFault::Disconnected),
            Ok(n) => Ok(ReadStep::Data(n)),
            Err(e) => match classify(&e) {
                IoClass::Retry => continue,
                IoClass::NoData => Ok(ReadStep::NoData),
                IoClass::Disconnected => Err(LinkFault::Disconnected),
                IoClass::Other(kind) => Err(LinkFault::Io(kind)),
            },
        };
    }
}

/// Write all of `bytes`, retrying EINTR and short writes; a transport timeout is an I/O fault
/// (a serial port that cannot take 150 bytes within its timeout is broken).
pub(crate) fn write_all_step<T: io::Write + ?Sized>(
    t: &mut T,
    mut bytes: &[u8],
) -> Result<(), LinkFault> {
    while !bytes.is_empty() {
        match t.write(bytes) {
            Ok(0) => return Err(LinkFault::Disconnected),
            Ok(n) => bytes = &bytes[n..],
            Err(e) => match classify(&e) {
                IoClass::Retry => {}
                IoClass::NoData => return Err(LinkFault::Io(io::ErrorKind::TimedOut)),
                IoClass::Disconnected => return Err(LinkFault::Disconnected),
                IoClass::Other(kind) => return Err(LinkFault::Io(kind)),
            },
        }
    }
    loop {
        return match t.flush() {
            Ok(()) => Ok(()),
            Err(e) => match classify(&e) {
                IoClass::Retry => continue,
                IoClass::Disconnected => Err(LinkFault::Disconnected),
                IoClass::NoData => Err(LinkFault::Io(io::ErrorKind::TimedOut)),
                IoClass::Other(kind) => Err(LinkFault::Io(kind)),
            },
        };
    }
}

/// Host stamps for frames that arrive in bursts: every frame one read completed arrived by
/// that read's return, so the newest is stamped with it and the older ones earlier by the
/// device's own clock, as far as that clock is plausible (forward, under a second; else the
/// read's time). Stamps strictly increase across bursts, so no two frames share one.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct BurstStamps {
    last_ns: u64,
}

impl BurstStamps {
    /// The stamp of a frame whose device clock reads `device_us`, in a burst whose newest
    /// frame reads `newest_device_us` and whose read returned at `read_ns`. Call oldest first.
    pub(crate) fn stamp(&mut self, read_ns: u64, newest_device_us: u64, device_us: u64) -> u64 {
        let back_us = newest_device_us
            .checked_sub(device_us)
            .filter(|us| *us < 1_000_000)
            .unwrap_or(0);
        let t = read_ns
            .saturating_sub(back_us * 1_000)
            .max(self.last_ns + 1);
        self.last_ns = t;
        t
    }
}

#[cfg(test)]
mod burst_tests {
    use super::BurstStamps;

    #[test]
    fn a_burst_keeps_the_device_spacing_and_stamps_never_repeat() {
        let mut s = BurstStamps::default();
        // Three frames 2 ms apart on the device, one read at 1 s.
        let read = 1_000_000_000;
        let got: Vec<u64> = [10_000, 12_000, 14_000]
            .iter()
            .map(|d| s.stamp(read, 14_000, *d))
            .collect();
        assert_eq!(got, [read - 4_000_000, read - 2_000_000, read]);
        // The next read came back at the same instant (a coarse clock): still later.
        assert_eq!(s.stamp(read, 16_000, 16_000), read + 1);
        // An implausible device clock (backwards, or a second apart): the read's time, kept
        // increasing.
        let read2 = 2_000_000_000;
        assert_eq!(s.stamp(read2, 5_000, 9_000), read2);
        assert_eq!(s.stamp(read2, 5_000_000, 1_000), read2 + 1);
    }
}
