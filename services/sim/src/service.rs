//! The `apf-sim` process: the robot in real time behind pseudo-terminals that speak the real
//! device protocols (HiPNUC IMU, lower board, optionally a Linux joystick).
//!
//! One thread, a 1 kHz absolute-deadline loop ([`rt::periodic::PeriodicLoop`]). Each tick:
//! read the board pty and decode commands, apply the command timeout, step the physics (in
//! substeps; several ticks' worth if the loop was late, so simulated time keeps up with real
//! time), answer with feedback, emit IMU frames at their rate and due joystick events, pass
//! every outgoing frame through its link's faults and latency queue, flush the ptys without
//! blocking. Nothing on this path allocates, locks or logs.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use clap::Parser;

use crate::board::Board;
use crate::config::SimConfig;
use crate::faults::{DeadMotor, DelayQueue, Dropout, LinkInjector};
use crate::imu::ImuModel;
use crate::pad::PadScript;
use crate::pty::PtyDevice;
use crate::robot::Robot;

/// Command line of `apf-sim`.
#[derive(Debug, Parser)]
#[command(
    name = "apf-sim",
    about = "Simulated Agile-PF on a gantry, behind device ptys"
)]
pub struct Args {
    /// `--cpu`, `--priority`, `--duration` (rt::node).
    #[command(flatten)]
    pub common: rt::node::CommonArgs,
    /// Configuration file (default: the shipped services/sim/sim.toml, compiled in).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Directory for `imu`, `board` (and `joystick`) symlinks to the ptys, and `ready` last.
    #[arg(long)]
    pub dev_dir: Option<PathBuf>,
    /// Create the joystick pty even if the config does not.
    #[arg(long)]
    pub joystick: bool,
    /// IMU link: probability per byte of a flipped bit.
    #[arg(long)]
    pub imu_corrupt_rate: Option<f64>,
    /// IMU link: probability per frame of a drop.
    #[arg(long)]
    pub imu_drop_rate: Option<f64>,
    /// IMU link: added latency, ms.
    #[arg(long)]
    pub imu_latency_ms: Option<f64>,
    /// IMU silent: `FROM` or `FROM:UNTIL`, seconds.
    #[arg(long, value_parser = parse_dropout)]
    pub imu_dropout: Option<Dropout>,
    /// Board link: probability per byte of a flipped bit.
    #[arg(long)]
    pub board_corrupt_rate: Option<f64>,
    /// Board link: probability per frame of a drop.
    #[arg(long)]
    pub board_drop_rate: Option<f64>,
    /// Board link: added latency, ms.
    #[arg(long)]
    pub board_latency_ms: Option<f64>,
    /// The board's USB link unplugged: `FROM` or `FROM:UNTIL`, seconds (its pty closes; a new
    /// one appears under the `board` symlink at UNTIL).
    #[arg(long, value_parser = parse_dropout)]
    pub board_unplug: Option<Dropout>,
    /// The joystick unplugged: `FROM` or `FROM:UNTIL`, seconds (like `--board-unplug`).
    #[arg(long, value_parser = parse_dropout)]
    pub joystick_unplug: Option<Dropout>,
    /// A motor stops answering: `JOINT@SECONDS`, e.g. `2@1.5`.
    #[arg(long, value_parser = parse_dead_motor)]
    pub dead_motor: Option<DeadMotor>,
    /// Seed of the fault generator.
    #[arg(long)]
    pub fault_seed: Option<u64>,
}

fn parse_dropout(s: &str) -> Result<Dropout, String> {
    let num = |x: &str| {
        x.trim()
            .parse::<f64>()
            .map_err(|e| format!("`{x}` is not a number of seconds: {e}"))
    };
    match s.split_once(':') {
        Some((a, b)) => Ok(Dropout {
            from_s: num(a)?,
            until_s: Some(num(b)?),
        }),
        None => Ok(Dropout {
            from_s: num(s)?,
            until_s: None,
        }),
    }
}

fn parse_dead_motor(s: &str) -> Result<DeadMotor, String> {
    let (j, t) = s
        .split_once('@')
        .ok_or_else(|| format!("`{s}`: expected JOINT@SECONDS"))?;
    Ok(DeadMotor {
        joint: j.trim().parse().map_err(|e| format!("joint `{j}`: {e}"))?,
        from_s: t.trim().parse().map_err(|e| format!("time `{t}`: {e}"))?,
    })
}

