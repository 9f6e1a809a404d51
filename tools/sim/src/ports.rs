//! The simulator's device ports: a pty per device (IMU, lower board, joystick) behind a
//! fault-injecting [`Link`], the `--dev-dir` symlinks and `ready` file ([`DevDir`]), and
//! unplugging a device and plugging it back (`DevicePlug`); [`SimDevices`] sets all of it up
//! for the device loop ([`crate::plant::run`]).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::Context;

use crate::faults::{DelayQueue, Dropout, LinkInjector};
use crate::pty::PtyDevice;

/// The symlinks and `ready` file of `--dev-dir`, removed on drop.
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
pub(crate) struct DevicePlug {
    pub(crate) name: &'static str,
    unplug: Option<Dropout>,
    link: Option<PathBuf>,
    unplugged: bool,
    pub(crate) unplugs: u64,
}

/// What a [`DevicePlug`] swaps: a bare pty, or a link's (which also forgets delayed frames).
pub(crate) trait HasPty {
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
    pub(crate) fn new(
        name: &'static str,
        unplug: Option<Dropout>,
        dev_dir: Option<&Path>,
    ) -> DevicePlug {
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
    pub(crate) fn plugged(&mut self, t_s: f64, dev: &mut impl HasPty) -> bool {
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

/// One outgoing link: faults, latency, pty.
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
/// the `--dev-dir` symlinks.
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
