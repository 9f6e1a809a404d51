//! What control drives: the [`Actuators`] trait (commands out, joint state in) that the tick
//! is generic over, and its error. The lower board over USB serial
//! ([`crate::board::BoardActuators`]) is the one implementation; a direct CAN bus would be
//! another.

use shm_types::{JointCommand, JointState, Peers};
use std::sync::Arc;

/// Why a command did not reach the actuators (small and `Copy`: it is made on the hot path).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ActuatorError {
    /// The link to the board failed.
    #[error("lower-board link failed: {0:?}")]
    Link(devices::ErrorKind),
}

/// Where commands go and feedback comes from.
pub trait Actuators {
    /// Writes the command; returns when it was written (ns, monotonic).
    fn send(&mut self, cmd: &JointCommand) -> Result<u64, ActuatorError>;
    /// The newest joint state, if a new one arrived.
    fn poll(&mut self) -> Option<JointState>;
    /// Believes only samples from `peers` on the bus topics it reads (`shm_types::trust`).
    fn trust(&mut self, _peers: Option<Arc<Peers>>) {}
    /// Times the link was reopened after it dropped.
    fn link_reopens(&self) -> u64 {
        0
    }
    /// Bus samples it dropped (foreign or of another layout).
    fn rejected(&self) -> u64 {
        0
    }
    /// Registers `damping` (the command builder's damping command) to be written to the
    /// actuators by the process's panic hook (`rt::node::on_panic`), from whichever thread
    /// panics, until the returned registration is dropped. An implementation with no way to
    /// do that without a lock says so (an error, which control logs once).
    fn damp_on_panic(&mut self, _damping: &JointCommand) -> anyhow::Result<rt::node::PanicAction> {
        anyhow::bail!("these actuators cannot be damped from a panic")
    }
}
