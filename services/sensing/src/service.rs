//! The process: command line, threads, reporting.
//!
//! - the IMU thread (pinned, SCHED_FIFO when granted) runs [`imu_link::run_loop`];
//! - the joystick thread (normal scheduling) runs [`joystick_link::run_loop`] when
//!   `--joystick` is given;
//! - the main thread publishes the latency snapshots and the heartbeat every 100 ms, logs
//!   state changes and link errors once per change, and on SIGTERM / SIGINT / end of
//!   `--duration` stops the threads and publishes a last snapshot.

use crate::imu_link::{self, ImuLinkOptions, ImuStatus};
use crate::joystick_link::{self, JoystickOptions};
use crate::{heartbeat_state, stages};
use anyhow::Context as _;
use clap::Parser;
use devices::joystick::JoystickMapping;
use rt::latency::LatencyAggregator;
use shm_types::{Bus, Heartbeat, PublisherId, fixed_str, monotonic_ns};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Command line of `apf-sensing` (and `apf service sensing`).
#[derive(Debug, Clone, Parser)]
#[command(
    name = "apf-sensing",
    about = "Reads the IMU (and a joystick) with the real drivers and publishes them on the bus"
)]
pub struct Args {
    /// `--cpu`, `--priority`, `--duration` (rt::node).
    #[command(flatten)]
    pub common: rt::node::CommonArgs,
    /// IMU serial device: /dev/ttyUSB0, or the simulator's DIR/imu.
    #[arg(long)]
    pub imu: PathBuf,
    /// IMU baud rate (ignored by USB CDC and ptys).
    #[arg(long, default_value_t = devices::imu::HIPNUC_DEFAULT_BAUD)]
    pub imu_baud: u32,
    /// Seconds to wait at start for the IMU device to appear and open.
    #[arg(long, default_value_t = 10.0)]
    pub imu_wait: f64,
    /// Heartbeat reports the IMU stale after this many ms without a valid frame.
    #[arg(long, default_value_t = 50.0)]
    pub stale_ms: f64,
    /// Joystick device (/dev/input/js0, or the simulator's DIR/joystick).
    #[arg(long)]
    pub joystick: Option<PathBuf>,
    /// Joystick mapping (TOML, see devices::joystick::JoystickMapping); default: Xbox layout.
    #[arg(long, requires = "joystick")]
    pub joystick_map: Option<PathBuf>,
}

/// Entry point of the process. `args` may start with the program name (argv\[0\]) or not:
/// this command takes no positional arguments, so a first argument that is not an option is
/// taken as the program name.
pub fn main_from_args(args: Vec<String>) -> anyhow::Result<()> {
    let args = parse(args)?;
    run(args, rt::node::stop_flag()?)
}

fn parse(args: Vec<String>) -> Result<Args, clap::Error> {
    let has_argv0 = args.first().is_some_and(|a| !a.starts_with('-'));
    let program = std::iter::once("apf-sensing".to_string());
    if has_argv0 {
        Args::try_parse_from(program.chain(args.into_iter().skip(1)))
    } else {
        Args::try_parse_from(program.chain(args))
    }
}

fn seconds(name: &str, s: f64) -> anyhow::Result<Duration> {
    Duration::try_from_secs_f64(s).map_err(|_| anyhow::anyhow!("--{name} {s}: must be ≥ 0 s"))
}

