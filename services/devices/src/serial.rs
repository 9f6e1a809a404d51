//! Opening a serial device (a USB CDC port, a USB-serial adapter or a simulator's pty) the same
//! way for every driver: raw 8N1, no flow control, exclusive, with a read timeout.

use std::time::Duration;

pub use serialport::TTYPort;

/// Error from [`open_serial`]. Not on a hot path, so it names the device.
#[derive(Debug, thiserror::Error)]
#[error("cannot open serial device {path}: {source}")]
pub struct SerialOpenError {
    /// The path that was opened.
    pub path: String,
    /// What serialport said.
    #[source]
    pub source: serialport::Error,
}

/// Open `path` raw at `baud` (ignored by USB CDC and ptys), reads returning
/// `io::ErrorKind::TimedOut` after `read_timeout` without data.
pub fn open_serial(
    path: &str,
    baud: u32,
    read_timeout: Duration,
) -> Result<TTYPort, SerialOpenError> {
    serialport::new(path, baud)
        .data_bits(serialport::DataBits::Eight)
        .parity(serialport::Parity::None)
        .stop_bits(serialport::StopBits::One)
        .flow_control(serialport::FlowControl::None)
        .timeout(read_timeout)
        .open_native()
        .map_err(|source| SerialOpenError {
            path: path.to_owned(),
            source,
        })
}

/// A connected pseudo-terminal pair: `(device_side, host_side_path, host_side)`. The device
/// side (the pty master) is what a simulator writes into; `host_side_path` is what a driver
/// opens as if it were `/dev/ttyUSB0`. Keep `host_side` open until the driver has opened the
/// path, or drop it right away if the driver uses it directly.
///
/// Both ends are close-on-exec: a child process started later must not inherit the master,
/// or the driver would never see the device hang up when the simulator closes it.
pub fn pty_pair() -> Result<(TTYPort, String, TTYPort), serialport::Error> {
    let (master, slave) = TTYPort::pair()?;
    for fd in [
        std::os::fd::AsRawFd::as_raw_fd(&master),
        std::os::fd::AsRawFd::as_raw_fd(&slave),
    ] {
        // SAFETY: fcntl on descriptors this function owns; F_SETFD takes no pointers.
        let rc = unsafe { libc::fcntl(fd, libc::F_SETFD, libc::FD_CLOEXEC) };
        if rc != 0 {
            return Err(serialport::Error::new(
                serialport::ErrorKind::Io(std::io::ErrorKind::Other),
                "cannot set close-on-exec on the pty",
            ));
        }
    }
    let path = serialport::SerialPort::name(&slave).ok_or_else(|| {
        serialport::Error::new(serialport::ErrorKind::Unknown, "pty slave has no name")
    })?;
    Ok((master, path, slave))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};

    #[test]
    fn a_pty_path_opens_like_a_serial_device_and_carries_bytes_both_ways() {
        let (mut master, path, slave) = pty_pair().unwrap();
        let mut port = open_serial(&path, 921_600, Duration::from_millis(500)).unwrap();
        drop(slave);
        master
            .write_all(&[0x00, 0x5A, 0xA5, 0x0A, 0x0D, 0xFF])
            .unwrap();
        let mut got = [0u8; 6];
        port.read_exact(&mut got).unwrap();
        // Raw mode: no CR/LF translation, no dropped NUL.
        assert_eq!(got, [0x00, 0x5A, 0xA5, 0x0A, 0x0D, 0xFF]);
        port.write_all(&[0x0A, 0x00, 0x11]).unwrap();
        let mut back = [0u8; 3];
        master.read_exact(&mut back).unwrap();
        assert_eq!(back, [0x0A, 0x00, 0x11]);
    }

    #[test]
    fn a_missing_device_names_its_path() {
        let err = open_serial(
            "/dev/does-not-exist-apf",
            115_200,
            Duration::from_millis(10),
        )
        .unwrap_err();
        assert!(err.to_string().contains("/dev/does-not-exist-apf"));
    }
}
