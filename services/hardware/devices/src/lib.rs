//! Device-level code of the Agile-PF runtime: the byte protocols of the robot's devices, the
//! driver traits the services program against, serial drivers over any byte transport, and
//! scripted fakes (for tests only: `cfg(test)` or the `test-support` feature, on one engine,
//! `script`).
//!
//! | module | device | what |
//! | --- | --- | --- |
//! | [`hipnuc`] | HiPNUC HI14M0 IMU | frame codec, 0x91 IMUSOL packet, streaming decoder |
//! | [`measurement`] | any IMU | [`measurement::ImuMeasurement`]: what an IMU reports, in SI units |
//! | [`imu`] | any IMU | [`imu::Imu`] trait, [`imu::HipnucImu`] serial driver, `ScriptedImu` |
//! | [`lower_board`] | DM-MC02 lower board | our USB CDC protocol (the `lower_board` crate, `services/hardware/lower_board/PROTOCOL.md`) |
//! | [`joint_bus`] | the joints behind the lower board | [`joint_bus::JointBus`] trait, host driver, fake |
//! | [`can_mit`] | EC-A8112 actuators | MIT-style CAN codec, [`can_mit::MotorBus`] trait, socketcan bus, fake |
//! | [`joystick`] | Linux joystick | `js_event` parser, TOML mapping to a command, reader, fake |
//! | [`conformance`] | - | one test suite per trait, run against every implementation |
//!
//! What this crate must never do: panic on bytes from a device, turn a corrupt frame or a
//! non-finite value into a command, allocate per frame, or know about shared memory or the
//! processes that use it (of the project's crates it depends only on `apf-clock`, the time
//! base).
//!
//! ```
//! use devices::hipnuc::{Decoder, Hi91, Packet, encode_hi91_frame};
//!
//! let frame = encode_hi91_frame(&Hi91 { acc_g: [0.0, 0.0, 1.0], system_time_ms: 42, ..Hi91::default() });
//! let mut decoder = Decoder::new();
//! let mut samples = Vec::new();
//! // Garbage before the frame is skipped and counted.
//! decoder.decode(&[0x00, 0x13, 0x37], |p| samples.push(p));
//! decoder.decode(&frame, |Packet::Hi91(p)| samples.push(Packet::Hi91(p)));
//! let Packet::Hi91(p) = samples[0];
//! assert_eq!(p.to_sample().accel_mps2, [0.0, 0.0, 9.8]);
//! assert_eq!(decoder.stats().discarded_bytes, 3);
//! ```

pub mod can_mit;
pub mod conformance;
pub mod crc;
pub mod error;
pub mod fuzz;
pub mod hipnuc;
pub mod imu;
pub mod joint_bus;
pub mod joystick;
pub mod link;
pub mod lower_board;
/// COBS framing, shared with the firmware (the `lower_board` crate).
pub use ::lower_board::cobs;
pub mod measurement;
#[cfg(any(test, feature = "test-support"))]
pub mod script;
pub mod serial;
#[cfg(test)]
mod test_support;

/// The project's time base (`apf-clock`): drivers stamp arrivals on it and take a [`Clock`]
/// so tests can set the time.
pub use apf_clock::{Clock, MonotonicClock, monotonic_ns};
pub use error::{DeviceError, ErrorKind};
pub use link::LinkStats;
