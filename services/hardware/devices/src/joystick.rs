//! Linux joystick devices (`/dev/input/js*`): the 8-byte `struct js_event` parser, a
//! configurable mapping (TOML) from sticks and buttons to a motion command, a driver over any
//! byte reader, and a scripted fake.
//!
//! `struct js_event` (linux/joystick.h), host byte order: `u32 time` (ms), `i16 value`,
//! `u8 type` (0x01 button, 0x02 axis, | 0x80 for the synthetic events that report the initial
//! state right after open), `u8 number`.

use std::fs::File;
use std::io::{self, Read};
use std::os::fd::AsRawFd;
use std::path::Path;
use std::time::{Duration, Instant};

use serde::Deserialize;

use crate::error::{DeviceError, ErrorKind};
use crate::link::{LinkFault, LinkStats, ReadStep, read_step};

/// Button event type bit.
pub const JS_EVENT_BUTTON: u8 = 0x01;
/// Axis event type bit.
pub const JS_EVENT_AXIS: u8 = 0x02;
/// Initial-state flag.
pub const JS_EVENT_INIT: u8 = 0x80;
/// Size of `struct js_event`.
pub const JS_EVENT_LEN: usize = 8;

/// Whether an event is about a button or an axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JsEventKind {
    /// Value 0 (released) or 1 (pressed).
    Button,
    /// Value -32767..=32767.
    Axis,
}

/// One joystick event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JsEvent {
    /// The driver's event time, ms (wraps).
    pub time_ms: u32,
    /// Button state or axis position.
    pub value: i16,
    /// Button or axis.
    pub kind: JsEventKind,
    /// A synthetic event reporting the state at open time, not a change.
    pub init: bool,
    /// Button or axis number.
    pub number: u8,
}

/// Error from [`JsEvent::parse`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum JsEventParseError {
    /// The type byte is neither a button nor an axis event.
    #[error("unknown js_event type {0:#04x}")]
    UnknownType(u8),
}

impl JsEvent {
    /// Parse one `struct js_event`.
    pub fn parse(b: &[u8; JS_EVENT_LEN]) -> Result<Self, JsEventParseError> {
        let ty = b[6];
        let kind = match ty & !JS_EVENT_INIT {
            JS_EVENT_BUTTON => JsEventKind::Button,
            JS_EVENT_AXIS => JsEventKind::Axis,
            _ => return Err(JsEventParseError::UnknownType(ty)),
        };
        Ok(Self {
            time_ms: u32::from_ne_bytes([b[0], b[1], b[2], b[3]]),
            value: i16::from_ne_bytes([b[4], b[5]]),
            kind,
            init: ty & JS_EVENT_INIT != 0,
            number: b[7],
        })
    }

    /// The `struct js_event` bytes (what the kernel writes; used by tests and the simulator).
    pub fn to_bytes(&self) -> [u8; JS_EVENT_LEN] {
        let mut b = [0u8; JS_EVENT_LEN];
        b[0..4].copy_from_slice(&self.time_ms.to_ne_bytes());
        b[4..6].copy_from_slice(&self.value.to_ne_bytes());
        b[6] = match self.kind {
            JsEventKind::Button => JS_EVENT_BUTTON,
            JsEventKind::Axis => JS_EVENT_AXIS,
        } | if self.init { JS_EVENT_INIT } else { 0 };
        b[7] = self.number;
        b
    }
}

fn default_deadzone() -> f32 {
    0.05
}

fn default_mode_count() -> u8 {
    2
}

/// How one axis becomes one velocity.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisMapping {
    /// Axis number.
    pub axis: u8,
    /// Output at full deflection (m/s or rad/s).
    pub scale: f32,
    /// Flip the sign (Linux reports stick-forward as negative).
    #[serde(default)]
    pub invert: bool,
    /// Fraction of full deflection around centre that reads as zero, in `[0, 1)`.
    #[serde(default = "default_deadzone")]
    pub deadzone: f32,
}