impl Args {
    /// The configuration with the command line's fault switches applied and checked.
    pub fn resolve_config(&self) -> anyhow::Result<SimConfig> {
        let mut c = match &self.config {
            Some(p) => SimConfig::load(p)?,
            None => SimConfig::shipped(),
        };
        let f = &mut c.faults;
        let set = |dst: &mut f64, v: Option<f64>| {
            if let Some(v) = v {
                *dst = v;
            }
        };
        set(&mut f.imu_link.corrupt_rate, self.imu_corrupt_rate);
        set(&mut f.imu_link.drop_rate, self.imu_drop_rate);
        set(&mut f.imu_link.latency_ms, self.imu_latency_ms);
        set(&mut f.board_link.corrupt_rate, self.board_corrupt_rate);
        set(&mut f.board_link.drop_rate, self.board_drop_rate);
        set(&mut f.board_link.latency_ms, self.board_latency_ms);
        if self.imu_dropout.is_some() {
            f.imu_dropout = self.imu_dropout;
        }
        if self.dead_motor.is_some() {
            f.dead_motor = self.dead_motor;
        }
        if self.board_unplug.is_some() {
            f.board_unplug = self.board_unplug;
        }
        if self.joystick_unplug.is_some() {
            f.joystick_unplug = self.joystick_unplug;
        }
        if let Some(s) = self.fault_seed {
            f.seed = s;
        }
        if self.joystick {
            c.joystick.enabled = true;
        }
        let name = self
            .config
            .as_ref()
            .map_or(crate::config::SHIPPED_PATH.to_owned(), |p| {
                p.display().to_string()
            });
        c.validate().map_err(|(key, why)| {
            anyhow::anyhow!("sim config {name} (with command-line overrides): `{key}` {why}")
        })?;
        self.common.duration()?;
        Ok(c)
    }
}

/// `apf-sim ARGS...` (`args[0]` is the program name), as `apf service sim ARGS...` runs it.
pub fn main_from_args(args: Vec<String>) -> anyhow::Result<()> {
    let args = Args::try_parse_from(args)?;
    run(&args)
}

/// The symlinks and `ready` file of `--dev-dir`, removed on drop. Public for the other
/// simulator backends (services/sim_mujoco), which announce their ptys the same way.
#[derive(Debug)]
pub struct DevDir {
    links: Vec<PathBuf>,
    ready: Option<PathBuf>,
}

impl DevDir {
    /// Symlinks `dir/NAME -> TARGET` for each link, then `dir/ready` (atomically, last).
    pub fn create(dir: &Path, links: &[(&str, &str)]) -> anyhow::Result<DevDir> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create --dev-dir {}", dir.display()))?;
        let mut made = DevDir {
            links: Vec::new(),
            ready: None,
        };
        let ready = dir.join("ready");
        // A stale `ready` from an earlier run must not announce this one early.
        let _ = std::fs::remove_file(&ready);
        for (name, target) in links {
            let link = dir.join(name);
            let _ = std::fs::remove_file(&link);
            std::os::unix::fs::symlink(target, &link)
                .with_context(|| format!("cannot create symlink {} -> {target}", link.display()))?;
            made.links.push(link);
        }
        let tmp = dir.join(".ready.tmp");
        let body: String = links
            .iter()
            .map(|(n, t)| format!("{n}={t}\n"))
            .chain([format!("pid={}\n", std::process::id())])
            .collect();
        std::fs::write(&tmp, body).with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, &ready)
            .with_context(|| format!("cannot create {}", ready.display()))?;
        made.ready = Some(ready);
        Ok(made)
    }
}

impl Drop for DevDir {
    fn drop(&mut self) {
        if let Some(r) = &self.ready {
            let _ = std::fs::remove_file(r);
        }
        for l in &self.links {
            let _ = std::fs::remove_file(l);
        }
    }
}

/// A device's unplug fault (`[faults.board_unplug]`, `[faults.joystick_unplug]`): closes its
/// pty at `from_s` and, at `until_s`, points the `--dev-dir` symlink at a new one, as a USB
/// device that is pulled and plugged back appears under the same udev name.
#[derive(Debug)]
struct DevicePlug {
    name: &'static str,
    unplug: Option<Dropout>,
    link: Option<PathBuf>,
    unplugged: bool,
    unplugs: u64,
}

/// What a [`DevicePlug`] swaps: a bare pty, or a link's (which also forgets delayed frames).
trait HasPty {
    fn pty(&self) -> &PtyDevice;
    fn replace(&mut self, pty: PtyDevice);
}

impl HasPty for PtyDevice {
    fn pty(&self) -> &PtyDevice {
        self
    }
    fn replace(&mut self, pty: PtyDevice) {
        *self = pty;
    }
}

