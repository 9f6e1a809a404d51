//! Opening a serial device (a USB CDC port, a USB-serial adapter or a simulator's pty) the same
//! way for every driver: raw 8N1, no flow control, exclusive, with a read timeout.

use std::os::fd::{AsRawFd, FromRawFd, IntoRawFd};
use std::os::unix::fs::OpenOptionsExt;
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
///
/// `serialport` sets the line through Linux's `termios2` ioctls (`TCGETS2`/`TCSETS2`, for any
/// baud rate). Where those are missing but the device is a tty (user-mode emulation:
/// `qemu-aarch64` up to at least 10.0 answers them `ENOTTY`, so an aarch64 build tried on an
/// x86 machine could open no device), the same settings are made with the classic termios
/// calls instead ([`open_serial_classic`]; standard baud rates only) and a warning says so.
pub fn open_serial(
    path: &str,
    baud: u32,
    read_timeout: Duration,
) -> Result<TTYPort, SerialOpenError> {
    let opened = serialport::new(path, baud)
        .data_bits(serialport::DataBits::Eight)
        .parity(serialport::Parity::None)
        .stop_bits(serialport::StopBits::One)
        .flow_control(serialport::FlowControl::None)
        .timeout(read_timeout)
        .open_native();
    match opened {
        Ok(port) => Ok(port),
        Err(source) if lacks_termios2(path) => {
            tracing::warn!(
                "{path}: this kernel (or emulator) refuses the termios2 ioctls serialport uses \
                 ({source}); setting the line with classic termios instead"
            );
            open_serial_classic(path, baud, read_timeout)
        }
        Err(source) => Err(SerialOpenError {
            path: path.to_owned(),
            source,
        }),
    }
}

/// `path` is a tty that answers the classic `TCGETS` but refuses `TCGETS2`.
fn lacks_termios2(path: &str) -> bool {
    let Ok(file) = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NOCTTY | libc::O_NONBLOCK)
        .open(path)
    else {
        return false;
    };
    let fd = file.as_raw_fd();
    // SAFETY: both ioctls write at most one struct of the named type through the pointer,
    // which outlives the calls; `fd` stays open for both.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        let mut t2: libc::termios2 = std::mem::zeroed();
        libc::ioctl(fd, libc::TCGETS, &mut t) == 0
            && libc::ioctl(fd, libc::TCGETS2, &mut t2) != 0
            && std::io::Error::last_os_error().raw_os_error() == Some(libc::ENOTTY)
    }
}

/// [`open_serial`] through the classic termios calls (`tcgetattr`/`cfmakeraw`/`cfsetspeed`/
/// `tcsetattr`): raw 8N1, no flow control, the modem lines ignored, exclusive (`flock` and
/// `TIOCEXCL`; a port another process holds is refused). `baud` must be a standard rate.
pub fn open_serial_classic(
    path: &str,
    baud: u32,
    read_timeout: Duration,
) -> Result<TTYPort, SerialOpenError> {
    let err = |kind, what: String| SerialOpenError {
        path: path.to_owned(),
        source: serialport::Error::new(kind, what),
    };
    let os = |what: &str| {
        let e = std::io::Error::last_os_error();
        err(serialport::ErrorKind::Io(e.kind()), format!("{what}: {e}"))
    };
    let speed = standard_speed(baud).ok_or_else(|| {
        err(
            serialport::ErrorKind::InvalidInput,
            format!("{baud} baud is not a standard rate (classic termios sets only those)"),
        )
    })?;
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NOCTTY | libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
        .map_err(|e| err(serialport::ErrorKind::Io(e.kind()), e.to_string()))?;
    let fd = file.as_raw_fd();
    // SAFETY: flock takes no pointers; `fd` is open.
    if unsafe { libc::flock(fd, libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        return Err(os("the port is in use (flock)"));
    }
    // SAFETY: tcgetattr/tcsetattr read and write one termios through pointers to a local
    // that outlives the calls; cfmakeraw and cfsetspeed only write that local; fcntl takes
    // an int.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        if libc::tcgetattr(fd, &mut t) != 0 {
            return Err(os("tcgetattr"));
        }
        libc::cfmakeraw(&mut t);
        t.c_cflag &= !(libc::CSTOPB | libc::PARENB | libc::CRTSCTS | libc::CSIZE);
        t.c_cflag |= libc::CS8 | libc::CLOCAL | libc::CREAD;
        t.c_iflag &= !(libc::IXON | libc::IXOFF | libc::IXANY);
        if libc::cfsetspeed(&mut t, speed) != 0 {
            return Err(os("cfsetspeed"));
        }
        if libc::tcsetattr(fd, libc::TCSANOW, &t) != 0 {
            return Err(os("tcsetattr"));
        }
        // Blocking from here on, as serialport leaves its ports (reads wait up to the
        // timeout in `poll`).
        let flags = libc::fcntl(fd, libc::F_GETFL);
        if flags < 0 || libc::fcntl(fd, libc::F_SETFL, flags & !libc::O_NONBLOCK) != 0 {
            return Err(os("fcntl"));
        }
    }
    // SAFETY: the descriptor is open and owned by nothing else once `into_raw_fd` gives it
    // up; TTYPort takes it over (TIOCEXCL, the flock again on the same open file, close on
    // drop).
    let mut port = unsafe { TTYPort::from_raw_fd(file.into_raw_fd()) };
    serialport::SerialPort::set_timeout(&mut port, read_timeout).map_err(|source| {
        SerialOpenError {
            path: path.to_owned(),
            source,
        }
    })?;
    Ok(port)
}