impl AxisMapping {
    /// The output for a raw axis value: deadzone removed, the rest rescaled to stay
    /// continuous, inverted if asked, scaled.
    pub fn shape(&self, raw: i16) -> f32 {
        let n = (f32::from(raw) / 32767.0).clamp(-1.0, 1.0);
        let m = n.abs();
        let shaped = if m <= self.deadzone {
            0.0
        } else {
            n.signum() * (m - self.deadzone) / (1.0 - self.deadzone)
        };
        let signed = if self.invert { -shaped } else { shaped };
        signed * self.scale
    }

    /// The raw axis value whose [`shape`](Self::shape) is closest to `output` (clamped to
    /// full deflection): what a scripted pad (the simulator's) sends to command `output`.
    pub fn raw_for(&self, output: f32) -> i16 {
        if self.scale == 0.0 || output == 0.0 || !output.is_finite() {
            return 0;
        }
        let signed = (output / self.scale).clamp(-1.0, 1.0);
        let shaped = if self.invert { -signed } else { signed };
        let n = shaped.signum() * (shaped.abs() * (1.0 - self.deadzone) + self.deadzone);
        // Round away from the deadzone's edge so the value lands past it.
        (n * 32767.0).round().clamp(-32767.0, 32767.0) as i16
    }
}

/// Which buttons do what.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ButtonMapping {
    /// Each press toggles `enabled` (ignored while e-stopped).
    pub enable: u8,
    /// Any press, including one held at open time, latches the e-stop and disables.
    pub estop: u8,
    /// Each press advances `mode` modulo `mode_count`.
    pub mode: u8,
    /// Number of modes to cycle through, ≥ 1.
    #[serde(default = "default_mode_count")]
    pub mode_count: u8,
}

/// The whole mapping, as read from TOML:
///
/// ```toml
/// [vx]
/// axis = 1
/// scale = 1.0      # m/s at full deflection
/// invert = true
/// deadzone = 0.08
/// [vy]
/// axis = 0
/// scale = 0.5
/// invert = true
/// [yaw_rate]
/// axis = 3
/// scale = 1.5      # rad/s
/// invert = true
/// [buttons]
/// enable = 0
/// estop = 1
/// mode = 3
/// mode_count = 2
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JoystickMapping {
    /// Forward velocity, m/s.
    pub vx: AxisMapping,
    /// Leftward velocity, m/s.
    pub vy: AxisMapping,
    /// Yaw rate (counter-clockwise seen from above), rad/s.
    pub yaw_rate: AxisMapping,
    /// Buttons.
    pub buttons: ButtonMapping,
}

impl Default for JoystickMapping {
    /// An Xbox-layout pad under the Linux `xpad` driver (left stick drives, right stick
    /// turns; A enables, B stops, Y changes mode). Other pads: write a TOML mapping.
    fn default() -> Self {
        Self {
            vx: AxisMapping {
                axis: 1,
                scale: 1.0,
                invert: true,
                deadzone: 0.05,
            },
            vy: AxisMapping {
                axis: 0,
                scale: 0.5,
                invert: true,
                deadzone: 0.05,
            },
            yaw_rate: AxisMapping {
                axis: 3,
                scale: 1.0,
                invert: true,
                deadzone: 0.05,
            },
            buttons: ButtonMapping {
                enable: 0,
                estop: 1,
                mode: 3,
                mode_count: 2,
            },
        }
    }
}

