//! The control process: its command line and configuration, its helper threads, and its tick
//! ([`crate::stage::ControlStage`]) ticked by a periodic [`rt::stage::Driver`] on this, the
//! main, thread, pinned and SCHED_FIFO.
//!
//! Every tick: read the newest joint state, IMU sample, joystick state and policy action;
//! step the safety machine; build the command; write it to the actuators; account latency;
//! publish the control status. Latency samples go through wait-free rings to a reporter thread
//! that publishes snapshots, so the tick never allocates, locks or logs.

use crate::actuators::Actuators;
use crate::command::{self, Demand};
use crate::config::ControlConfig;
use crate::report::{MissReport, spawn_reporter};
use crate::stage::{ControlStage, Links, Plan, Ports, Recorders};
use crate::swap::Listener;
use anyhow::Context;
use clap::Parser;
use rt::clock::{Clock, MonotonicClock};
use rt::latency::LatencyAggregator;
use rt::periodic::PeriodicLoop;
use rt::stage::Driver;
use shm_types::*;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Command line of `apf-control` (and `apf service control`).
#[derive(Debug, Parser)]
#[command(
    name = "apf-control",
    about = "PD control with the safety state machine"
)]
pub struct Args {
    /// `--cpu`, `--priority`, `--duration` (rt::node).
    #[command(flatten)]
    pub common: rt::node::CommonArgs,
    /// Control config (TOML); defaults when absent.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Robot profile (TOML): control's robot keys (rate, gains, stand pose, limits, stale
    /// limits, action-delay budget) come from it, and control follows only a policy whose
    /// published contract matches it (`control::contract`).
    #[arg(long)]
    pub profile: Option<PathBuf>,
    /// The lower board's serial device (`/dev/ttyACM0`, or the simulator's `<dev-dir>/board`):
    /// where the commands go and the joint state comes from.
    #[arg(long)]
    pub board: PathBuf,
    /// How long to wait for the board device to appear, s.
    #[arg(long, default_value_t = 10.0)]
    pub board_wait_s: f64,
    /// Excitation mode: after stand-up, play this joint trajectory (`t`, `<joint>.q_des`
    /// columns, as `apf gap excite` writes) instead of a policy, under every watchdog and
    /// clamp. No inference process is needed.
    #[arg(long)]
    pub excite: Option<PathBuf>,
    /// Excitation mode: ramp from the stand pose to the trajectory's start over this long, s.
    #[arg(long, default_value_t = 2.0)]
    pub excite_ramp_s: f64,
    /// Leave passive without an operator's enable once every input is fresh (the simulator
    /// has no operator; never on a robot). Ignored by a control that was restarted
    /// (`APF_RESTARTS` > 0, set by `apf up`): it stays passive until an operator enables it.
    #[arg(long)]
    pub auto_enable: bool,
    /// Leave damping by itself once a stale input is fresh again (config `auto_recover`: the
    /// simulator restarts a crashed input and has no operator; never on a robot).
    #[arg(long)]
    pub auto_recover: bool,
    /// Fault injection, for tests: `EVERY:MICROS` makes every EVERY-th tick busy-wait MICROS
    /// µs after it has sent its command and published its status, so the next deadlines pass
    /// through the tick's own fault (they count as overruns, `control_status.overrun_ticks`).
    /// The commands themselves are unchanged.
    #[arg(long, value_parser = parse_injection)]
    pub inject_overrun: Option<OverrunInjection>,
    /// Fault injection, for tests only (hidden from `--help`): `tick:N` panics in the tick
    /// with index N; `helper:MS` panics in a helper thread MS ms after the loop started. Either
    /// way the process's panic hook damps the board and ends the process (exit 101).
    #[arg(long, hide = true, value_parser = parse_panic_injection)]
    pub inject_panic: Option<PanicInjection>,
    /// The software e-stop's latch file (the manifests put it in the run folder): control
    /// starts latched while it exists, and keeps it while an e-stop is latched, so a control
    /// restarted under an e-stop still holds it (see `control::operator`).
    #[arg(long)]
    pub estop_file: Option<PathBuf>,
}

pub use crate::stage::{OverrunInjection, stages};

