//! `apf log ...`: the subcommands that read logger files. The `apf` binary embeds
//! [`LogCommand`] as its `log` subcommand and calls [`run`].

use clap::Subcommand;
use std::path::PathBuf;

/// Reading MCAP files written by the logger.
#[derive(Debug, Clone, Subcommand)]
pub enum LogCommand {
    /// Verify and summarise a file: channels, counts, time range, drops, truncated tail.
    /// Exits with an error when the file is incomplete (a killed logger) or undecodable.
    Check {
        /// The MCAP file.
        file: PathBuf,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Write selected topics to CSV (the format `apf gap diagnose` reads): `t`, then per joint
    /// `<joint>.q_des`, `<joint>.q`, `<joint>.dq`, `<joint>.tau`.
    Export {
        /// The MCAP file.
        file: PathBuf,
        /// Topics, comma separated or repeated (default: joint_command,joint_state).
        #[arg(long, num_args = 1..)]
        topics: Vec<String>,
        /// The CSV file to write.
        #[arg(long)]
        out: PathBuf,
    },
}

/// The file is readable but not complete (`apf log check` exit status 1).
#[derive(Debug, Clone, thiserror::Error)]
#[error("{file}: incomplete: {reason}")]
pub struct Incomplete {
    /// The file.
    pub file: PathBuf,
    /// Why.
    pub reason: String,
}

/// Runs one subcommand.
pub fn run(cmd: LogCommand) -> anyhow::Result<()> {
    match cmd {
        LogCommand::Check { file, json } => {
            let r = crate::check::check(&file)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                crate::check::print(&r);
            }
            if !r.complete {
                return Err(Incomplete {
                    file,
                    reason: r
                        .truncated
                        .unwrap_or_else(|| "the summary disagrees with the data".into()),
                }
                .into());
            }
            if r.undecodable > 0 {
                anyhow::bail!("{}: {} undecodable messages", file.display(), r.undecodable);
            }
            Ok(())
        }
        LogCommand::Export { file, topics, out } => {
            let s = crate::export::export(&file, &topics, &out)?;
            println!(
                "{}: {} rows, {} columns{}",
                out.display(),
                s.rows,
                s.columns.len(),
                if s.truncated {
                    " (the file ends in a truncated tail: exported up to it)"
                } else {
                    ""
                }
            );
            Ok(())
        }
    }
}
