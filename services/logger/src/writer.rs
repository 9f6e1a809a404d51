//! The writer side: serialises queued samples to JSON, writes them into MCAP chunks (zstd),
//! closes a chunk and flushes it to the OS at least every `chunk_ms` (so a SIGKILL loses at most
//! that much), writes `/apf/logger_stats` at each flush, rotates files by size or age, and
//! finishes each file with its summary (indexes, statistics) when it rotates or stops.

use crate::recorder::Counters;
use crate::topics::{
    self, BUS_TOPICS, JointNames, MESSAGE_ENCODING, SCHEMA_ENCODING, STATS_TOPIC, Sample,
    channel_metadata, channel_topic,
};
use anyhow::Context as _;
use shm_types::monotonic_ns;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Name of the metadata record each file opens with: the clocks at open, the file's index,
/// the logger's pid.
pub const METADATA_NAME: &str = "apf";
/// Its key for `CLOCK_MONOTONIC` at open, ns (the clock of every log and publish time).
pub const MONOTONIC_AT_OPEN_KEY: &str = "monotonic_ns_at_open";
/// Its key for the wall clock (`CLOCK_REALTIME`, ns since the UNIX epoch) read just after.
pub const UNIX_AT_OPEN_KEY: &str = "unix_ns_at_open";

/// Target uncompressed chunk size: a chunk closes at this size or at the flush interval.
pub const CHUNK_BYTES: u64 = 1024 * 1024;

/// Where files go.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Output {
    /// `FILE.mcap`; rotated files are `FILE-001.mcap`, `FILE-002.mcap`, ...
    File(PathBuf),
    /// A folder: `apf-<unix seconds at start>-000.mcap`, `-001`, ...
    Dir(PathBuf),
}

impl Output {
    /// `--out`: a path ending in `.mcap` is a file, anything else a folder (created if needed).
    pub fn parse(path: &Path) -> Output {
        if path.extension().is_some_and(|e| e == "mcap") {
            Output::File(path.to_path_buf())
        } else {
            Output::Dir(path.to_path_buf())
        }
    }

    /// The path of file number `index` of a run started at `unix_s`.
    pub fn path(&self, index: u32, unix_s: u64) -> PathBuf {
        match self {
            Output::File(p) if index == 0 => p.clone(),
            Output::File(p) => {
                let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned());
                p.with_file_name(format!("{}-{index:03}.mcap", stem.unwrap_or_default()))
            }
            Output::Dir(d) => d.join(format!("apf-{unix_s}-{index:03}.mcap")),
        }
    }
}

/// When to start a new file.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Rotation {
    /// After this many bytes (checked at each flush).
    pub max_bytes: Option<u64>,
    /// After this long.
    pub max_age: Option<Duration>,
}

/// Writer settings.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// Output.
    pub output: Output,
    /// Rotation.
    pub rotation: Rotation,
    /// Close and flush the open chunk at least this often.
    pub flush_interval: Duration,
    /// zstd level (0 = zstd's default, 3).
    pub zstd_level: u32,
    /// The run's joint names (its robot profile's), written into every channel's schema and
    /// metadata.
    pub joint_names: JointNames,
}

/// What the writer did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct WriterSummary {
    /// Files written, in order.
    pub files: Vec<PathBuf>,
    /// Messages written (bus topics; stats records excluded).
    pub messages: u64,
    /// Uncompressed JSON bytes written.
    pub json_bytes: u64,
    /// Bytes on disk over every file.
    pub file_bytes: u64,
    /// Failed creations, writes, flushes and finishes (see [`run`]).
    pub write_errors: u64,
}

struct McapFile {
    writer: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    channels: [u16; BUS_TOPICS.len()],
    stats_channel: u16,
    sequence: u32,
    opened_ns: u64,
}