/// Error from [`JoystickMapping::from_toml`].
#[derive(Debug, thiserror::Error)]
pub enum MappingError {
    /// Not valid TOML for a mapping.
    #[error("joystick mapping: {0}")]
    Toml(#[from] toml::de::Error),
    /// Valid TOML, impossible values.
    #[error("joystick mapping: {0}")]
    Invalid(&'static str),
}

impl JoystickMapping {
    /// Parse and validate a TOML mapping.
    pub fn from_toml(text: &str) -> Result<Self, MappingError> {
        let m: Self = toml::from_str(text)?;
        m.validate()?;
        Ok(m)
    }

    /// Deadzones in `[0, 1)`, finite scales, distinct axes, distinct buttons, ≥ 1 mode.
    pub fn validate(&self) -> Result<(), MappingError> {
        for a in [&self.vx, &self.vy, &self.yaw_rate] {
            if !(0.0..1.0).contains(&a.deadzone) {
                return Err(MappingError::Invalid("deadzone must be in [0, 1)"));
            }
            if !a.scale.is_finite() {
                return Err(MappingError::Invalid("scale must be finite"));
            }
        }
        let axes = [self.vx.axis, self.vy.axis, self.yaw_rate.axis];
        if axes[0] == axes[1] || axes[0] == axes[2] || axes[1] == axes[2] {
            return Err(MappingError::Invalid(
                "vx, vy and yaw_rate need three different axes",
            ));
        }
        let b = &self.buttons;
        if b.enable == b.estop || b.enable == b.mode || b.estop == b.mode {
            return Err(MappingError::Invalid(
                "enable, estop and mode need three different buttons",
            ));
        }
        if b.mode_count == 0 {
            return Err(MappingError::Invalid("mode_count must be at least 1"));
        }
        Ok(())
    }
}

/// What the operator asks for.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JoystickCommand {
    /// Forward velocity, m/s; 0 unless enabled and not e-stopped.
    pub vx_mps: f32,
    /// Leftward velocity, m/s; 0 unless enabled and not e-stopped.
    pub vy_mps: f32,
    /// Yaw rate, rad/s; 0 unless enabled and not e-stopped.
    pub yaw_rate_radps: f32,
    /// The operator enabled motion.
    pub enabled: bool,
    /// The e-stop was pressed and not cleared.
    pub estop: bool,
    /// Selected mode, `0..mode_count`.
    pub mode: u8,
    /// Driver time of the last event applied, ms.
    pub last_event_ms: u32,
}

/// Folds events into a [`JoystickCommand`] under a mapping.
#[derive(Debug, Clone)]
pub struct JoystickState {
    mapping: JoystickMapping,
    axes: [f32; 3],
    held: [bool; 3],
    command: JoystickCommand,
}

impl JoystickState {
    /// Nothing pressed, sticks centred, disabled.
    pub fn new(mapping: JoystickMapping) -> Self {
        Self {
            mapping,
            axes: [0.0; 3],
            held: [false; 3],
            command: JoystickCommand::default(),
        }
    }

    /// Apply one event.
    pub fn apply(&mut self, ev: &JsEvent) {
        self.command.last_event_ms = ev.time_ms;
        let m = &self.mapping;
        match ev.kind {
            JsEventKind::Axis => {
                for (i, a) in [m.vx, m.vy, m.yaw_rate].iter().enumerate() {
                    if a.axis == ev.number {
                        self.axes[i] = a.shape(ev.value);
                    }
                }
            }
            JsEventKind::Button => {
                let pressed = ev.value != 0;
                let b = m.buttons;
                let slot = [b.enable, b.estop, b.mode]
                    .iter()
                    .position(|n| *n == ev.number);
                if let Some(i) = slot {
                    let rising = pressed && !self.held[i] && !ev.init;
                    self.held[i] = pressed;
                    match i {
                        0 if rising && !self.command.estop => {
                            self.command.enabled = !self.command.enabled
                        }
                        // Fail safe: a held e-stop at open time counts.
                        1 if pressed => {
                            self.command.estop = true;
                            self.command.enabled = false;
                        }
                        2 if rising => {
                            self.command.mode = (self.command.mode + 1) % b.mode_count.max(1)
                        }
                        _ => {}
                    }
                }
            }
        }
        let moving = self.command.enabled && !self.command.estop;
        let [vx, vy, wz] = if moving { self.axes } else { [0.0; 3] };
        self.command.vx_mps = vx;
        self.command.vy_mps = vy;
        self.command.yaw_rate_radps = wz;
    }

    /// The current command.
    pub fn command(&self) -> JoystickCommand {
        self.command
    }

