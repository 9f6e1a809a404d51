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
pub mod decode;
pub mod export;
pub mod recorder;
pub mod service;
pub mod topics;
pub mod writer;

// The face other crates use (`apf log`, tests reading the files back).
pub use cli::{LogCommand, run as run_log_command};
pub use decode::JsonDecodeError;
pub use export::{export, export_csv};
pub use recorder::{Counters, Recorder};
pub use service::main_from_args;
pub use topics::{
    BUS_TOPICS, JOINT_NAMES_KEY, JointNames, MESSAGE_ENCODING, SCHEMA_ENCODING, Sample,
    TOPIC_PREFIX, channel_topic, joint_names, recorded_joint_names, schema,
};
pub use writer::{METADATA_NAME, MONOTONIC_AT_OPEN_KEY, UNIX_AT_OPEN_KEY};

/// Writes `samples` into the MCAP file `path` as the logger service writes a recording (its
/// channels, schemas, chunks and summary, by the same writer), without a bus: for tools and
/// tests that make recordings offline. The samples go in the order given; the joints are
/// labelled with the Agile-PF names, as the logger without `--profile` labels them.
pub fn write_recording(
    path: &std::path::Path,
    samples: Vec<Sample>,
) -> anyhow::Result<writer::WriterSummary> {
    write_recording_with(path, samples, topics::joint_names(None)?)
}

/// [`write_recording`] with the joints labelled `joint_names` (a robot profile's).
pub fn write_recording_with(
    path: &std::path::Path,
    samples: Vec<Sample>,
    joint_names: JointNames,
) -> anyhow::Result<writer::WriterSummary> {
    let (mut producer, consumer) = rtrb::RingBuffer::new(samples.len().max(1));
    for s in samples {
        if producer.push(s).is_err() {
            anyhow::bail!("the writer queue is full");
        }
    }
    let counters = recorder::Counters::default();
    // Set before the writer starts: it drains the queue, finishes the file and returns.
    let stop = std::sync::atomic::AtomicBool::new(true);
    let opts = writer::WriterOptions {
        output: writer::Output::File(path.to_path_buf()),
        rotation: writer::Rotation::default(),
        flush_interval: std::time::Duration::from_secs(1),
        zstd_level: 0,
        joint_names,
    };
    let summary = writer::run(&opts, consumer, &counters, &stop);
    if summary.write_errors > 0 || summary.files.is_empty() {
        anyhow::bail!(
            "writing {}: {} write errors",
            path.display(),
            summary.write_errors
        );
    }
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use shm_types::{Header, JointCommand, JointState};

    #[test]
    fn a_recording_written_offline_exports_like_a_logged_one() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.mcap");
        let mut samples = Vec::new();
        for k in 0..50u64 {
            let t = 1_000_000_000 + k * 5_000_000;
            let mut c = JointCommand {
                header: Header {
                    seq: k + 1,
                    sample_time_ns: t,
                    publish_time_ns: t - 1000,
                    ..Header::default()
                },
                mode: 2,
                ..JointCommand::default()
            };
            c.joints[0].q_des_rad = 0.01 * k as f32;
            c.joints[0].kp_nm_rad = 30.0;
            let mut s = JointState {
                header: Header {
                    seq: k + 1,
                    sample_time_ns: t,
                    publish_time_ns: t,
                    ..Header::default()
                },
                ..JointState::default()
            };
            s.joints[0].q_rad = 0.009 * k as f32;
            samples.push(super::Sample::JointCommand(c));
            samples.push(super::Sample::JointState(s));
        }
        let summary = super::write_recording(&path, samples).unwrap();
        assert_eq!(summary.messages, 100);
        let (csv, e) = super::export_csv(&path, &[]).unwrap();
        assert_eq!(e.rows, 50);
        assert!(!e.truncated);
        let last: Vec<f64> = csv
            .lines()
            .last()
            .unwrap()
            .split(',')
            .map(|x| x.parse().unwrap())
            .collect();
        // t, then l_hip_abad's q_des, q, dq, tau.
        assert!((last[0] - 0.245).abs() < 1e-9);
        assert!((last[1] - 0.49).abs() < 1e-6);
        assert!((last[2] - 0.441).abs() < 1e-6);
        assert!((last[4] - 30.0 * (0.49 - 0.441)).abs() < 1e-4);
    }
}
