//! The logger service: records every bus topic into MCAP files that Foxglove and the Python
//! `mcap` package open without plugins, and reads them back (`apf log check`, `apf log export`).
//!
//! What it is for:
//! - [`topics`]: one MCAP channel per bus topic, JSON schema + JSON messages, log time =
//!   publish time = the header's publish stamp, the sample time inside the message;
//! - [`recorder`]: the subscriber side, draining every topic into a lock-free queue and
//!   counting losses (header sequence gaps, a full queue);
//! - [`writer`]: serialisation, zstd chunks closed and flushed at least every second (a killed
//!   logger leaves a file readable up to its last complete chunk), `/apf/logger_stats`,
//!   rotation by size or age, a summary when each file is finished;
//! - [`service`]: the process (`apf-logger`, [`main_from_args`]);
//! - [`cli`], [`check`], [`mod@export`]: `apf log check FILE` and `apf log export FILE --topics ...
//!   --out X.csv` (the CSV format of `apf gap diagnose`).
//!
//! What it must never do: serialise, compress or touch a file on the subscriber thread; drop a
//! sample without counting it; publish anything but its heartbeat.
//!
//! ```no_run
//! // Record for ten seconds into a folder, then check the file.
//! logger::main_from_args(["apf-logger", "--out", "/tmp/logs", "--duration", "10"]
//!     .map(String::from).to_vec())?;
//! logger::cli::run(logger::cli::LogCommand::Check {
//!     file: "/tmp/logs/apf-1765000000-000.mcap".into(),
//!     json: false,
//! })?;
//! # Ok::<(), anyhow::Error>(())
//! ```

pub mod check;
pub mod cli;
pub mod export;
pub mod recorder;
pub mod service;
pub mod topics;
pub mod writer;

// The face other crates use (`apf log`, tests reading the files back).
pub use cli::{LogCommand, run as run_log_command};
pub use export::export;
pub use service::main_from_args;