fn parse_injection(s: &str) -> Result<OverrunInjection, String> {
    let (every, us) = s
        .split_once(':')
        .ok_or_else(|| format!("'{s}': expected EVERY:MICROS, e.g. 500:5000"))?;
    let every_ticks: u64 = every
        .parse()
        .map_err(|_| format!("'{every}' is not a tick count"))?;
    let busy_us: u64 = us
        .parse()
        .map_err(|_| format!("'{us}' is not a number of microseconds"))?;
    if every_ticks == 0 || busy_us == 0 || busy_us > 1_000_000 {
        return Err(format!(
            "'{s}': EVERY must be >= 1 and MICROS within 1..=1000000"
        ));
    }
    Ok(OverrunInjection {
        every_ticks,
        busy_us,
    })
}

/// `--inject-panic`: a deliberate panic, for the tests of the panic path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PanicInjection {
    /// The tick with this index panics.
    Tick(u64),
    /// A helper thread panics this many ms after the loop started.
    Helper(u64),
}

fn parse_panic_injection(s: &str) -> Result<PanicInjection, String> {
    let (place, n) = s
        .split_once(':')
        .ok_or_else(|| format!("'{s}': expected tick:N or helper:MS"))?;
    let n: u64 = n.parse().map_err(|_| format!("'{n}' is not a count"))?;
    match place {
        "tick" => Ok(PanicInjection::Tick(n)),
        "helper" => Ok(PanicInjection::Helper(n)),
        _ => Err(format!("'{place}': expected tick or helper")),
    }
}

/// The set's processes, from the run folder `apf up`, a swap or a systemd unit names in
/// `APF_RUN_DIR` (`shm_types::trust`), kept up to date by a helper thread off the tick's core
/// ([`rt::thread::become_helper`]). Without
/// a run folder control believes every publisher of the bus, and says so.
#[derive(Debug)]
pub struct TrustedPeers(Option<shm_types::PeerWatch>);

impl TrustedPeers {
    /// The table for `Subscriber::trusting` (`None`: believe everyone).
    pub fn peers(&self) -> Option<Arc<Peers>> {
        self.0.as_ref().map(shm_types::PeerWatch::peers)
    }

    /// The set's run folder, if there is one.
    pub fn run_dir(&self) -> Option<&std::path::Path> {
        self.0.as_ref().map(shm_types::PeerWatch::run_dir)
    }
}

fn trusted_peers() -> anyhow::Result<TrustedPeers> {
    let watch = shm_types::PeerWatch::from_env_with(|| {
        rt::thread::become_helper();
    })
    .context("reading the run folder's process registry")?;
    match &watch {
        Some(w) => tracing::info!(
            "trusting only the set's processes on the bus ({} listed in {})",
            w.peers().pids().len(),
            w.run_dir().display()
        ),
        None => tracing::warn!(
            "no run folder ({} unset): control believes every publisher of the bus; under \
             `apf up` or the systemd units only the set's processes are believed",
            shm_types::trust::RUN_DIR_ENV
        ),
    }
    Ok(TrustedPeers(watch))
}