/// Runs the process until `stop` is set or `--duration` passed.
pub fn run(args: Args, stop: Arc<AtomicBool>) -> anyhow::Result<()> {
    let started = monotonic_ns();
    let mapping = match &args.joystick_map {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read joystick mapping {}", p.display()))?;
            JoystickMapping::from_toml(&text)
                .with_context(|| format!("joystick mapping {}", p.display()))?
        }
        None => JoystickMapping::default(),
    };
    let mut imu_opts = ImuLinkOptions::new(&args.imu);
    imu_opts.baud = args.imu_baud;
    imu_opts.stale_after = Duration::from_secs_f64(args.stale_ms.max(0.0) / 1e3);
    let wait = seconds("imu-wait", args.imu_wait)?;
    let end_ns = match args.common.duration {
        Some(d) => Some(started + seconds("duration", d)?.as_nanos() as u64),
        None => None,
    };

    let bus = Bus::from_env("sensing").context("sensing cannot open the bus")?;
    let root = bus.root().to_string();
    let mut latency_pub = bus.latency()?.publisher(PublisherId::SENSING)?;
    let mut heartbeat_pub = bus.heartbeat()?.publisher(PublisherId::SENSING)?;

    let imu = imu_opts.open_waiting(wait, &stop)?;
    tracing::info!("IMU {} open", args.imu.display());

    let mut agg = LatencyAggregator::new();
    // 1 s of samples at 500 Hz between two 100 ms drains: room for a stalled reporter.
    let mut rec = agg.stage(stages::IMU_PUBLISH, 512);
    let status = Arc::new(ImuStatus::default());
    let threads_stop = Arc::new(AtomicBool::new(false));

    let imu_thread = {
        let (status, stop, opts, root) = (
            status.clone(),
            threads_stop.clone(),
            imu_opts.clone(),
            root.clone(),
        );
        let rt_setup = rt::thread::RtSetup::loop_thread(args.common.cpu, args.common.priority);
        std::thread::Builder::new()
            .name("imu".into())
            .spawn(move || -> anyhow::Result<()> {
                let bus =
                    Bus::new(&root, "sensing-imu").context("IMU thread cannot open the bus")?;
                let mut publisher = bus.imu()?.publisher(PublisherId::SENSING)?;
                let real_time = rt::node::RealTime::enter(&rt_setup);
                let outcome = real_time.outcome();
                tracing::info!(
                    "IMU thread pinned {:?}, FIFO {:?}",
                    outcome.pinned_cpu,
                    outcome.fifo_priority
                );
                let reopen_opts = opts.clone();
                imu_link::run_loop(
                    &opts,
                    Some(imu),
                    || reopen_opts.open().ok(),
                    &mut publisher,
                    &mut rec,
                    &status,
                    &stop,
                );
                drop(real_time);
                Ok(())
            })
            .context("cannot spawn the IMU thread")?
    };

    let joystick_thread = match &args.joystick {
        Some(path) => {
            let opts = JoystickOptions {
                path: path.clone(),
                mapping,
                read_timeout: Duration::from_millis(50),
                reopen_every: Duration::from_millis(200),
            };
            let (stop, root) = (threads_stop.clone(), root.clone());
            Some(
                std::thread::Builder::new()
                    .name("joystick".into())
                    .spawn(move || -> anyhow::Result<()> {
                        let bus = Bus::new(&root, "sensing-joystick")
                            .context("joystick thread cannot open the bus")?;
                        let mut publisher = bus.joystick()?.publisher(PublisherId::SENSING)?;
                        joystick_link::run_loop(&opts, &mut publisher, &stop);
                        Ok(())
                    })
                    .context("cannot spawn the joystick thread")?,
            )
        }
        None => None,
    };

    let mut reporter = Reporter::new(&args.imu);
    let mut report = |agg: &mut LatencyAggregator, state: u32| {
        let now = monotonic_ns();
        for s in agg.snapshots(now) {
            let _ = latency_pub.publish(s, now);
        }
        let hb = Heartbeat {
            process: fixed_str("sensing"),
            pid: std::process::id(),
            state,
            started_ns: started,
            ..Default::default()
        };
        let _ = heartbeat_pub.publish(hb, now);
    };
    loop {
        std::thread::sleep(Duration::from_millis(100));
        let done = stop.load(Ordering::Relaxed)
            || end_ns.is_some_and(|e| monotonic_ns() >= e)
            || imu_thread.is_finished()
            || joystick_thread.as_ref().is_some_and(|t| t.is_finished());
        if done {
            break;
        }
        reporter.log_changes(&status);
        report(&mut agg, status.state());
    }
    report(&mut agg, heartbeat_state::STOPPING);
    threads_stop.store(true, Ordering::Relaxed);
    let imu_result = imu_thread
        .join()
        .map_err(|_| anyhow::anyhow!("the IMU thread panicked"))?;
    let joy_result = match joystick_thread {
        Some(t) => t
            .join()
            .map_err(|_| anyhow::anyhow!("the joystick thread panicked"))?,
        None => Ok(()),
    };
    reporter.log_changes(&status);
    report(&mut agg, heartbeat_state::STOPPING);
    imu_result?;
    joy_result?;
    tracing::info!(
        "stopped: {} IMU samples published, {} CRC errors, {} framing errors",
        status.published.load(Ordering::Relaxed),
        status.crc_errors.load(Ordering::Relaxed),
        status.framing_errors.load(Ordering::Relaxed)
    );
    Ok(())
}

/// Logs what the IMU thread reports, once per change.
struct Reporter {
    device: String,
    state: u32,
    errors: [u64; 4],
}

impl Reporter {
    fn new(device: &std::path::Path) -> Self {
        Reporter {
            device: device.display().to_string(),
            state: heartbeat_state::WAITING_FOR_IMU,
            errors: [0; 4],
        }
    }

    fn log_changes(&mut self, s: &ImuStatus) {
        let state = s.state();
        if state != self.state {
            match state {
                heartbeat_state::RUNNING => {
                    tracing::info!("IMU {}: samples flowing", self.device)
                }
                heartbeat_state::IMU_LINK_LOST => tracing::warn!(
                    "IMU {}: link lost; not publishing, reopening every 100 ms",
                    self.device
                ),
                heartbeat_state::IMU_STALE => {
                    tracing::warn!("IMU {}: no valid frame; not publishing", self.device)
                }
                heartbeat_state::WAITING_FOR_IMU => {
                    tracing::info!("IMU {}: reopened, waiting for frames", self.device)
                }
                _ => {}
            }
            self.state = state;
        }
        let errors = [
            s.crc_errors.load(Ordering::Relaxed),
            s.framing_errors.load(Ordering::Relaxed),
            s.non_finite.load(Ordering::Relaxed),
            s.publish_errors.load(Ordering::Relaxed),
        ];
        if errors != self.errors {
            tracing::warn!(
                "IMU {}: {} CRC errors, {} framing errors, {} non-finite frames, {} publish \
                 failures, {} bytes skipped so far (dropped, never published)",
                self.device,
                errors[0],
                errors[1],
                errors[2],
                errors[3],
                s.discarded_bytes.load(Ordering::Relaxed)
            );
            self.errors = errors;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arguments_parse_with_or_without_the_program_name() {
        let a = parse(vec![
            "--imu".into(),
            "/dev/x".into(),
            "--cpu".into(),
            "1".into(),
        ])
        .unwrap();
        let b = parse(vec!["apf-sensing".into(), "--imu".into(), "/dev/x".into()]).unwrap();
        assert_eq!(
            (a.imu.clone(), a.common.cpu),
            (PathBuf::from("/dev/x"), Some(1))
        );
        assert_eq!(b.imu, a.imu);
        assert!(
            parse(vec![
                "--joystick-map".into(),
                "m.toml".into(),
                "--imu".into(),
                "x".into()
            ])
            .is_err()
        );
    }
}
