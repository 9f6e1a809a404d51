//! Operator commands (`apf enable`, `apf estop`, `apf estop --release`) on their way to the
//! control tick, and the e-stop latch that outlives a control process.
//!
//! Like the swap request ([`crate::swap`]), the command subscriber lives on its own thread
//! with normal scheduling: a command tool creating and dropping its publisher makes iceoryx2
//! map and unmap its segment inside `receive`, which must not happen on the tick. The thread
//! checks each command ([`judge`]) and hands the accepted ones to the tick through a
//! wait-free ring (no command is collapsed or lost: an e-stop behind an enable still arrives);
//! the refused ones are counted (`control_status.rejected_commands`). Only the set's processes
//! are believed ([`shm_types::Subscriber::trusting`], the set's registry): a command any other
//! process publishes on the bus is dropped and counted with the refused ones. The operator's
//! own commands come through control's operator socket ([`crate::operator_socket`]), which
//! checks who is asking and publishes them from control's process. It polls every
//! [`LISTENER_POLL`], so a command reaches the tick at most that long after it was published,
//! and takes effect on that tick.
//!
//! The latch file (`--estop-file`, the manifests put it in the run folder): the thread
//! creates it when the tick reports a latched e-stop and removes it on the release, and a
//! control that starts while it exists comes up latched. So a control that crashes or is
//! restarted under an e-stop still holds it. A latch set less than one poll before a crash can
//! be lost; the restarted control is then passive (no stand-up without an enable) anyway.

use anyhow::Context as _;
use shm_types::{
    Background, Bus, LAYOUT_VERSION, OperatorCommand, Peers, monotonic_ns, operator_commands,
};
use std::io::Write as _;
use std::os::unix::fs::OpenOptionsExt as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

/// How often the listener looks for commands.
pub const LISTENER_POLL: Duration = Duration::from_millis(1);

/// Why a command was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// Published with another message layout version.
    LayoutVersion(u32),
    /// Not one of [`operator_commands`].
    UnknownCode(u32),
    /// Stamped further in the future than the tolerance.
    FutureStamp,
    /// An enable or a release older than the command age limit.
    TooOld {
        /// Its age, ns.
        age_ns: u64,
    },
}

/// Judges one command read at `now_ns`: `Ok(code)` to hand to the tick. An e-stop is refused
/// only when its layout differs (its bytes may mean something else); an enable or a release
/// also when stamped in the future or older than `max_age_ns`.
pub fn judge(cmd: &OperatorCommand, now_ns: u64, max_age_ns: u64) -> Result<u32, Refusal> {
    if cmd.header.layout_version != LAYOUT_VERSION {
        return Err(Refusal::LayoutVersion(cmd.header.layout_version));
    }
    match cmd.command {
        operator_commands::ESTOP => Ok(cmd.command),
        operator_commands::ENABLE | operator_commands::ESTOP_RELEASE => {
            match shm_types::stamp_age_ns(now_ns, cmd.header.sample_time_ns) {
                None => Err(Refusal::FutureStamp),
                Some(age_ns) if age_ns > max_age_ns => Err(Refusal::TooOld { age_ns }),
                Some(_) => Ok(cmd.command),
            }
        }
        other => Err(Refusal::UnknownCode(other)),
    }
}

/// What the tick shares with the listener thread.
#[derive(Debug, Default)]
pub struct Shared {
    /// Commands refused so far.
    pub rejected: AtomicU64,
    /// Commands dropped unread so far: published by a process outside the set, or in another
    /// layout, or replayed (the subscriber's [`shm_types::Rejected`] total).
    pub dropped: AtomicU64,
    /// The tick's latch, mirrored every tick for the latch file.
    pub latched: AtomicBool,
}

/// Whether `path` says an e-stop is latched (it exists). A path that cannot be examined for
/// another reason than its absence also reads as latched: the safe answer.
pub fn latch_file_set(path: &Path) -> bool {
    match std::fs::symlink_metadata(path) {
        Ok(_) => true,
        Err(e) => e.kind() != std::io::ErrorKind::NotFound,
    }
}