    /// Clear the e-stop if its button is released; returns whether it is now clear. Motion
    /// stays disabled until the next enable press.
    pub fn clear_estop(&mut self) -> bool {
        if !self.held[1] {
            self.command.estop = false;
        }
        !self.command.estop
    }
}

/// A joystick.
pub trait Joystick {
    /// The driver's error.
    type Error: DeviceError;
    /// Block until the next event, or fail with [`ErrorKind::Timeout`] (a pad at rest sends
    /// nothing: a timeout is normal). Events of unknown type are counted and skipped.
    fn read_event(&mut self) -> Result<JsEvent, Self::Error>;
    /// Counters since the driver was created.
    fn link_stats(&self) -> LinkStats;
}

/// Error from [`Joystick::read_event`]: the same shape as `ImuReadError` on purpose (see
/// there).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum JoystickReadError {
    /// No event within the timeout.
    #[error("no joystick event within {timeout_ms} ms")]
    Timeout {
        /// The driver's timeout.
        timeout_ms: u64,
    },
    /// The pad went away (unplugged, out of radio range with some receivers).
    #[error("joystick disconnected")]
    Disconnected,
    /// Any other failure.
    #[error("joystick I/O error: {0:?}")]
    Io(io::ErrorKind),
}

impl DeviceError for JoystickReadError {
    fn kind(&self) -> ErrorKind {
        match self {
            Self::Timeout { .. } => ErrorKind::Timeout,
            Self::Disconnected => ErrorKind::Disconnected,
            Self::Io(_) => ErrorKind::Io,
        }
    }
}

/// A file whose reads wait at most `timeout` (poll(2)), then fail with `TimedOut`: makes a
/// blocking `/dev/input/js*` usable with a timeout.
#[derive(Debug)]
pub struct PolledFile {
    file: File,
    timeout: Duration,
}

impl PolledFile {
    /// Open `path` read-only.
    pub fn open(path: &Path, timeout: Duration) -> io::Result<Self> {
        Ok(Self {
            file: File::open(path)?,
            timeout,
        })
    }
}

impl Read for PolledFile {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let mut pfd = libc::pollfd {
            fd: self.file.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = self.timeout.as_millis().min(i32::MAX as u128) as libc::c_int;
        // SAFETY: one valid pollfd for a file descriptor we own, for the duration of the call.
        let r = unsafe { libc::poll(&mut pfd, 1, ms) };
        match r {
            -1 => Err(io::Error::last_os_error()),
            0 => Err(io::ErrorKind::TimedOut.into()),
            // Readable, hung up or in error: read says which.
            _ => self.file.read(buf),
        }
    }
}

/// The Linux joystick driver over any reader (`/dev/input/js0`, a pty, a fifo, a file).
#[derive(Debug)]
pub struct LinuxJoystick<R> {
    reader: R,
    timeout: Duration,
    partial: [u8; JS_EVENT_LEN],
    have: usize,
    stats: LinkStats,
    disconnected: bool,
}

impl LinuxJoystick<PolledFile> {
    /// Open a joystick device.
    pub fn open(path: impl AsRef<Path>, timeout: Duration) -> io::Result<Self> {
        Ok(Self::new(
            PolledFile::open(path.as_ref(), timeout)?,
            timeout,
        ))
    }
}

impl<R: Read> LinuxJoystick<R> {
    /// A driver owning `reader`, which should return within its own timeout.
    pub fn new(reader: R, timeout: Duration) -> Self {
        Self {
            reader,
            timeout,
            partial: [0; JS_EVENT_LEN],
            have: 0,
            stats: LinkStats::default(),
            disconnected: false,
        }
    }
}

impl<R: Read> Joystick for LinuxJoystick<R> {
    type Error = JoystickReadError;

