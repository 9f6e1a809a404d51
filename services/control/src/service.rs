//! The control process: a periodic loop on a pinned real-time thread.
//!
//! Every tick: read the newest joint state, IMU sample, joystick state and policy action;
//! step the safety machine; build the command; write it to the actuators; account latency;
//! publish the control status. Latency samples go through wait-free rings to a reporter thread
//! that publishes snapshots, so the tick never allocates, locks or logs.

use crate::actuators::Actuators;
use crate::command::{self, Demand};
use crate::config::ControlConfig;
use crate::report::{MissReport, Phase, TickPhases, clock_now, spawn_reporter};
use crate::safety::{Decision, Inputs, SafetyMachine};
use crate::swap::{ActionFilter, Listener};
use anyhow::Context;
use clap::Parser;
use rt::clock::{Clock, MonotonicClock};
use rt::latency::LatencyAggregator;
use rt::periodic::PeriodicLoop;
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

/// `--inject-overrun EVERY:MICROS`: a deliberately slow tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OverrunInjection {
    /// Every this many ticks (>= 1).
    pub every_ticks: u64,
    /// Busy-wait this long, µs (1..=1 000 000).
    pub busy_us: u64,
}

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
/// `APF_RUN_DIR` (`shm_types::trust`), kept up to date by a thread off `control_cpu`. Without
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

