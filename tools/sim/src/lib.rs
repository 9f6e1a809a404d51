//! Simulated Agile-PF hung on a gantry, the built-in default robot: a physical model and a
//! process that looks like the hardware *at the device level*.
//!
//! - [`joint`]: one actuator and its joint (armature, damping, Coulomb friction, torque limit
//!   and falloff, command delay, the motor's own PD); shared with the gap-diagnosis tool.
//! - [`leg`]: rigid-body terms of one leg on a fixed base.
//! - [`robot`]: both legs, six joints, integrated in substeps.
//! - [`config`]: `sim.toml`, every parameter.
//! - [`imu`], [`board`]: what the HI14M0 and the DM-MC02 lower board send (the board through
//!   the MIT CAN codec, so quantisation is real).
//! - [`faults`]: corruption, drops, latency, IMU dropout, a dead motor.
//! - [`plant`]: the [`plant::Plant`] trait (the physics behind the devices; the gantry
//!   [`plant::GantryPlant`] here, MuJoCo in `sim_mujoco`) and the device loop every
//!   simulator runs.
//! - [`pty`], [`ports`]: the pseudo-terminals and the device ports on them (fault-injecting
//!   links, `--dev-dir`, unplugging).
//! - [`service`]: the `apf-sim` process.
//!
//! What it must never do: block physics on a slow reader, allocate or log in its loop, or
//! bypass the real wire protocols (the drivers under test must parse every byte).
//!
//! ```
//! use sim::joint::ActuatorCommand;
//! use sim::robot::Robot;
//! use sim::config::SimConfig;
//!
//! let mut robot = Robot::new(SimConfig::shipped().robot()).unwrap();
//! let knee = ActuatorCommand::pd(0.5, 30.0, 1.5);
//! let hold = ActuatorCommand::pd(0.0, 100.0, 2.0);
//! for _ in 0..1000 {
//!     robot.step(0.001, &[hold, hold, knee, hold, hold, knee]);
//! }
//! assert!((robot.state()[2].q_rad - 0.5).abs() < 0.05);
//! ```

pub mod board;
pub mod config;
pub mod faults;
pub mod imu;
pub mod joint;
pub mod leg;
pub mod pad;
pub mod plant;
pub mod ports;
pub mod pty;
pub mod robot;
pub mod service;

pub use service::main_from_args;
