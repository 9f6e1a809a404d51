//! The process: command line, threads, reporting.
//!
//! - the IMU thread (pinned, SCHED_FIFO when granted) runs the [`ImuStage`] free-running
//!   ([`rt::node::spawn_stage`]: the `--cpu` / `--priority` flags apply to it);
//! - the joystick thread, a helper ([`rt::thread::spawn_helper`]: normal scheduling, off
//!   the IMU thread's core), runs [`joystick_link::run_loop`] when `--joystick` is given;
//! - the main thread, a helper too, is a stage every 100 ms: it publishes the latency
//!   snapshots and the heartbeat, logs state changes and link errors once per change, and
//!   on SIGTERM / SIGINT / end of `--duration` stops the threads and publishes a last
//!   snapshot.

use crate::imu_link::{ImuLinkOptions, ImuStage, ImuStatus};
use crate::joystick_link::{self, JoystickOptions};
use crate::{heartbeat_state, stages};
use anyhow::Context as _;
use clap::Parser;
use devices::joystick::JoystickMapping;
use rt::clock::{Clock, MonotonicClock};
use rt::latency::LatencyAggregator;
use rt::periodic::PeriodicLoop;
use rt::stage::{Driver, Flow, Stage, Tick};
use shm_types::{Bus, Heartbeat, LatencySnapshot, Publisher, PublisherId, fixed_str, monotonic_ns};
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

/// What the command line asks for, checked.
struct Settings {
    imu: ImuLinkOptions,
    imu_wait: Duration,
    joystick: Option<JoystickOptions>,
    end_ns: Option<u64>,
}

impl Settings {
    fn from_args(args: &Args, started_ns: u64) -> anyhow::Result<Settings> {
        let mapping = match &args.joystick_map {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("cannot read joystick mapping {}", p.display()))?;
                JoystickMapping::from_toml(&text)
                    .with_context(|| format!("joystick mapping {}", p.display()))?
            }
            None => JoystickMapping::default(),
        };
        let mut imu = ImuLinkOptions::new(&args.imu);
        imu.baud = args.imu_baud;
        imu.stale_after = Duration::from_secs_f64(args.stale_ms.max(0.0) / 1e3);
        let end_ns = match args.common.duration {
            Some(d) => Some(started_ns + seconds("duration", d)?.as_nanos() as u64),
            None => None,
        };
        Ok(Settings {
            imu,
            imu_wait: seconds("imu-wait", args.imu_wait)?,
            joystick: args.joystick.as_ref().map(|path| JoystickOptions {
                path: path.clone(),
                mapping,
                read_timeout: Duration::from_millis(50),
                reopen_every: Duration::from_millis(200),
            }),
            end_ns,
        })
    }
}

