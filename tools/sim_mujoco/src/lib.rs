//! Agile-PF on a floating base in MuJoCo, behind the same device ptys as the gantry
//! simulator (`apf-sim`): the robot stands on the ground, falls if nothing balances it, and is
//! pushed; the drivers under test still parse every IMU and lower-board byte.
//!
//! - [`model`]: the Agile-PF MJCF (`models/agile_pf.xml`, ours, from the paper) in MuJoCo,
//!   through `mujoco-rs`; its joints, motors, IMU sensors, free base and hoist.
//! - [`actuator`]: the gantry simulator's actuator model (delay, PD, torque limit and
//!   torque–speed falloff) turned into torques on MuJoCo's joints.
//! - [`config`]: `sim_mujoco.toml` (hoist, start pose, pushes) on top of a `sim.toml`.
//! - [`replay`]: a recording's desired trajectory played into a fixed-base model block by
//!   block, as `apf gap simulate --mjcf` scores an exported model.
//! - [`service`]: the `apf-sim-mujoco` process.
//!
//! What it must never do: block physics on a slow reader, allocate or log in its loop, or
//! bypass the real wire protocols.
//!
//! MuJoCo comes from the PyPI wheel `mujoco==3.17.0` that `tools/scripts/setup.sh` installs
//! in `.venv`; `.cargo/config.toml` points mujoco-rs at it and `build.rs` records an rpath.
//!
//! ```no_run
//! use sim_mujoco::model::MjRobot;
//!
//! let mut robot = MjRobot::agile_pf().unwrap();
//! robot.place([0.0, 0.0, 0.296], &[0.0, 0.8, 1.6, 0.0, 0.8, 1.6]);
//! robot.step(&[0.0; 6]);
//! assert!(robot.hoist_engaged());
//! ```

pub mod actuator;
pub mod config;
pub mod model;
pub mod replay;
pub mod service;

pub use model::{MjRobot, ModelLoadError, ModelNames};
pub use replay::{ReplayJoint, ReplaySetup, replay_block};
pub use service::main_from_args;

/// Joints on the robot, in the robot profile's joint order.
pub const JOINT_COUNT: usize = shm_types::JOINT_COUNT;