/// Entry point of the process, from its command line (program name first, as `std::env::args`).
pub fn main_from_args(args: Vec<String>) -> anyhow::Result<()> {
    let args = Args::try_parse_from(args)?;
    let (mut cfg, profile) = configure(&args)?;
    if let Some(p) = &profile {
        tracing::info!("robot profile '{}' ({})", p.name, p.origin());
    }
    let restarts = std::env::var("APF_RESTARTS")
        .ok()
        .and_then(|v| v.parse::<u32>().ok())
        .unwrap_or(0);
    cfg.auto_enable = auto_enable_after(cfg.auto_enable, restarts);
    // Held until this function returns, i.e. for the process's whole life.
    let _cpu_latency = cfg.cpu_latency_us.and_then(hold_cpu_latency);
    let stop = rt::node::stop_flag()?;
    let excite = match &args.excite {
        Some(path) => {
            let traj = crate::excite::Trajectory::load(path, &cfg, cfg.stand_pose_rad)?;
            tracing::info!(
                "excitation mode: {} ({:.1} s, {} samples) after stand-up",
                path.display(),
                traj.duration_s(),
                traj.t_s.len()
            );
            Some(crate::excite::Player::new(
                traj,
                cfg.stand_pose_rad,
                args.excite_ramp_s,
            ))
        }
        None => None,
    };
    let estop_latched = args
        .estop_file
        .as_deref()
        .is_some_and(crate::operator::latch_file_set);
    if let Some(path) = args.estop_file.as_deref().filter(|_| estop_latched) {
        tracing::warn!(
            "a software e-stop is latched ({}): control holds the safe mode until `apf estop \
             --release` and a fresh enable",
            path.display()
        );
    }
    let opts = RunOptions {
        duration: args.common.duration,
        excite,
        inject: args.inject_overrun,
        inject_panic: args.inject_panic,
        estop_file: args.estop_file.clone(),
        estop_latched,
        profile,
    };
    let bus = Bus::from_env("control").context("control cannot open the bus")?;
    anyhow::ensure!(
        args.board_wait_s.is_finite() && args.board_wait_s >= 0.0,
        "--board-wait-s must be >= 0 (got {})",
        args.board_wait_s
    );
    let wait = Duration::from_secs_f64(args.board_wait_s);
    let board = |outbox: &mut rt::outbox::OutboxBuilder| {
        crate::board::BoardActuators::open(outbox, &args.board, wait)
    };
    run(cfg, &bus, board, stop, opts)
}

/// The configuration control runs with: its config file over the robot profile, then the
/// command line. Everything control refuses before it touches the bus or the board is
/// refused here: a bad file or key, and a robot that would stand up without an operator.
pub fn configure(args: &Args) -> anyhow::Result<(ControlConfig, Option<robots::RobotProfile>)> {
    args.common.duration()?;
    let profile = args
        .profile
        .as_deref()
        .map(robots::RobotProfile::load)
        .transpose()?;
    let mut cfg = ControlConfig::load_with_profile(args.config.as_deref(), profile.as_ref())?;
    for (flag, on) in [
        ("--auto-enable", args.auto_enable),
        ("--auto-recover", args.auto_recover),
    ] {
        if on {
            crate::config::check_operator_rule(profile.as_ref(), "control's command line", flag)?;
        }
    }
    if args.common.cpu.is_some() {
        cfg.cpu = args.common.cpu;
    }
    if args.common.priority.is_some() {
        cfg.priority = args.common.priority;
    }
    cfg.auto_enable |= args.auto_enable;
    cfg.auto_recover |= args.auto_recover;
    Ok((cfg, profile))
}

/// What `apf up`, `apf systemd` and `apf bundle` ask before anything starts: whether control
/// would start with these arguments (program name not included), by [`configure`].
pub fn check_args(args: &[String]) -> anyhow::Result<()> {
    let argv = std::iter::once("apf-control".to_string()).chain(args.iter().cloned());
    configure(&Args::try_parse_from(argv)?).map(|_| ())
}

/// Whether control may enable itself, given what it was asked (`--auto-enable` or the config)
/// and how often `apf up` restarted it: a restarted control never does (it may have died in a
/// fault; an operator decides whether the robot stands up again). Says which, once.
pub fn auto_enable_after(asked: bool, restarts: u32) -> bool {
    match (asked, restarts) {
        (false, _) => false,
        (true, 0) => {
            tracing::warn!(
                "auto-enable is on: control stands the robot up without an operator's enable \
                 (a simulator setting; never on a robot)"
            );
            true
        }
        (true, n) => {
            tracing::warn!(
                "restarted ({n}): auto-enable ignored; control stays passive until an operator \
                 enables it (joystick enable or `apf enable`)"
            );
            false
        }
    }
}

/// Asks for at most `max_us` of idle-exit latency (config `cpu_latency_us`); without the
/// right to (no root), warns and returns `None`: control runs on, only with slower wake-ups.
fn hold_cpu_latency(max_us: u32) -> Option<rt::thread::CpuLatencyGuard> {
    match rt::thread::hold_cpu_latency(max_us) {
        Ok(guard) => {
            tracing::info!(
                "cpu_latency_us = {max_us}: holding a PM QoS request of <= {max_us} µs \
                 (/dev/cpu_dma_latency) while control runs"
            );
            Some(guard)
        }
        Err(e) => {
            tracing::warn!(
                "cpu_latency_us = {max_us}: {e}; continuing without it (latency will be worse)"
            );
            None
        }
    }
}

