//! The services built into `apf` (`apf service NAME ARGS...`), so `apf up` can start each
//! process of the set from this one binary. Each service is also its own binary
//! (`apf-sim`, `apf-sensing`, `apf-inference`, `apf-control`, `apf-logger`).

use anyhow::bail;

/// Names of the built-in services.
pub const NAMES: &[&str] = &["sim", "sensing", "inference", "control", "logger"];

/// Runs service `name` with `args` (without a program name) in this process.
pub fn run(name: &str, args: Vec<String>) -> anyhow::Result<()> {
    let argv = std::iter::once(format!("apf-{name}")).chain(args).collect();
    match name {
        "sim" => sim::service::main_from_args(argv),
        "sensing" => sensing::service::main_from_args(argv),
        "inference" => inference::cli::main_from_args(argv),
        "control" => control::service::main_from_args(argv),
        "logger" => logger::main_from_args(argv),
        other => bail!(
            "unknown service `{other}`; built-in services: {}",
            NAMES.join(", ")
        ),
    }
}
