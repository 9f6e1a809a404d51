//! The logger process: a recorder thread drains the bus into a queue, the writer thread turns
//! it into MCAP files. SIGTERM / SIGINT (or `--duration`) stop it cleanly: the recorder takes
//! a last drain, the writer empties the queue and finishes the file with its summary.

use crate::recorder::{Counters, Recorder};
use crate::topics::{BUS_TOPICS, Sample};
use crate::writer::{self, Output, Rotation, WriterOptions, WriterSummary};
use anyhow::Context as _;
use clap::Parser;
use rt::thread::RtSetup;
use shm_types::{Bus, Heartbeat, PublisherId, fixed_str, heartbeat_states, monotonic_ns};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Records every bus topic into MCAP files (JSON channels, zstd chunks).
#[derive(Debug, Clone, Parser)]
#[command(name = "apf-logger", version)]
pub struct Args {
    /// `--cpu`, `--priority`, `--duration` (rt::node).
    #[command(flatten)]
    pub common: rt::node::CommonArgs,
    /// Output: FILE.mcap (rotated files FILE-001.mcap, ...) or a folder
    /// (`apf-<unix seconds>-000.mcap`, ...).
    #[arg(long)]
    pub out: PathBuf,
    /// Start a new file when the current one reaches this many MiB (checked at each flush).
    #[arg(long)]
    pub rotate_mb: Option<f64>,
    /// Start a new file after this many seconds.
    #[arg(long)]
    pub rotate_s: Option<f64>,
    /// Close and flush a chunk at least this often, ms: a killed logger loses at most this.
    #[arg(long, default_value_t = 1000)]
    pub flush_ms: u64,
    /// zstd level (0 = zstd's default, 3; 1 is cheaper, 19 smaller).
    #[arg(long, default_value_t = 0)]
    pub zstd_level: u32,
    /// How often the recorder drains the subscribers, ms (each holds 512 samples: 1 s at 500 Hz).
    #[arg(long, default_value_t = 2)]
    pub poll_ms: u64,
    /// Robot profile (TOML, `rt/robots/*.toml`) whose joint names label the recorded joint
    /// arrays (schemas and channel metadata; `apf log export` takes its CSV columns from
    /// them). Without it the joints are labelled with the Agile-PF names.
    #[arg(long)]
    pub profile: Option<PathBuf>,
    /// Instance number (heartbeat publisher id).
    #[arg(long, default_value_t = 0)]
    pub instance: u16,
}

/// Samples the queue between recorder and writer holds (about 8 s of every topic at full rate).
pub const QUEUE_CAPACITY: usize = 1 << 15;

/// What a run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    /// Files and bytes.
    pub writer: WriterSummary,
    /// Per topic: received, gaps, queue drops, written.
    pub topics: Vec<(String, [u64; 4])>,
    /// Gaps + queue drops.
    pub drops: u64,
}

/// Runs the logger with parsed arguments until `stop` is set or the duration passes.
pub fn run(args: &Args, stop: Arc<AtomicBool>) -> anyhow::Result<RunSummary> {
    let (duration, opts) = checked_options(args)?;
    let node = format!("logger-{}", args.instance);
    let bus = Bus::from_env(&node).with_context(|| format!("opening the bus as '{node}'"))?;
    let mut recorder = Recorder::new(&bus).context("subscribing to every topic")?;
    let id = PublisherId::LOGGER.instance(args.instance);
    let mut heartbeat = bus
        .heartbeat()
        .and_then(|s| s.publisher(id))
        .context("creating the heartbeat publisher")?;
    let counters = Arc::new(Counters::default());
    let (mut producer, consumer) = rtrb::RingBuffer::<Sample>::new(QUEUE_CAPACITY);
    let (writer, stop_writer) = spawn_writer(opts, consumer, counters.clone(), args.common.cpu)?;

    RtSetup {
        cpu: args.common.cpu,
        fifo_priority: args.common.priority,
        lock_memory: args.common.priority.is_some(),
        prefault_stack_bytes: 64 * 1024,
    }
    .apply();
    let started = monotonic_ns();
    let end = duration.map(|d| started.saturating_add(d.as_nanos() as u64));
    let poll = Duration::from_millis(args.poll_ms);
    let mut next_heartbeat = 0u64;
    // The writer never stops on its own (a write error is an alarm it recovers from); if it
    // died (a panic), stop recording.
    while !stop.load(Ordering::Relaxed)
        && !writer.is_finished()
        && end.is_none_or(|e| monotonic_ns() < e)
    {
        recorder.drain(&mut producer, &counters);
        let now = monotonic_ns();
        if now >= next_heartbeat {
            next_heartbeat = now + 100_000_000;
            // A failed heartbeat is not worth stopping the recording for.
            let _ = heartbeat.publish(heartbeat_of(&counters, started), now);
        }
        std::thread::sleep(poll);
    }
    // What arrived up to the stop is still written.
    recorder.drain(&mut producer, &counters);
    stop_writer.store(true, Ordering::Relaxed);
    let summary = writer
        .join()
        .map_err(|_| anyhow::anyhow!("the writer thread panicked"))?;
    Ok(RunSummary {
        writer: summary,
        topics: topic_counts(&counters),
        drops: counters.drops(),
    })
}

