//! Benchmarks of the Agile-PF runtime. Each prints p50/p99/p99.9/max, the machine it ran on
//! and how contended that machine was while each result was measured ([`contention`]); none
//! asserts a time limit (speed is measured here, correctness in the tests).
//!
//! - [`ipc_latency`]: one-way latency between two pinned processes over iceoryx2 (polled and
//!   event wake-up), a Unix domain socket and UDP loopback, for the real
//!   `shm_types::JointState` on the real `shm_types::Bus` and for a 4 KiB payload.
//! - [`connect_cost`]: what a new iceoryx2 peer costs a running 500 Hz loop (the calls that
//!   connect to it against steady calls), per memory-locking mode.
//!
//! What this crate must never do: be a dependency of a service or tool (it sits on top of the
//! layers), or allocate inside a measured loop.
//!
//! ```no_run
//! // The same entry point as `cargo run --release -p apf-benches --bin ipc_latency -- --help`.
//! let code = apf_benches::ipc_latency::main();
//! # let _ = code;
//! ```

pub mod connect_cost;
pub mod contention;
pub mod ipc_latency;
