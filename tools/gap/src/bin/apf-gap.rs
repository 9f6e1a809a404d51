//! `apf-gap`: the `apf gap` subcommands (`diagnose`, `selftest`, `excite`) as a standalone
//! binary. Exit status 1 on an error, 2 when a selftest case fails.

use clap::Parser;

/// Sim-to-real gap diagnosis.
#[derive(Debug, Parser)]
#[command(name = "apf-gap", version, about)]
struct Cli {
    #[command(subcommand)]
    cmd: gap::cli::GapCommand,
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    match gap::cli::run(Cli::parse().cmd) {
        Ok(true) => std::process::ExitCode::SUCCESS,
        Ok(false) => std::process::ExitCode::from(2),
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
