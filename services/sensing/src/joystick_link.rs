//! The joystick side: a Linux joystick device (or a pty speaking `js_event`) read with
//! [`devices::joystick::LinuxJoystick`], sticks and buttons mapped by a
//! [`JoystickMapping`], published as [`shm_types::JoystickState`].
//!
//! Published on every event, and again every read timeout while the pad is quiet (a pad at
//! rest sends nothing), so consumers can tell a quiet pad from a dead process by the publish
//! time. `sample_time_ns` stays the arrival time of the newest event. Velocities are the
//! shaped stick positions and `buttons` the mapped buttons *held now*: the control service
//! owns enable and mode logic and finds presses from edges. A pad that goes away is published
//! as `connected = 0` with everything released, and reopened.

use devices::DeviceError as _;
use devices::ErrorKind;
use devices::joystick::{
    Joystick, JoystickMapping, JsEvent, JsEventKind, LinuxJoystick, PolledFile,
};
use shm_types::{JoystickState, Publisher, buttons, monotonic_ns};
use std::io::Read;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// How the joystick link is run.
#[derive(Debug, Clone)]
pub struct JoystickOptions {
    /// `/dev/input/js0`, or a simulator's `DIR/joystick`.
    pub path: PathBuf,
    /// Sticks and buttons.
    pub mapping: JoystickMapping,
    /// Read timeout, also the keep-alive period of a quiet pad.
    pub read_timeout: Duration,
    /// Pause between open attempts while the pad is missing.
    pub reopen_every: Duration,
}

/// The byte source of a joystick: a character device, or a tty (a pty) put in raw mode.
pub type PadReader = Box<dyn Read + Send>;

/// Opens the joystick at `path`. A terminal (a simulator's pty) is opened as a raw serial
/// port so no line discipline touches the 8-byte events; anything else with `poll(2)`.
pub fn open_pad(path: &Path, timeout: Duration) -> std::io::Result<LinuxJoystick<PadReader>> {
    let probe = std::fs::File::open(path)?;
    // SAFETY: isatty only inspects a file descriptor we own for the duration of the call.
    let is_tty = unsafe { libc::isatty(probe.as_raw_fd()) } == 1;
    drop(probe);
    let reader: PadReader = if is_tty {
        let p = path
            .to_str()
            .ok_or_else(|| std::io::Error::other("joystick path is not valid UTF-8"))?;
        Box::new(devices::serial::open_serial(p, 115_200, timeout).map_err(std::io::Error::other)?)
    } else {
        Box::new(PolledFile::open(path, timeout)?)
    };
    Ok(LinuxJoystick::new(reader, timeout))
}

/// Folds events into the published state under a mapping.
#[derive(Debug, Clone)]
pub struct PadFold {
    mapping: JoystickMapping,
    velocity: [f32; 3],
    held: u32,
}

impl PadFold {
    /// Sticks centred, nothing held.
    pub fn new(mapping: JoystickMapping) -> Self {
        PadFold {
            mapping,
            velocity: [0.0; 3],
            held: 0,
        }
    }

    /// Everything released (the pad went away).
    pub fn reset(&mut self) {
        self.velocity = [0.0; 3];
        self.held = 0;
    }

    /// Applies one event (initial-state events included: an e-stop held at open counts).
    pub fn apply(&mut self, ev: &JsEvent) {
        let m = &self.mapping;
        match ev.kind {
            JsEventKind::Axis => {
                for (i, a) in [m.vx, m.vy, m.yaw_rate].iter().enumerate() {
                    if a.axis == ev.number {
                        self.velocity[i] = a.shape(ev.value);
                    }
                }
            }
            JsEventKind::Button => {
                let b = m.buttons;
                for (number, flag) in [
                    (b.enable, buttons::ENABLE),
                    (b.estop, buttons::ESTOP),
                    (b.mode, buttons::MODE),
                ] {
                    if number == ev.number {
                        if ev.value != 0 {
                            self.held |= flag;
                        } else {
                            self.held &= !flag;
                        }
                    }
                }
            }
        }
    }

