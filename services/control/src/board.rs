//! The motor bus inside the control process: the DM-MC02 lower board over USB serial (or the
//! simulator's pty that speaks the same protocol).
//!
//! Control writes each tick's command straight to the board from its real-time thread (one
//! ~150-byte write, no hop through another process) and reads the board's feedback without
//! waiting. Both are also published on the bus, so the logger, inference and the monitor see
//! exactly what went to the motors and what came back.
//!
//! Never blocks the loop: the serial port is opened with a zero read timeout and
//! [`LowerBoardHost::poll_feedback`] only takes what has arrived.
//!
//! A link that drops (the USB cable pulled, the board reset: a write fails as disconnected)
//! is reopened off the real-time thread: the tick hands the dead port to a reopen thread and
//! carries on without one (every send fails and is counted, so control damps on
//! `actuator_link`); the thread retries the device with backoff (50 ms doubling to 1 s),
//! checks the board answers, and hands the new port back, which the tick takes on its next
//! send. Driving resumes only through an operator's enable (the `actuator_link` damping is
//! latched).
//!
//! A panic anywhere in the process still reaches the board: [`Actuators::damp_on_panic`]
//! registers, with the node harness's panic hook (`rt::node::on_panic`), a damping frame
//! encoded beforehand and a duplicate of the current port's descriptor ([`LastResortPort`],
//! which the reopen thread points at each new port); the hook writes it with plain `write(2)`
//! calls, no lock and no allocation, before the process ends.

use crate::actuators::{ActuatorError, Actuators};
use anyhow::Context;
use devices::joint_bus::{FeedbackReading, JointBus, LowerBoardHost};
use devices::lower_board::{self, JointMode};
use devices::serial::{NoWaitTty, TTYPort, open_serial};
use shm_types::*;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, sync_channel};
use std::time::{Duration, Instant};

/// Messages each of the board's outbox rings holds: half a second of 500 Hz feedback.
const OUTBOX_CAPACITY: usize = 256;

type Host = LowerBoardHost<NoWaitTty<TTYPort>>;

/// First wait between reopen attempts; it doubles up to [`REOPEN_BACKOFF_MAX`].
pub const REOPEN_BACKOFF_MIN: Duration = Duration::from_millis(50);
/// Longest wait between reopen attempts.
pub const REOPEN_BACKOFF_MAX: Duration = Duration::from_secs(1);

/// Converts a bus command to the lower board's frame. Unknown modes are `Disabled`.
pub fn to_board_frame(cmd: &JointCommand) -> lower_board::JointCommandFrame {
    let mut frame = lower_board::JointCommandFrame::default();
    let mode = cmd.mode();
    for (out, t) in frame.joints.iter_mut().zip(cmd.joints.iter()) {
        *out = match mode {
            CommandMode::Disabled => lower_board::JointCommand::default(),
            CommandMode::Damping => lower_board::JointCommand {
                kd_nm_s_per_rad: t.kd_nm_s_rad,
                mode: JointMode::Damping,
                ..Default::default()
            },
            CommandMode::PositionPd => lower_board::JointCommand {
                q_des_rad: t.q_des_rad,
                dq_des_rad_s: t.dq_des_rad_s,
                kp_nm_per_rad: t.kp_nm_rad,
                kd_nm_s_per_rad: t.kd_nm_s_rad,
                tau_ff_nm: t.tau_ff_nm,
                mode: JointMode::Enabled,
            },
            CommandMode::Torque => lower_board::JointCommand {
                tau_ff_nm: t.tau_ff_nm,
                mode: JointMode::Enabled,
                ..Default::default()
            },
        };
    }
    frame
}