/// The termios speed constant of a standard baud rate.
fn standard_speed(baud: u32) -> Option<libc::speed_t> {
    Some(match baud {
        9_600 => libc::B9600,
        19_200 => libc::B19200,
        38_400 => libc::B38400,
        57_600 => libc::B57600,
        115_200 => libc::B115200,
        230_400 => libc::B230400,
        460_800 => libc::B460800,
        500_000 => libc::B500000,
        576_000 => libc::B576000,
        921_600 => libc::B921600,
        1_000_000 => libc::B1000000,
        1_500_000 => libc::B1500000,
        2_000_000 => libc::B2000000,
        3_000_000 => libc::B3000000,
        4_000_000 => libc::B4000000,
        _ => return None,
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

/// Tty I/O that never waits: reads return `WouldBlock` unless [`bytes_waiting`] says bytes
/// are there, writes go straight to `write(2)` on a non-blocking descriptor, `flush` is a
/// no-op. For a real-time loop that owns a serial port.
///
/// On Linux a tty `read` or `poll` that finds its input queue empty first waits for the
/// kernel worker that moves bytes from the driver (a pty's other side) into that queue
/// (`tty_buffer_flush_work` in `n_tty_read`/`n_tty_poll`), even with `O_NONBLOCK` or a zero
/// timeout. That worker runs at normal priority, so on a loaded machine such a call can
/// stall the loop for milliseconds. `serialport`'s own `write` polls for writability first
/// (the same wait: control's tick was held 4 to 6.5 ms in that `ppoll` at start-up, kernel
/// stack `n_tty_poll` → `__flush_work`) and its `flush` is `tcdrain`, which waits until the
/// bytes have left. So this wrapper bypasses both: `FIONREAD` and `read(2)` for input,
/// `write(2)` for output. A write the kernel cannot take now (the other side stopped
/// reading and the queue is full) returns `WouldBlock` instead of waiting.
///
/// A hang-up (the pty master closed, a USB device unplugged) is still seen: the kernel hangs
/// the tty up and `FIONREAD`, `read` and `write` then fail with `EIO`.
#[derive(Debug)]
pub struct NoWaitTty<P> {
    inner: P,
}

impl<P: std::os::fd::AsRawFd> NoWaitTty<P> {
    /// Wraps `inner`, switching its open file (and so every descriptor sharing it, `inner`'s
    /// own reads and writes included) to non-blocking for good.
    ///
    /// A write the kernel takes only part of before its queue is full returns that part; the
    /// caller's `write_all` then fails with the rest unsent. The frame protocols on top
    /// (COBS for the lower board) resynchronise at the next delimiter, and the other side
    /// drops the torn frame as corrupt (its CRC fails).
    pub fn new(inner: P) -> std::io::Result<Self> {
        let fd = inner.as_raw_fd();
        // SAFETY: fcntl on a descriptor `inner` owns; F_GETFL takes no pointer.
        let flags = unsafe { libc::fcntl(fd, libc::F_GETFL) };
        if flags < 0 {
            return Err(std::io::Error::last_os_error());
        }
        // SAFETY: as above; F_SETFL takes an int.
        if unsafe { libc::fcntl(fd, libc::F_SETFL, flags | libc::O_NONBLOCK) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(NoWaitTty { inner })
    }
}

impl<P> NoWaitTty<P> {
    /// The wrapped port.
    pub fn get_ref(&self) -> &P {
        &self.inner
    }

    /// The wrapped port, mutably.
    pub fn get_mut(&mut self) -> &mut P {
        &mut self.inner
    }
}

/// `read(2)`/`write(2)`'s return value as io: `EAGAIN` is `WouldBlock`.
fn syscall_len(rc: isize) -> std::io::Result<usize> {
    if rc < 0 {
        Err(std::io::Error::last_os_error())
    } else {
        Ok(rc as usize)
    }
}

impl<P: std::os::fd::AsRawFd> std::io::Read for NoWaitTty<P> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let fd = self.inner.as_raw_fd();
        if bytes_waiting(fd)? == 0 {
            return Err(std::io::ErrorKind::WouldBlock.into());
        }
        // SAFETY: `buf` is valid for `buf.len()` bytes of writes for the whole call.
        syscall_len(unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) })
    }
}