    /// The message (header left for the publisher).
    pub fn message(&self, connected: bool) -> JoystickState {
        let [vx, vy, wz] = if connected { self.velocity } else { [0.0; 3] };
        JoystickState {
            vx_m_s: vx,
            vy_m_s: vy,
            yaw_rate_rad_s: wz,
            buttons: if connected { self.held } else { 0 },
            connected: u32::from(connected),
            ..Default::default()
        }
    }
}

/// Runs the joystick link until `stop`. Not real-time: it may log (once per change).
pub fn run_loop(
    opts: &JoystickOptions,
    publisher: &mut Publisher<JoystickState>,
    stop: &AtomicBool,
) {
    let mut pad: Option<LinuxJoystick<PadReader>> = None;
    let mut fold = PadFold::new(opts.mapping);
    let mut last_event_ns = monotonic_ns();
    let mut missing_logged = false;
    while !stop.load(Ordering::Relaxed) {
        let Some(driver) = pad.as_mut() else {
            match open_pad(&opts.path, opts.read_timeout) {
                Ok(d) => {
                    tracing::info!("joystick {} open", opts.path.display());
                    missing_logged = false;
                    fold.reset();
                    pad = Some(d);
                }
                Err(e) => {
                    if !missing_logged {
                        tracing::warn!(
                            "joystick {} not available ({e}); publishing it as disconnected \
                             and retrying",
                            opts.path.display()
                        );
                        missing_logged = true;
                    }
                    let _ = publisher.publish(fold.message(false), last_event_ns);
                    std::thread::sleep(opts.reopen_every);
                }
            }
            continue;
        };
        match driver.read_event() {
            Ok(ev) => {
                fold.apply(&ev);
                last_event_ns = monotonic_ns();
                let _ = publisher.publish(fold.message(true), last_event_ns);
            }
            Err(e) if e.kind() == ErrorKind::Timeout => {
                let _ = publisher.publish(fold.message(true), last_event_ns);
            }
            Err(e) => {
                tracing::warn!("joystick {} lost ({e}); reopening", opts.path.display());
                pad = None;
                fold.reset();
                let _ = publisher.publish(fold.message(false), last_event_ns);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev(kind: JsEventKind, number: u8, value: i16, init: bool) -> JsEvent {
        JsEvent {
            time_ms: 0,
            value,
            kind,
            init,
            number,
        }
    }

    #[test]
    fn sticks_are_shaped_and_buttons_report_what_is_held() {
        let m = JoystickMapping::default();
        let mut f = PadFold::new(m);
        // An e-stop held when the pad was opened is reported held.
        f.apply(&ev(JsEventKind::Button, m.buttons.estop, 1, true));
        assert_eq!(f.message(true).buttons, buttons::ESTOP);
        f.apply(&ev(JsEventKind::Button, m.buttons.estop, 0, false));
        f.apply(&ev(JsEventKind::Button, m.buttons.enable, 1, false));
        f.apply(&ev(JsEventKind::Button, 9, 1, false)); // unmapped
        assert_eq!(f.message(true).buttons, buttons::ENABLE);
        // Full forward stick (Linux: negative) with the default inverted vx axis.
        f.apply(&ev(JsEventKind::Axis, m.vx.axis, -32767, false));
        let s = f.message(true);
        assert!((s.vx_m_s - m.vx.scale).abs() < 1e-6, "{s:?}");
        assert_eq!((s.vy_m_s, s.yaw_rate_rad_s, s.connected), (0.0, 0.0, 1));
        // Disconnected: nothing held, no motion.
        let d = f.message(false);
        assert_eq!((d.vx_m_s, d.buttons, d.connected), (0.0, 0, 0));
        f.reset();
        assert_eq!(f.message(true).vx_m_s, 0.0);
    }
}