/// Converts the board's feedback to the bus's joint state (header left for the publisher).
pub fn from_feedback(r: &FeedbackReading, crc_errors: u64, framing_errors: u64) -> JointState {
    let mut js = JointState::default();
    // The board's own status, on every joint: it concerns them all.
    let board = r.feedback.status;
    let mut board_bits = 0;
    for (bit, joint_bit) in [
        (
            lower_board::board_status::COMMAND_TIMEOUT,
            joint_status::BOARD_TIMEOUT,
        ),
        (
            lower_board::board_status::CAN_ERROR,
            joint_status::BOARD_CAN_ERROR,
        ),
        (
            lower_board::board_status::RX_ERROR,
            joint_status::BOARD_RX_ERROR,
        ),
    ] {
        if board & bit != 0 {
            board_bits |= joint_bit;
        }
    }
    for (out, f) in js.joints.iter_mut().zip(r.feedback.joints.iter()) {
        let mut status = board_bits;
        if f.answered() {
            status |= joint_status::ANSWERED;
        }
        if f.motor_error != 0 {
            status |= joint_status::FAULT;
        }
        if f.mode == JointMode::Enabled {
            status |= joint_status::ENABLED;
        }
        *out = JointSample {
            q_rad: f.q_rad,
            dq_rad_s: f.dq_rad_s,
            torque_nm: f.tau_nm,
            temperature_c: f32::from(f.temperature_c),
            status,
            error_code: u32::from(f.motor_error),
        };
    }
    js.board_time_us = r.feedback.board_time_us;
    js.crc_errors = crc_errors.min(u64::from(u32::MAX)) as u32;
    js.framing_errors = framing_errors.min(u64::from(u32::MAX)) as u32;
    js
}

/// Actuators behind the lower board.
pub struct BoardActuators {
    /// `None` while the link is down (the reopen thread has the dead port or is looking for
    /// the device).
    host: Option<Host>,
    /// Joint state and command telemetry go out through the outbox thread: a subscriber that
    /// arrives (a swapped policy, `apf monitor`) is connected there, not in the tick.
    joint_state: rt::outbox::Outbox<JointState>,
    commands: rt::outbox::Outbox<JointCommand>,
    write_errors: u64,
    reopens: u64,
    /// Link counters of the ports before the current one (each port counts from zero).
    crc_before: u64,
    framing_before: u64,
    reopen: Reopener,
    /// Where the panic hook writes its damping frame.
    last_resort: Arc<LastResortPort>,
}

impl core::fmt::Debug for BoardActuators {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("BoardActuators")
            .field("write_errors", &self.write_errors)
            .field("reopens", &self.reopens)
            .finish_non_exhaustive()
    }
}

/// A duplicate of the current board port's descriptor, for the panic hook's damping frame
/// (see [`Actuators::damp_on_panic`]): the hook may run on any thread, the tick's in the
/// middle of a write included, so it neither locks nor takes the port from the host; it
/// writes to this descriptor of the same open file.
#[derive(Debug)]
pub struct LastResortPort {
    /// -1 while there is none.
    fd: AtomicI32,
    /// Set by the panic hook's first write: from then on the tick sends nothing (a command
    /// of a tick still running on another thread would follow the damping frame).
    fired: AtomicBool,
}

impl LastResortPort {
    fn new() -> LastResortPort {
        LastResortPort {
            fd: AtomicI32::new(-1),
            fired: AtomicBool::new(false),
        }
    }

    /// Whether the panic hook has written (the process is ending).
    pub fn fired(&self) -> bool {
        self.fired.load(Ordering::Acquire)
    }

    /// Points at a duplicate of `fd` (a port that just answered), closing the previous one.
    fn point_at(&self, fd: std::os::fd::RawFd) {
        // SAFETY: dup takes any integer; it fails with EBADF for one that is not open.
        let new = unsafe { libc::dup(fd) };
        let old = self.fd.swap(new.max(-1), Ordering::AcqRel);
        if old >= 0 {
            // SAFETY: `old` came from dup above and nothing else closes it.
            unsafe { libc::close(old) };
        }
    }

    /// Writes `bytes` whole: a few tries while the tty's queue is full, then gives up (the
    /// board's own command timeout damps in the end). Whether all of it went out.
    pub fn write(&self, bytes: &[u8]) -> bool {
        self.fired.store(true, Ordering::Release);
        let fd = self.fd.load(Ordering::Acquire);
        if fd < 0 {
            return false;
        }
        let mut rest = bytes;
        for _ in 0..50 {
            if rest.is_empty() {
                return true;
            }
            // SAFETY: `rest` is valid for `rest.len()` bytes of reads for the whole call.
            let n = unsafe { libc::write(fd, rest.as_ptr().cast(), rest.len()) };
            if n > 0 {
                rest = &rest[n as usize..];
            } else if n < 0
                && std::io::Error::last_os_error().kind() == std::io::ErrorKind::WouldBlock
            {
                std::thread::sleep(Duration::from_millis(1));
            } else {
                return false;
            }
        }
        rest.is_empty()
    }
}

