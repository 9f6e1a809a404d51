//! `apf board info|hold|zero DEVICE`: the lower board on its own, for bring-up (the firmware
//! README's checklist) and for checking a board before the set runs. Each talks to the board
//! through the host driver control uses (`devices::joint_bus::LowerBoardHost`), so it works
//! against a real DM-MC02 and against the simulator's board pty alike.
//!
//! None of them runs beside the set (the device is one serial port); `hold` and `zero` are the
//! operator's own commands, run by hand on a hung robot. Every way out of `hold` (its end,
//! Ctrl-C, a crash, unplugging) stops the commands, and the board damps every joint 20 ms
//! later (its command timeout).

use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use devices::joint_bus::{FeedbackReading, JointBus, LowerBoardHost};
use devices::lower_board::{
    BoardInfo, JOINT_COUNT, JointCommand, JointCommandFrame, JointFeedbackFrame, JointMode,
    board_status, joint_flags,
};
use devices::serial::{NoWaitTty, TTYPort, open_serial};
use serde::Serialize;

use crate::UsageError;

/// `apf board` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum BoardCommand {
    /// Ask the board who it is and print one feedback frame: protocol and firmware versions,
    /// receive counters, status bits, every joint's mode, state and flags.
    Info {
        /// The board's serial device (/dev/ttyACM0, or a simulator's pty).
        device: String,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Hold one joint for a while, the others Disabled: damping only (default), or a soft
    /// position hold with --kp at the position it had when the hold started. For bring-up on
    /// a hung robot: motors one by one, the timeout test (unplug USB mid-hold).
    Hold {
        /// The board's serial device.
        device: String,
        /// Joint name (l_hip_abad, l_hip_pitch, l_knee, r_hip_abad, r_hip_pitch, r_knee).
        #[arg(long)]
        joint: String,
        /// Stiffness, N·m/rad, at most 20 (0: damping only).
        #[arg(long, default_value_t = 0.0)]
        kp: f32,
        /// Damping, N·m·s/rad, at most 5.
        #[arg(long, default_value_t = 1.0)]
        kd: f32,
        /// How long, s (at most 600).
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Zero joints at their current position (MIT set-zero), every joint Disabled meanwhile;
    /// exit 3 if the board did not confirm each. Put the legs in the calibration pose first.
    Zero {
        /// The board's serial device.
        device: String,
        /// Comma-separated joint names, or `all`.
        #[arg(long)]
        joints: String,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
}

/// Command period: control's 500 Hz.
const PERIOD: Duration = Duration::from_millis(2);
/// Driver timeout for the handshake.
const TIMEOUT: Duration = Duration::from_millis(500);
const KP_MAX: f32 = 20.0;
const KD_MAX: f32 = 5.0;

type Host = LowerBoardHost<NoWaitTty<TTYPort>>;

/// The board's port as control opens it: exclusive (a port the running set holds is
/// refused), non-blocking, so polling never waits.
fn open(device: &str) -> anyhow::Result<Host> {
    let port = open_serial(device, 921_600, Duration::ZERO)
        .with_context(|| format!("lower board {device}"))?;
    let port = NoWaitTty::new(port).with_context(|| format!("lower board {device}"))?;
    Ok(LowerBoardHost::new(port, TIMEOUT))
}

fn joint_index(name: &str) -> anyhow::Result<usize> {
    robots::agile_pf_joint_names()
        .iter()
        .position(|n| *n == name)
        .ok_or_else(|| {
            UsageError(format!(
                "no joint `{name}`: the joints are {}",
                robots::agile_pf_joint_names().join(", ")
            ))
            .into()
        })
}

/// The status bits by name.
fn status_names(status: u16) -> Vec<&'static str> {
    [
        (board_status::COMMAND_TIMEOUT, "COMMAND_TIMEOUT"),
        (board_status::CAN_ERROR, "CAN_ERROR"),
        (board_status::RX_ERROR, "RX_ERROR"),
        (board_status::MOTOR_FAULT, "MOTOR_FAULT"),
    ]
    .into_iter()
    .filter(|(bit, _)| status & bit != 0)
    .map(|(_, n)| n)
    .collect()
}

fn flag_names(flags: u8) -> Vec<&'static str> {
    [
        (joint_flags::ANSWERED, "ANSWERED"),
        (joint_flags::SILENT, "SILENT"),
        (joint_flags::ZEROED, "ZEROED"),
    ]
    .into_iter()
    .filter(|(bit, _)| flags & bit != 0)
    .map(|(_, n)| n)
    .collect()
}

