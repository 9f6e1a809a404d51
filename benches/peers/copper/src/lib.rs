//! The peer loop's stages as copper-rs tasks ([`tasks`]) and copper's unified log, shared by the
//! one-process graph (`peers-copper`) and the graph split into processes over copper's
//! iceoryx2 bridge (`peers-copper-mp`).

pub mod tasks;

use cu29::prelude::*;
use std::sync::{Arc, Mutex};

/// Copper's unified log `<name>` in `$PEERS_OUT` (the current folder without it), 16 MiB slabs
/// that grow as needed.
pub fn unified_logger(name: &str) -> anyhow::Result<Arc<Mutex<UnifiedLoggerWrite>>> {
    let dir = std::env::var_os(peers_common::OUT_ENV)
        .map_or_else(|| std::path::PathBuf::from("."), std::path::PathBuf::from);
    let path = dir.join(name);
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