impl Drop for LastResortPort {
    fn drop(&mut self) {
        let fd = self.fd.swap(-1, Ordering::AcqRel);
        if fd >= 0 {
            // SAFETY: `fd` came from `point_at`'s dup and nothing else closes it.
            unsafe { libc::close(fd) };
        }
    }
}

/// `cmd` as the bytes the panic hook writes: a delimiter first (it ends whatever frame a
/// write the panic interrupted left torn, which the board drops as corrupt; an idle delimiter
/// is no error, PROTOCOL.md section 3.2), then the frame with sequence number 0 (the board
/// accepts any).
fn last_resort_bytes(
    cmd: &JointCommand,
) -> anyhow::Result<([u8; lower_board::MAX_FRAME_LEN + 1], usize)> {
    let mut frame = [0u8; lower_board::MAX_FRAME_LEN];
    let n = lower_board::encode_frame(
        0,
        &lower_board::Message::JointCommand(to_board_frame(cmd)),
        &mut frame,
    )
    .map_err(|e| anyhow::anyhow!("the damping frame cannot be encoded: {e:?}"))?;
    let mut bytes = [0u8; lower_board::MAX_FRAME_LEN + 1];
    bytes[1..=n].copy_from_slice(&frame[..n]);
    Ok((bytes, n + 1))
}

/// Opens the board at `path` once: the serial port, non-blocking, and the info handshake;
/// then points `last_resort` at it.
fn open_host(path: &Path, last_resort: &LastResortPort) -> anyhow::Result<Host> {
    let name = path.to_string_lossy();
    // Neither reads nor writes may wait for the kernel's normal-priority tty worker, which
    // held this FIFO loop for milliseconds (devices::serial::NoWaitTty).
    let port = NoWaitTty::new(open_serial(&name, 921_600, Duration::ZERO)?)
        .with_context(|| format!("lower board {}: non-blocking mode", path.display()))?;
    let fd = port.get_ref().as_raw_fd();
    let mut host = LowerBoardHost::new(port, Duration::from_millis(500));
    let info = host
        .request_info()
        .with_context(|| format!("lower board {} does not answer", path.display()))?;
    tracing::info!(
        "lower board {}: protocol {}, firmware {}.{}.{}, {} joints, command timeout {} ms",
        path.display(),
        info.protocol_version,
        info.firmware_version[0],
        info.firmware_version[1],
        info.firmware_version[2],
        info.joint_count,
        info.command_timeout_ms
    );
    // `fd` stays open while `host` owns the port; the duplicate outlives it.
    last_resort.point_at(fd);
    Ok(host)
}

