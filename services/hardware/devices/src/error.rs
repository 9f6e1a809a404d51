//! The one error vocabulary every driver trait shares (embedded-hal style `Error::kind`).

use std::io;

/// What kind of failure a driver reported, independent of the driver.
///
/// Callers decide on the kind (retry on `Timeout`, reopen on `Disconnected`, ...) and keep the
/// concrete error for the log.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// Nothing valid arrived within the driver's timeout. The link may still be fine.
    Timeout,
    /// The device went away (EOF, hangup, EIO): reopen it.
    Disconnected,
    /// The caller asked for something that must never reach the device (a NaN gain, ...).
    /// Nothing was written.
    InvalidCommand,
    /// Any other I/O failure of the transport.
    Io,
}

/// Implemented by every driver error: a small `Copy` value with a [`ErrorKind`].
pub trait DeviceError: std::error::Error + Copy + Send + Sync + 'static {
    /// The kind of this error.
    fn kind(&self) -> ErrorKind;
}

/// How the drivers sort a transport's `io::Error`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum IoClass {
    /// Try the same call again (EINTR).
    Retry,
    /// No data for now (transport timeout or `WouldBlock`): check the driver's deadline.
    NoData,
    /// The peer is gone.
    Disconnected,
    /// Anything else.
    Other(io::ErrorKind),
}

pub(crate) fn classify(e: &io::Error) -> IoClass {
    match e.kind() {
        io::ErrorKind::Interrupted => IoClass::Retry,
        io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock => IoClass::NoData,
        io::ErrorKind::BrokenPipe
        | io::ErrorKind::UnexpectedEof
        | io::ErrorKind::ConnectionReset
        | io::ErrorKind::ConnectionAborted
        | io::ErrorKind::NotConnected => IoClass::Disconnected,
        kind => match e.raw_os_error() {
            // A pty whose other side closed, or a USB serial device that was unplugged.
            Some(libc::EIO) | Some(libc::ENXIO) | Some(libc::ENODEV) => IoClass::Disconnected,
            _ => IoClass::Other(kind),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn io_errors_are_sorted_by_what_the_caller_must_do() {
        assert_eq!(
            classify(&io::Error::from(io::ErrorKind::Interrupted)),
            IoClass::Retry
        );
        assert_eq!(
            classify(&io::Error::from(io::ErrorKind::TimedOut)),
            IoClass::NoData
        );
        assert_eq!(
            classify(&io::Error::from(io::ErrorKind::WouldBlock)),
            IoClass::NoData
        );
        assert_eq!(
            classify(&io::Error::from(io::ErrorKind::BrokenPipe)),
            IoClass::Disconnected
        );
        assert_eq!(
            classify(&io::Error::from_raw_os_error(libc::EIO)),
            IoClass::Disconnected
        );
        assert_eq!(
            classify(&io::Error::from(io::ErrorKind::PermissionDenied)),
            IoClass::Other(io::ErrorKind::PermissionDenied)
        );
    }
}