fn trusted_peers(control_cpu: Option<usize>) -> anyhow::Result<TrustedPeers> {
    let watch = shm_types::PeerWatch::from_env_with(move || {
        rt::thread::keep_off_cpu(control_cpu);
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
    let mut outbox = rt::outbox::OutboxBuilder::new();
    let actuators = crate::board::BoardActuators::open(&mut outbox, &args.board, wait)?;
    run(cfg, &bus, actuators, outbox, stop, opts)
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

/// Stage names this process publishes.
pub mod stages {
    /// Wake-up lateness of the control tick.
    pub const CONTROL_JITTER: &str = "control_jitter";
    /// Command written − sample time of the observation behind the action (first use).
    pub const ACTION_DELAY: &str = "action_delay";
    /// Action published → control tick that consumed it.
    pub const ACTION_TO_TICK: &str = "action_to_tick";
    /// Action delay, part 1: the newest sensor sample → the policy step began.
    pub const DELAY_SENSOR_AGE: &str = "delay_sensor_age";
    /// Part 2: building the observation.
    pub const DELAY_OBSERVATION: &str = "delay_observation";
    /// Part 3: the models.
    pub const DELAY_INFERENCE: &str = "delay_inference";
    /// Part 4: inference end → the action published.
    pub const DELAY_PUBLISH: &str = "delay_publish";
    /// Part 6 (part 5 is [`ACTION_TO_TICK`]): the consuming tick's wake-up → its command
    /// written.
    pub const TICK_TO_WRITE: &str = "tick_to_write";
    /// The parts of [`ACTION_DELAY`] in order: for every applied action they add up to it
    /// exactly (each from the action's own stamps and the tick's).
    pub const ACTION_DELAY_PARTS: [&str; 6] = [
        DELAY_SENSOR_AGE,
        DELAY_OBSERVATION,
        DELAY_INFERENCE,
        DELAY_PUBLISH,
        ACTION_TO_TICK,
        TICK_TO_WRITE,
    ];
    /// Work of one tick (wake-up → command written).
    pub const CONTROL_COMPUTE: &str = "control_compute";
    /// The tick lock's phase error, absolute, per IMU sample while locked (`crate::lock`).
    pub const TICK_LOCK_ERROR: &str = "tick_lock_error";
    /// Age of the joint state at the tick.
    pub const JOINT_STATE_AGE: &str = "joint_state_age";
    /// A policy tick's wait for its due action, wake-up → the action read or the bound
    /// (`crate::wait`; only ticks that waited).
    pub const ACTION_WAIT: &str = "action_wait";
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

/// Runs the loop until `stop` (then damping for a moment) or `opts.duration`. `outbox` holds
/// the actuators' bus topics; control's status joins them, and one thread sends them all.
pub fn run<A: Actuators>(
    cfg: ControlConfig,
    bus: &Bus,
    mut actuators: A,
    mut outbox: rt::outbox::OutboxBuilder,
    stop: Arc<AtomicBool>,
    opts: RunOptions,
) -> anyhow::Result<()> {
    let RunOptions {
        duration,
        mut excite,
        inject,
        inject_panic,
        estop_file,
        estop_latched,
        profile,
    } = opts;
    // From here on a panic in any thread (the tick's included) first sends the board what
    // damping mode sends, through the node harness's panic hook (rt::node::exit_on_panic).
    let damping = command::build(&cfg, Demand::Damping, &JointState::default());
    let _damp_on_panic = match actuators.damp_on_panic(&damping) {
        Ok(action) => Some(action),
        Err(e) => {
            tracing::warn!("{e:#}; a panic leaves the damping to the board's command timeout");
            None
        }
    };
    let peers = trusted_peers(cfg.cpu)?;
    let contracts = match profile {
        Some(p) => Some(crate::contract::Listener::spawn(
            bus.root(),
            cfg.cpu,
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
    let imu = bus.imu()?.subscriber(1)?.trusting(peers.peers());
    let joystick = bus.joystick()?.subscriber(1)?.trusting(peers.peers());
    let actions = bus.policy_action()?.subscriber(8)?.trusting(peers.peers());
    actuators.trust(peers.peers());
    // Its own thread owns the swap request subscriber, so the swap tool's coming and going
    // costs the tick no IPC set-up (crate::swap).
    let swap_listener = Listener::spawn(bus.root(), cfg.cpu, peers.peers())?;
    let stale_action_ns = (cfg.stale_action_ms * 1e6) as u64;
    // Operator commands, checked off the tick (crate::operator).
    let (operator, mut operator_rx) = crate::operator::Listener::spawn(
        bus.root(),
        cfg.cpu,
        (cfg.command_max_age_ms * 1e6) as u64,
        estop_file,
        estop_latched,
        peers.peers(),
    )?;
    // The operator's commands and swap requests come through the run folder's socket, which
    // checks who asks (crate::operator_socket); without a run folder there is none, and the
    // bus believes every publisher anyway.
    let _operator_socket = match peers.run_dir() {
        Some(dir) => Some(crate::operator_socket::Server::spawn(
            dir,
            bus.root(),
            cfg.cpu,
            operator.counts(),
        )?),
        None => None,
    };
    let mut filter = ActionFilter::default();
    // Every topic the tick publishes goes out through one outbox thread (rt::outbox): a
    // subscriber that arrives later (`apf monitor`, a swapped policy, an operator tool) is
    // connected there, never inside a tick. Spawned here, before the real-time set-up, so it
    // keeps normal scheduling; it returns once its publishers are connected.
    let mut status_pub = outbox.topic(PublisherId::CONTROL, 256, |bus, id| {
        bus.control_status()?.publisher(id)
    });
    let outbox_thread = outbox.spawn(bus.root(), "control-outbox", cfg.cpu)?;

    let mut agg = LatencyAggregator::new();
    let mut rec_jitter = agg.stage(stages::CONTROL_JITTER, 4096);
    let mut rec_delay = agg.stage(stages::ACTION_DELAY, 1024);
    let mut rec_a2t = agg.stage(stages::ACTION_TO_TICK, 1024);
    let mut rec_parts = [
        stages::DELAY_SENSOR_AGE,
        stages::DELAY_OBSERVATION,
        stages::DELAY_INFERENCE,
        stages::DELAY_PUBLISH,
        stages::TICK_TO_WRITE,
    ]
    .map(|name| agg.stage(name, 1024));
    let mut rec_compute = agg.stage(stages::CONTROL_COMPUTE, 4096);
    let mut rec_js_age = agg.stage(stages::JOINT_STATE_AGE, 4096);
    let mut rec_lock = agg.stage(stages::TICK_LOCK_ERROR, 4096);
    let mut rec_wait = agg.stage(stages::ACTION_WAIT, 1024);
    let reporter_stop = Arc::new(AtomicBool::new(false));
    // Missed-tick reports leave the tick through a wait-free ring; the reporter thread logs
    // them (a log write can block, and a blocked tick would overrun the next one).
    let (mut miss_tx, miss_rx) = rtrb::RingBuffer::<MissReport>::new(64);
    let reporter = spawn_reporter(
        agg,
        miss_rx,
        reporter_stop.clone(),
        bus.root().to_string(),
        cfg.cpu,
    )?;

    // The loop thread is this one: real-time setup after the reporter thread was spawned, so
    // the reporter keeps normal scheduling.
    let real_time =
        rt::node::RealTime::enter(&rt::thread::RtSetup::loop_thread(cfg.cpu, cfg.priority));
    let outcome = real_time.outcome();
    tracing::info!(
        "control at {} Hz, {:?}, pinned {:?}, FIFO {:?}",
        cfg.rate_hz,
        cfg.drive_mode,
        outcome.pinned_cpu,
        outcome.fifo_priority
    );

    // Connect to every peer there is now, off the clock: the first receive or publish of a
    // port maps the peers' memory, and may wait for a peer still setting up its own (a
    // clean-clone CI run had a first tick blocked 16 ms in this, 7 ticks missed). Publishers
    // that come later (a restarted or swapped policy) are connected by the tick that meets
    // them; subscribers that come later, by the outbox thread.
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

    let clock = MonotonicClock;
    let period = cfg.period_ns();
    // Align ticks to multiples of the period on the monotonic clock, so inference can run on
    // the same grid and its action is consumed at the very next tick.
    let now = clock.now_ns();
    let start = now - now % period;
    let mut lp = PeriodicLoop::starting_at(clock, period, start)
        .with_spin_ns(u64::from(cfg.wake_spin_us) * 1_000);
    let mut machine = SafetyMachine::new(cfg.clone(), now).with_estop_latched(estop_latched);
    let end_ns = duration.map(|d| now + (d * 1e9) as u64);

    // The first status says where the machine starts (passive), before any input arrives.
    let status = ControlStatus {
        state: machine.state() as u32,
        reason: machine.reason() as u32,
        state_since_ns: machine.since_ns(),
        ..Default::default()
    };
    status_pub.publish(status, now);
    let mut tick_state = TickState {
        cfg: &cfg,
        imu: &imu,
        joystick: &joystick,
        actions: &actions,
        actuators: &mut actuators,
        swap_listener: &swap_listener,
        contracts: contracts.as_ref().map(crate::contract::Listener::book),
        operator: &operator,
        operator_rx: &mut operator_rx,
        status_pub: &mut status_pub,
        filter: &mut filter,
        excite: excite.as_mut(),
        machine: &mut machine,
        rec: Recorders {
            delay: &mut rec_delay,
            a2t: &mut rec_a2t,
            parts: &mut rec_parts,
            compute: &mut rec_compute,
            js_age: &mut rec_js_age,
            lock: &mut rec_lock,
            wait: &mut rec_wait,
        },
        lock: crate::lock::TickLock::new(cfg.lock(), period),
        wait: crate::wait::ActionWait::new(cfg.action_wait_ns(), period),
        stale_action_ns,
        swap_seen: 0,
        refused_swaps: 0,
        joint_state: None,
        imu_sample: None,
        joy: JoystickState::default(),
        joystick_seen_ns: None,
        send_failures_in_row: 0,
        action: None,
        last_policy: 0,
        swaps: 0,
        excite_seq: 0,
        status,
    };
    let mut shutdown_since: Option<u64> = None;

    let mut last_work = rt::periodic::WorkCost::default();
    // Where the previous tick's time went, for the missed-tick warning (see `TickPhases`).
    let mut last_phases = TickPhases::default();
    let mut phases = TickPhases::default();
    let mut meter = rt::thread::WorkMeter::default();
    // For the end-of-run line: ticks that blocked, and the costliest tick with its phases.
    let mut blocked_ticks = 0u64;
    let mut worst: Option<(u64, rt::periodic::WorkCost, TickPhases)> = None;
    let panic_tick = match inject_panic {
        Some(PanicInjection::Tick(n)) => Some(n),
        _ => None,
    };
    let _panicking_helper = match inject_panic {
        Some(PanicInjection::Helper(ms)) => Some(spawn_panicking_helper(ms)?),
        _ => None,
    };
    loop {
        let tick = lp.wait_next();
        if panic_tick == Some(tick.index) {
            panic!("--inject-panic: tick {} panics on purpose", tick.index);
        }
        rec_jitter.record(tick.lateness_ns);
        let now = tick.woke_ns;
        meter.begin(now);
        if let Some(cause) = tick.cause {
            // Logged by the reporter thread; a full ring drops the report, not the tick.
            let _ = miss_tx.push(MissReport {
                missed: tick.missed,
                index: tick.index,
                since_start_ns: now.saturating_sub(start),
                cause,
                last_work,
                last_phases,
                lateness_ns: tick.lateness_ns,
            });
        }
        phases.start(now);
        let stopping = stop.load(Ordering::Relaxed) || end_ns.is_some_and(|e| now >= e);
        if stopping && shutdown_since.is_none() {
            shutdown_since = Some(now);
        }
        // The four stages of a tick: inputs, safety, command, output.
        let inputs = tick_state.gather_inputs(now, stopping, &mut phases);
        lp.shift_ns(tick_state.follow_imu(tick.deadline_ns));
        let decision = tick_state.machine.step(&inputs);
        let cmd = tick_state.build_command(now, tick.index, &decision);
        phases.mark(Phase::Decide);
        tick_state.emit(now, &cmd, &decision, &lp, &mut phases);
        if let Some(inj) = inject
            && tick.index.is_multiple_of(inj.every_ticks)
        {
            let until = clock_now() + inj.busy_us * 1_000;
            while clock_now() < until {
                core::hint::spin_loop();
            }
        }
        last_work = meter.end(clock_now());
        lp.report_work(last_work);
        last_phases = phases;
        blocked_ticks += u64::from(last_work.blocked);
        if worst.is_none_or(|(_, w, _)| last_work.own_ns() > w.own_ns()) {
            worst = Some((tick.index, last_work, phases));
        }

        // After a stop request, keep damping for 100 ms so the motors are safe, then leave.
        if shutdown_since.is_some_and(|t| now.saturating_sub(t) > 100_000_000) {
            break;
        }
    }
    // Teardown at normal priority (an early return leaves it the same way).
    drop(real_time);
    if let Some((index, w, p)) = worst {
        tracing::info!(
            "{} ticks, {} of them blocked in a system call; the costliest was tick {index}: \
             {} µs wall, {} µs CPU{} ({p})",
            lp.ticks(),
            blocked_ticks,
            w.wall_ns / 1_000,
            w.cpu_ns / 1_000,
            if w.blocked { ", blocked" } else { "" },
        );
    }
    let lock = &tick_state.lock;
    tracing::info!(
        "tick lock {}: {}, phase error {} µs, lead {} µs, {} losses of the IMU",
        if cfg.lock_to_imu { "on" } else { "off" },
        lock_states::name(lock.state().code()),
        lock.phase_error_ns() / 1_000,
        lock.lead_ns() / 1_000,
        lock.losses()
    );
    let waits = tick_state.wait.counts();
    tracing::info!(
        "action wait {} µs at most: {} policy ticks waited for their action, {} found it, {} \
         went on without",
        cfg.action_wait_ns() / 1_000,
        waits.waits,
        waits.found,
        waits.timeouts
    );
    reporter_stop.store(true, Ordering::Relaxed);
    let _ = reporter.join();
    // Sends what is still queued (the last status: damping at the shutdown), then joins.
    drop(outbox_thread);
    let sent = status_pub.stats();
    if sent.dropped + sent.failed > 0 {
        tracing::warn!(
            "control status: {} sent, {} dropped (the outbox thread was starved), {} failed",
            sent.sent,
            sent.dropped,
            sent.failed
        );
    }
    Ok(())
}

/// `--inject-panic helper:MS`: a helper thread that panics after `ms` (unless stopped first).
fn spawn_panicking_helper(ms: u64) -> anyhow::Result<Background> {
    Background::spawn("control-inject-panic", move |stop| {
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

/// The latency stages the tick records (besides the jitter, recorded at the wake-up).
struct Recorders<'a> {
    delay: &'a mut rt::latency::StageRecorder,
    a2t: &'a mut rt::latency::StageRecorder,
    /// The action delay's own parts besides `a2t`: sensor age, observation, inference,
    /// publish, tick → write.
    parts: &'a mut [rt::latency::StageRecorder; 5],
    compute: &'a mut rt::latency::StageRecorder,
    js_age: &'a mut rt::latency::StageRecorder,
    lock: &'a mut rt::latency::StageRecorder,
    /// How long a policy tick waited for its due action (`crate::wait`).
    wait: &'a mut rt::latency::StageRecorder,
}

/// What one tick reads and writes, and what it carries to the next: the ports, the safety
/// machine, the newest inputs and the status. [`run`] calls the stages in order on every tick:
/// [`TickState::gather_inputs`] → [`SafetyMachine::step`] → [`TickState::build_command`] →
/// [`TickState::emit`]. None of them logs, allocates or takes a lock.
struct TickState<'a, A: Actuators> {
    cfg: &'a ControlConfig,
    imu: &'a Subscriber<ImuSample>,
    joystick: &'a Subscriber<JoystickState>,
    actions: &'a Subscriber<PolicyAction>,
    actuators: &'a mut A,
    swap_listener: &'a Listener,
    /// The contract verdicts (`None`: no profile, every policy counts).
    contracts: Option<&'a crate::contract::ContractBook>,
    operator: &'a crate::operator::Listener,
    operator_rx: &'a mut rtrb::Consumer<u32>,
    status_pub: &'a mut rt::outbox::Outbox<ControlStatus>,
    filter: &'a mut ActionFilter,
    excite: Option<&'a mut crate::excite::Player>,
    machine: &'a mut SafetyMachine,
    rec: Recorders<'a>,
    /// The tick grid's lock to the IMU.
    lock: crate::lock::TickLock,
    /// When a policy tick waits for its action.
    wait: crate::wait::ActionWait,
    stale_action_ns: u64,
    swap_seen: u32,
    /// Swap requests naming a policy control is not receiving (counted with the refused
    /// operator commands); a swap follows only a policy whose actions are arriving.
    refused_swaps: u64,
    joint_state: Option<JointState>,
    imu_sample: Option<ImuSample>,
    joy: JoystickState,
    joystick_seen_ns: Option<u64>,
    send_failures_in_row: u32,
    action: Option<PolicyAction>,
    last_policy: u32,
    swaps: u64,
    excite_seq: u64,
    status: ControlStatus,
}

impl<A: Actuators> TickState<'_, A> {
    /// Whether control may follow `policy_id`: its contract matches the robot profile, or
    /// there is no profile.
    fn contract_ok(&self, policy_id: u32) -> bool {
        self.contracts
            .is_none_or(|b| b.verdict(policy_id) == crate::contract::Verdict::Matches)
    }

    /// Stage 1: the newest of every input (feedback, IMU, joystick, operator commands, a swap
    /// request, policy actions or the excitation player), as the safety machine's inputs.
    fn gather_inputs(&mut self, now: u64, stopping: bool, phases: &mut TickPhases) -> Inputs {
        if let Some(js) = self.actuators.poll() {
            self.joint_state = Some(js);
        }
        phases.mark(Phase::Feedback);
        if let Ok(Some(s)) = self.imu.latest() {
            self.imu_sample = Some(s);
        }
        if let Ok(Some(j)) = self.joystick.latest() {
            self.joy = j;
            if j.connected != 0 {
                self.joystick_seen_ns = Some(j.header.publish_time_ns);
            }
        }
        phases.mark(Phase::Sensors);
        // Swap requests first: the switch happens at this tick boundary (crate::swap).
        if let Some(policy_id) = self.swap_listener.mailbox().take(&mut self.swap_seen) {
            if policy_id != 0 && !self.contract_ok(policy_id) {
                // Never switch to a policy whose contract was not checked or was refused.
                self.refused_swaps += 1;
            } else {
                match self.filter.request(policy_id, now, self.stale_action_ns) {
                    crate::swap::Requested::Switched(Some(a)) => self.action = Some(a),
                    crate::swap::Requested::Switched(None) => {}
                    crate::swap::Requested::Refused => self.refused_swaps += 1,
                }
            }
        }
        if !self.take_actions() {
            self.await_due_action(now);
        }
        // Operator commands after the actions: an e-stop sent while the tick waited for one
        // is taken by this tick.
        let (mut enable_command, mut estop_command, mut estop_release) = (false, false, false);
        while let Ok(code) = self.operator_rx.pop() {
            match code {
                operator_commands::ENABLE => enable_command = true,
                operator_commands::ESTOP => estop_command = true,
                operator_commands::ESTOP_RELEASE => estop_release = true,
                _ => continue,
            }
            self.status.operator_commands += 1;
        }
        self.excite_action(now);
        phases.mark(Phase::Actions);
        Inputs {
            now_ns: now,
            read_ns: clock_now(),
            joint_state: self.joint_state,
            imu_sample_ns: self.imu_sample.map(|s| s.header.sample_time_ns),
            gravity_body: self
                .imu_sample
                .map_or([f32::NAN; 3], |s| s.projected_gravity()),
            action: self.action,
            buttons: if self.joy.connected != 0 {
                self.joy.buttons
            } else {
                0
            },
            estop_command,
            estop_release,
            enable_command,
            joystick_seen_ns: self.joystick_seen_ns,
            send_failures_in_row: self.send_failures_in_row,
            shutdown: stopping,
        }
    }

    /// Reads every policy action that arrived; returns whether a new one was taken.
    fn take_actions(&mut self) -> bool {
        let mut taken = false;
        while let Ok(Some(a)) = self.actions.recv() {
            if self.excite.is_none()
                && let Some(a) = self.filter.offer(a)
            {
                if self.contract_ok(a.policy_id) {
                    // Its sample → publish cost places the locked tick.
                    let (sampled, published) = (a.header.sample_time_ns, a.header.publish_time_ns);
                    if sampled > 0 && published >= sampled {
                        self.lock.action_cost(published - sampled);
                    }
                    self.wait.took(a.policy_id, a.header.seq, sampled);
                    self.action = Some(a);
                    taken = true;
                } else {
                    self.status.unchecked_actions += 1;
                }
            }
        }
        taken
    }

    /// A policy tick whose action is due and not yet there waits for it, sleeping between
    /// reads, a bounded time (`crate::wait`).
    fn await_due_action(&mut self, now: u64) {
        if self.excite.is_some() || self.machine.state() != SafetyState::Policy {
            return;
        }
        let Some(until) = self.wait.due(now) else {
            return;
        };
        let clock = MonotonicClock;
        let mut t = clock.now_ns();
        let found = loop {
            if self.take_actions() {
                break true;
            }
            if t >= until {
                break false;
            }
            clock.sleep_until((t + crate::wait::POLL_NS).min(until));
            t = clock.now_ns();
        };
        self.wait.ended(found);
        self.rec.wait.record(clock.now_ns().saturating_sub(now));
    }

    /// The lock's step for the IMU sample this tick read (see `crate::lock`): how far to move
    /// the next deadlines.
    fn follow_imu(&mut self, deadline_ns: u64) -> i64 {
        let sample = self
            .imu_sample
            .map(|s| (s.header.seq, s.header.sample_time_ns));
        let shift = self.lock.on_tick(deadline_ns, sample);
        if self.lock.tracked() {
            self.rec
                .lock
                .record(self.lock.phase_error_ns().unsigned_abs());
        }
        shift
    }

    /// The excitation player's action in place of a policy's (see `crate::excite`).
    fn excite_action(&mut self, now: u64) {
        let Some(player) = self.excite.as_mut() else {
            return;
        };
        // A fresh, valid action each tick once stand-up is done; the machine and the
        // command builder judge and clamp it like any policy's. In damping too, with the
        // stand pose (never applied there): the player is always ready, and an automatic
        // recovery from a starved input waits for a fresh action, as it would for a
        // policy's. The recovery stands up again and the player starts over, ramp first.
        let machine = &self.machine;
        let damping = machine.state() == SafetyState::Damping;
        if damping {
            player.restart();
        }
        let standing = damping
            || machine.state() == SafetyState::Policy
            || (machine.state() == SafetyState::StandUp
                && now.saturating_sub(machine.since_ns()) as f64 / 1e9 >= self.cfg.stand_up_s);
        if standing {
            self.excite_seq += 1;
            let mut a = PolicyAction {
                policy_id: crate::excite::EXCITE_POLICY_ID,
                flags: action_flags::VALID,
                q_target_rad: if damping {
                    self.cfg.stand_pose_rad
                } else {
                    player.targets(now)
                },
                ..Default::default()
            };
            a.header.seq = self.excite_seq;
            a.header.sample_time_ns = now;
            a.header.publish_time_ns = now;
            self.action = Some(a);
        }
    }

    /// Stage 3: the joint command for the machine's decision, stamped with the action it
    /// carries out (or the tick).
    fn build_command(&mut self, now: u64, index: u64, decision: &Decision) -> JointCommand {
        self.operator
            .shared()
            .latched
            .store(self.machine.estop_latched(), Ordering::Relaxed);
        let state = self.joint_state.unwrap_or_default();
        let mut cmd = command::build(self.cfg, decision.demand, &state);
        cmd.tick = index;
        if let (Demand::Track(_), Some(a)) = (decision.demand, self.action)
            && self.machine.state() == SafetyState::Policy
        {
            cmd.policy_id = a.policy_id;
            cmd.action_seq = a.header.seq;
            cmd.header.sample_time_ns = a.header.sample_time_ns;
        } else {
            cmd.header.sample_time_ns = now;
        }
        cmd
    }

    /// Stage 4: the command to the actuators, the latency records, the status.
    fn emit(
        &mut self,
        now: u64,
        cmd: &JointCommand,
        decision: &Decision,
        lp: &PeriodicLoop<MonotonicClock>,
        phases: &mut TickPhases,
    ) {
        let written = match self.actuators.send(cmd) {
            Ok(t) => {
                self.send_failures_in_row = 0;
                t
            }
            Err(_) => {
                // Counted and published; a run of them is a fault on the next tick.
                self.send_failures_in_row = self.send_failures_in_row.saturating_add(1);
                self.status.send_failures += 1;
                0
            }
        };
        phases.mark(Phase::Send);
        if let Some(a) = decision.new_action {
            // The tick's wake-up, or the action's publication if the tick waited for it: the
            // parts still add up to the delay (action → tick, then tick → write, from here).
            let taken_at = now.max(a.header.publish_time_ns);
            if written > 0 {
                self.rec
                    .delay
                    .record(written.saturating_sub(a.header.sample_time_ns));
                // The parts, from the action's own stamps (an action from an older policy
                // process without them, or with stamps out of order, is left out).
                let stamps = [
                    a.header.sample_time_ns,
                    a.obs_start_ns,
                    a.obs_built_ns,
                    a.inference_end_ns,
                    a.header.publish_time_ns,
                ];
                if stamps[0] > 0 && stamps.windows(2).all(|w| w[0] <= w[1]) {
                    for k in 0..4 {
                        self.rec.parts[k].record(stamps[k + 1] - stamps[k]);
                    }
                    self.rec.parts[4].record(written.saturating_sub(taken_at));
                }
            }
            self.rec
                .a2t
                .record(taken_at.saturating_sub(a.header.publish_time_ns));
            if self.last_policy != 0 && a.policy_id != self.last_policy {
                self.swaps += 1;
            }
            self.last_policy = a.policy_id;
        }
        if let Some(js) = &self.joint_state {
            self.rec
                .js_age
                .record(now.saturating_sub(js.header.sample_time_ns));
        }
        let work_ns = clock_now().saturating_sub(now);
        self.rec.compute.record(work_ns);

        let machine = &self.machine;
        let c = machine.counters();
        let status = &mut self.status;
        status.state = machine.state() as u32;
        status.reason = machine.reason() as u32;
        status.fault_flags = decision.faults;
        status.active_policy_id = self.last_policy;
        status.state_since_ns = machine.since_ns();
        status.ticks = lp.ticks();
        status.missed_ticks = lp.missed();
        status.overrun_ticks = lp.overrun_misses();
        status.late_wakeup_ticks = lp.late_wakeup_misses();
        status.estop_latched = u32::from(machine.estop_latched());
        status.enable_source = machine.enable_source();
        let commands = self.operator.shared();
        status.rejected_commands = commands.rejected.load(Ordering::Relaxed)
            + commands.dropped.load(Ordering::Relaxed)
            + self.swap_listener.dropped()
            + self.refused_swaps;
        status.stale_actions = c.stale_actions + c.too_old_actions;
        status.invalid_actions = c.invalid_actions;
        status.policy_swaps = self.swaps;
        status.link_reopens = self.actuators.link_reopens();
        status.lock_state = self.lock.state().code();
        status.lock_phase_error_ns =
            self.lock
                .phase_error_ns()
                .clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32;
        status.lock_lead_ns = self.lock.lead_ns();
        status.lock_losses = self.lock.losses();
        status.foreign_samples = self.imu.rejected().total()
            + self.joystick.rejected().total()
            + self.actions.rejected().total()
            + self.actuators.rejected();
        self.status_pub.publish(*status, now);
        phases.mark(Phase::Status);
    }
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
