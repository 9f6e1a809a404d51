//! MIT-style CAN for the EC-A8112 actuators: the codec (re-exported from the `lower_board`
//! crate, the one implementation the host, the simulator and the DM-MC02 firmware share; frame
//! layout in its `mit` module), the [`MotorBus`] trait, a socketcan implementation for CAN
//! wired straight to the computer, and a scripted fake.

use std::io;
use std::time::Duration;

use crate::error::{DeviceError, ErrorKind, IoClass, classify};
use crate::link::LinkStats;

pub use ::lower_board::mit::*;

/// The motors on one bus and their models.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MotorTable {
    motors: Vec<(u8, MotorLimits)>,
}

impl MotorTable {
    /// A table from `(CAN id, limits)` pairs.
    pub fn new(motors: impl IntoIterator<Item = (u8, MotorLimits)>) -> Self {
        Self {
            motors: motors.into_iter().collect(),
        }
    }

    /// The limits of motor `id`, if it is on this bus.
    pub fn limits(&self, id: u8) -> Option<&MotorLimits> {
        self.motors.iter().find(|(m, _)| *m == id).map(|(_, l)| l)
    }
}

/// A CAN bus with MIT-protocol motors on it.
pub trait MotorBus {
    /// The bus's error.
    type Error: DeviceError;
    /// Send `command` to motor `motor_id`. A non-finite command, or an id not on the bus,
    /// fails with [`ErrorKind::InvalidCommand`] and sends nothing.
    fn send(&mut self, motor_id: u8, command: &MotorCommand) -> Result<(), Self::Error>;
    /// The next reply from any motor on the bus, within the bus's timeout. Frames that are not
    /// replies of a known motor are counted and skipped.
    fn receive_feedback(&mut self) -> Result<MitFeedback, Self::Error>;
    /// Counters since the bus was opened.
    fn link_stats(&self) -> LinkStats;
}

/// Error from a [`MotorBus`] operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum MotorBusError {
    /// No reply within the timeout.
    #[error("no motor reply within {timeout_ms} ms")]
    Timeout {
        /// The bus timeout.
        timeout_ms: u64,
    },
    /// The interface went down or away.
    #[error("CAN interface disconnected")]
    Disconnected,
    /// Refused before sending.
    #[error("command for motor {motor_id} refused: {reason}")]
    InvalidCommand {
        /// The addressed motor.
        motor_id: u8,
        /// Why.
        reason: InvalidMotorCommand,
    },
    /// Any other socket failure.
    #[error("CAN I/O error: {0:?}")]
    Io(io::ErrorKind),
}

/// Why a motor command was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum InvalidMotorCommand {
    /// The id is not in the bus's motor table.
    #[error("motor id not on this bus")]
    UnknownMotor,
    /// A field is not finite.
    #[error("{0}")]
    Encode(MitEncodeError),
}

impl DeviceError for MotorBusError {
    fn kind(&self) -> ErrorKind {
        match self {
            Self::Timeout { .. } => ErrorKind::Timeout,
            Self::Disconnected => ErrorKind::Disconnected,
            Self::InvalidCommand { .. } => ErrorKind::InvalidCommand,
            Self::Io(_) => ErrorKind::Io,
        }
    }
}

fn encode_for(
    table: &MotorTable,
    motor_id: u8,
    command: &MotorCommand,
) -> Result<[u8; 8], MotorBusError> {
    let limits = table
        .limits(motor_id)
        .ok_or(MotorBusError::InvalidCommand {
            motor_id,
            reason: InvalidMotorCommand::UnknownMotor,
        })?;
    encode_command(command, limits).map_err(|e| MotorBusError::InvalidCommand {
        motor_id,
        reason: InvalidMotorCommand::Encode(e),
    })
}

fn socket_error(e: &io::Error) -> MotorBusError {
    match classify(e) {
        IoClass::Disconnected => MotorBusError::Disconnected,
        _ if matches!(e.raw_os_error(), Some(libc::ENETDOWN) | Some(libc::ENODEV)) => {
            MotorBusError::Disconnected
        }
        IoClass::Other(kind) => MotorBusError::Io(kind),
        IoClass::Retry | IoClass::NoData => MotorBusError::Io(e.kind()),
    }
}

/// MIT motors on a Linux socketcan interface (a USB-CAN adapter, `can0`).
#[derive(Debug)]
pub struct SocketCanBus {
    socket: socketcan::CanSocket,
    table: MotorTable,
    timeout: Duration,
    stats: LinkStats,
}

impl SocketCanBus {
    /// Open interface `ifname`. The error is the raw `io::Error` so callers can tell "no such
    /// interface" (ENODEV) and "no CAN in this kernel" (EAFNOSUPPORT) apart.
    pub fn open(ifname: &str, table: MotorTable, timeout: Duration) -> io::Result<Self> {
        use socketcan::Socket;
        Ok(Self::new(
            socketcan::CanSocket::open(ifname)?,
            table,
            timeout,
        ))
    }

    /// A bus over an open socket.
    pub fn new(socket: socketcan::CanSocket, table: MotorTable, timeout: Duration) -> Self {
        Self {
            socket,
            table,
            timeout,
            stats: LinkStats::default(),
        }
    }
}

impl MotorBus for SocketCanBus {
    type Error = MotorBusError;