#[derive(Debug, Serialize)]
struct JointReport {
    name: &'static str,
    mode: &'static str,
    q_rad: f32,
    dq_rad_s: f32,
    tau_nm: f32,
    temperature_c: i8,
    motor_error: u8,
    flags: Vec<&'static str>,
}

#[derive(Debug, Serialize)]
struct FeedbackReport {
    board_time_us: u64,
    command_seq: u16,
    status: Vec<&'static str>,
    joints: Vec<JointReport>,
}

fn mode_name(m: JointMode) -> &'static str {
    match m {
        JointMode::Disabled => "disabled",
        JointMode::Damping => "damping",
        JointMode::Enabled => "enabled",
    }
}

fn feedback_report(f: &JointFeedbackFrame) -> FeedbackReport {
    FeedbackReport {
        board_time_us: f.board_time_us,
        command_seq: f.command_seq,
        status: status_names(f.status),
        joints: (0..JOINT_COUNT)
            .map(|j| {
                let r = &f.joints[j];
                JointReport {
                    name: robots::agile_pf_joint_names()[j],
                    mode: mode_name(r.mode),
                    q_rad: r.q_rad,
                    dq_rad_s: r.dq_rad_s,
                    tau_nm: r.tau_nm,
                    temperature_c: r.temperature_c,
                    motor_error: r.motor_error,
                    flags: flag_names(r.flags),
                }
            })
            .collect(),
    }
}

fn print_feedback(f: &FeedbackReport) {
    let status = if f.status.is_empty() {
        "none".to_string()
    } else {
        f.status.join(" ")
    };
    println!(
        "feedback: board time {:.3} s, command_seq {}, status {status}",
        f.board_time_us as f64 * 1e-6,
        f.command_seq
    );
    println!(
        "  {:<12} {:<9} {:>9} {:>9} {:>8} {:>5} {:>5}  flags",
        "joint", "mode", "q rad", "dq rad/s", "tau N·m", "°C", "err"
    );
    for j in &f.joints {
        println!(
            "  {:<12} {:<9} {:>9.4} {:>9.3} {:>8.2} {:>5} {:>5}  {}",
            j.name,
            j.mode,
            j.q_rad,
            j.dq_rad_s,
            j.tau_nm,
            j.temperature_c,
            j.motor_error,
            j.flags.join(" ")
        );
    }
}

#[derive(Debug, Serialize)]
struct InfoReport {
    device: String,
    protocol_version: u8,
    joint_count: u8,
    firmware_version: String,
    command_timeout_ms: u16,
    rx_crc_errors: u32,
    rx_framing_errors: u32,
    feedback: Option<FeedbackReport>,
}

