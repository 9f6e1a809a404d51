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

/// Bytes waiting in the read queue of tty `fd` (`FIONREAD`): what a `read` would return
/// now. Unlike `read` and `poll`, it never waits for the kernel's tty worker.
pub fn bytes_waiting(fd: std::os::fd::RawFd) -> std::io::Result<usize> {
    let mut n: libc::c_int = 0;
    // SAFETY: FIONREAD writes one c_int through the pointer, which outlives the call.
    let rc = unsafe { libc::ioctl(fd, libc::FIONREAD, &mut n) };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(usize::try_from(n).unwrap_or(0))
}

/// Reads that never wait: `WouldBlock` unless [`bytes_waiting`] says bytes are there.
///
/// On Linux a tty `read` or `poll` that finds its queue empty first waits for the kernel
/// worker that moves bytes from the driver (a pty's other side) into that queue
/// (`tty_buffer_flush_work` in `n_tty_read`/`n_tty_poll`), even with `O_NONBLOCK` or a zero
/// timeout. That worker runs at normal priority, so on a loaded machine a real-time loop's
/// "non-blocking" read can stall for milliseconds. Asking `FIONREAD` first skips the wait:
/// bytes still with the worker are read on the next call. Every `probe_every` empty calls in
/// a row one real read is made, so a hang-up (EOF, `EIO`) is still seen.
#[derive(Debug)]
pub struct NoWaitReads<P> {
    inner: P,
    empty_calls: u32,
    probe_every: u32,
}

impl<P> NoWaitReads<P> {
    /// Wraps `inner`; one real read after `probe_every` empty calls in a row (at least 1).
    pub fn new(inner: P, probe_every: u32) -> Self {
        NoWaitReads {
            inner,
            empty_calls: 0,
            probe_every: probe_every.max(1),
        }
    }

    /// The wrapped port.
    pub fn get_ref(&self) -> &P {
        &self.inner
    }

    /// The wrapped port, mutably.
    pub fn get_mut(&mut self) -> &mut P {
        &mut self.inner
    }
}

impl<P: std::io::Read + std::os::fd::AsRawFd> std::io::Read for NoWaitReads<P> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if bytes_waiting(self.inner.as_raw_fd())? == 0 {
            self.empty_calls += 1;
            if self.empty_calls < self.probe_every {
                return Err(std::io::ErrorKind::WouldBlock.into());
            }
        }
        self.empty_calls = 0;
        self.inner.read(buf)
    }
}

impl<P: std::io::Write> std::io::Write for NoWaitReads<P> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.inner.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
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
    fn no_wait_reads_return_what_is_queued_and_still_see_a_hang_up() {
        use std::io::{Read, Write};
        let (mut master, path, slave) = pty_pair().unwrap();
        drop(slave);
        let port = open_serial(&path, 115_200, Duration::ZERO).unwrap();
        let mut port = NoWaitReads::new(port, 3);
        let mut buf = [0u8; 16];
        let e = port.read(&mut buf).unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::WouldBlock);
        master.write_all(b"abc").unwrap();
        // The tty worker moves the bytes soon; FIONREAD shows them once it has.
        let started = std::time::Instant::now();
        while bytes_waiting(std::os::fd::AsRawFd::as_raw_fd(port.get_ref())).unwrap() < 3 {
            assert!(
                started.elapsed() < Duration::from_secs(10),
                "bytes never arrived"
            );
            std::thread::sleep(Duration::from_millis(1));
        }
        assert_eq!(port.read(&mut buf).unwrap(), 3);
        assert_eq!(&buf[..3], b"abc");
        // The device side goes away: the periodic real read reports it.
        drop(master);
        let mut hung_up = false;
        for _ in 0..10 {
            match port.read(&mut buf) {
                Ok(0) => hung_up = true,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
                Err(_) => hung_up = true,
                Ok(n) => panic!("read {n} bytes from a closed pty"),
            }
            if hung_up {
                break;
            }
        }
        assert!(hung_up, "a closed device side was never reported");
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
