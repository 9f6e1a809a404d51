//! The physics behind the simulator's devices. A [`Plant`] is what the device loop
//! ([`run`]) steps between the board's commands and the IMU's frames: the gantry model
//! ([`GantryPlant`], the built-in robot) and the floating-base MuJoCo model
//! (`sim_mujoco`) are two. Everything device-side is the loop's, once, for every plant: the
//! ptys and their fault-injecting links, the lower board's firmware behaviour, IMU frames at
//! their rate and dropouts, the joystick script, unplugging the board or the joystick, the
//! real-time set-up and the announcement.
//!
//! One thread, a 1 kHz absolute-deadline loop ([`rt::periodic::PeriodicLoop`]). Each tick:
//! read the board pty and decode commands, apply the command timeout, advance the plant to
//! the simulated time real time has reached (several ticks' worth if the loop was late),
//! answer with feedback, emit due joystick events, pass every outgoing frame through its
//! link's faults and latency queue, flush the ptys without blocking. The IMU keeps its own
//! clock ([`crate::imu::ImuClock`]: a start phase of its own, a rate error with wander): the
//! loop sleeps to each of its samples' instants that fall before the next tick (or within
//! [`IMU_AHEAD_NS`] after a wake-up) and sends the frame then, spinning the last
//! [`IMU_SPIN_NS`], so a frame leaves at its sensor's time, not at the loop's. Nothing on this
//! path allocates, locks or logs.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use devices::hipnuc::HI91_FRAME_LEN;
use rt::clock::MonotonicClock;
use rt::node::CommonArgs;
use rt::periodic::{PeriodicLoop, Tick};

use crate::board::{MotorStats, SimBoard};
use crate::config::SimConfig;
use crate::imu::{ImuClock, ImuModel};
use crate::joint::{ActuatorCommand, JointState};
use crate::pad::PadScript;
use crate::ports::{DevicePlug, Link, SimDevices};
use crate::pty::PtyDevice;
use crate::robot::Robot;
use lower_board::board::BoardStats;

/// Joints of the robot.
pub const JOINT_COUNT: usize = shm_types::JOINT_COUNT;
/// IMU samples due this soon after a loop wake-up are sent before the board's work.
pub const IMU_AHEAD_NS: u64 = 100_000;
/// The loop busy-waits this last part of the time to an IMU sample.
pub const IMU_SPIN_NS: u64 = 30_000;

/// The physics of a simulated robot, as the device loop drives it.
pub trait Plant {
    /// Simulated time, s.
    fn time_s(&self) -> f64;
    /// Runs the physics up to simulated time `until_s` (in its own steps) with the motors
    /// executing `commands` (what the board passes on, after its command timeout).
    fn advance(&mut self, until_s: f64, commands: &[ActuatorCommand; JOINT_COUNT]);
    /// What the motors measure now (the board reports it through the MIT CAN codec).
    fn joint_state(&self) -> [JointState; JOINT_COUNT];
    /// The IMU's HI91 frame for the state now, stamped `device_ms` on the IMU's clock.
    fn imu_frame(&mut self, device_ms: u32) -> [u8; HI91_FRAME_LEN];
    /// Once a tick, before the board's commands reach the motors (e.g. read the bus).
    fn before_tick(&mut self, _t_s: f64) {}
    /// Once a tick, after the physics and the frames, with the joystick's pty when it is
    /// plugged in (a plant may play a script of its own on it).
    fn after_tick(&mut self, _t_s: f64, _pad: Option<&mut PtyDevice>) {}
}

/// The gantry-hung robot ([`Robot`]) and its IMU on the fixed base ([`ImuModel`]).
#[derive(Debug)]
pub struct GantryPlant {
    /// The legs.
    pub robot: Robot,
    imu: ImuModel,
}