/// Creates (latched) or removes (released) the latch file. Never follows a symlink: a link
/// at `path` is left alone and reported.
pub fn write_latch_file(path: &Path, latched: bool) -> std::io::Result<()> {
    if latched {
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .custom_flags(libc::O_NOFOLLOW)
            .open(path)?;
        writeln!(
            f,
            "software e-stop latched (monotonic {} ns); release: apf estop --release",
            monotonic_ns()
        )
    } else {
        match std::fs::remove_file(path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
            _ => Ok(()),
        }
    }
}

/// Judges `cmd` and hands an accepted one to the tick through `tx`; a refused one, or one
/// the full queue drops, is counted in `shared.rejected`. Logs either way.
fn pass_on(cmd: &OperatorCommand, max_age_ns: u64, tx: &mut rtrb::Producer<u32>, shared: &Shared) {
    match judge(cmd, monotonic_ns(), max_age_ns) {
        Ok(code) => {
            if tx.push(code).is_err() {
                // The tick drains every 2 ms; 64 queued means it is
                // not running. Counted and logged.
                shared.rejected.fetch_add(1, Ordering::Relaxed);
                tracing::error!(
                    "operator command {code} dropped: the tick is not \
                         draining its queue"
                );
            } else {
                tracing::info!(
                    "operator command {} from publisher {:#x}",
                    operator_commands::name(code),
                    cmd.header.publisher.0
                );
            }
        }
        Err(why) => {
            shared.rejected.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(
                "operator command refused ({why:?}) from publisher \
                     {:#x}",
                cmd.header.publisher.0
            );
        }
    }
}

/// The e-stop latch file (if any) and what was last written to it.
struct LatchFile {
    path: Option<PathBuf>,
    written: bool,
}

impl LatchFile {
    /// Writes `latched` to the file when it changed (retried on the next call if it failed).
    fn follow(&mut self, latched: bool) {
        if let Some(path) = &self.path
            && latched != self.written
        {
            match write_latch_file(path, latched) {
                Ok(()) => {
                    self.written = latched;
                    tracing::info!(
                        "e-stop {} ({})",
                        if latched { "latched" } else { "released" },
                        path.display()
                    );
                }
                Err(e) => tracing::error!("e-stop latch file {}: {e} (retrying)", path.display()),
            }
        }
    }
}

/// The thread that owns the operator command subscriber; stops when dropped.
#[derive(Debug)]
pub struct Listener {
    shared: Arc<Shared>,
    _thread: Background,
}

impl Listener {
    /// Starts the listener with its own bus node on `root`, a helper thread off the tick's
    /// core (`crate::listener::spawn_helper`), and returns with the consumer end the tick
    /// drains once it has subscribed. `max_age_ns` is the command age limit; `latch_file` the
    /// e-stop latch file, if any; `peers` the processes whose commands are believed (`None`:
    /// every publisher's). Spawn it after the tick's thread was pinned, so its core is known.
    pub fn spawn(
        root: &str,
        max_age_ns: u64,
        latch_file: Option<PathBuf>,
        latched_at_start: bool,
        peers: Option<Arc<Peers>>,
    ) -> anyhow::Result<(Listener, rtrb::Consumer<u32>)> {
        let shared = Arc::new(Shared::default());
        shared.latched.store(latched_at_start, Ordering::Relaxed);
        let (mut tx, rx) = rtrb::RingBuffer::<u32>::new(64);
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
        let thread = {
            let (shared, root) = (shared.clone(), root.to_string());
            crate::listener::spawn_helper("operator-listener", move |stop| {
                let (sub, _bus) = match Bus::new(&root, "control-operator").and_then(|bus| {
                    Ok((bus.operator_command()?.subscriber(16)?.trusting(peers), bus))
                }) {
                    Ok(s) => s,
                    Err(e) => {
                        let _ = ready_tx.send(Err(e.to_string()));
                        return;
                    }
                };
                let _ = ready_tx.send(Ok(()));
                let mut latch = LatchFile {
                    path: latch_file,
                    written: latched_at_start,
                };
                while !Background::stopping(stop) {
                    while let Ok(Some(cmd)) = sub.recv() {
                        pass_on(&cmd, max_age_ns, &mut tx, &shared);
                    }
                    let dropped = sub.rejected().total();
                    if dropped != shared.dropped.swap(dropped, Ordering::Relaxed) {
                        tracing::warn!(
                            "operator commands dropped unread so far: {dropped} (from a process \
                             outside the set, in another layout, or replayed)"
                        );
                    }
                    latch.follow(shared.latched.load(Ordering::Relaxed));
                    std::thread::sleep(LISTENER_POLL);
                }
            })
            .context("starting the operator command listener thread")?
        };
        ready_rx
            .recv()
            .context("the operator command listener thread ended before it subscribed")?
            .map_err(|e| anyhow::anyhow!("the operator command listener cannot subscribe: {e}"))?;
        Ok((
            Listener {
                shared,
                _thread: thread,
            },
            rx,
        ))
    }