/// Runs the process until `stop` is set or `--duration` passed: the IMU stage on its
/// real-time thread, the joystick on a helper, the reports from this thread (a helper too).
pub fn run(args: Args, stop: Arc<AtomicBool>) -> anyhow::Result<()> {
    let started = monotonic_ns();
    let settings = Settings::from_args(&args, started)?;
    let bus = Bus::from_env("sensing").context("sensing cannot open the bus")?;
    let root = bus.root().to_string();
    let status = Arc::new(ImuStatus::default());
    let mut reports = Reports::new(&bus, started, &args.imu, status.clone())?;

    let imu = settings.imu.open_waiting(settings.imu_wait, &stop)?;
    tracing::info!("IMU {} open", args.imu.display());
    // 1 s of samples at 500 Hz between two 100 ms drains: room for a stalled reporter.
    let rec = reports.latency.stage(stages::IMU_PUBLISH, 512);
    let threads_stop = Arc::new(AtomicBool::new(false));
    let imu_thread = rt::node::spawn_stage(
        "imu",
        args.common.loop_thread(),
        Driver::free_running(MonotonicClock),
        threads_stop.clone(),
        {
            let (opts, root, status) = (settings.imu.clone(), root.clone(), status.clone());
            move || {
                let bus =
                    Bus::new(&root, "sensing-imu").context("IMU thread cannot open the bus")?;
                let publisher = bus.imu()?.publisher(PublisherId::SENSING)?;
                let reopen_opts = opts.clone();
                let reopen = move || reopen_opts.open().ok();
                let stage = ImuStage::new(opts, Some(imu), reopen, publisher, rec, status);
                Ok(OnBus { stage, _bus: bus })
            }
        },
    )?;
    let joystick_thread = match settings.joystick {
        Some(opts) => Some(spawn_joystick(opts, root, threads_stop.clone())?),
        None => None,
    };
    // Spawned after the IMU thread was pinned, so off its core, as this thread now is.
    rt::thread::become_helper();

    let mut main_stage = MainStage {
        reports: &mut reports,
        end_ns: settings.end_ns,
        imu: &imu_thread,
        joystick: joystick_thread.as_ref(),
    };
    let period = Duration::from_millis(100).as_nanos() as u64;
    Driver::periodic(PeriodicLoop::new(MonotonicClock, period)).run(&mut main_stage, &stop)?;

    reports.publish(heartbeat_state::STOPPING);
    threads_stop.store(true, Ordering::Relaxed);
    let imu_result = imu_thread.join();
    let joy_result = match joystick_thread {
        Some(t) => t
            .join()
            .map_err(|_| anyhow::anyhow!("the joystick thread panicked"))?,
        None => Ok(()),
    };
    reports.log.log_changes(&status);
    reports.publish(heartbeat_state::STOPPING);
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

/// A stage with the bus its ports came from, which lives as long as they do (fields drop
/// in order: the stage's ports first).
struct OnBus<S> {
    stage: S,
    _bus: Bus,
}

impl<C: Clock, S: Stage<C>> Stage<C> for OnBus<S> {
    fn start(&mut self, clock: &C) -> anyhow::Result<()> {
        self.stage.start(clock)
    }

    fn process(&mut self, tick: &Tick<'_, C>) -> Flow {
        self.stage.process(tick)
    }

    fn stop(&mut self, report: &rt::stage::StageReport) {
        self.stage.stop(report);
    }
}

/// The joystick link on a helper thread (normal scheduling, off the real-time cores).
fn spawn_joystick(
    opts: JoystickOptions,
    root: String,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<std::thread::JoinHandle<anyhow::Result<()>>> {
    rt::thread::spawn_helper("joystick", move || -> anyhow::Result<()> {
        let bus =
            Bus::new(&root, "sensing-joystick").context("joystick thread cannot open the bus")?;
        let mut publisher = bus.joystick()?.publisher(PublisherId::SENSING)?;
        joystick_link::run_loop(&opts, &mut publisher, &stop);
        Ok(())
    })
    .context("cannot spawn the joystick thread")
}

/// What the main thread publishes: the latency snapshots and the heartbeat, and the log of
/// the IMU thread's changes.
struct Reports {
    started_ns: u64,
    latency: LatencyAggregator,
    latency_pub: Publisher<LatencySnapshot>,
    heartbeat_pub: Publisher<Heartbeat>,
    log: Reporter,
    status: Arc<ImuStatus>,
}

impl Reports {
    fn new(
        bus: &Bus,
        started_ns: u64,
        device: &std::path::Path,
        status: Arc<ImuStatus>,
    ) -> anyhow::Result<Reports> {
        Ok(Reports {
            started_ns,
            latency: LatencyAggregator::new(),
            latency_pub: bus.latency()?.publisher(PublisherId::SENSING)?,
            heartbeat_pub: bus.heartbeat()?.publisher(PublisherId::SENSING)?,
            log: Reporter::new(device),
            status,
        })
    }

    /// The latency snapshots, and a heartbeat in `state`.
    fn publish(&mut self, state: u32) {
        let now = monotonic_ns();
        for s in self.latency.snapshots(now) {
            let _ = self.latency_pub.publish(s, now);
        }
        let hb = Heartbeat {
            process: fixed_str("sensing"),
            pid: std::process::id(),
            state,
            started_ns: self.started_ns,
            ..Default::default()
        };
        let _ = self.heartbeat_pub.publish(hb, now);
    }
}

/// The main thread's stage, every 100 ms: log what changed, publish the reports; it ends
/// on a stop request, at the end of `--duration`, or when a link thread ended.
struct MainStage<'a> {
    reports: &'a mut Reports,
    end_ns: Option<u64>,
    imu: &'a rt::node::StageThread,
    joystick: Option<&'a std::thread::JoinHandle<anyhow::Result<()>>>,
}

impl<C: Clock> Stage<C> for MainStage<'_> {
    fn process(&mut self, tick: &Tick<'_, C>) -> Flow {
        let done = tick.stop_requested
            || self.end_ns.is_some_and(|e| tick.woke_ns >= e)
            || self.imu.is_finished()
            || self.joystick.is_some_and(|t| t.is_finished());
        if done {
            return Flow::Stop;
        }
        let status = self.reports.status.clone();
        self.reports.log.log_changes(&status);
        self.reports.publish(status.state());
        Flow::Continue
    }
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
