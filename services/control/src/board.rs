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

use crate::service::{ActuatorError, Actuators};
use anyhow::Context;
use devices::joint_bus::{FeedbackReading, JointBus, LowerBoardHost};
use devices::lower_board::{self, JointMode};
use devices::serial::{NoWaitTty, TTYPort, open_serial};
use shm_types::*;
use std::path::Path;
use std::time::{Duration, Instant};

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
    for (out, f) in js.joints.iter_mut().zip(r.feedback.joints.iter()) {
        let mut status = 0;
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
    host: LowerBoardHost<NoWaitTty<TTYPort>>,
    joint_state: Publisher<JointState>,
    commands: Publisher<JointCommand>,
    write_errors: u64,
}

impl core::fmt::Debug for BoardActuators {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("BoardActuators")
            .field("write_errors", &self.write_errors)
            .finish_non_exhaustive()
    }
}

impl BoardActuators {
    /// Opens the board at `path`, waiting up to `wait` for the device to appear (a simulator
    /// or a USB device that is still enumerating), and checks its protocol version.
    pub fn open(bus: &Bus, path: &Path, wait: Duration) -> anyhow::Result<BoardActuators> {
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
        let name = path.to_string_lossy();
        // Neither reads nor writes may wait for the kernel's normal-priority tty worker, which
        // held this FIFO loop for milliseconds (devices::serial::NoWaitTty).
        let port = NoWaitTty::new(open_serial(&name, 921_600, Duration::ZERO)?)
            .with_context(|| format!("lower board {}: non-blocking mode", path.display()))?;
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
        Ok(BoardActuators {
            host,
            joint_state: bus.joint_state()?.publisher(PublisherId::CONTROL)?,
            commands: bus.joint_command()?.publisher(PublisherId::CONTROL)?,
            write_errors: 0,
        })
    }
}

impl Actuators for BoardActuators {
    fn connect(&mut self) -> Result<(), PublishError> {
        self.joint_state.connect()?;
        self.commands.connect()
    }
    fn send(&mut self, cmd: &JointCommand) -> Result<u64, ActuatorError> {
        let frame = to_board_frame(cmd);
        if let Err(e) = self.host.send_command(&frame) {
            self.write_errors += 1;
            return Err(ActuatorError::Link(devices::DeviceError::kind(&e)));
        }
        let written = monotonic_ns();
        // Telemetry only: the motors already have the command.
        let _ = self.commands.publish(*cmd, cmd.header.sample_time_ns);
        Ok(written)
    }

    fn poll(&mut self) -> Option<JointState> {
        // Every frame is published (the log keeps the board's full rate); the newest is what
        // the tick uses. Two come together when the previous tick's read came before the
        // kernel passed a frame on (the reads never wait for it: NoWaitTty).
        let mut newest: Option<JointState> = None;
        let publisher = &mut self.joint_state;
        let (crc, framing) = {
            let s = self.host.link_stats();
            (s.crc_errors, s.framing_errors)
        };
        self.host
            .poll_feedback_each(|reading| {
                let js = from_feedback(reading, crc, framing);
                newest = Some(match publisher.publish(js, reading.host_time_ns) {
                    Ok(header) => JointState { header, ..js },
                    Err(_) => {
                        let mut js = js;
                        js.header.sample_time_ns = reading.host_time_ns;
                        js
                    }
                });
            })
            .ok()
            .flatten()?;
        newest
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
    }
}