impl HasPty for Link {
    fn pty(&self) -> &PtyDevice {
        &self.pty
    }
    fn replace(&mut self, pty: PtyDevice) {
        self.replace_pty(pty);
    }
}

impl DevicePlug {
    fn new(name: &'static str, unplug: Option<Dropout>, dev_dir: Option<&Path>) -> DevicePlug {
        DevicePlug {
            name,
            unplug,
            link: dev_dir.map(|d| d.join(name)),
            unplugged: false,
            unplugs: 0,
        }
    }

    /// Whether the device is plugged in at `t_s`; unplugs and replugs `dev` as the fault says.
    /// Work (a pty open, a symlink change) happens only on the two edges.
    fn plugged(&mut self, t_s: f64, dev: &mut impl HasPty) -> bool {
        let out = self.unplug.is_some_and(|d| d.active(t_s));
        if out && !self.unplugged {
            self.unplugged = true;
            self.unplugs += 1;
            match PtyDevice::open() {
                Ok(pty) => dev.replace(pty),
                Err(e) => tracing::error!("{} unplug: cannot create the next pty: {e}", self.name),
            }
            if let Some(l) = &self.link {
                let _ = std::fs::remove_file(l);
            }
            tracing::info!("{} unplugged at {t_s:.3} s (fault injection)", self.name);
        } else if !out && self.unplugged {
            self.unplugged = false;
            if let Some(l) = &self.link {
                let _ = std::fs::remove_file(l);
                if let Err(e) = std::os::unix::fs::symlink(dev.pty().path(), l) {
                    tracing::error!("{} replug: cannot link {}: {e}", self.name, l.display());
                }
            }
            tracing::info!(
                "{} plugged back at {t_s:.3} s as {} (fault injection)",
                self.name,
                dev.pty().path()
            );
        }
        !self.unplugged
    }
}

/// One outgoing link: faults, latency, pty. Public for the other simulator backends.
#[derive(Debug)]
pub struct Link {
    /// The device side of the pty (read host bytes through it).
    pub pty: PtyDevice,
    injector: LinkInjector,
    delay: DelayQueue,
    latency_ns: u64,
    scratch: [u8; crate::faults::MAX_DELAYED_FRAME],
}

impl Link {
    /// A link writing to `pty` through `injector`'s faults and latency.
    pub fn new(pty: PtyDevice, injector: LinkInjector) -> Link {
        let latency_ns = (injector.faults().latency_ms * 1e6) as u64;
        Link {
            pty,
            injector,
            // 1 kHz frames for up to a second of latency.
            delay: DelayQueue::new(if latency_ns > 0 { 1024 } else { 1 }),
            latency_ns,
            scratch: [0; crate::faults::MAX_DELAYED_FRAME],
        }
    }

    /// Sends one frame at `now_ns` (faults applied; queued for the latency if any).
    pub fn send(&mut self, frame: &[u8], now_ns: u64) {
        let n = frame.len().min(self.scratch.len());
        self.scratch[..n].copy_from_slice(&frame[..n]);
        if !self.injector.apply(&mut self.scratch[..n]) {
            return;
        }
        if self.latency_ns == 0 {
            self.pty.queue(&self.scratch[..n]);
        } else {
            self.delay
                .push(now_ns + self.latency_ns, &self.scratch[..n]);
        }
    }

    /// Replaces the pty (an unplugged device: the old one closes, so its host side reads and
    /// writes fail) and forgets the frames still delayed for the old one.
    pub fn replace_pty(&mut self, pty: PtyDevice) {
        self.pty = pty;
        self.delay = DelayQueue::new(if self.latency_ns > 0 { 1024 } else { 1 });
    }

    /// Moves due frames to the pty and writes without blocking.
    pub fn flush(&mut self, now_ns: u64) {
        let pty = &mut self.pty;
        self.delay.pop_due(now_ns, |f| {
            pty.queue(f);
        });
        self.pty.flush();
    }

    /// Logs the link's counters.
    pub fn report(&self, name: &str) {
        let i = self.injector.stats();
        let p = self.pty.stats();
        tracing::info!(
            "{name}: {} frames, {} dropped by fault, {} corrupted, {} overflowed, {} stale flushes, {} delayed-queue overflows, {} bytes out, {} bytes in",
            i.frames,
            i.dropped,
            i.corrupted_frames,
            p.frames_overflowed,
            p.stale_flushes,
            self.delay.overflowed(),
            p.bytes_written,
            p.bytes_read
        );
    }
}

