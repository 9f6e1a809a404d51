//! The services built into `apf` (`apf service NAME ARGS...`), so `apf up` can start each
//! process of the set from this one binary. Each service is also its own binary.

use anyhow::bail;

/// Names of the built-in services.
pub const NAMES: &[&str] = &["control"];

/// Runs service `name` with `args` in this process.
pub fn run(name: &str, args: Vec<String>) -> anyhow::Result<()> {
    match name {
        "control" => control::service::main_from_args(args),
        other => bail!(
            "unknown service `{other}`; built-in services: {}",
            NAMES.join(", ")
        ),
    }
}