impl McapFile {
    /// Creates file number `index` or, when that name is taken (an earlier recording, a
    /// logger restarted in the same second), the next free number: an earlier recording is
    /// never truncated, and a symlink planted at the name is never followed (`O_EXCL`).
    fn create_free(
        opts: &WriterOptions,
        index: u32,
        unix_s: u64,
    ) -> anyhow::Result<(McapFile, PathBuf, u32)> {
        let output = &opts.output;
        for i in index..index.saturating_add(10_000) {
            let path = output.path(i, unix_s);
            match McapFile::create(&path, i, opts) {
                Ok(f) => return Ok((f, path, i)),
                Err(e)
                    if e.downcast_ref::<std::io::Error>()
                        .is_some_and(|e| e.kind() == std::io::ErrorKind::AlreadyExists) =>
                {
                    tracing::info!(file = %path.display(), "exists: kept, trying the next name");
                }
                Err(e) => return Err(e.context(format!("creating log file {}", path.display()))),
            }
        }
        anyhow::bail!(
            "10000 log file names after {} are taken",
            output.path(index, unix_s).display()
        )
    }

    fn create(path: &Path, index: u32, opts: &WriterOptions) -> anyhow::Result<McapFile> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("creating the log folder {}", dir.display()))?;
        }
        // The io::Error stays the error itself (no context), so create_free can see
        // AlreadyExists.
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)?;
        // The file is ours (create_new): if its header cannot be written (a full disk), it
        // is removed rather than left as an empty file per retry.
        Self::init(file, path, index, opts).inspect_err(|_| {
            let _ = std::fs::remove_file(path);
        })
    }

    fn init(file: File, path: &Path, index: u32, opts: &WriterOptions) -> anyhow::Result<McapFile> {
        let ctx = || format!("writing MCAP header records to {}", path.display());
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(opts.zstd_level)
            // Compress on this thread: the machine has two cores and control owns one.
            .compression_threads(0)
            .chunk_size(Some(CHUNK_BYTES))
            .library(concat!("apf-logger ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(256 * 1024, file))
            .with_context(ctx)?;
        let meta = channel_metadata(&opts.joint_names);
        let mut channels = [0u16; BUS_TOPICS.len()];
        for (i, topic) in BUS_TOPICS.iter().enumerate() {
            let (name, schema) = topics::schema(i, &opts.joint_names);
            let schema_id = writer
                .add_schema(name, SCHEMA_ENCODING, schema.to_string().as_bytes())
                .with_context(ctx)?;
            channels[i] = writer
                .add_channel(schema_id, &channel_topic(topic), MESSAGE_ENCODING, &meta)
                .with_context(ctx)?;
        }
        let stats_schema = writer
            .add_schema(
                "apf.LoggerStats",
                SCHEMA_ENCODING,
                topics::stats_schema().to_string().as_bytes(),
            )
            .with_context(ctx)?;
        let stats_channel = writer
            .add_channel(
                stats_schema,
                STATS_TOPIC,
                MESSAGE_ENCODING,
                &BTreeMap::new(),
            )
            .with_context(ctx)?;
        let opened_ns = monotonic_ns();
        let unix_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        let mut md = BTreeMap::new();
        md.insert(MONOTONIC_AT_OPEN_KEY.into(), opened_ns.to_string());
        md.insert(UNIX_AT_OPEN_KEY.into(), unix_ns.to_string());
        md.insert("file_index".into(), index.to_string());
        md.insert(
            "clock".into(),
            "CLOCK_MONOTONIC ns (log and publish times)".into(),
        );
        md.insert("logger_pid".into(), std::process::id().to_string());
        writer
            .write_metadata(&mcap::records::Metadata {
                name: METADATA_NAME.into(),
                metadata: md,
            })
            .with_context(ctx)?;
        // The header records reach the OS now: even a file killed before its first chunk
        // opens in a reader.
        writer.flush().with_context(ctx)?;
        Ok(McapFile {
            writer,
            path: path.to_path_buf(),
            channels,
            stats_channel,
            sequence: 0,
            opened_ns,
        })
    }

    fn write(&mut self, channel: u16, time_ns: u64, data: &[u8]) -> anyhow::Result<()> {
        self.sequence = self.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time: time_ns,
            publish_time: time_ns,
        };
        self.writer
            .write_to_known_channel(&header, data)
            .with_context(|| format!("writing to {}", self.path.display()))
    }

    fn flush(&mut self) -> anyhow::Result<u64> {
        self.writer
            .flush()
            .with_context(|| format!("flushing {}", self.path.display()))?;
        Ok(std::fs::metadata(&self.path).map_or(0, |m| m.len()))
    }

    fn finish(mut self) -> anyhow::Result<u64> {
        self.writer
            .finish()
            .with_context(|| format!("finishing {}", self.path.display()))?;
        drop(self.writer);
        Ok(std::fs::metadata(&self.path).map_or(0, |m| m.len()))
    }
}