/// The device side every simulator backend sets up the same way: a pty per device (IMU,
/// lower board, and the joystick if enabled) behind fault-injecting [`Link`]s, SIGINT/SIGTERM
/// turned into a stop flag, and, once the backend is ready, the one-line announcement and
/// the `--dev-dir` symlinks. Public for services/sim_mujoco.
#[derive(Debug)]
pub struct SimDevices {
    /// The IMU's link.
    pub imu_link: Link,
    /// The lower board's link.
    pub board_link: Link,
    /// The joystick's pty, when the joystick is enabled.
    pub pad: Option<PtyDevice>,
    /// Set by SIGINT or SIGTERM.
    pub stop: Arc<AtomicBool>,
    names: Vec<(&'static str, String)>,
    dev_dir: Option<DevDir>,
}

impl SimDevices {
    /// Creates the ptys and links (`faults` per link, seeded from `faults.seed`) and installs
    /// the signal handlers.
    pub fn open(faults: &crate::faults::FaultParams, joystick: bool) -> anyhow::Result<Self> {
        let imu_pty = PtyDevice::open().context("cannot create the IMU pty")?;
        let board_pty = PtyDevice::open().context("cannot create the board pty")?;
        let pad = if joystick {
            Some(PtyDevice::open().context("cannot create the joystick pty")?)
        } else {
            None
        };
        let mut names = vec![
            ("imu", imu_pty.path().to_owned()),
            ("board", board_pty.path().to_owned()),
        ];
        if let Some(p) = &pad {
            names.push(("joystick", p.path().to_owned()));
        }
        let stop = rt::node::stop_flag()?;
        Ok(SimDevices {
            imu_link: Link::new(imu_pty, LinkInjector::new(faults.imu_link, faults.seed)),
            board_link: Link::new(
                board_pty,
                LinkInjector::new(faults.board_link, faults.seed.wrapping_add(1)),
            ),
            pad,
            stop,
            names,
            dev_dir: None,
        })
    }

    /// "imu PATH board PATH[ joystick PATH]", for the start-up log line.
    pub fn describe(&self) -> String {
        self.names
            .iter()
            .map(|(n, p)| format!("{n} {p}"))
            .collect::<Vec<_>>()
            .join(" ")
    }