/// How a [`run`] goes besides its config.
#[derive(Debug)]
pub struct RunOptions {
    /// Stop after this many seconds (`None`: at `stop`).
    pub duration: Option<f64>,
    /// The trajectory player that stands in for the policy (see [`crate::excite`]).
    pub excite: Option<crate::excite::Player>,
    /// Ticks made slow on purpose (see [`Args::inject_overrun`]).
    pub inject: Option<OverrunInjection>,
    /// A panic on purpose (see [`Args::inject_panic`]).
    pub inject_panic: Option<PanicInjection>,
    /// The e-stop latch file (see [`Args::estop_file`]).
    pub estop_file: Option<PathBuf>,
    /// Start with a software e-stop latched.
    pub estop_latched: bool,
    /// The robot profile: given one, control follows only policies whose contract matches
    /// it ([`crate::contract`]); `None`: every policy's actions count.
    pub profile: Option<robots::RobotProfile>,
}

impl RunOptions {
    /// The stage's plan, for a grid starting at `start_ns`, built at `now_ns`.
    fn plan(self, now_ns: u64, start_ns: u64) -> Plan {
        Plan {
            now_ns,
            grid_start_ns: start_ns,
            end_ns: self.duration.map(|d| now_ns + (d * 1e9) as u64),
            estop_latched: self.estop_latched,
            excite: self.excite,
            inject: self.inject,
            panic_tick: match self.inject_panic {
                Some(PanicInjection::Tick(n)) => Some(n),
                _ => None,
            },
        }
    }
}

/// Runs the loop until `stop` (then damping for a moment) or `opts.duration`.
/// `open_actuators` opens what the tick drives, given the outbox its bus topics join
/// (control's status joins them too, and one thread sends them all).
///
/// The order keeps the helper threads off control's core without a CPU number: this thread,
/// the tick's, is pinned first (`pin_tick_thread`), so every helper spawned after it
/// through [`rt::thread::spawn_helper`] (the board's reopen thread, the peer watch, the
/// listeners, the operator socket, the outbox, the reporter) runs on the other cores at
/// normal priority. SCHED_FIFO and the memory lock come last, just before the first tick.
pub fn run<A, F>(
    cfg: ControlConfig,
    bus: &Bus,
    open_actuators: F,
    stop: Arc<AtomicBool>,
    mut opts: RunOptions,
) -> anyhow::Result<()>
where
    A: Actuators,
    F: FnOnce(&mut rt::outbox::OutboxBuilder) -> anyhow::Result<A>,
{
    // Before any helper thread starts (see above).
    let pinned = pin_tick_thread(cfg.cpu);
    let mut outbox = rt::outbox::OutboxBuilder::new();
    let mut actuators = open_actuators(&mut outbox)?;
    // From here on a panic in any thread (the tick's included) first sends the board what
    // damping mode sends, through the node harness's panic hook (rt::node::exit_on_panic).
    let _damp_on_panic = damp_on_panic(&cfg, &mut actuators);
    let peers = trusted_peers()?;
    let (helpers, operator_rx) = Helpers::spawn(&cfg, bus, &peers, &mut opts)?;
    let imu = bus.imu()?.subscriber(1)?.trusting(peers.peers());
    let joystick = bus.joystick()?.subscriber(1)?.trusting(peers.peers());
    let actions = bus.policy_action()?.subscriber(8)?.trusting(peers.peers());
    let action_arrivals = Some(bus.arrival_listener(PolicyAction::TOPIC)?);
    actuators.trust(peers.peers());
    let (outputs, status, rec, misses) = Outputs::spawn(bus, outbox)?;

    // The loop thread is this one, pinned already (when the OS granted it): now SCHED_FIFO.
    let real_time = rt::node::RealTime::enter(&rt::thread::RtSetup {
        cpu: pinned.pinned_cpu,
        ..rt::thread::RtSetup::loop_thread(cfg.cpu, cfg.priority)
    });
    let outcome = real_time.outcome();
    tracing::info!(
        "control at {} Hz, {:?}, pinned {:?}, FIFO {:?}",
        cfg.rate_hz,
        cfg.drive_mode,
        outcome.pinned_cpu,
        outcome.fifo_priority
    );
    connect_inputs(&imu, &joystick, &actions);
    let ports = Ports {
        imu,
        joystick,
        actions,
        action_arrivals,
        actuators,
        status,
    };
    let (mut driver, now, start) = tick_grid(&cfg);
    let panic_helper_ms = match opts.inject_panic {
        Some(PanicInjection::Helper(ms)) => Some(ms),
        _ => None,
    };
    let links = helpers.links(operator_rx, misses);
    let mut stage = ControlStage::new(&cfg, ports, links, rec, opts.plan(now, start));
    let _panicking_helper = match panic_helper_ms {
        Some(ms) => Some(spawn_panicking_helper(ms)?),
        None => None,
    };
    let report = driver.run(&mut stage, &stop)?;
    // Teardown at normal priority (an early return leaves it the same way).
    drop(real_time);
    stage.log_end(driver.last_work(), &report);
    outputs.finish(|| stage.status_stats());
    Ok(())
}