fn stats_json(
    counters: &Counters,
    file_index: u32,
    json_bytes: u64,
    file_bytes: u64,
    last: bool,
) -> Vec<u8> {
    let mut per_topic = serde_json::Map::new();
    for (i, t) in BUS_TOPICS.iter().enumerate() {
        let c = &counters.topics[i];
        per_topic.insert(
            t.to_string(),
            serde_json::json!({
                "received": c.received.load(Ordering::Relaxed),
                "gaps": c.gaps.load(Ordering::Relaxed),
                "queue_drops": c.queue_drops.load(Ordering::Relaxed),
                "written": c.written.load(Ordering::Relaxed),
            }),
        );
    }
    serde_json::json!({
        "time_ns": monotonic_ns(),
        "file_index": file_index,
        "topics": per_topic,
        "drops": counters.drops(),
        "json_bytes": json_bytes,
        "file_bytes": file_bytes,
        "final": last,
    })
    .to_string()
    .into_bytes()
}

/// How long the writer waits after a failure before it tries a new file.
pub const RETRY_AFTER: Duration = Duration::from_secs(1);

/// The writer's state between failures: the open file, or when to try the next one.
struct Sink<'a> {
    opts: &'a WriterOptions,
    counters: &'a Counters,
    unix_s: u64,
    file: Option<McapFile>,
    /// Number of the next file to create.
    next_index: u32,
    /// No new file before this time (after a failure).
    retry_at_ns: u64,
    /// Errors in the current failing episode (0: not failing).
    episode_errors: u64,
}

impl Sink<'_> {
    /// Opens a file if none is open and the retry time has come. Whether one is open.
    fn ensure_open(&mut self, now: u64, summary: &mut WriterSummary) -> bool {
        if self.file.is_some() {
            return true;
        }
        if now < self.retry_at_ns {
            return false;
        }
        match McapFile::create_free(self.opts, self.next_index, self.unix_s) {
            Ok((f, path, i)) => {
                if self.episode_errors > 0 {
                    tracing::info!(
                        file = %path.display(),
                        errors = self.episode_errors,
                        "recording again after the write errors"
                    );
                } else {
                    tracing::info!(file = %path.display(), "recording {} topics", BUS_TOPICS.len());
                }
                self.episode_errors = 0;
                self.counters.failing.store(false, Ordering::Relaxed);
                self.next_index = i + 1;
                summary.files.push(path);
                self.file = Some(f);
                true
            }
            Err(e) => {
                self.failed(now, &e);
                false
            }
        }
    }

    /// Counts a failure, raises the alarm, abandons the open file (it keeps every chunk
    /// flushed before the failure) and waits [`RETRY_AFTER`] before the next file.
    fn failed(&mut self, now: u64, e: &anyhow::Error) {
        self.counters.write_errors.fetch_add(1, Ordering::Relaxed);
        self.counters.failing.store(true, Ordering::Relaxed);
        if self.episode_errors == 0 {
            tracing::error!(
                "ALARM: the log cannot be written ({e:#}); samples are queued, then dropped and \
                 counted, and a new file is tried every {} s; the set keeps running",
                RETRY_AFTER.as_secs_f64()
            );
        } else {
            tracing::debug!("still failing: {e:#}");
        }
        self.episode_errors += 1;
        if let Some(f) = self.file.take() {
            // Dropping finishes what it can; on a full disk that fails too, and the file ends
            // at its last flushed chunk.
            drop(f);
        }
        self.retry_at_ns = now + RETRY_AFTER.as_nanos() as u64;
    }
}

