//! The peer loop as a copper-rs task graph (`copperconfig.ron`): the four stages are copper
//! tasks of one process, run in order by copper's own loop on one thread at its 500 Hz rate
//! target, every CopperList written to copper's unified log, as copper intends an application
//! to run. The loop's thread gets the control stage's settings (core 1, `SCHED_FIFO` 80): every
//! task runs on it. When the sink has the command for the sensor's last sample it raises
//! SIGINT, copper's own way to stop (its Ctrl-C handler ends the loop and stops the tasks, and
//! each task writes its result file then).

mod tasks;

use cu29::prelude::*;
use peers_common::{StageKind, rtprio};
use std::sync::{Arc, Mutex};

#[copper_runtime(config = "copperconfig.ron")]
struct PeerLoop {}

/// Copper's unified log in `$PEERS_OUT` (the current folder without it), 16 MiB slabs that
/// grow as needed.
fn unified_logger() -> anyhow::Result<Arc<Mutex<UnifiedLoggerWrite>>> {
    let dir = std::env::var_os(peers_common::OUT_ENV)
        .map_or_else(|| std::path::PathBuf::from("."), std::path::PathBuf::from);
    let path = dir.join("copper.copper");
    let logger = UnifiedLoggerBuilder::new()
        .file_base_name(&path)
        .preallocated_size(16 * 1024 * 1024)
        .write(true)
        .create(true)
        .build()
        .map_err(|e| anyhow::anyhow!("copper log {}: {e}", path.display()))?;
    let UnifiedLogger::Write(logger) = logger else {
        anyhow::bail!("copper log {}: opened for reading", path.display());
    };
    Ok(Arc::new(Mutex::new(logger)))
}

fn main() -> anyhow::Result<()> {
    tasks::set_warnings(rtprio::apply(StageKind::Control.settings()));
    let logger = unified_logger()?;
    let app = PeerLoop::builder()
        .with_logger::<memmap::MmapSectionStorage, UnifiedLoggerWrite>(logger.clone())
        .build()
        .map_err(|e| anyhow::anyhow!("copper: cannot build the task graph: {e}"))?;
    app.run_until_shutdown()
        .map_err(|e| anyhow::anyhow!("copper: the loop failed: {}", e.error))?;
    drop(logger);
    Ok(())
}
