//! The control service: the last line between a policy and 13 kg of robot.
//!
//! - [`config`]: the TOML configuration (rate, drive mode, gains, limits, watchdogs, budgets).
//! - [`safety`]: the safety state machine (passive → stand-up → policy; damping from
//!   anywhere, latched or, for stale inputs with `auto_recover`, left through stand-up) with
//!   its watchdogs.
//! - [`service`]: the process: command line, configuration, helper threads, the driver.
//! - [`stage`]: the 500 Hz tick as a stage (inputs, safety, command, write, latency, status).
//! - [`lock`]: the tick grid's phase-locked loop to the IMU's own clock.
//! - [`wait`]: the policy tick's bounded wait for the action of its step.
//! - [`report`]: missed-tick reports and latency snapshots, published off the tick.
//! - [`operator`]: operator commands (enable, e-stop) off the tick, and the e-stop latch file.
//! - [`contract`]: which policies control follows: those whose published contract matches the
//!   robot profile.
//! - [`swap`]: the policy hot-swap request (which policy control follows) and its protocol.
//! - [`actuators`]: what the tick drives (commands out, joint state in).
//! - [`board`]: the motor bus inside the process: the lower board over USB serial.
//! - [`command`]: the command builder that guarantees nothing non-finite, out of the joint
//!   limits or beyond the torque limit reaches the bus.
//!
//! What it must never do: apply an invalid action, an action older than the action-delay
//! budget, or allocate / lock / log on the control tick after start-up.
//!
//! ```
//! use control::{command::{build, Demand}, config::ControlConfig};
//! use shm_types::{CommandMode, JointState};
//!
//! let cfg = ControlConfig::default();
//! let cmd = build(&cfg, Demand::Track([f32::NAN; 6]), &JointState::default());
//! assert_eq!(cmd.mode(), CommandMode::Damping); // a NaN never reaches a motor
//! ```

pub mod actuators;
pub mod board;
pub mod command;
pub mod config;
pub mod contract;
pub mod excite;
mod listener;
pub mod lock;
pub mod operator;
pub mod operator_socket;
pub mod report;
pub mod safety;
pub mod service;
pub mod stage;
pub mod swap;
pub mod wait;

// The face other crates use (the tools): the process entry and the config it loads.
pub use config::ControlConfig;
/// The operator socket's client side (`apf enable`, `apf estop`, `apf swap-policy`).
pub use operator_socket::{
    OPERATORS_GROUP, Reply as OperatorReply, Request as OperatorRequest, SOCKET_FILE,
    Verdict as OperatorVerdict, request as operator_request, socket_path as operator_socket_path,
};
/// The parts the action delay splits into, in order (stage names; `apf up` and `apf monitor`
/// show their means).
pub use service::stages::ACTION_DELAY_PARTS;
pub use service::{check_args, main_from_args};
