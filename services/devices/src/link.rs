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
