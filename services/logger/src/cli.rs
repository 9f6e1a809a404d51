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
    /// `<joint>.q_des`, `<joint>.q`, `<joint>.dq`, `<joint>.tau`. Or, with `--ros2 DIR`, the
    /// recording as a rosbag2 bag (MCAP, CDR messages, `metadata.yaml`) that `ros2 bag` opens.
    Export {
        /// The MCAP file.
        file: PathBuf,
        /// Topics, comma separated or repeated (default: joint_command,joint_state).
        #[arg(long, num_args = 1..)]
        topics: Vec<String>,
        /// The CSV file to write.
        #[arg(long, required_unless_present = "ros2")]
        out: Option<PathBuf>,
        /// Write a rosbag2 bag into this new folder instead: every topic with a ROS 2 type,
        /// stamps on the wall clock (written by `apf`, which has the bridge's ROS 2 types).
        #[arg(long, value_name = "DIR", conflicts_with_all = ["out", "topics"])]
        ros2: Option<PathBuf>,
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
        LogCommand::Export {
            file,
            ros2: Some(dir),
            ..
        } => anyhow::bail!(
            "{}: --ros2 {}: the rosbag2 export is `apf log export --ros2`, built with the \
             bridge (its ROS 2 message types)",
            file.display(),
            dir.display()
        ),
        LogCommand::Export {
            file, topics, out, ..
        } => {
            let out = out.ok_or_else(|| anyhow::anyhow!("apf log export: give --out FILE.csv"))?;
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