    fn read_event(&mut self) -> Result<JsEvent, JoystickReadError> {
        if self.disconnected {
            return Err(JoystickReadError::Disconnected);
        }
        let started = Instant::now();
        loop {
            if self.have == JS_EVENT_LEN {
                self.have = 0;
                match JsEvent::parse(&self.partial) {
                    Ok(ev) => {
                        self.stats.frames += 1;
                        return Ok(ev);
                    }
                    Err(_) => {
                        self.stats.rejected += 1;
                        continue;
                    }
                }
            }
            if started.elapsed() >= self.timeout {
                return Err(JoystickReadError::Timeout {
                    timeout_ms: self.timeout.as_millis().try_into().unwrap_or(u64::MAX),
                });
            }
            // Read only the rest of one event: never split the next one across calls.
            match read_step(&mut self.reader, &mut self.partial[self.have..]) {
                Ok(ReadStep::Data(n)) => self.have += n,
                Ok(ReadStep::NoData) => {}
                Err(LinkFault::Disconnected) => {
                    self.disconnected = true;
                    return Err(JoystickReadError::Disconnected);
                }
                Err(LinkFault::Io(kind)) => return Err(JoystickReadError::Io(kind)),
            }
        }
    }

    fn link_stats(&self) -> LinkStats {
        self.stats
    }
}

/// One step of a [`ScriptedJoystick`].
#[cfg(any(test, feature = "test-support"))]
#[derive(Debug, Clone, PartialEq)]
pub enum JoystickStep {
    /// The next read returns this event.
    Event(JsEvent),
    /// An event of unknown type arrives (counted as rejected, skipped).
    BadEvent,
    /// The next read times out.
    Timeout,
    /// The pad goes away: this and every later read fail with `Disconnected`.
    Disconnect,
}

#[cfg(any(test, feature = "test-support"))]
impl crate::script::Step for JoystickStep {
    fn is_disconnect(&self) -> bool {
        *self == JoystickStep::Disconnect
    }
}

/// A scripted joystick on [`crate::script`].
#[cfg(any(test, feature = "test-support"))]
#[derive(Debug)]
pub struct ScriptedJoystick {
    script: crate::script::Script<JoystickStep>,
}

#[cfg(any(test, feature = "test-support"))]
impl ScriptedJoystick {
    /// A fake pad playing `steps`.
    pub fn new(steps: impl IntoIterator<Item = JoystickStep>) -> Self {
        Self {
            script: crate::script::Script::new("ScriptedJoystick", steps),
        }
    }

    /// Assert that the whole script was played.
    pub fn done(&mut self) {
        self.script.done();
    }
}

#[cfg(any(test, feature = "test-support"))]
impl Joystick for ScriptedJoystick {
    type Error = JoystickReadError;

    fn read_event(&mut self) -> Result<JsEvent, JoystickReadError> {
        use crate::script::Play;
        self.script.call(
            "read_event",
            || JoystickReadError::Disconnected,
            |step, stats| match step {
                JoystickStep::Event(ev) => {
                    stats.frames += 1;
                    Play::Return(Ok(ev))
                }
                JoystickStep::BadEvent => {
                    stats.rejected += 1;
                    Play::Skip
                }
                JoystickStep::Timeout => {
                    Play::Return(Err(JoystickReadError::Timeout { timeout_ms: 0 }))
                }
                JoystickStep::Disconnect => unreachable!("the script plays Disconnect itself"),
            },
        )
    }