impl GantryPlant {
    /// The robot and IMU of `config`.
    pub fn new(config: &SimConfig) -> Result<GantryPlant, crate::robot::RobotParamsError> {
        Ok(GantryPlant {
            robot: Robot::new(config.robot())?,
            imu: ImuModel::new(config.imu, config.leg.gravity_m_s2),
        })
    }
}

impl Plant for GantryPlant {
    fn time_s(&self) -> f64 {
        self.robot.time_s()
    }
    fn advance(&mut self, until_s: f64, commands: &[ActuatorCommand; JOINT_COUNT]) {
        let dt_s = until_s - self.robot.time_s();
        if dt_s > 0.0 {
            self.robot.step(dt_s, commands);
        }
    }
    fn joint_state(&self) -> [JointState; JOINT_COUNT] {
        self.robot.state()
    }
    fn imu_frame(&mut self, device_ms: u32) -> [u8; HI91_FRAME_LEN] {
        self.imu.frame(device_ms)
    }
}

/// The IMU's frames at its own clock's instants.
struct ImuEmitter {
    clock: ImuClock,
    frames: u64,
    silenced: u64,
}

impl ImuEmitter {
    /// Sends every sample due by `until_ns`, each at its instant (sleeping, then spinning the
    /// last [`IMU_SPIN_NS`], to it; one already past goes at once), unless a dropout silences
    /// it.
    fn emit_due(
        &mut self,
        until_ns: u64,
        t_s: f64,
        faults: &crate::faults::FaultParams,
        plant: &mut impl Plant,
        link: &mut crate::ports::Link,
    ) {
        let clock = rt::clock::MonotonicClock;
        while self.clock.next_ns() <= until_ns {
            let due = self.clock.next_ns();
            rt::clock::Clock::sleep_until(&clock, due.saturating_sub(IMU_SPIN_NS));
            rt::clock::Clock::spin_until(&clock, due);
            let device_ms = self.clock.device_ms();
            self.clock.advance();
            if faults.imu_dropout.is_some_and(|d| d.active(t_s)) {
                self.silenced += 1;
                continue;
            }
            let frame = plant.imu_frame(device_ms);
            let now = rt::clock::Clock::now_ns(&clock);
            link.send(&frame, now);
            link.flush(now);
            self.frames += 1;
        }
    }
}

/// What a run of [`run`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopStats {
    /// Loop ticks that missed their deadline.
    pub overruns: u64,
    /// IMU frames sent.
    pub imu_frames: u64,
    /// IMU frames withheld by an injected dropout.
    pub imu_silenced: u64,
    /// The board's counters.
    pub board: BoardStats,
    /// The simulated motors' counters.
    pub motors: MotorStats,
    /// Host frames the board could not decode: CRC and framing errors.
    pub board_rx_errors: (u64, u64),
}

/// Runs `plant` behind the device ptys until SIGINT/SIGTERM or `common.duration` of simulated
/// time: `program` names the process in its announcement (`PROGRAM ready imu=... board=...`)
/// and log, `describe` adds the plant's own words to the start-up line.
pub fn run(
    program: &str,
    config: &SimConfig,
    common: &CommonArgs,
    dev_dir: Option<&Path>,
    plant: &mut impl Plant,
    describe: &str,
) -> anyhow::Result<LoopStats> {
    let faults = config.faults;
    let mut dev = SimDevices::open(&faults, config.joystick.enabled)?;
    let limit_ticks = common
        .duration()?
        .map(|d| (d.as_secs_f64() * 1000.0).round() as u64);

    let real_time = rt::node::RealTime::enter(&common.loop_thread());
    let outcome = real_time.outcome();
    tracing::info!(
        "{program}: {}{describe}; rt: cpu {:?} fifo {:?}",
        dev.describe(),
        outcome.pinned_cpu,
        outcome.fifo_priority
    );
    dev.announce(program, dev_dir)?;
    let SimDevices {
        ref mut imu_link,
        ref mut board_link,
        ref mut pad,
        ref stop,
        ..
    } = dev;

    let clock = rt::clock::MonotonicClock;
    let start_ns = rt::clock::Clock::now_ns(&clock);
    let imu = ImuEmitter::start(program, config, start_ns);
    let board = SimBoard::new(config.board, config.motor, faults.dead_motor, start_ns)?
        .with_encoder_offsets(config.encoder_offsets_rad());
    let mut lp = rt::periodic::PeriodicLoop::starting_at(clock, 1_000_000, start_ns);
    let mut devices = DeviceLoop {
        config,
        plant,
        imu_link,
        board_link,
        pad,
        stop,
        imu,
        board,
        pad_script: PadScript::default(),
        sim_ticks: 0,
        rx: [0u8; 512],
        plug: DevicePlug::new("board", faults.board_unplug, dev_dir),
        pad_plug: DevicePlug::new("joystick", faults.joystick_unplug, dev_dir),
    };

    while !stop.load(Ordering::Relaxed) && limit_ticks.is_none_or(|l| devices.sim_ticks < l) {
        let tick = lp.wait_next();
        devices.tick(&tick, &lp);
    }
    // Teardown at normal priority (an early return leaves it the same way).
    drop(real_time);

    let stats = devices.stats(lp.missed());
    devices.report(program, &stats);
    Ok(stats)
}

