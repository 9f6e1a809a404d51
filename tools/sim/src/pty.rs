//! One simulated device's pseudo-terminal: the master side, non-blocking, with a fixed
//! transmit buffer so a slow or absent reader never stalls physics.
//!
//! Whole frames only: a frame is queued if it fits in the buffer, else dropped and counted.
//! When the host side stops reading and the kernel's buffer fills, the stale bytes waiting on
//! the host side and in our buffer are discarded (counted), so a driver that opens the device
//! late reads fresh data, as from a real device that was streaming into an unopened port.

use std::fs::File;
use std::io::{self, Read, Write};
use std::os::fd::{AsRawFd, FromRawFd, IntoRawFd};

use devices::serial::pty_pair;

/// Bytes the transmit buffer holds (about 50 IMU frames).
pub const TX_CAPACITY: usize = 4096;

/// Counters of one pty.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PtyStats {
    /// Frames accepted into the transmit buffer.
    pub frames_queued: u64,
    /// Frames dropped because the transmit buffer was full.
    pub frames_overflowed: u64,
    /// Bytes handed to the kernel.
    pub bytes_written: u64,
    /// Times the host side was not reading and stale bytes were discarded.
    pub stale_flushes: u64,
    /// Bytes read from the host.
    pub bytes_read: u64,
}

/// The device side of one pty.
#[derive(Debug)]
pub struct PtyDevice {
    master: File,
    /// Held open so the line stays up (and keeps its raw settings) while no driver has it
    /// open; also the handle the stale input is flushed through.
    slave: File,
    path: String,
    tx: Box<[u8; TX_CAPACITY]>,
    tx_len: usize,
    stats: PtyStats,
}

impl PtyDevice {
    /// A new pty in raw mode, master non-blocking.
    pub fn open() -> io::Result<PtyDevice> {
        let (master, path, slave) = pty_pair().map_err(io::Error::other)?;
        // SAFETY: the fds come straight out of TTYPorts we own and give up here.
        let master = unsafe { File::from_raw_fd(master.into_raw_fd()) };
        let slave = unsafe { File::from_raw_fd(slave.into_raw_fd()) };
        set_nonblocking(&master)?;
        Ok(PtyDevice {
            master,
            slave,
            path,
            tx: Box::new([0; TX_CAPACITY]),
            tx_len: 0,
            stats: PtyStats::default(),
        })
    }

    /// The path a driver opens (`/dev/pts/N`).
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Counters.
    pub fn stats(&self) -> PtyStats {
        self.stats
    }

    /// Queue a whole frame; `false` if it did not fit (dropped, counted).
    pub fn queue(&mut self, frame: &[u8]) -> bool {
        if self.tx_len + frame.len() > TX_CAPACITY {
            self.stats.frames_overflowed += 1;
            return false;
        }
        self.tx[self.tx_len..self.tx_len + frame.len()].copy_from_slice(frame);
        self.tx_len += frame.len();
        self.stats.frames_queued += 1;
        true
    }

    /// Write what the kernel takes now; never blocks.
    pub fn flush(&mut self) {
        while self.tx_len > 0 {
            match self.master.write(&self.tx[..self.tx_len]) {
                Ok(0) => break,
                Ok(n) => {
                    self.tx.copy_within(n..self.tx_len, 0);
                    self.tx_len -= n;
                    self.stats.bytes_written += n as u64;
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                    // The host side's input queue is full: nobody is reading. Discard what
                    // waits there and here; a reader that comes later must get fresh data.
                    // SAFETY: a valid tty fd we own.
                    unsafe { libc::tcflush(self.slave.as_raw_fd(), libc::TCIFLUSH) };
                    self.tx_len = 0;
                    self.stats.stale_flushes += 1;
                    break;
                }
                // EIO and the like: no reader right now; keep the bytes for later.
                Err(_) => break,
            }
        }
    }

    /// Read what the host sent, without blocking; `Ok(0)` when nothing is waiting.
    pub fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        // FIONREAD first: a tty read that finds its queue empty waits for the kernel's
        // normal-priority tty worker even on a non-blocking fd, which stalled this real-time
        // loop on a loaded machine (see devices::serial::NoWaitTty). EIO reads as "nothing"
        // here anyway, so no real read is needed to see a hang-up.
        if devices::serial::bytes_waiting(self.master.as_raw_fd())? == 0 {
            return Ok(0);
        }
        loop {
            return match self.master.read(buf) {
                Ok(n) => {
                    self.stats.bytes_read += n as u64;
                    Ok(n)
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => Ok(0),
                // No slave side open (cannot happen while we hold it, but harmless).
                Err(e) if e.raw_os_error() == Some(libc::EIO) => Ok(0),
                Err(e) => Err(e),
            };
        }
    }
}

fn set_nonblocking(f: &File) -> io::Result<()> {
    let fd = f.as_raw_fd();
    // SAFETY: fcntl on a valid fd we own.
    let flags = unsafe { libc::fcntl(fd, libc::F_GETFL) };
    if flags < 0 || unsafe { libc::fcntl(fd, libc::F_SETFL, flags | libc::O_NONBLOCK) } < 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn frames_reach_a_driver_that_opened_the_path() {
        let mut dev = PtyDevice::open().unwrap();
        let mut port =
            devices::serial::open_serial(dev.path(), 921_600, Duration::from_millis(500)).unwrap();
        assert!(dev.queue(&[0x5A, 0x00, 0x0A, 0xFF]));
        dev.flush();
        let mut got = [0u8; 4];
        port.read_exact(&mut got).unwrap();
        assert_eq!(got, [0x5A, 0x00, 0x0A, 0xFF]);
        port.write_all(&[1, 2, 3]).unwrap();
        let mut back = [0u8; 8];
        let mut n = 0;
        for _ in 0..1000 {
            n += dev.read(&mut back[n..]).unwrap();
            if n >= 3 {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        assert_eq!(&back[..n], &[1, 2, 3]);
    }

    #[test]
    fn nobody_reading_never_blocks_and_a_late_reader_gets_fresh_bytes() {
        let mut dev = PtyDevice::open().unwrap();
        // Far more than any kernel pty buffer, with nobody reading.
        for _ in 0..20_000 {
            dev.queue(&[0x11; 64]);
            dev.flush();
        }
        let s = dev.stats();
        assert!(s.stale_flushes > 0, "{s:?}");
        let mut port =
            devices::serial::open_serial(dev.path(), 921_600, Duration::from_millis(200)).unwrap();
        dev.queue(&[0x22; 8]);
        dev.flush();
        // What is waiting is at most the bytes written since the last flush, then the new ones.
        let mut buf = vec![0u8; 1 << 20];
        let mut got = Vec::new();
        while let Ok(n) = port.read(&mut buf) {
            got.extend_from_slice(&buf[..n]);
            if got.ends_with(&[0x22; 8]) {
                break;
            }
        }
        assert!(got.ends_with(&[0x22; 8]));
        assert!(got.len() < 200_000, "{} stale bytes", got.len());
    }
}