/// The threads that carry the tick's outputs: the outbox (every topic the tick publishes)
/// and the latency reporter.
struct Outputs {
    outbox: rt::outbox::OutboxThread,
    reporter: std::thread::JoinHandle<()>,
    reporter_stop: Arc<AtomicBool>,
}

impl Outputs {
    /// Starts both (as helpers: after the tick's thread was pinned), the outbox with
    /// control's status beside the actuators' topics; returns them with the status's outbox,
    /// the latency recorders and the missed-tick ring the tick writes to.
    fn spawn(
        bus: &Bus,
        mut outbox: rt::outbox::OutboxBuilder,
    ) -> anyhow::Result<(
        Outputs,
        rt::outbox::Outbox<ControlStatus>,
        Recorders,
        rtrb::Producer<MissReport>,
    )> {
        // Every topic the tick publishes goes out through one outbox thread (rt::outbox): a
        // subscriber that arrives later (`apf monitor`, a swapped policy, an operator tool)
        // is connected there, never inside a tick. It returns once its publishers are
        // connected.
        let status = outbox.topic(PublisherId::CONTROL, 256, |bus, id| {
            bus.control_status()?.publisher(id)
        });
        let outbox = outbox.spawn_helper(bus.root(), "control-outbox")?;
        let mut agg = LatencyAggregator::new();
        let rec = Recorders::register(&mut agg);
        // Missed-tick reports leave the tick through a wait-free ring; the reporter thread
        // logs them (a log write can block, and a blocked tick would overrun the next one).
        let (misses, miss_rx) = rtrb::RingBuffer::<MissReport>::new(64);
        let reporter_stop = Arc::new(AtomicBool::new(false));
        let reporter = spawn_reporter(agg, miss_rx, reporter_stop.clone(), bus.root().to_string())?;
        let outputs = Outputs {
            outbox,
            reporter,
            reporter_stop,
        };
        Ok((outputs, status, rec, misses))
    }

    /// Stops the reporter (after its last snapshot), then the outbox, which sends what is
    /// still queued (the last status: damping at the shutdown); warns if statuses were lost
    /// (`status_stats`, read once the outbox thread ended).
    fn finish(self, status_stats: impl FnOnce() -> rt::outbox::OutboxStats) {
        self.reporter_stop.store(true, Ordering::Relaxed);
        let _ = self.reporter.join();
        drop(self.outbox);
        let sent = status_stats();
        if sent.dropped + sent.failed > 0 {
            tracing::warn!(
                "control status: {} sent, {} dropped (the outbox thread was starved), {} failed",
                sent.sent,
                sent.dropped,
                sent.failed
            );
        }
    }
}

/// Pins the calling thread, the tick's, to control's CPU (`--cpu`; scheduling stays normal)
/// before any helper thread starts: [`rt::thread::RtSetup::apply`] records the core, so every
/// helper spawned afterwards through [`rt::thread::spawn_helper`] keeps off it without being
/// told. What the OS refuses is one warning.
fn pin_tick_thread(cpu: Option<usize>) -> rt::thread::RtOutcome {
    rt::thread::RtSetup {
        cpu,
        ..rt::thread::RtSetup::default()
    }
    .apply()
}