    fn send(&mut self, motor_id: u8, command: &MotorCommand) -> Result<(), MotorBusError> {
        use socketcan::{EmbeddedFrame, Socket, StandardId};
        let data = encode_for(&self.table, motor_id, command)?;
        let id = StandardId::new(u16::from(motor_id)).ok_or(MotorBusError::InvalidCommand {
            motor_id,
            reason: InvalidMotorCommand::UnknownMotor,
        })?;
        let frame = socketcan::CanFrame::new(id, &data)
            .ok_or(MotorBusError::Io(io::ErrorKind::InvalidData))?;
        self.socket
            .write_frame(&frame)
            .map_err(|e| socket_error(&e))
    }

    fn receive_feedback(&mut self) -> Result<MitFeedback, MotorBusError> {
        use socketcan::{EmbeddedFrame, Socket};
        let deadline = std::time::Instant::now() + self.timeout;
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Err(MotorBusError::Timeout {
                    timeout_ms: self.timeout.as_millis().try_into().unwrap_or(u64::MAX),
                });
            }
            let frame = match self.socket.read_frame_timeout(left) {
                Ok(f) => f,
                Err(e) => match classify(&e) {
                    IoClass::Retry | IoClass::NoData => continue,
                    _ => return Err(socket_error(&e)),
                },
            };
            let socketcan::CanFrame::Data(data) = frame else {
                self.stats.unknown += 1;
                continue;
            };
            let bytes = data.data();
            let Some(limits) = bytes.first().and_then(|id| self.table.limits(*id)) else {
                self.stats.unknown += 1;
                continue;
            };
            match decode_feedback(bytes, limits) {
                Ok(fb) => {
                    self.stats.frames += 1;
                    return Ok(fb);
                }
                Err(_) => self.stats.framing_errors += 1,
            }
        }
    }

    fn link_stats(&self) -> LinkStats {
        self.stats
    }
}

/// One step of a [`ScriptedMotorBus`].
#[cfg(any(test, feature = "test-support"))]
#[derive(Debug, Clone, PartialEq)]
pub enum MotorBusStep {
    /// The next `send` must address this motor with this command. MIT commands are compared
    /// after a round trip through the codec, i.e. within quantisation.
    ExpectSend(u8, MotorCommand),
    /// The next `receive_feedback` returns this reply.
    Reply(MitFeedback),
    /// A frame that is no reply of a known motor arrives (counted, skipped).
    Stray,
    /// The next `receive_feedback` times out.
    Timeout,
    /// The interface goes away: this and every later call fail with `Disconnected`.
    Disconnect,
}

#[cfg(any(test, feature = "test-support"))]
impl crate::script::Step for MotorBusStep {
    fn is_disconnect(&self) -> bool {
        *self == MotorBusStep::Disconnect
    }
}

/// A scripted motor bus peer on [`crate::script`]: checks every `send` against the script,
/// plays replies; panics on a mismatch.
#[cfg(any(test, feature = "test-support"))]
#[derive(Debug)]
pub struct ScriptedMotorBus {
    table: MotorTable,
    script: crate::script::Script<MotorBusStep>,
}

#[cfg(any(test, feature = "test-support"))]
impl ScriptedMotorBus {
    /// A fake bus with the motors in `table`.
    pub fn new(table: MotorTable, steps: impl IntoIterator<Item = MotorBusStep>) -> Self {
        Self {
            table,
            script: crate::script::Script::new("ScriptedMotorBus", steps),
        }
    }

    /// Assert that the whole script was played.
    pub fn done(&mut self) {
        self.script.done();
    }
}

#[cfg(any(test, feature = "test-support"))]
impl MotorBus for ScriptedMotorBus {
    type Error = MotorBusError;

    fn send(&mut self, motor_id: u8, command: &MotorCommand) -> Result<(), MotorBusError> {
        use crate::script::Play;
        // Like the real bus: gone first, then a command the codec refuses, before any step.
        if self.script.disconnected() {
            return Err(MotorBusError::Disconnected);
        }
        let sent = encode_for(&self.table, motor_id, command)?;
        let table = &self.table;
        self.script.call(
            "send",
            || MotorBusError::Disconnected,
            |step, _| match step {
                MotorBusStep::ExpectSend(id, expected) => {
                    // The table knows `motor_id`, so it has limits for the expected command
                    // too when the ids agree; compare the frames that would be on the wire.
                    let want = table.limits(id).map(|l| encode_command(&expected, l));
                    assert!(
                        id == motor_id && want == Some(Ok(sent)),
                        "ScriptedMotorBus: sent {command:?} to motor {motor_id}, expected {expected:?} to motor {id}"
                    );
                    Play::Return(Ok(()))
                }
                other => panic!(
                    "ScriptedMotorBus: sent {command:?} to motor {motor_id}, script says {other:?}"
                ),
            },
        )
    }

    fn receive_feedback(&mut self) -> Result<MitFeedback, MotorBusError> {
        use crate::script::Play;
        self.script.call(
            "receive_feedback",
            || MotorBusError::Disconnected,
            |step, stats| match step {
                MotorBusStep::Reply(fb) => {
                    stats.frames += 1;
                    Play::Return(Ok(fb))
                }
                MotorBusStep::Stray => {
                    stats.unknown += 1;
                    Play::Skip
                }
                MotorBusStep::Timeout => {
                    Play::Return(Err(MotorBusError::Timeout { timeout_ms: 0 }))
                }
                other => panic!("ScriptedMotorBus: receive_feedback called, script says {other:?}"),
            },
        )
    }

    fn link_stats(&self) -> LinkStats {
        self.script.stats()
    }
}

#[cfg(test)]
mod tests;
