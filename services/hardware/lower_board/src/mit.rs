//! MIT-style CAN codec for the EC-A8112 actuators (and any motor speaking the MIT Cheetah
//! frame layout): what the board puts on CAN, what the motors answer, and (for the simulator's
//! motor model and tests) the other direction of both. The host's bus trait and socketcan
//! driver are in `devices::can_mit`, on top of this.
//!
//! Command, 8 bytes, big-endian bit packing as in the MIT Cheetah motor firmware:
//!
//! ```text
//! byte   0        1        2        3           4        5        6           7
//!        p[15:8]  p[7:0]   v[11:4]  v[3:0]kp[11:8] kp[7:0] kd[11:4] kd[3:0]t[11:8] t[7:0]
//! ```
//!
//! Feedback, 8 bytes: `id | p[15:8] | p[7:0] | v[11:4] | v[3:0] t[11:8] | t[7:0] | temperature
//! (i8, °C) | error code`. The 6-byte original (no temperature, no error) is accepted too.
//!
//! Each field maps linearly onto `[min, max]` of its range, `x = min + raw * (max - min) /
//! (2^bits - 1)`; ranges are per motor model ([`MotorLimits`]): positions, velocities and torques
//! symmetric, gains from 0. Out-of-range values saturate; non-finite values are refused.
//! Special frames: `FF FF FF FF FF FF FF FC` enter motor mode, `.. FD` exit, `.. FE` set the
//! current position to zero. An MIT command that would pack to one of them (every field at its
//! maximum) is moved by at most 2 LSB of torque so it can never be mistaken for one.

/// Field ranges of one motor model. Positions, velocities and torques span `[-max, max]`,
/// gains `[0, max]`.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields))]
pub struct MotorLimits {
    /// Position range, rad.
    pub p_max_rad: f32,
    /// Velocity range, rad/s.
    pub v_max_rad_s: f32,
    /// Torque range, N·m.
    pub t_max_nm: f32,
    /// Stiffness range, N·m/rad.
    pub kp_max_nm_per_rad: f32,
    /// Damping range, N·m·s/rad.
    pub kd_max_nm_s_per_rad: f32,
}

impl MotorLimits {
    /// EC-A8112-P1-18 defaults. Torque (90 N·m peak) and the 15 rad/s speed limit are from the
    /// Agile-PF paper's actuator table; the packing ranges themselves are not published where
    /// we could find them, so these are the values typical for this class of MIT-protocol
    /// actuators (±12.5 rad, a velocity range just above the speed limit, kp to 500, kd to 5).
    /// They must match what the motor firmware is configured with: set them per model in the
    /// configuration when they differ.
    pub const EC_A8112: Self = Self {
        p_max_rad: 12.5,
        v_max_rad_s: 18.0,
        t_max_nm: 90.0,
        kp_max_nm_per_rad: 500.0,
        kd_max_nm_s_per_rad: 5.0,
    };

    /// Every range must be finite and strictly positive.
    pub fn validate(&self) -> Result<(), LimitsError> {
        for (name, v) in [
            ("p_max_rad", self.p_max_rad),
            ("v_max_rad_s", self.v_max_rad_s),
            ("t_max_nm", self.t_max_nm),
            ("kp_max_nm_per_rad", self.kp_max_nm_per_rad),
            ("kd_max_nm_s_per_rad", self.kd_max_nm_s_per_rad),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(LimitsError { field: name });
            }
        }
        Ok(())
    }

    /// One LSB of each field: (position, velocity, kp, kd, torque).
    pub fn resolution(&self) -> [f32; 5] {
        [
            2.0 * self.p_max_rad / P_SPAN as f32,
            2.0 * self.v_max_rad_s / V_SPAN as f32,
            self.kp_max_nm_per_rad / V_SPAN as f32,
            self.kd_max_nm_s_per_rad / V_SPAN as f32,
            2.0 * self.t_max_nm / V_SPAN as f32,
        ]
    }
}

impl Default for MotorLimits {
    fn default() -> Self {
        Self::EC_A8112
    }
}

/// A range in [`MotorLimits`] is not a positive finite number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("motor limit {field} must be finite and > 0")]
pub struct LimitsError {
    /// The offending field.
    pub field: &'static str,
}

const P_SPAN: u32 = (1 << 16) - 1;
const V_SPAN: u32 = (1 << 12) - 1;

/// Map `x` (already finite) onto `bits` bits over `[min, max]`, saturating, rounding to nearest.
fn to_uint(x: f32, min: f32, max: f32, span: u32) -> u16 {
    let x = x.clamp(min, max);
    let scaled = (x - min) / (max - min) * span as f32;
    // In 0..=span after the clamp; `as` saturates anyway.
    (round_non_negative(scaled) as u32).min(span) as u16
}