impl<P: std::os::fd::AsRawFd> std::io::Write for NoWaitTty<P> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        // SAFETY: `buf` is valid for `buf.len()` bytes of reads for the whole call.
        syscall_len(unsafe { libc::write(self.inner.as_raw_fd(), buf.as_ptr().cast(), buf.len()) })
    }

    /// Nothing to do: the kernel sends what `write` handed it on its own, and waiting until
    /// it has (`tcdrain`) is what a real-time loop must not do.
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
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
    fn the_classic_termios_path_opens_raw_exclusive_and_refuses_a_rate_it_cannot_set() {
        let (mut master, path, slave) = pty_pair().unwrap();
        let mut port = open_serial_classic(&path, 921_600, Duration::from_millis(500)).unwrap();
        drop(slave);
        master
            .write_all(&[0x00, 0x5A, 0xA5, 0x0A, 0x0D, 0xFF, 0x11, 0x13])
            .unwrap();
        let mut got = [0u8; 8];
        port.read_exact(&mut got).unwrap();
        // Raw: no CR/LF translation, no dropped NUL, XON/XOFF bytes are data.
        assert_eq!(got, [0x00, 0x5A, 0xA5, 0x0A, 0x0D, 0xFF, 0x11, 0x13]);
        port.write_all(&[0x0A, 0x00, 0x11]).unwrap();
        let mut back = [0u8; 3];
        master.read_exact(&mut back).unwrap();
        assert_eq!(back, [0x0A, 0x00, 0x11]);
        // Reads time out as configured rather than blocking.
        let t0 = std::time::Instant::now();
        let e = port.read(&mut back).unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::TimedOut, "{e}");
        assert!(t0.elapsed() >= Duration::from_millis(400));
        // Exclusive: a second open of the same port is refused, by either path.
        let e = open_serial_classic(&path, 921_600, Duration::from_millis(10)).unwrap_err();
        assert!(e.to_string().contains(&path), "{e}");
        assert!(open_serial(&path, 921_600, Duration::from_millis(10)).is_err());
        drop(port);
        // A rate classic termios has no constant for.
        let e = open_serial_classic(&path, 1_234_567, Duration::from_millis(10)).unwrap_err();
        assert!(e.to_string().contains("1234567 baud"), "{e}");
    }

    #[test]
    fn no_wait_reads_return_what_is_queued_and_see_a_hang_up() {
        let (mut master, path, slave) = pty_pair().unwrap();
        drop(slave);
        // A port opened with a long timeout: the wrapper must not use it.
        let port = open_serial(&path, 115_200, Duration::from_secs(30)).unwrap();
        let mut port = NoWaitTty::new(port).unwrap();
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
        // The device side goes away: the next read reports it (EIO), not "no data".
        drop(master);
        let e = port.read(&mut buf).unwrap_err();
        assert_ne!(e.kind(), std::io::ErrorKind::WouldBlock, "{e}");
        let e = port.write(b"x").unwrap_err();
        assert_ne!(e.kind(), std::io::ErrorKind::WouldBlock, "{e}");
    }

    #[test]
    fn no_wait_writes_reach_the_other_side_and_refuse_instead_of_waiting_when_it_stops_reading() {
        let (mut master, path, slave) = pty_pair().unwrap();
        drop(slave);
        let port = open_serial(&path, 921_600, Duration::from_secs(30)).unwrap();
        let mut port = NoWaitTty::new(port).unwrap();
        port.write_all(b"hello").unwrap();
        port.flush().unwrap();
        let mut got = [0u8; 5];
        master.read_exact(&mut got).unwrap();
        assert_eq!(&got, b"hello");
        // Nobody reads the master now: the kernel's queue fills, then writes are refused
        // (a blocking write would hang here).
        let chunk = [0x55u8; 1024];
        let mut taken = 0usize;
        let refused = loop {
            match port.write(&chunk) {
                Ok(n) => taken += n,
                Err(e) => break e,
            }
            assert!(
                taken < 64 << 20,
                "the pty took {taken} bytes without a reader"
            );
        };
        assert_eq!(refused.kind(), std::io::ErrorKind::WouldBlock, "{refused}");
        assert!(taken > 0);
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