/// The board's answer to an InfoRequest and its next feedback frame (a heartbeat comes every
/// 100 ms, so 300 ms of waiting sees one).
pub fn info(device: &str) -> anyhow::Result<(BoardInfo, Option<JointFeedbackFrame>)> {
    let mut bus = open(device)?;
    let info = bus
        .request_info()
        .with_context(|| format!("lower board {device} does not answer"))?;
    let started = Instant::now();
    let mut last = None;
    while started.elapsed() < Duration::from_millis(300) && last.is_none() {
        if let Some(r) = bus.poll_feedback()? {
            last = Some(r.feedback);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    Ok((info, last))
}

fn info_report(device: &str, info: &BoardInfo, f: Option<&JointFeedbackFrame>) -> InfoReport {
    let v = info.firmware_version;
    InfoReport {
        device: device.to_string(),
        protocol_version: info.protocol_version,
        joint_count: info.joint_count,
        firmware_version: format!("{}.{}.{}", v[0], v[1], v[2]),
        command_timeout_ms: info.command_timeout_ms,
        rx_crc_errors: info.rx_crc_errors,
        rx_framing_errors: info.rx_framing_errors,
        feedback: f.map(feedback_report),
    }
}

/// One line for `apf doctor`.
pub fn describe(info: &BoardInfo) -> String {
    let v = info.firmware_version;
    format!(
        "protocol {}, firmware {}.{}.{}, {} joints, command timeout {} ms, host frames dropped: {} CRC, {} framing",
        info.protocol_version,
        v[0],
        v[1],
        v[2],
        info.joint_count,
        info.command_timeout_ms,
        info.rx_crc_errors,
        info.rx_framing_errors
    )
}

/// Send `frame` (from `make`, given the latest feedback) every 2 ms for `seconds`, collecting
/// every feedback; returns them.
fn drive(
    bus: &mut Host,
    seconds: f64,
    mut make: impl FnMut(Option<&FeedbackReading>) -> JointCommandFrame,
    mut after_first: impl FnMut(&mut Host) -> anyhow::Result<()>,
) -> anyhow::Result<Vec<FeedbackReading>> {
    let started = Instant::now();
    let mut got: Vec<FeedbackReading> = Vec::new();
    let mut next = started;
    let mut sent = 0u64;
    while started.elapsed().as_secs_f64() < seconds {
        while let Some(r) = bus.poll_feedback()? {
            got.push(r);
        }
        let frame = make(got.last());
        bus.send_command(&frame)?;
        sent += 1;
        if sent == 5 {
            after_first(bus)?;
        }
        next += PERIOD;
        if let Some(wait) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
    }
    // The feedback to the last commands.
    let tail = Instant::now();
    while tail.elapsed() < Duration::from_millis(20) {
        while let Some(r) = bus.poll_feedback()? {
            got.push(r);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    Ok(got)
}

#[derive(Debug, Serialize)]
struct HoldReport {
    joint: &'static str,
    kp_nm_rad: f32,
    kd_nm_s_rad: f32,
    seconds: f64,
    hold_at_rad: Option<f32>,
    feedback_frames: usize,
    answered_frames: usize,
    silent_frames: usize,
    q_min_rad: f32,
    q_max_rad: f32,
    last: Option<FeedbackReport>,
}

fn hold(device: &str, joint: &str, kp: f32, kd: f32, seconds: f64) -> anyhow::Result<HoldReport> {
    let j = joint_index(joint)?;
    if !(kp.is_finite() && (0.0..=KP_MAX).contains(&kp)) {
        bail!(UsageError(format!(
            "--kp {kp} must be within [0, {KP_MAX}] N·m/rad"
        )));
    }
    if !(kd.is_finite() && (0.0..=KD_MAX).contains(&kd)) {
        bail!(UsageError(format!(
            "--kd {kd} must be within [0, {KD_MAX}] N·m·s/rad"
        )));
    }
    if !(seconds.is_finite() && seconds > 0.0 && seconds <= 600.0) {
        bail!(UsageError(format!(
            "--seconds {seconds} must be within (0, 600]"
        )));
    }
    let mut bus = open(device)?;
    let info = bus
        .request_info()
        .with_context(|| format!("lower board {device} does not answer"))?;
    tracing::info!("lower board {device}: {}", describe(&info));
    // Where the joint is when the hold starts: the first fresh record of it.
    let mut hold_at: Option<f32> = None;
    let got = drive(
        &mut bus,
        seconds,
        |last| {
            if hold_at.is_none()
                && let Some(r) = last
                && r.feedback.joints[j].answered()
            {
                hold_at = Some(r.feedback.joints[j].q_rad);
            }
            let mut frame = JointCommandFrame::all(JointMode::Disabled);
            frame.joints[j] = match (kp > 0.0, hold_at) {
                (true, Some(q)) => JointCommand {
                    q_des_rad: q,
                    kp_nm_per_rad: kp,
                    kd_nm_s_per_rad: kd,
                    mode: JointMode::Enabled,
                    ..JointCommand::default()
                },
                // Damping until the position is known (and for a damping-only hold).
                _ => JointCommand {
                    kd_nm_s_per_rad: kd,
                    mode: JointMode::Damping,
                    ..JointCommand::default()
                },
            };
            frame
        },
        |_| Ok(()),
    )?;
    let q: Vec<f32> = got
        .iter()
        .filter(|r| r.feedback.joints[j].answered())
        .map(|r| r.feedback.joints[j].q_rad)
        .collect();
    Ok(HoldReport {
        joint: robots::agile_pf_joint_names()[j],
        kp_nm_rad: kp,
        kd_nm_s_rad: kd,
        seconds,
        hold_at_rad: hold_at,
        feedback_frames: got.len(),
        answered_frames: q.len(),
        silent_frames: got
            .iter()
            .filter(|r| r.feedback.joints[j].flags & joint_flags::SILENT != 0)
            .count(),
        q_min_rad: q.iter().copied().fold(f32::INFINITY, f32::min),
        q_max_rad: q.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        last: got.last().map(|r| feedback_report(&r.feedback)),
    })
}

fn parse_joints(list: &str) -> anyhow::Result<u8> {
    if list == "all" {
        return Ok((1 << JOINT_COUNT) - 1);
    }
    let mut mask = 0u8;
    for name in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        mask |= 1 << joint_index(name)?;
    }
    if mask == 0 {
        bail!(UsageError("--joints names no joint".into()));
    }
    Ok(mask)
}

#[derive(Debug, Serialize)]
struct ZeroReport {
    requested: Vec<&'static str>,
    zeroed: Vec<&'static str>,
    not_zeroed: Vec<&'static str>,
    after: Option<FeedbackReport>,
}

fn zero(device: &str, joints: &str) -> anyhow::Result<ZeroReport> {
    let mask = parse_joints(joints)?;
    let mut bus = open(device)?;
    let info = bus
        .request_info()
        .with_context(|| format!("lower board {device} does not answer"))?;
    tracing::info!("lower board {device}: {}", describe(&info));
    // Every joint Disabled (ends the boot timeout, leaves motor mode), the request after the
    // fifth command, then Disabled a while longer for the confirmation.
    let got = drive(
        &mut bus,
        0.3,
        |_| JointCommandFrame::all(JointMode::Disabled),
        |bus| {
            bus.request_zero(mask)?;
            Ok(())
        },
    )?;
    let mut confirmed = 0u8;
    for r in &got {
        for j in 0..JOINT_COUNT {
            if r.feedback.joints[j].flags & joint_flags::ZEROED != 0 {
                confirmed |= 1 << j;
            }
        }
    }
    let names = |m: u8| -> Vec<&'static str> {
        (0..JOINT_COUNT)
            .filter(|j| m & (1 << j) != 0)
            .map(|j| robots::agile_pf_joint_names()[j])
            .collect()
    };
    Ok(ZeroReport {
        requested: names(mask),
        zeroed: names(mask & confirmed),
        not_zeroed: names(mask & !confirmed),
        after: got.last().map(|r| feedback_report(&r.feedback)),
    })
}

/// `apf board ...`: `Ok(false)` (exit 3) when a zero was not confirmed or a hold saw its motor
/// never answer.
pub fn run(cmd: &BoardCommand) -> anyhow::Result<bool> {
    match cmd {
        BoardCommand::Info { device, json } => {
            let (info, feedback) = info(device)?;
            let report = info_report(device, &info, feedback.as_ref());
            if *json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!("lower board {device}: {}", describe(&info));
                match &report.feedback {
                    Some(f) => print_feedback(f),
                    None => println!("feedback: none within 300 ms"),
                }
            }
            Ok(info.protocol_version == devices::lower_board::PROTOCOL_VERSION)
        }
        BoardCommand::Hold {
            device,
            joint,
            kp,
            kd,
            seconds,
            json,
        } => {
            let r = hold(device, joint, *kp, *kd, *seconds)?;
            if *json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "held {} for {:.1} s (kp {} kd {}): {} feedback frames, the motor answered in {}, silent in {}; q from {:.4} to {:.4} rad{}",
                    r.joint,
                    r.seconds,
                    r.kp_nm_rad,
                    r.kd_nm_s_rad,
                    r.feedback_frames,
                    r.answered_frames,
                    r.silent_frames,
                    r.q_min_rad,
                    r.q_max_rad,
                    r.hold_at_rad
                        .map(|q| format!(", held at {q:.4} rad"))
                        .unwrap_or_default()
                );
                if let Some(f) = &r.last {
                    print_feedback(f);
                }
                println!("stopped sending: the board damps every joint 20 ms later");
            }
            Ok(r.answered_frames > 0)
        }
        BoardCommand::Zero {
            device,
            joints,
            json,
        } => {
            let r = zero(device, joints)?;
            if *json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "zeroed: {}; not zeroed: {}",
                    if r.zeroed.is_empty() {
                        "none".into()
                    } else {
                        r.zeroed.join(", ")
                    },
                    if r.not_zeroed.is_empty() {
                        "none".into()
                    } else {
                        r.not_zeroed.join(", ")
                    }
                );
                if let Some(f) = &r.after {
                    print_feedback(f);
                }
            }
            Ok(r.not_zeroed.is_empty())
        }
    }
}