/// `x.round()` for `0 <= x < 2^24` without `std` (half away from zero, as `f32::round`): the
/// fraction `x - trunc(x)` is exact in that range.
fn round_non_negative(x: f32) -> f32 {
    let whole = x as u32 as f32;
    if x - whole >= 0.5 { whole + 1.0 } else { whole }
}

fn to_float(raw: u16, min: f32, max: f32, span: u32) -> f32 {
    min + f32::from(raw) * (max - min) / span as f32
}

/// An MIT impedance command: `tau = kp (q_des - q) + kd (dq_des - dq) + tau_ff`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MitCommand {
    /// Desired position, rad.
    pub q_des_rad: f32,
    /// Desired velocity, rad/s.
    pub dq_des_rad_s: f32,
    /// Stiffness, N·m/rad.
    pub kp_nm_per_rad: f32,
    /// Damping, N·m·s/rad.
    pub kd_nm_s_per_rad: f32,
    /// Feed-forward torque, N·m.
    pub tau_ff_nm: f32,
}

/// Everything a motor can be told.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MotorCommand {
    /// Impedance setpoint.
    Mit(MitCommand),
    /// Start driving current (required before MIT commands take effect).
    EnterMotorMode,
    /// Stop driving current.
    ExitMotorMode,
    /// Declare the current position zero.
    SetZero,
}

/// Enter-motor-mode frame.
pub const ENTER_MOTOR_MODE: [u8; 8] = [0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFC];
/// Exit-motor-mode frame.
pub const EXIT_MOTOR_MODE: [u8; 8] = [0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFD];
/// Set-zero frame.
pub const SET_ZERO: [u8; 8] = [0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFE];

/// Which field of a command or feedback was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MitField {
    /// Position.
    Position,
    /// Velocity.
    Velocity,
    /// Stiffness.
    Kp,
    /// Damping.
    Kd,
    /// Torque.
    Torque,
}

/// Error from [`encode_command`] / [`encode_feedback`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum MitEncodeError {
    /// NaN or infinity: never sent.
    #[error("{0:?} is not finite")]
    NonFinite(MitField),
}

/// Error from [`decode_command`] / [`decode_feedback`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum MitDecodeError {
    /// Wrong data length for the frame kind.
    #[error("CAN payload of {0} bytes")]
    Length(usize),
}

/// Position (16 bits) and velocity (12 bits), packed alike in commands and replies.
fn pack_position_velocity(
    q_rad: f32,
    dq_rad_s: f32,
    l: &MotorLimits,
) -> Result<(u16, u16), MitEncodeError> {
    Ok((
        to_uint(
            check(q_rad, MitField::Position)?,
            -l.p_max_rad,
            l.p_max_rad,
            P_SPAN,
        ),
        to_uint(
            check(dq_rad_s, MitField::Velocity)?,
            -l.v_max_rad_s,
            l.v_max_rad_s,
            V_SPAN,
        ),
    ))
}

fn check(v: f32, field: MitField) -> Result<f32, MitEncodeError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(MitEncodeError::NonFinite(field))
    }
}

/// Pack a command for a motor with `limits`.
pub fn encode_command(cmd: &MotorCommand, limits: &MotorLimits) -> Result<[u8; 8], MitEncodeError> {
    let c = match cmd {
        MotorCommand::EnterMotorMode => return Ok(ENTER_MOTOR_MODE),
        MotorCommand::ExitMotorMode => return Ok(EXIT_MOTOR_MODE),
        MotorCommand::SetZero => return Ok(SET_ZERO),
        MotorCommand::Mit(c) => c,
    };
    let l = limits;
    let (p, v) = pack_position_velocity(c.q_des_rad, c.dq_des_rad_s, l)?;
    let kp = to_uint(
        check(c.kp_nm_per_rad, MitField::Kp)?,
        0.0,
        l.kp_max_nm_per_rad,
        V_SPAN,
    );
    let kd = to_uint(
        check(c.kd_nm_s_per_rad, MitField::Kd)?,
        0.0,
        l.kd_max_nm_s_per_rad,
        V_SPAN,
    );
    let mut t = to_uint(
        check(c.tau_ff_nm, MitField::Torque)?,
        -l.t_max_nm,
        l.t_max_nm,
        V_SPAN,
    );
    if p == 0xFFFF && v == 0xFFF && kp == 0xFFF && kd == 0xFFF && (0xFFC..=0xFFE).contains(&t) {
        // Would read as a special frame: take the nearest value that does not.
        t = if t == 0xFFC { 0xFFB } else { 0xFFF };
    }
    Ok(pack_command(p, v, kp, kd, t))
}