impl ImuEmitter {
    /// The IMU's clock of `config` from `start_ns`, its rate error and first sample logged.
    fn start(program: &str, config: &SimConfig, start_ns: u64) -> ImuEmitter {
        let imu = ImuEmitter {
            clock: ImuClock::new(&config.imu, start_ns),
            frames: 0,
            silenced: 0,
        };
        tracing::info!(
            "{program}: IMU clock {:+.1} ppm (wander {} ppm), first sample {} µs after the start \
             (imu.clock_seed = {})",
            config.imu.rate_error_ppm,
            config.imu.rate_wander_ppm,
            (imu.clock.next_ns() - start_ns) / 1_000,
            imu.clock.seed()
        );
        imu
    }
}

/// The state of [`run`]'s loop: the plant, the device links, the board's firmware, the IMU's
/// emitter, the joystick's script and the plugs, stepped a tick at a time.
struct DeviceLoop<'a, P: Plant> {
    config: &'a SimConfig,
    plant: &'a mut P,
    imu_link: &'a mut Link,
    board_link: &'a mut Link,
    pad: &'a mut Option<PtyDevice>,
    /// Set by SIGINT or SIGTERM, or by a broken board pty.
    stop: &'a AtomicBool,
    imu: ImuEmitter,
    board: SimBoard,
    pad_script: PadScript,
    /// Simulated 1 ms ticks so far, missed ones included.
    sim_ticks: u64,
    /// The board pty's read buffer.
    rx: [u8; 512],
    plug: DevicePlug,
    pad_plug: DevicePlug,
}