    /// What the tick shares with the thread.
    pub fn shared(&self) -> &Shared {
        &self.shared
    }

    /// The same, for another thread that refuses commands (the operator socket's).
    pub fn counts(&self) -> Arc<Shared> {
        self.shared.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd(command: u32, stamp_ns: u64) -> OperatorCommand {
        let mut c = OperatorCommand {
            command,
            ..Default::default()
        };
        c.header.sample_time_ns = stamp_ns;
        c
    }

    const NOW: u64 = 10_000_000_000;
    const MAX: u64 = 500_000_000;

    #[test]
    fn fresh_commands_pass_and_stale_or_future_enables_do_not() {
        use operator_commands::*;
        assert_eq!(judge(&cmd(ENABLE, NOW - 1_000), NOW, MAX), Ok(ENABLE));
        assert_eq!(
            judge(&cmd(ESTOP_RELEASE, NOW - 1_000), NOW, MAX),
            Ok(ESTOP_RELEASE)
        );
        assert_eq!(
            judge(&cmd(ENABLE, NOW - 600_000_000), NOW, MAX),
            Err(Refusal::TooOld {
                age_ns: 600_000_000
            })
        );
        assert_eq!(
            judge(&cmd(ENABLE, NOW + 3_600_000_000_000), NOW, MAX),
            Err(Refusal::FutureStamp)
        );
        assert_eq!(
            judge(&cmd(ESTOP_RELEASE, NOW + 5_000_000), NOW, MAX),
            Err(Refusal::FutureStamp)
        );
    }

    #[test]
    fn an_estop_is_taken_whatever_its_stamp_but_not_in_another_layout() {
        use operator_commands::*;
        assert_eq!(judge(&cmd(ESTOP, 0), NOW, MAX), Ok(ESTOP));
        assert_eq!(judge(&cmd(ESTOP, u64::MAX), NOW, MAX), Ok(ESTOP));
        let mut other = cmd(ESTOP, NOW);
        other.header.layout_version = LAYOUT_VERSION + 1;
        assert_eq!(
            judge(&other, NOW, MAX),
            Err(Refusal::LayoutVersion(LAYOUT_VERSION + 1))
        );
        assert_eq!(judge(&cmd(0, NOW), NOW, MAX), Err(Refusal::UnknownCode(0)));
        assert_eq!(
            judge(&cmd(99, NOW), NOW, MAX),
            Err(Refusal::UnknownCode(99))
        );
    }

    #[test]
    fn the_latch_file_is_set_and_cleared_and_a_symlink_is_never_followed() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("estop");
        assert!(!latch_file_set(&path));
        write_latch_file(&path, true).unwrap();
        assert!(latch_file_set(&path));
        write_latch_file(&path, true).unwrap();
        write_latch_file(&path, false).unwrap();
        assert!(!latch_file_set(&path));
        write_latch_file(&path, false).unwrap();
        // A symlink planted at the path: writing through it is refused, its target untouched.
        let target = dir.path().join("precious");
        std::fs::write(&target, "keep").unwrap();
        std::os::unix::fs::symlink(&target, &path).unwrap();
        assert!(write_latch_file(&path, true).is_err());
        assert_eq!(std::fs::read_to_string(&target).unwrap(), "keep");
        // It still reads as latched: present.
        assert!(latch_file_set(&path));
    }
}