fn pack_command(p: u16, v: u16, kp: u16, kd: u16, t: u16) -> [u8; 8] {
    [
        (p >> 8) as u8,
        p as u8,
        (v >> 4) as u8,
        (((v & 0xF) << 4) | (kp >> 8)) as u8,
        kp as u8,
        (kd >> 4) as u8,
        (((kd & 0xF) << 4) | (t >> 8)) as u8,
        t as u8,
    ]
}

/// Unpack a command frame (what a motor, or the simulator's motor model, does).
pub fn decode_command(data: &[u8], limits: &MotorLimits) -> Result<MotorCommand, MitDecodeError> {
    let d: &[u8; 8] = data
        .try_into()
        .map_err(|_| MitDecodeError::Length(data.len()))?;
    match *d {
        ENTER_MOTOR_MODE => return Ok(MotorCommand::EnterMotorMode),
        EXIT_MOTOR_MODE => return Ok(MotorCommand::ExitMotorMode),
        SET_ZERO => return Ok(MotorCommand::SetZero),
        _ => {}
    }
    let p = u16::from(d[0]) << 8 | u16::from(d[1]);
    let v = u16::from(d[2]) << 4 | u16::from(d[3] >> 4);
    let kp = u16::from(d[3] & 0xF) << 8 | u16::from(d[4]);
    let kd = u16::from(d[5]) << 4 | u16::from(d[6] >> 4);
    let t = u16::from(d[6] & 0xF) << 8 | u16::from(d[7]);
    let l = limits;
    Ok(MotorCommand::Mit(MitCommand {
        q_des_rad: to_float(p, -l.p_max_rad, l.p_max_rad, P_SPAN),
        dq_des_rad_s: to_float(v, -l.v_max_rad_s, l.v_max_rad_s, V_SPAN),
        kp_nm_per_rad: to_float(kp, 0.0, l.kp_max_nm_per_rad, V_SPAN),
        kd_nm_s_per_rad: to_float(kd, 0.0, l.kd_max_nm_s_per_rad, V_SPAN),
        tau_ff_nm: to_float(t, -l.t_max_nm, l.t_max_nm, V_SPAN),
    }))
}

/// A motor's reply.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MitFeedback {
    /// The replying motor's id.
    pub motor_id: u8,
    /// Position, rad.
    pub q_rad: f32,
    /// Velocity, rad/s.
    pub dq_rad_s: f32,
    /// Torque, N·m.
    pub tau_nm: f32,
    /// Temperature, °C (0 from a 6-byte reply).
    pub temperature_c: i8,
    /// The motor's error code (0 = none, or from a 6-byte reply).
    pub error: u8,
}

/// Pack a reply (the simulator's motor model, and tests).
pub fn encode_feedback(fb: &MitFeedback, limits: &MotorLimits) -> Result<[u8; 8], MitEncodeError> {
    let l = limits;
    let (p, v) = pack_position_velocity(fb.q_rad, fb.dq_rad_s, l)?;
    let t = to_uint(
        check(fb.tau_nm, MitField::Torque)?,
        -l.t_max_nm,
        l.t_max_nm,
        V_SPAN,
    );
    Ok([
        fb.motor_id,
        (p >> 8) as u8,
        p as u8,
        (v >> 4) as u8,
        (((v & 0xF) << 4) | (t >> 8)) as u8,
        t as u8,
        fb.temperature_c.to_le_bytes()[0],
        fb.error,
    ])
}

/// Unpack a 6- or 8-byte reply.
pub fn decode_feedback(data: &[u8], limits: &MotorLimits) -> Result<MitFeedback, MitDecodeError> {
    if data.len() != 6 && data.len() != 8 {
        return Err(MitDecodeError::Length(data.len()));
    }
    let d = data;
    let p = u16::from(d[1]) << 8 | u16::from(d[2]);
    let v = u16::from(d[3]) << 4 | u16::from(d[4] >> 4);
    let t = u16::from(d[4] & 0xF) << 8 | u16::from(d[5]);
    let l = limits;
    Ok(MitFeedback {
        motor_id: d[0],
        q_rad: to_float(p, -l.p_max_rad, l.p_max_rad, P_SPAN),
        dq_rad_s: to_float(v, -l.v_max_rad_s, l.v_max_rad_s, V_SPAN),
        tau_nm: to_float(t, -l.t_max_nm, l.t_max_nm, V_SPAN),
        temperature_c: d.get(6).map_or(0, |b| i8::from_le_bytes([*b])),
        error: d.get(7).copied().unwrap_or(0),
    })
}

#[cfg(test)]
mod tests;