impl<P: Plant> DeviceLoop<'_, P> {
    /// One loop tick woken at `tick`: the IMU samples due, the host's commands to the board,
    /// the physics caught up with the wall clock, the board's answer, the joystick, the ptys
    /// flushed, and the IMU samples due before `lp`'s next deadline.
    fn tick(&mut self, tick: &Tick, lp: &PeriodicLoop<MonotonicClock>) {
        let faults = &self.config.faults;
        let t_s = self.plant.time_s();
        self.imu.emit_due(
            tick.woke_ns + IMU_AHEAD_NS,
            t_s,
            faults,
            self.plant,
            self.imu_link,
        );
        let now_ns = rt::clock::Clock::now_ns(&MonotonicClock);
        let plugged = self.plug.plugged(t_s, self.board_link);
        // Host → board (nothing while unplugged).
        if plugged {
            self.receive_host(now_ns);
        }
        let board_link = &mut *self.board_link;
        self.board.command(now_ns, t_s, |f| {
            if plugged {
                board_link.send(f, now_ns)
            }
        });
        let commands = self.board.motor_commands();
        self.plant.before_tick(t_s);
        // Catch up on missed ticks so simulated time follows the wall clock.
        self.sim_ticks += 1 + tick.missed;
        self.plant.advance(self.sim_ticks as f64 * 1e-3, &commands);
        let t_s = self.plant.time_s();
        let state = self.plant.joint_state();
        self.board.answer(&state, now_ns, t_s, |f| {
            if plugged {
                board_link.send(f, now_ns)
            }
        });

        let mut pad_now = match self.pad.as_mut() {
            Some(p) => self.pad_plug.plugged(t_s, p).then_some(p),
            None => None,
        };
        if let Some(p) = pad_now.as_deref_mut() {
            self.pad_script.pump(p, &self.config.joystick, t_s);
        }
        self.plant.after_tick(t_s, pad_now);
        self.imu_link.flush(now_ns);
        if plugged {
            self.board_link.flush(now_ns);
        }
        self.imu.emit_due(
            lp.next_deadline_ns(),
            t_s,
            faults,
            self.plant,
            self.imu_link,
        );
    }

    /// Passes everything the host wrote to the board pty to the board; a broken master fd is
    /// not recoverable: it sets `stop` so the loop ends cleanly.
    fn receive_host(&mut self, now_ns: u64) {
        loop {
            match self.board_link.pty.read(&mut self.rx) {
                Ok(0) => break,
                Ok(n) => self.board.receive(&self.rx[..n], now_ns),
                Err(_) => {
                    self.stop.store(true, Ordering::Relaxed);
                    break;
                }
            }
        }
    }

    /// What the run did, with `overruns` loop ticks that missed their deadline.
    fn stats(&self, overruns: u64) -> LoopStats {
        LoopStats {
            overruns,
            imu_frames: self.imu.frames,
            imu_silenced: self.imu.silenced,
            board: self.board.stats(),
            motors: self.board.motor_stats(),
            board_rx_errors: (
                self.board.rx_stats().crc_errors,
                self.board.rx_stats().framing_errors,
            ),
        }
    }

    /// Logs the run's `stats`, the links' fault counts and the unplugs.
    fn report(&self, program: &str, stats: &LoopStats) {
        let b = stats.board;
        tracing::info!(
            "{program}: stopped after {:.3} s simulated, {} loop overruns; imu {} frames ({} silenced by dropout); board {} commands, {} feedback ({} heartbeats), {} timeouts, {} cycles ({} incomplete), {} CAN frames ({} ignored by a dead motor), rx crc {} framing {}",
            self.plant.time_s(),
            stats.overruns,
            stats.imu_frames,
            stats.imu_silenced,
            b.commands,
            b.feedback_sent,
            b.heartbeats,
            b.timeouts,
            b.cycles,
            b.incomplete_cycles,
            b.can_sent,
            stats.motors.ignored_frames,
            stats.board_rx_errors.0,
            stats.board_rx_errors.1
        );
        self.imu_link.report("imu link");
        self.board_link.report("board link");
        for p in [&self.plug, &self.pad_plug] {
            if p.unplugs > 0 {
                tracing::info!("{} unplugged {} time(s)", p.name, p.unplugs);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gantry_plant_advances_to_the_time_asked_and_never_back() {
        let config = SimConfig::shipped();
        let mut p = GantryPlant::new(&config).unwrap();
        let hold = ActuatorCommand::pd(0.0, 100.0, 2.0);
        p.advance(0.003, &[hold; JOINT_COUNT]);
        assert!((p.time_s() - 0.003).abs() < 1e-9, "{}", p.time_s());
        // Asked for a time already past: nothing happens.
        p.advance(0.001, &[hold; JOINT_COUNT]);
        assert!((p.time_s() - 0.003).abs() < 1e-9);
        assert_eq!(p.joint_state().len(), JOINT_COUNT);
        let f = p.imu_frame(7);
        assert_eq!(f.len(), HI91_FRAME_LEN);
    }
}