/// Runs until `stop` is set and the queue is empty (or, with no file writable, until `stop`).
/// Never gives up on an I/O error: each is counted ([`Counters::write_errors`]) and raises the
/// alarm ([`Counters::failing`]) until a new file takes writes again. Returns the files written.
pub fn run(
    opts: &WriterOptions,
    mut queue: rtrb::Consumer<Sample>,
    counters: &Counters,
    stop: &AtomicBool,
) -> WriterSummary {
    let mut sink = Sink {
        opts,
        counters,
        unix_s: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
        file: None,
        next_index: 0,
        retry_at_ns: 0,
        episode_errors: 0,
    };
    let mut summary = WriterSummary::default();
    let mut buf = Vec::with_capacity(4096);
    let mut last_flush = monotonic_ns();
    let flush_ns = opts.flush_interval.as_nanos() as u64;
    let mut reported_drops = 0u64;
    loop {
        // Read the flag before draining: everything queued before the stop is written.
        let stopping = stop.load(Ordering::Relaxed);
        let now = monotonic_ns();
        let open = sink.ensure_open(now, &mut summary);
        let wrote = sink.write_queued(&mut queue, &mut buf, &mut summary, last_flush, flush_ns);
        let now = monotonic_ns();
        if stopping && (queue.is_empty() || !open) {
            sink.finish_last(now, &mut summary);
            break;
        }
        if now.saturating_sub(last_flush) >= flush_ns {
            last_flush = now;
            reported_drops = report_drops(counters, reported_drops);
            sink.flush_and_rotate(now, &mut summary);
        }
        if wrote == 0 {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    summary.write_errors = counters.write_errors.load(Ordering::Relaxed);
    summary
}

/// Warns when samples were lost since the last report; the drops reported so far.
fn report_drops(counters: &Counters, reported: u64) -> u64 {
    let drops = counters.drops();
    if drops > reported {
        tracing::warn!(
            drops,
            new = drops - reported,
            "samples lost (sequence gaps or a full writer queue); counted in {STATS_TOPIC}"
        );
    }
    drops.max(reported)
}

impl Sink<'_> {
    /// Writes queued samples into the open file until the queue is empty, a write fails, or
    /// (under a sustained backlog) the flush is due; the samples written. Without a file the
    /// samples wait in the queue; when it is full the recorder drops and counts them
    /// (queue_drops).
    fn write_queued(
        &mut self,
        queue: &mut rtrb::Consumer<Sample>,
        buf: &mut Vec<u8>,
        summary: &mut WriterSummary,
        last_flush: u64,
        flush_ns: u64,
    ) -> usize {
        let mut wrote = 0usize;
        while let Some(f) = self.file.as_mut()
            && let Ok(sample) = queue.pop()
        {
            buf.clear();
            if let Err(e) = sample.write_json(buf) {
                tracing::warn!("a sample could not be serialised, skipped: {e}");
                continue;
            }
            let i = sample.topic_index();
            if let Err(e) = f.write(f.channels[i], sample.header().publish_time_ns, buf) {
                self.failed(monotonic_ns(), &e);
                break;
            }
            self.counters.topics[i]
                .written
                .fetch_add(1, Ordering::Relaxed);
            summary.messages += 1;
            summary.json_bytes += buf.len() as u64;
            wrote += 1;
            // Keep the flush cadence even under a sustained backlog.
            if wrote.is_multiple_of(1024) && monotonic_ns().saturating_sub(last_flush) >= flush_ns {
                break;
            }
        }
        wrote
    }

    /// At the stop: the final stats record, then the file's summary.
    fn finish_last(&mut self, now: u64, summary: &mut WriterSummary) {
        if let Some(mut f) = self.file.take() {
            let stats = stats_json(
                self.counters,
                self.next_index - 1,
                summary.json_bytes,
                0,
                true,
            );
            match f
                .write(f.stats_channel, now, &stats)
                .and_then(|()| f.finish())
            {
                Ok(bytes) => summary.file_bytes += bytes,
                Err(e) => self.failed(now, &e),
            }
        }
    }

    /// The periodic flush: a stats record into the chunk being closed (so a killed file's
    /// last complete chunk carries the counts up to it), the flush, and a rotation when the
    /// file is too big or too old.
    fn flush_and_rotate(&mut self, now: u64, summary: &mut WriterSummary) {
        let Some(f) = self.file.as_mut() else {
            return;
        };
        let size_before = std::fs::metadata(&f.path).map_or(0, |m| m.len());
        let index = self.next_index - 1;
        let stats = stats_json(self.counters, index, summary.json_bytes, size_before, false);
        match f
            .write(f.stats_channel, now, &stats)
            .and_then(|()| f.flush())
        {
            Err(e) => self.failed(now, &e),
            Ok(size) => {
                let rotation = &self.opts.rotation;
                let too_big = rotation.max_bytes.is_some_and(|m| size >= m);
                let too_old = rotation
                    .max_age
                    .is_some_and(|a| now.saturating_sub(f.opened_ns) >= a.as_nanos() as u64);
                if too_big || too_old {
                    let f = self.file.take().expect("open");
                    match f.finish() {
                        Ok(bytes) => summary.file_bytes += bytes,
                        Err(e) => self.failed(now, &e),
                    }
                    tracing::info!("rotating");
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outputs_name_rotated_files_predictably() {
        let f = Output::parse(Path::new("/logs/run.mcap"));
        assert_eq!(f.path(0, 7), PathBuf::from("/logs/run.mcap"));
        assert_eq!(f.path(2, 7), PathBuf::from("/logs/run-002.mcap"));
        let d = Output::parse(Path::new("/logs"));
        assert_eq!(d, Output::Dir(PathBuf::from("/logs")));
        assert_eq!(d.path(1, 1700), PathBuf::from("/logs/apf-1700-001.mcap"));
    }

    #[test]
    fn an_earlier_recording_is_never_truncated_nor_a_symlink_followed() {
        let dir = tempfile::tempdir().unwrap();
        let out = Output::parse(&dir.path().join("run.mcap"));
        // An earlier recording at the name, and a symlink planted at the next one.
        std::fs::write(dir.path().join("run.mcap"), b"earlier recording").unwrap();
        let target = dir.path().join("precious");
        std::fs::write(&target, b"keep").unwrap();
        std::os::unix::fs::symlink(&target, dir.path().join("run-001.mcap")).unwrap();
        let opts = WriterOptions {
            output: out,
            rotation: Rotation::default(),
            flush_interval: Duration::from_secs(1),
            zstd_level: 0,
            joint_names: topics::joint_names(None).unwrap(),
        };
        let (file, path, index) = McapFile::create_free(&opts, 0, 7).unwrap();
        assert_eq!((path.clone(), index), (dir.path().join("run-002.mcap"), 2));
        file.finish().unwrap();
        assert_eq!(
            std::fs::read(dir.path().join("run.mcap")).unwrap(),
            b"earlier recording"
        );
        assert_eq!(std::fs::read(&target).unwrap(), b"keep");
        assert!(std::fs::metadata(&path).unwrap().len() > 0);
    }
}
