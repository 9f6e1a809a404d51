//! The scripted joystick: plays `[joystick]` events from the config on the joystick pty in the
//! Linux joystick event format, as `/dev/input/js0` would deliver them (first the driver's
//! initial-state events for every button and axis, then each event at its time). Shared by the
//! gantry sim and the MuJoCo backend.

use crate::config::{EventKind, JoystickParams};
use crate::pty::PtyDevice;
use devices::joystick::{JsEvent, JsEventKind};

/// Where the script is.
#[derive(Debug, Default)]
pub struct PadScript {
    next_event: usize,
    init_sent: bool,
}

impl PadScript {
    /// Queues what is due at `t_s` (s since start) on `pad` and flushes it.
    pub fn pump(&mut self, pad: &mut PtyDevice, joystick: &JoystickParams, t_s: f64) {
        let time_ms = (t_s * 1000.0) as u32;
        if !self.init_sent {
            self.init_sent = true;
            for (kind, count) in [
                (JsEventKind::Button, joystick.buttons),
                (JsEventKind::Axis, joystick.axes),
            ] {
                for number in 0..count {
                    let e = JsEvent {
                        time_ms,
                        value: 0,
                        kind,
                        init: true,
                        number,
                    };
                    pad.queue(&e.to_bytes());
                }
            }
        }
        while let Some(e) = joystick.events.get(self.next_event)
            && e.t_s <= t_s
        {
            let ev = JsEvent {
                time_ms,
                value: e.value,
                kind: match e.kind {
                    EventKind::Button => JsEventKind::Button,
                    EventKind::Axis => JsEventKind::Axis,
                },
                init: false,
                number: e.number,
            };
            pad.queue(&ev.to_bytes());
            self.next_event += 1;
        }
        pad.flush();
    }
}