/// Registers the damping command with the panic hook (see [`Actuators::damp_on_panic`]).
fn damp_on_panic<A: Actuators>(
    cfg: &ControlConfig,
    actuators: &mut A,
) -> Option<rt::node::PanicAction> {
    let damping = command::build(cfg, Demand::Damping, &JointState::default());
    match actuators.damp_on_panic(&damping) {
        Ok(action) => Some(action),
        Err(e) => {
            tracing::warn!("{e:#}; a panic leaves the damping to the board's command timeout");
            None
        }
    }
}

/// Connects to every peer there is now, off the clock: the first receive or publish of a
/// port maps the peers' memory, and may wait for a peer still setting up its own (a
/// clean-clone CI run had a first tick blocked 16 ms in this, 7 ticks missed). Publishers that
/// come later (a restarted or swapped policy) are connected by the tick that meets them;
/// subscribers that come later, by the outbox thread.
fn connect_inputs(
    imu: &Subscriber<ImuSample>,
    joystick: &Subscriber<JoystickState>,
    actions: &Subscriber<PolicyAction>,
) {
    let connected = [
        ("imu", imu.connect()),
        ("joystick", joystick.connect()),
        ("policy_action", actions.connect()),
    ];
    for (topic, r) in connected {
        if let Err(e) = r {
            tracing::warn!("{topic}: {e}; the first ticks will try again");
        }
    }
}

/// The tick's driver: periodic on `cfg`'s period, its work measured (so a missed deadline is
/// told an overrun or a late wake-up), waking `wake_spin_us` early to spin. Ticks are aligned
/// to multiples of the period on the monotonic clock, so inference can run on the same grid
/// and its action is consumed at the very next tick. Returns the driver, now and the grid's
/// start.
fn tick_grid(cfg: &ControlConfig) -> (Driver<MonotonicClock>, u64, u64) {
    let clock = MonotonicClock;
    let period = cfg.period_ns();
    let now = clock.now_ns();
    let start = now - now % period;
    let lp = PeriodicLoop::starting_at(clock, period, start)
        .with_spin_ns(u64::from(cfg.wake_spin_us) * 1_000);
    (Driver::periodic(lp).measuring_work(), now, start)
}

/// Control's helper threads that the tick reads from, each with its own bus node, spawned
/// after the tick's thread was pinned (see [`run`]); each stops when dropped.
struct Helpers {
    /// Judges the policies' contracts (`None`: no profile).
    contracts: Option<crate::contract::Listener>,
    /// Owns the swap request subscriber, so the swap tool's coming and going costs the tick
    /// no IPC set-up (`crate::swap`).
    swap: Listener,
    /// Checks operator commands off the tick (`crate::operator`).
    operator: crate::operator::Listener,
    /// The run folder's operator socket (`None`: no run folder).
    _socket: Option<crate::operator_socket::Server>,
}

impl Helpers {
    /// Starts them (taking the profile and the latch file from `opts`); returns them with
    /// the queue of checked operator commands.
    fn spawn(
        cfg: &ControlConfig,
        bus: &Bus,
        peers: &TrustedPeers,
        opts: &mut RunOptions,
    ) -> anyhow::Result<(Helpers, rtrb::Consumer<u32>)> {
        let contracts = match opts.profile.take() {
            Some(p) => Some(crate::contract::Listener::spawn(
                bus.root(),
                p,
                peers.peers(),
            )?),
            None => {
                tracing::warn!(
                    "no robot profile: control follows every policy without checking its contract"
                );
                None
            }
        };
        let swap = Listener::spawn(bus.root(), peers.peers())?;
        let (operator, operator_rx) = crate::operator::Listener::spawn(
            bus.root(),
            (cfg.command_max_age_ms * 1e6) as u64,
            opts.estop_file.take(),
            opts.estop_latched,
            peers.peers(),
        )?;
        // The operator's commands and swap requests come through the run folder's socket,
        // which checks who asks (crate::operator_socket); without a run folder there is none,
        // and the bus believes every publisher anyway.
        let socket = match peers.run_dir() {
            Some(dir) => Some(crate::operator_socket::Server::spawn(
                dir,
                bus.root(),
                operator.counts(),
            )?),
            None => None,
        };
        let helpers = Helpers {
            contracts,
            swap,
            operator,
            _socket: socket,
        };
        Ok((helpers, operator_rx))
    }

