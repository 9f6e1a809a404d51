//! The peer loop as a copper-rs task graph (`copperconfig.ron`): the four stages are copper
//! tasks of one process, run in order by copper's own loop on one thread at its 500 Hz rate
//! target, every CopperList written to copper's unified log, as copper intends an application
//! to run. The loop's thread gets the control stage's settings (core 1, `SCHED_FIFO` 80): every
//! task runs on it. When the sink has the command for the sensor's last sample it raises
//! SIGINT, copper's own way to stop (its Ctrl-C handler ends the loop and stops the tasks, and
//! each task writes its result file then).

use cu29::prelude::*;
use peers_common::{StageKind, rtprio};
use peers_copper::{tasks, unified_logger};

#[copper_runtime(config = "copperconfig.ron")]
struct PeerLoop {}

fn main() -> anyhow::Result<()> {
    tasks::set_warnings(rtprio::apply(StageKind::Control.settings()));
    let logger = unified_logger("copper.copper")?;
    let app = PeerLoop::builder()
        .with_logger::<memmap::MmapSectionStorage, UnifiedLoggerWrite>(logger.clone())
        .build()
        .map_err(|e| anyhow::anyhow!("copper: cannot build the task graph: {e}"))?;
    app.run_until_shutdown()
        .map_err(|e| anyhow::anyhow!("copper: the loop failed: {}", e.error))?;
    drop(logger);
    Ok(())
}