/// The reopen thread and its two one-slot hand-offs (wait-free on the tick's side:
/// `try_send` / `try_recv` on a bounded channel with nobody blocked on the other end).
struct Reopener {
    dead: SyncSender<Host>,
    fresh: Receiver<Host>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Reopener {
    fn start(path: PathBuf, last_resort: Arc<LastResortPort>) -> anyhow::Result<Reopener> {
        let (dead, dead_rx) = sync_channel::<Host>(1);
        let (fresh_tx, fresh) = sync_channel::<Host>(1);
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        // A helper: off the tick's core, which `crate::service::run` pinned before it opened
        // the board.
        let thread = rt::thread::spawn_helper("board-reopen", move || {
            reopen_loop(&path, &dead_rx, &fresh_tx, &flag, &last_resort)
        })
        .context("starting the board reopen thread")?;
        Ok(Reopener {
            dead,
            fresh,
            stop,
            thread: Some(thread),
        })
    }
}

impl Drop for Reopener {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Waits for a dead port, drops it (the close and the free happen here, not on the tick), and
/// looks for the device until it answers again.
fn reopen_loop(
    path: &Path,
    dead: &Receiver<Host>,
    fresh: &SyncSender<Host>,
    stop: &AtomicBool,
    last_resort: &LastResortPort,
) {
    while !stop.load(Ordering::Relaxed) {
        match dead.recv_timeout(Duration::from_millis(100)) {
            Ok(port) => drop(port),
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => return,
        }
        tracing::warn!(
            "lower board {}: link lost; damping, reopening with backoff",
            path.display()
        );
        let started = Instant::now();
        let mut wait = REOPEN_BACKOFF_MIN;
        let mut attempts = 0u64;
        let mut last_error = String::new();
        while !stop.load(Ordering::Relaxed) {
            attempts += 1;
            let result = if path.exists() {
                open_host(path, last_resort)
            } else {
                Err(anyhow::anyhow!("{} does not exist", path.display()))
            };
            match result {
                Ok(host) => {
                    tracing::info!(
                        "lower board {}: reopened after {attempts} attempt(s), {:.2} s; driving \
                         again needs an operator's enable",
                        path.display(),
                        started.elapsed().as_secs_f64()
                    );
                    // The slot is empty: the tick took the previous port before it could lose it.
                    let _ = fresh.try_send(host);
                    break;
                }
                Err(e) => {
                    let e = format!("{e:#}");
                    if e != last_error {
                        tracing::info!("lower board reopen attempt {attempts}: {e}");
                        last_error = e;
                    }
                    std::thread::sleep(wait);
                    wait = (wait * 2).min(REOPEN_BACKOFF_MAX);
                }
            }
        }
    }
}

impl BoardActuators {
    /// Opens the board at `path`, waiting up to `wait` for the device to appear (a simulator
    /// or a USB device that is still enumerating), and checks its protocol version; starts the
    /// thread that reopens it if the link drops later.
    pub fn open(
        outbox: &mut rt::outbox::OutboxBuilder,
        path: &Path,
        wait: Duration,
    ) -> anyhow::Result<BoardActuators> {
        let started = Instant::now();
        while !path.exists() {
            anyhow::ensure!(
                started.elapsed() < wait,
                "lower board {} did not appear within {:.1} s",
                path.display(),
                wait.as_secs_f64()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        let last_resort = Arc::new(LastResortPort::new());
        let host = open_host(path, &last_resort)?;
        Ok(BoardActuators {
            host: Some(host),
            joint_state: outbox.topic(PublisherId::CONTROL, OUTBOX_CAPACITY, |bus, id| {
                bus.joint_state()?.publisher(id)
            }),
            commands: outbox.topic(PublisherId::CONTROL, OUTBOX_CAPACITY, |bus, id| {
                bus.joint_command()?.publisher(id)
            }),
            write_errors: 0,
            reopens: 0,
            crc_before: 0,
            framing_before: 0,
            reopen: Reopener::start(path.to_path_buf(), last_resort.clone())?,
            last_resort,
        })
    }

    /// Takes a reopened port if the reopen thread has one. Whether a port is there.
    fn take_reopened(&mut self) -> bool {
        if self.host.is_none()
            && let Ok(host) = self.reopen.fresh.try_recv()
        {
            self.host = Some(host);
            self.reopens += 1;
        }
        self.host.is_some()
    }

    /// Gives the dead port to the reopen thread.
    fn lose_link(&mut self) {
        if let Some(host) = self.host.take() {
            let s = host.link_stats();
            self.crc_before += s.crc_errors;
            self.framing_before += s.framing_errors;
            // Empty slot: a port is only handed over after the previous one came back.
            let _ = self.reopen.dead.try_send(host);
        }
    }
}

impl Actuators for BoardActuators {
    fn send(&mut self, cmd: &JointCommand) -> Result<u64, ActuatorError> {
        if self.last_resort.fired() {
            // The panic hook's damping frame is the board's last word.
            return Err(ActuatorError::Link(devices::ErrorKind::Disconnected));
        }
        if !self.take_reopened() {
            self.write_errors += 1;
            return Err(ActuatorError::Link(devices::ErrorKind::Disconnected));
        }
        let frame = to_board_frame(cmd);
        let host = self.host.as_mut().expect("checked above");
        if let Err(e) = host.send_command(&frame) {
            self.write_errors += 1;
            let kind = devices::DeviceError::kind(&e);
            if kind == devices::ErrorKind::Disconnected {
                self.lose_link();
            }
            return Err(ActuatorError::Link(kind));
        }
        let written = monotonic_ns();
        // Telemetry only: the motors already have the command.
        self.commands.queue(*cmd, cmd.header.sample_time_ns);
        Ok(written)
    }

    fn poll(&mut self) -> Option<JointState> {
        // Every frame is published (the log keeps the board's full rate); the newest is what
        // the tick uses. Two come together when the previous tick's read came before the
        // kernel passed a frame on (the reads never wait for it: NoWaitTty).
        let mut newest: Option<JointState> = None;
        let publisher = &mut self.joint_state;
        let host = self.host.as_mut()?;
        let (crc, framing) = {
            let s = host.link_stats();
            (
                self.crc_before + s.crc_errors,
                self.framing_before + s.framing_errors,
            )
        };
        let polled = host.poll_feedback_each(|reading| {
            let js = from_feedback(reading, crc, framing);
            // Queued: the tick's status publish, after the command is written, wakes the
            // outbox thread for every topic (one system call per tick).
            let header = publisher.queue(js, reading.host_time_ns);
            newest = Some(JointState { header, ..js });
        });
        if let Err(e) = &polled
            && devices::DeviceError::kind(e) == devices::ErrorKind::Disconnected
        {
            self.lose_link();
        }
        polled.ok().flatten()?;
        newest
    }

    fn link_reopens(&self) -> u64 {
        self.reopens
    }

    fn damp_on_panic(&mut self, damping: &JointCommand) -> anyhow::Result<rt::node::PanicAction> {
        let (bytes, n) = last_resort_bytes(damping)?;
        let port = self.last_resort.clone();
        Ok(rt::node::on_panic(move || {
            port.write(&bytes[..n]);
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_map_to_the_board_and_drop_what_the_mode_ignores() {
        let mut cmd = JointCommand::default();
        for t in cmd.joints.iter_mut() {
            *t = JointTarget {
                q_des_rad: 0.5,
                dq_des_rad_s: 0.1,
                kp_nm_rad: 30.0,
                kd_nm_s_rad: 1.5,
                tau_ff_nm: 2.0,
            };
        }
        cmd.mode = CommandMode::PositionPd as u32;
        let f = to_board_frame(&cmd);
        assert_eq!(f.joints[0].mode, JointMode::Enabled);
        assert_eq!(f.joints[5].kp_nm_per_rad, 30.0);
        assert_eq!(f.joints[5].tau_ff_nm, 2.0);

        cmd.mode = CommandMode::Damping as u32;
        let f = to_board_frame(&cmd);
        assert_eq!(f.joints[2].mode, JointMode::Damping);
        assert_eq!(f.joints[2].kp_nm_per_rad, 0.0);
        assert_eq!(f.joints[2].kd_nm_s_per_rad, 1.5);
        assert_eq!(f.joints[2].tau_ff_nm, 0.0);

        cmd.mode = CommandMode::Torque as u32;
        let f = to_board_frame(&cmd);
        assert_eq!(f.joints[1].mode, JointMode::Enabled);
        assert_eq!(
            (f.joints[1].kp_nm_per_rad, f.joints[1].kd_nm_s_per_rad),
            (0.0, 0.0)
        );
        assert_eq!(f.joints[1].tau_ff_nm, 2.0);

        cmd.mode = 77; // unknown: no torque
        let f = to_board_frame(&cmd);
        assert_eq!(f.joints[4], lower_board::JointCommand::default());
    }

    #[test]
    fn feedback_flags_become_joint_status() {
        let mut r = FeedbackReading {
            seq: 3,
            feedback: lower_board::JointFeedbackFrame::default(),
            host_time_ns: 42,
        };
        r.feedback.joints[0].flags = lower_board::joint_flags::ANSWERED;
        r.feedback.joints[0].mode = JointMode::Enabled;
        r.feedback.joints[1].motor_error = 9;
        r.feedback.joints[2].q_rad = 1.25;
        let js = from_feedback(&r, 4, 5);
        assert_eq!(
            js.joints[0].status,
            joint_status::ANSWERED | joint_status::ENABLED
        );
        assert_eq!(js.joints[1].status, joint_status::FAULT);
        assert_eq!(js.joints[1].error_code, 9);
        assert_eq!(js.joints[2].q_rad, 1.25);
        assert_eq!((js.crc_errors, js.framing_errors), (4, 5));
        // The board's status bits land on every joint.
        r.feedback.status =
            lower_board::board_status::COMMAND_TIMEOUT | lower_board::board_status::RX_ERROR;
        let js = from_feedback(&r, 4, 5);
        for j in &js.joints {
            assert_ne!(j.status & joint_status::BOARD_TIMEOUT, 0);
            assert_ne!(j.status & joint_status::BOARD_RX_ERROR, 0);
            assert_eq!(j.status & joint_status::BOARD_CAN_ERROR, 0);
        }
    }
}