    /// Announces the ptys: `PROGRAM ready imu=PATH board=PATH[ joystick=PATH]` on stdout
    /// (for scripts and tests), then the `dev_dir` symlinks and its `ready` file (removed
    /// when `self` is dropped).
    pub fn announce(&mut self, program: &str, dev_dir: Option<&Path>) -> anyhow::Result<()> {
        let links: Vec<(&str, &str)> = self.names.iter().map(|(n, p)| (*n, p.as_str())).collect();
        println!(
            "{program} ready {}",
            links
                .iter()
                .map(|(n, p)| format!("{n}={p}"))
                .collect::<Vec<_>>()
                .join(" ")
        );
        if let Some(d) = dev_dir {
            self.dev_dir = Some(DevDir::create(d, &links)?);
        }
        Ok(())
    }
}

fn run(args: &Args) -> anyhow::Result<()> {
    let config = args.resolve_config()?;
    let mut robot = Robot::new(config.robot()).context("robot model")?;
    let faults = config.faults;
    let mut dev = SimDevices::open(&faults, config.joystick.enabled)?;
    let mut imu = ImuModel::new(config.imu, config.leg.gravity_m_s2);

    let real_time = rt::node::RealTime::enter(&rt::thread::RtSetup::loop_thread(
        args.common.cpu,
        args.common.priority,
    ));
    let outcome = real_time.outcome();
    tracing::info!(
        "apf-sim: {}; rt: cpu {:?} fifo {:?}",
        dev.describe(),
        outcome.pinned_cpu,
        outcome.fifo_priority
    );
    dev.announce("apf-sim", args.dev_dir.as_deref())?;
    let SimDevices {
        ref mut imu_link,
        ref mut board_link,
        ref mut pad,
        ref stop,
        ..
    } = dev;

    let clock = rt::clock::MonotonicClock;
    let start_ns = rt::clock::Clock::now_ns(&clock);
    let mut board = Board::new(config.board, config.motor, faults.dead_motor, start_ns);
    let mut lp = rt::periodic::PeriodicLoop::starting_at(clock, 1_000_000, start_ns);
    let imu_period_ns = (1e9 / config.imu.rate_hz) as u64;
    let mut next_imu_ns = start_ns;
    let mut pad_script = PadScript::default();
    let mut imu_frames = 0u64;
    let mut imu_silenced = 0u64;
    let mut sim_ticks = 0u64;
    let mut rx = [0u8; 512];
    let limit_ticks = args.common.duration.map(|d| (d * 1000.0).round() as u64);
    let mut plug = DevicePlug::new("board", faults.board_unplug, args.dev_dir.as_deref());
    let mut pad_plug = DevicePlug::new("joystick", faults.joystick_unplug, args.dev_dir.as_deref());

    while !stop.load(Ordering::Relaxed) && limit_ticks.is_none_or(|l| sim_ticks < l) {
        let tick = lp.wait_next();
        let now_ns = tick.woke_ns;
        let t_s = robot.time_s();
        let plugged = plug.plugged(t_s, board_link);
        // Host → board (nothing while unplugged).
        if plugged {
            loop {
                match board_link.pty.read(&mut rx) {
                    Ok(0) => break,
                    Ok(n) => board.receive(&rx[..n], now_ns, t_s),
                    // A broken master fd is not recoverable; stop cleanly.
                    Err(_) => {
                        stop.store(true, Ordering::Relaxed);
                        break;
                    }
                }
            }
        }
        let commands = board.motor_commands(now_ns, t_s);
        // Catch up on missed ticks so simulated time follows the wall clock.
        let ms = 1 + tick.missed;
        robot.step(ms as f64 * 1e-3, &commands);
        sim_ticks += ms;
        let t_s = robot.time_s();
        let state = robot.state();
        board.emit(&state, now_ns, t_s, |f| {
            if plugged {
                board_link.send(f, now_ns)
            }
        });

        while next_imu_ns <= now_ns {
            let device_ms = ((next_imu_ns - start_ns) / 1_000_000) as u32;
            if faults.imu_dropout.is_some_and(|d| d.active(t_s)) {
                imu_silenced += 1;
            } else {
                let frame = imu.frame(device_ms);
                imu_link.send(&frame, now_ns);
                imu_frames += 1;
            }
            next_imu_ns += imu_period_ns;
        }

        if let Some(p) = pad.as_mut()
            && pad_plug.plugged(t_s, p)
        {
            pad_script.pump(p, &config.joystick, t_s);
        }
        imu_link.flush(now_ns);
        if plugged {
            board_link.flush(now_ns);
        }
    }
    // Teardown at normal priority (an early return leaves it the same way).
    drop(real_time);

    let b = board.stats();
    let r = board.rx_stats();
    tracing::info!(
        "apf-sim: stopped after {:.3} s simulated, {} loop overruns; imu {} frames ({} silenced by dropout); board {} commands, {} feedback ({} heartbeats), {} timeouts, {} joint commands ignored (dead motor), rx crc {} framing {}",
        robot.time_s(),
        lp.missed(),
        imu_frames,
        imu_silenced,
        b.commands,
        b.feedback_sent,
        b.heartbeats,
        b.timeouts,
        b.ignored_joint_commands,
        r.crc_errors,
        r.framing_errors
    );
    imu_link.report("imu link");
    board_link.report("board link");
    for p in [&plug, &pad_plug] {
        if p.unplugs > 0 {
            tracing::info!("{} unplugged {} time(s)", p.name, p.unplugs);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fault_flags_override_the_file_and_are_checked() {
        let a = Args::try_parse_from([
            "apf-sim",
            "--imu-corrupt-rate",
            "0.01",
            "--board-latency-ms",
            "5",
            "--imu-dropout",
            "1:2.5",
            "--dead-motor",
            "2@1.5",
        ])
        .unwrap();
        let c = a.resolve_config().unwrap();
        assert_eq!(c.faults.imu_link.corrupt_rate, 0.01);
        assert_eq!(c.faults.board_link.latency_ms, 5.0);
        assert_eq!(
            c.faults.imu_dropout,
            Some(Dropout {
                from_s: 1.0,
                until_s: Some(2.5)
            })
        );
        assert_eq!(
            c.faults.dead_motor,
            Some(DeadMotor {
                joint: 2,
                from_s: 1.5
            })
        );
        let bad = Args::try_parse_from(["apf-sim", "--imu-drop-rate", "1.5"]).unwrap();
        let e = bad.resolve_config().unwrap_err().to_string();
        assert!(e.contains("faults.imu_link.drop_rate"), "{e}");
        let bad = Args::try_parse_from(["apf-sim", "--dead-motor", "9@1"]).unwrap();
        let e = bad.resolve_config().unwrap_err().to_string();
        assert!(e.contains("faults.dead_motor.joint"), "{e}");
        assert!(Args::try_parse_from(["apf-sim", "--dead-motor", "2"]).is_err());
    }
}
