//! The sensing process: reads the robot's sensors with the real device drivers and publishes
//! them on the shared-memory bus.
//!
//! What it is for:
//! - the HiPNUC HI14M0 IMU on a serial device (`/dev/ttyUSB0`, or the simulator's pty) read
//!   with [`devices::imu::HipnucImu`] on a pinned real-time thread as fast as the device sends
//!   (500 Hz), each valid frame published at once as a [`shm_types::ImuSample`] whose header
//!   `sample_time_ns` is the host arrival time of the frame and whose body carries the device
//!   time and the link's CRC / framing error counters ([`imu_link`]);
//! - optionally a Linux joystick (`/dev/input/js*`, or a pty speaking `js_event`) mapped by a
//!   TOML file ([`devices::joystick::JoystickMapping`]) to a [`shm_types::JoystickState`]
//!   ([`joystick_link`]);
//! - the latency stage [`stages::IMU_PUBLISH`] (frame arrival → published) as
//!   [`shm_types::LatencySnapshot`]s, and a [`shm_types::Heartbeat`] whose `state` is one of
//!   [`heartbeat_state`], both every 100 ms from the main thread ([`service`]).
//!
//! What it must never do: publish a sample from a corrupt frame or with a non-finite value
//! (they are counted and dropped), invent samples while the IMU link is down (consumers see
//! the samples stop and judge staleness themselves), or allocate, lock or log on the IMU
//! thread after start-up.
//!
//! ```no_run
//! // What the `apf-sensing` binary does (`apf service sensing ...` does the same).
//! sensing::main_from_args(vec!["--imu".into(), "/dev/ttyUSB0".into(), "--cpu".into(), "1".into()])?;
//! # Ok::<(), anyhow::Error>(())
//! ```

pub mod imu_link;
pub mod joystick_link;
pub mod service;

pub use service::{Args, main_from_args, run};

/// Stage names of the latency snapshots this process publishes.
pub mod stages {
    /// Host arrival of the IMU frame (the read that completed it returned) → sample handed to
    /// shared memory.
    pub const IMU_PUBLISH: &str = "imu_publish";
}

/// [`shm_types::Heartbeat::state`] codes of the sensing process.
pub mod heartbeat_state {
    /// IMU samples are flowing.
    pub const RUNNING: u32 = 0;
    /// The IMU is open but no valid frame has arrived yet.
    pub const WAITING_FOR_IMU: u32 = 1;
    /// The IMU link went away (unplugged, simulator stopped): reopening, nothing published.
    pub const IMU_LINK_LOST: u32 = 2;
    /// The IMU is open but sent no valid frame for longer than the stale limit.
    pub const IMU_STALE: u32 = 3;
    /// Stopping (SIGTERM or end of `--duration`).
    pub const STOPPING: u32 = 4;

    /// Name of a state code, for logs.
    pub fn name(code: u32) -> &'static str {
        match code {
            RUNNING => "running",
            WAITING_FOR_IMU => "waiting_for_imu",
            IMU_LINK_LOST => "imu_link_lost",
            IMU_STALE => "imu_stale",
            STOPPING => "stopping",
            _ => "unknown",
        }
    }
}