    /// What the tick reads from them.
    fn links(
        &self,
        operator_rx: rtrb::Consumer<u32>,
        misses: rtrb::Producer<MissReport>,
    ) -> Links<'_> {
        Links {
            swap: &self.swap,
            contracts: self.contracts.as_ref().map(crate::contract::Listener::book),
            operator: &self.operator,
            operator_rx,
            misses,
        }
    }
}

/// `--inject-panic helper:MS`: a helper thread that panics after `ms` (unless stopped first).
fn spawn_panicking_helper(ms: u64) -> anyhow::Result<Background> {
    crate::listener::spawn_helper("control-inject-panic", move |stop| {
        let until = std::time::Instant::now() + Duration::from_millis(ms);
        while !Background::stopping(stop) {
            if std::time::Instant::now() >= until {
                panic!("--inject-panic: a helper thread panics on purpose");
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    })
    .context("starting the --inject-panic helper")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_first_start_may_enable_itself() {
        assert!(!auto_enable_after(false, 0));
        assert!(auto_enable_after(true, 0));
        assert!(!auto_enable_after(true, 1));
        assert!(!auto_enable_after(false, 3));
        // The code default is off: a robot never moves without an operator.
        assert!(!ControlConfig::default().auto_enable);
        let args = Args::try_parse_from(["apf-control", "--board", "b", "--auto-enable"]).unwrap();
        assert!(args.auto_enable);
        assert!(
            !Args::try_parse_from(["apf-control", "--board", "b"])
                .unwrap()
                .auto_enable
        );
        // The board is where commands go: there is no control without one.
        assert!(Args::try_parse_from(["apf-control"]).is_err());
    }

    #[test]
    fn panic_injection_parses_its_two_places_and_refuses_others() {
        let parse = |v: &str| {
            Args::try_parse_from(["apf-control", "--board", "b", "--inject-panic", v])
                .map(|a| a.inject_panic)
        };
        assert_eq!(parse("tick:250").unwrap(), Some(PanicInjection::Tick(250)));
        assert_eq!(
            parse("helper:40").unwrap(),
            Some(PanicInjection::Helper(40))
        );
        for bad in ["tick", "tick:x", "reporter:3", ""] {
            assert!(parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_flags_that_skip_the_operator_are_refused_unless_the_profile_is_simulated() {
        let robots = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt/robots");
        let args = |profile: Option<&str>, flag: &str| {
            let mut a = vec!["--board".to_string(), "/dev/null".into(), flag.into()];
            if let Some(p) = profile {
                a.extend([
                    "--profile".to_string(),
                    robots.join(p).display().to_string(),
                ]);
            }
            a
        };
        for flag in ["--auto-enable", "--auto-recover"] {
            for profile in [Some("agile_pf.toml"), None] {
                let e = format!("{:#}", check_args(&args(profile, flag)).unwrap_err());
                assert!(e.contains(flag) && e.contains("without an operator"), "{e}");
            }
            check_args(&args(Some("agile_pf_sim.toml"), flag)).unwrap();
            let parsed = Args::try_parse_from(
                std::iter::once("apf-control".to_string())
                    .chain(args(Some("agile_pf_sim.toml"), flag)),
            )
            .unwrap();
            let (cfg, _) = configure(&parsed).unwrap();
            assert_eq!(
                (cfg.auto_enable, cfg.auto_recover),
                (flag == "--auto-enable", flag == "--auto-recover")
            );
        }
        // Without either, the robot's own files start.
        check_args(&[
            "--board".into(),
            "/dev/null".into(),
            "--config".into(),
            robots
                .join("../../services/control/control.toml")
                .display()
                .to_string(),
            "--profile".into(),
            robots.join("agile_pf.toml").display().to_string(),
        ])
        .unwrap();
    }
}