    fn link_stats(&self) -> LinkStats {
        self.script.stats()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn button(number: u8, pressed: bool, init: bool) -> JsEvent {
        JsEvent {
            time_ms: 5,
            value: i16::from(pressed),
            kind: JsEventKind::Button,
            init,
            number,
        }
    }

    fn axis(number: u8, value: i16) -> JsEvent {
        JsEvent {
            time_ms: 6,
            value,
            kind: JsEventKind::Axis,
            init: false,
            number,
        }
    }

    #[test]
    fn parses_the_kernel_layout() {
        let mut b = [0u8; 8];
        b[0..4].copy_from_slice(&123_456u32.to_ne_bytes());
        b[4..6].copy_from_slice(&(-32767i16).to_ne_bytes());
        b[6] = JS_EVENT_AXIS | JS_EVENT_INIT;
        b[7] = 4;
        let ev = JsEvent::parse(&b).unwrap();
        assert_eq!(
            ev,
            JsEvent {
                time_ms: 123_456,
                value: -32767,
                kind: JsEventKind::Axis,
                init: true,
                number: 4
            }
        );
        assert_eq!(ev.to_bytes(), b);
        b[6] = 0x04;
        assert_eq!(
            JsEvent::parse(&b),
            Err(JsEventParseError::UnknownType(0x04))
        );
        b[6] = JS_EVENT_INIT;
        assert!(JsEvent::parse(&b).is_err());
    }

    #[test]
    fn axis_shaping_applies_deadzone_invert_and_scale() {
        let a = AxisMapping {
            axis: 0,
            scale: 2.0,
            invert: true,
            deadzone: 0.1,
        };
        assert_eq!(a.shape(0), 0.0);
        assert_eq!(a.shape(3000), 0.0); // 0.0916 < 0.1
        assert_eq!(a.shape(32767), -2.0);
        assert_eq!(a.shape(-32767), 2.0);
        assert_eq!(a.shape(-32768), 2.0);
        // Continuous at the deadzone edge, linear beyond.
        let half = a.shape((0.55 * 32767.0) as i16);
        assert!((half + 1.0).abs() < 1e-3, "{half}");
        let plain = AxisMapping {
            axis: 0,
            scale: 1.0,
            invert: false,
            deadzone: 0.0,
        };
        assert!((plain.shape(16384) - 0.5).abs() < 1e-3);
    }

    #[test]
    fn buttons_enable_stop_and_cycle_modes() {
        let m = JoystickMapping::default();
        let mut s = JoystickState::new(m);
        s.apply(&axis(1, -32767)); // stick fully forward
        assert_eq!(s.command().vx_mps, 0.0, "disabled: no motion");
        s.apply(&button(0, true, false));
        assert!(s.command().enabled);
        assert_eq!(s.command().vx_mps, 1.0);
        s.apply(&button(0, false, false));
        // Mode cycles on presses only.
        s.apply(&button(3, true, false));
        s.apply(&button(3, false, false));
        assert_eq!(s.command().mode, 1);
        s.apply(&button(3, true, false));
        assert_eq!(s.command().mode, 0);
        // E-stop latches and disables; enable is ignored while it holds.
        s.apply(&button(1, true, false));
        assert!(s.command().estop && !s.command().enabled);
        assert_eq!(s.command().vx_mps, 0.0);
        s.apply(&button(0, true, false));
        assert!(!s.command().enabled);
        assert!(!s.clear_estop(), "cannot clear while the button is held");
        s.apply(&button(1, false, false));
        assert!(s.command().estop, "releasing does not clear");
        assert!(s.clear_estop());
        assert!(!s.command().enabled, "clearing does not enable");
        s.apply(&button(0, false, false));
        s.apply(&button(0, true, false));
        assert!(s.command().enabled);
        assert_eq!(s.command().last_event_ms, 5);
    }

    #[test]
    fn initial_state_events_never_toggle_but_a_held_estop_counts() {
        let mut s = JoystickState::new(JoystickMapping::default());
        s.apply(&button(0, true, true));
        assert!(
            !s.command().enabled,
            "an enable held at open time does not enable"
        );
        s.apply(&button(0, false, false));
        s.apply(&button(0, true, false));
        assert!(s.command().enabled);
        let mut s = JoystickState::new(JoystickMapping::default());
        s.apply(&button(1, true, true));
        assert!(s.command().estop);
    }

    #[test]
    fn mappings_come_from_toml_and_are_validated() {
        let text = r#"
            [vx]
            axis = 1
            scale = 1.2
            invert = true
            deadzone = 0.08
            [vy]
            axis = 0
            scale = 0.5
            [yaw_rate]
            axis = 2
            scale = 1.5
            invert = true
            [buttons]
            enable = 7
            estop = 6
            mode = 4
            mode_count = 3
        "#;
        let m = JoystickMapping::from_toml(text).unwrap();
        assert_eq!(m.vx.scale, 1.2);
        assert_eq!(m.vy.deadzone, 0.05);
        assert!(!m.vy.invert);
        assert_eq!(m.buttons.mode_count, 3);
        assert!(matches!(
            JoystickMapping::from_toml(&text.replace("axis = 2", "axis = 1")),
            Err(MappingError::Invalid(_))
        ));
        assert!(matches!(
            JoystickMapping::from_toml(&text.replace("deadzone = 0.08", "deadzone = 1.0")),
            Err(MappingError::Invalid(_))
        ));
        assert!(matches!(
            JoystickMapping::from_toml(&text.replace("mode = 4", "mode = 6")),
            Err(MappingError::Invalid(_))
        ));
        assert!(matches!(
            JoystickMapping::from_toml(&text.replace("enable = 7", "enable = 7\nturbo = 1")),
            Err(MappingError::Toml(_))
        ));
        JoystickMapping::default().validate().unwrap();
    }

    #[test]
    fn a_polled_file_times_out_instead_of_blocking() {
        // A fifo with a writer that never writes.
        let dir = std::env::temp_dir().join(format!("apf-js-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("js0");
        let _ = std::fs::remove_file(&path);
        let c = std::ffi::CString::new(path.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let writer = std::thread::spawn({
            let path = path.clone();
            move || std::fs::OpenOptions::new().write(true).open(path).unwrap()
        });
        let mut js = LinuxJoystick::open(&path, Duration::from_millis(30)).unwrap();
        let mut w = writer.join().unwrap();
        assert_eq!(js.read_event().unwrap_err().kind(), ErrorKind::Timeout);
        std::io::Write::write_all(&mut w, &button(2, true, false).to_bytes()).unwrap();
        assert_eq!(js.read_event().unwrap(), button(2, true, false));
        drop(w);
        assert_eq!(
            js.read_event().unwrap_err(),
            JoystickReadError::Disconnected
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    proptest! {
        #[test]
        fn raw_for_inverts_shape(out in -2.0f32..2.0, scale in 0.1f32..3.0, dz in 0.0f32..0.5, invert: bool) {
            let m = AxisMapping { axis: 0, scale, invert, deadzone: dz };
            let want = out.clamp(-scale, scale);
            let got = m.shape(m.raw_for(out));
            // One raw step is 1/32767 of full deflection, stretched by the deadzone.
            prop_assert!((got - want).abs() <= 2.0 * scale / (32767.0 * (1.0 - dz)) + 1e-6,
                "{out} -> {} -> {got}, want {want}", m.raw_for(out));
        }
    }

    proptest! {
        #[test]
        fn any_bytes_parse_or_fail_cleanly(b in proptest::array::uniform8(any::<u8>())) {
            if let Ok(ev) = JsEvent::parse(&b) {
                prop_assert_eq!(ev.to_bytes(), b);
            }
        }

        /// Whatever the events, velocities stay within the scales and are zero unless enabled.
        #[test]
        fn commands_stay_bounded(events in proptest::collection::vec(proptest::array::uniform8(any::<u8>()), 0..200)) {
            let m = JoystickMapping::default();
            let mut s = JoystickState::new(m);
            for b in &events {
                if let Ok(ev) = JsEvent::parse(b) {
                    s.apply(&ev);
                }
                let c = s.command();
                prop_assert!(c.vx_mps.abs() <= m.vx.scale && c.vy_mps.abs() <= m.vy.scale);
                prop_assert!(c.yaw_rate_radps.abs() <= m.yaw_rate.scale);
                prop_assert!(c.mode < m.buttons.mode_count);
                if !c.enabled || c.estop {
                    prop_assert_eq!((c.vx_mps, c.vy_mps, c.yaw_rate_radps), (0.0, 0.0, 0.0));
                }
                prop_assert!(!(c.enabled && c.estop));
            }
        }
    }
}
