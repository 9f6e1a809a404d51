//! Simulated Agile-PF hung on a gantry: the per-joint actuator model (shared with the
//! sim-to-real gap tool) and the rigid-body terms of each leg.

pub mod joint;
pub mod leg;
pub mod robot;