/// The arguments checked (every bad value an error naming its flag or file): the duration
/// and the writer's options, the joint names from `--profile` among them.
fn checked_options(args: &Args) -> anyhow::Result<(Option<Duration>, WriterOptions)> {
    let positive = |v: Option<f64>, flag: &str| -> anyhow::Result<Option<f64>> {
        match v {
            Some(x) if !(x.is_finite() && x > 0.0) => {
                anyhow::bail!("--{flag} must be > 0 (got {x})")
            }
            v => Ok(v),
        }
    };
    let duration = positive(args.common.duration, "duration")?.map(Duration::from_secs_f64);
    let rotation = Rotation {
        max_bytes: positive(args.rotate_mb, "rotate-mb")?.map(|m| (m * 1024.0 * 1024.0) as u64),
        max_age: positive(args.rotate_s, "rotate-s")?.map(Duration::from_secs_f64),
    };
    anyhow::ensure!(args.flush_ms > 0, "--flush-ms must be > 0");
    anyhow::ensure!(
        (1..=1000).contains(&args.poll_ms),
        "--poll-ms must be in 1..=1000 (got {})",
        args.poll_ms
    );
    let joint_names = crate::topics::joint_names(args.profile.as_deref()).context("--profile")?;
    let opts = WriterOptions {
        output: Output::parse(&args.out),
        rotation,
        flush_interval: Duration::from_millis(args.flush_ms),
        zstd_level: args.zstd_level,
        joint_names,
    };
    Ok((duration, opts))
}

/// Starts the writer thread (on the logger's core, without a real-time priority); its handle
/// and the flag that stops it.
fn spawn_writer(
    opts: WriterOptions,
    consumer: rtrb::Consumer<Sample>,
    counters: Arc<Counters>,
    cpu: Option<usize>,
) -> anyhow::Result<(std::thread::JoinHandle<WriterSummary>, Arc<AtomicBool>)> {
    let stop_writer = Arc::new(AtomicBool::new(false));
    let flag = stop_writer.clone();
    let handle = std::thread::Builder::new()
        .name("logger-writer".into())
        .spawn(move || {
            if cpu.is_some() {
                RtSetup {
                    cpu,
                    fifo_priority: None,
                    lock_memory: false,
                    prefault_stack_bytes: 0,
                }
                .apply();
            }
            writer::run(&opts, consumer, &counters, &flag)
        })
        .context("starting the writer thread")?;
    Ok((handle, stop_writer))
}

/// The logger's heartbeat. Its alarm: no file takes writes now (`FAILING`); the error count
/// stays after a recovery.
fn heartbeat_of(counters: &Counters, started: u64) -> Heartbeat {
    let failing = counters.failing.load(Ordering::Relaxed);
    Heartbeat {
        process: fixed_str("logger"),
        pid: std::process::id(),
        state: if failing {
            heartbeat_states::FAILING
        } else {
            heartbeat_states::RUNNING
        },
        started_ns: started,
        errors: counters.write_errors.load(Ordering::Relaxed),
        ..Default::default()
    }
}

/// Per topic: received, gaps, queue drops, written.
fn topic_counts(counters: &Counters) -> Vec<(String, [u64; 4])> {
    BUS_TOPICS
        .iter()
        .zip(&counters.topics)
        .map(|(t, c)| {
            (
                t.to_string(),
                [
                    c.received.load(Ordering::Relaxed),
                    c.gaps.load(Ordering::Relaxed),
                    c.queue_drops.load(Ordering::Relaxed),
                    c.written.load(Ordering::Relaxed),
                ],
            )
        })
        .collect()
}

/// Runs the logger from its command line (`args[0]` is the program name), as the
/// `apf-logger` binary and `apf service logger ...` do.
pub fn main_from_args(args: Vec<String>) -> anyhow::Result<()> {
    let args = Args::try_parse_from(args)?;
    let s = run(&args, rt::node::stop_flag()?)?;
    for (topic, [received, gaps, queue_drops, written]) in &s.topics {
        tracing::info!(topic, received, gaps, queue_drops, written, "topic summary");
    }
    let files: Vec<String> = s
        .writer
        .files
        .iter()
        .map(|f| f.display().to_string())
        .collect();
    tracing::info!(
        messages = s.writer.messages,
        drops = s.drops,
        write_errors = s.writer.write_errors,
        json_bytes = s.writer.json_bytes,
        file_bytes = s.writer.file_bytes,
        files = files.join(", "),
        "logger stopped; files finished with their summaries"
    );
    Ok(())
}
