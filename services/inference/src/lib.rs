//! Policy inference for Agile-PF: loads an ONNX policy described by a TOML config, builds its
//! observation from the bus, runs it on the built-in MLP engine, ONNX Runtime (`ort`) or tract,
//! and publishes [`shm_types::PolicyAction`]s at the policy rate, aligned to control's ticks.
//!
//! What it is for:
//! - [`config`]: the policy config (observation terms and scales, history, model graph,
//!   action scale / clip / torque-aware clamp), validated key by key;
//! - [`observation`]: the observation builder, allocation-free after start-up;
//! - [`backend`]: the [`backend::Backend`] trait with ONNX Runtime, tract and the built-in MLP
//!   engine behind it, and [`select`], which of them runs a policy; [`onnx_proto`], ONNX's
//!   messages the built-in engine reads a model with;
//! - [`policy`]: config + models checked against each other, one [`policy::Policy::step`]
//!   per tick, invalid outputs flagged and counted, never published as valid;
//! - [`service`]: the process (binary `apf-inference`): set-up, the 12 ms inference budget
//!   gate; [`step`], its loop as a stage of the `rt` harness (trigger, observation, models,
//!   action, stage recording); latency snapshots and heartbeats from a helper thread;
//! - [`cli`]: the command line, [`main_from_args`] (also `apf service inference ...`).
//!
//! Features: `tract` builds the tract engine (`--backend tract`; off by default, as the main
//! job runs the built-in engine checked against ONNX Runtime). Without it a request for tract is
//! refused with [`backend::TRACT_REBUILD`], the command that builds it in.
//!
//! What it must never do: publish a NaN, infinite or out-of-range action as valid; allocate,
//! lock or log in the observation builder; guess at a config key it does not know.
//!
//! ```no_run
//! use inference::backend::BackendKind;
//! use inference::observation::SensorFrame;
//! use inference::policy::Policy;
//!
//! // The robot it runs on: the torque-aware clamp takes the profile's per-joint torque limits.
//! let robot = robots::RobotProfile::load("rt/robots/agile_pf.toml".as_ref())?;
//! let config = "services/inference/policies/agile_pf.toml".as_ref();
//! let mut policy = Policy::load_for_robot(config, Some(&robot), BackendKind::Ort)?;
//! let frame = SensorFrame { quat_wxyz: [1.0, 0.0, 0.0, 0.0], ..Default::default() };
//! let action = policy.step(&frame);
//! assert!(action.is_valid());
//! println!("q targets: {:?}", action.q_target_rad);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod backend;
pub mod cli;
pub mod config;
pub mod observation;
pub mod onnx_proto;
pub mod policy;
mod protocol;
pub mod schedule;
pub mod select;
pub mod service;
mod stats;
pub mod step;

// The face other crates use (the tools, the MuJoCo walk test): the process entry, the
// config it loads, and the engines.
#[cfg(feature = "tract")]
pub use backend::TractBackend;
pub use backend::{
    Backend, BackendKind, Kernel, MlpBackend, TRACT_REBUILD, find_onnxruntime,
    onnxruntime_libraries_in,
};
pub use cli::{check_args, main_from_args};
pub use config::{LoadedConfig, PolicyConfig, expand_scale};
pub use observation::SensorFrame;
pub use policy::{ActionOutput, Policy};
pub use select::{BackendChoice, BackendRequest, ChoiceReason, MLP_TOLERANCE};
pub use service::{ContractRefused, check_contract};
