//! Who may publish into a process set's bus.
//!
//! iceoryx2 stamps every sample with the node of the process that sent it, and a node's id
//! carries that process's pid; a process cannot change it through the API. A set's processes
//! are listed in its run folder: `apf up` writes `{run_dir}/pids/<name>.pid` for each child it
//! starts, a hot-swap writes `{run_dir}/adopted/<name>.pid` for its candidate, and a systemd
//! unit written by `apf systemd` writes its own pid file after start. [`Peers`] holds those
//! pids; a [`crate::Subscriber`] given them ([`crate::Subscriber::trusting`]) drops and counts
//! every sample sent by any other process, whatever its header says about its publisher.
//!
//! This guards against a stray process of the bus's user (a probe, a second inference started
//! by hand, a test left running): it is not a boundary against a malicious one, which can
//! write the shared memory directly, nor against other users (the OS must keep them out).
//! Operator commands and swap requests come from the user's own `apf` commands, so their
//! subscribers do not use it.

use crate::Background;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::time::Duration;

/// Environment variable naming the set's run folder (set by `apf up`, `apf swap-policy` and
/// the systemd units for every process they start).
pub const RUN_DIR_ENV: &str = "APF_RUN_DIR";

/// Most processes a set lists at once.
pub const MAX_PEERS: usize = 64;

/// How often a [`PeerWatch`] reads the registries again.
pub const REFRESH: Duration = Duration::from_millis(20);

/// The set's pids, shared between the thread that reads the registries and the real-time
/// threads that check samples against them.
///
/// A reader never waits for the writer. A sequence lock would make it: the writer runs at
/// normal priority, and a real-time reader on its CPU that spins while a write is half done
/// holds off the very writer it waits for (every process on the simulator's core stalled
/// 80-130 ms that way in walks here, until the kernel let the writer run). So there are two
/// tables: the writer fills the one readers do not use, then makes it the one they use. A
/// reader scans the table in use and checks that no write began meanwhile (a second write
/// would refill the table it scanned); if one did, it scans the table now in use, which is
/// complete. Writes happen only when the set changes.
#[derive(Debug)]
pub struct Peers {
    /// Writes begun so far.
    writes: AtomicU64,
    /// The table readers use (0 or 1).
    active: AtomicU32,
    lens: [AtomicU32; 2],
    tables: [[AtomicU32; MAX_PEERS]; 2],
}

impl Default for Peers {
    fn default() -> Self {
        Peers {
            writes: AtomicU64::new(0),
            active: AtomicU32::new(0),
            lens: [AtomicU32::new(0), AtomicU32::new(0)],
            tables: std::array::from_fn(|_| std::array::from_fn(|_| AtomicU32::new(0))),
        }
    }
}

impl Peers {
    /// A table holding `pids` (at most [`MAX_PEERS`] are kept).
    pub fn with(pids: &[u32]) -> Peers {
        let p = Peers::default();
        p.set(pids);
        p
    }

    /// Replaces the set (a no-op when it is the same). One writer at a time (the
    /// [`PeerWatch`] thread); never blocks a reader.
    pub fn set(&self, pids: &[u32]) {
        let n = pids.len().min(MAX_PEERS);
        if self.pids() == pids[..n] {
            return;
        }
        let w = 1 - (self.active.load(Ordering::Acquire) as usize & 1);
        self.writes.fetch_add(1, Ordering::AcqRel);
        for (slot, pid) in self.tables[w].iter().zip(&pids[..n]) {
            slot.store(*pid, Ordering::Relaxed);
        }
        self.lens[w].store(n as u32, Ordering::Relaxed);
        self.active.store(w as u32, Ordering::Release);
    }

    /// Whether `pid` is one of the set's processes.
    pub fn contains(&self, pid: u32) -> bool {
        self.read(|slots| slots.iter().any(|p| p.load(Ordering::Relaxed) == pid))
    }

    /// The pids now in the table.
    pub fn pids(&self) -> Vec<u32> {
        self.read(|slots| slots.iter().map(|p| p.load(Ordering::Relaxed)).collect())
    }

    /// `f` over the table in use, as one complete write left it.
    fn read<R>(&self, f: impl Fn(&[AtomicU32]) -> R) -> R {
        loop {
            let before = self.writes.load(Ordering::Acquire);
            let a = self.active.load(Ordering::Acquire) as usize & 1;
            let n = (self.lens[a].load(Ordering::Relaxed) as usize).min(MAX_PEERS);
            let r = f(&self.tables[a][..n]);
            core::sync::atomic::fence(Ordering::Acquire);
            if self.writes.load(Ordering::Relaxed) == before {
                return r;
            }
        }
    }
}

/// The pids a run folder's registries list (`pids/*.pid`, `adopted/*.pid`), sorted, without
/// duplicates. Files that do not hold a pid are skipped; missing folders list nothing.
pub fn registered_pids(run_dir: &Path) -> Vec<u32> {
    let mut out = Vec::new();
    for sub in ["pids", "adopted"] {
        let Ok(rd) = std::fs::read_dir(run_dir.join(sub)) else {
            continue;
        };
        for e in rd.flatten() {
            let path = e.path();
            if path.extension().is_none_or(|x| x != "pid") {
                continue;
            }
            if let Some(pid) = std::fs::read_to_string(&path)
                .ok()
                .and_then(|s| s.trim().parse::<u32>().ok())
                .filter(|p| *p > 0)
            {
                out.push(pid);
            }
        }
    }
    out.sort_unstable();
    out.dedup();
    out
}

/// Keeps a [`Peers`] table up to date with a run folder, from a thread of its own (normal
/// priority: reading the folder can block), every [`REFRESH`]. The calling process is always
/// in it. Stops with the value.
#[derive(Debug)]
pub struct PeerWatch {
    peers: Arc<Peers>,
    run_dir: PathBuf,
    _thread: Background,
}

impl PeerWatch {
    /// Reads `run_dir` once (so the table is full when this returns) and starts the thread.
    pub fn start(run_dir: &Path) -> std::io::Result<PeerWatch> {
        PeerWatch::start_with(run_dir, || {})
    }

    /// Like [`PeerWatch::start`]; the thread first runs `on_start` (e.g. to move itself off
    /// a real-time loop's CPU).
    pub fn start_with(
        run_dir: &Path,
        on_start: impl FnOnce() + Send + 'static,
    ) -> std::io::Result<PeerWatch> {
        let peers = Arc::new(Peers::default());
        let me = std::process::id();
        let refresh = {
            let (peers, dir) = (peers.clone(), run_dir.to_path_buf());
            move || {
                let mut pids = registered_pids(&dir);
                if !pids.contains(&me) {
                    pids.push(me);
                }
                peers.set(&pids);
            }
        };
        refresh();
        let thread = Background::spawn("peer-watch", move |stop| {
            on_start();
            while !Background::stopping(stop) {
                std::thread::sleep(REFRESH);
                refresh();
            }
        })?;
        Ok(PeerWatch {
            peers,
            run_dir: run_dir.to_path_buf(),
            _thread: thread,
        })
    }

    /// From [`RUN_DIR_ENV`]; `None` when it is not set (a process run on its own, outside a
    /// set: then there is no list to check against).
    pub fn from_env() -> std::io::Result<Option<PeerWatch>> {
        PeerWatch::from_env_with(|| {})
    }

    /// [`PeerWatch::from_env`] with [`PeerWatch::start_with`]'s `on_start`.
    pub fn from_env_with(
        on_start: impl FnOnce() + Send + 'static,
    ) -> std::io::Result<Option<PeerWatch>> {
        match std::env::var_os(RUN_DIR_ENV) {
            Some(dir) if !dir.is_empty() => {
                PeerWatch::start_with(Path::new(&dir), on_start).map(Some)
            }
            _ => Ok(None),
        }
    }

    /// The table, for [`crate::Subscriber::trusting`].
    pub fn peers(&self) -> Arc<Peers> {
        self.peers.clone()
    }

    /// The run folder it reads.
    pub fn run_dir(&self) -> &Path {
        &self.run_dir
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicBool;

    #[test]
    fn the_table_holds_what_was_set_and_nothing_else() {
        let p = Peers::with(&[10, 20, 30]);
        assert!(p.contains(20));
        assert!(!p.contains(40));
        assert!(!p.contains(0), "an empty slot is not pid 0's");
        p.set(&[40]);
        assert!(p.contains(40) && !p.contains(10));
        assert_eq!(p.pids(), vec![40]);
        let many: Vec<u32> = (1..=100).collect();
        p.set(&many);
        assert_eq!(p.pids().len(), MAX_PEERS);
    }

    #[test]
    fn a_reader_does_not_wait_for_a_writer_stalled_halfway() {
        // The writer (normal priority) is preempted in the middle of a write, here for good:
        // a real-time reader must still answer at once, from the complete table.
        let p = Peers::with(&[10, 20]);
        let w = 1 - p.active.load(Ordering::Acquire) as usize;
        p.writes.fetch_add(1, Ordering::AcqRel);
        p.tables[w][0].store(99, Ordering::Relaxed);
        p.lens[w].store(1, Ordering::Relaxed);
        let (tx, rx) = std::sync::mpsc::channel();
        let p = Arc::new(p);
        let reader = {
            let p = p.clone();
            std::thread::spawn(move || {
                let _ = tx.send((p.contains(10), p.contains(99), p.pids()));
            })
        };
        let got = rx
            .recv_timeout(Duration::from_secs(10))
            .expect("the reader waited for the stalled writer");
        assert_eq!(got, (true, false, vec![10, 20]));
        reader.join().unwrap();
    }

    #[test]
    fn a_reader_never_sees_a_half_written_table() {
        // A writer flips between two tables; every read must be one of them, never a mix.
        let p = Arc::new(Peers::with(&[1, 2, 3]));
        let stop = Arc::new(AtomicBool::new(false));
        let writer = {
            let (p, stop) = (p.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut k = 0u32;
                while !stop.load(Ordering::Relaxed) {
                    if k.is_multiple_of(2) {
                        p.set(&[4, 5, 6, 7]);
                    } else {
                        p.set(&[1, 2, 3]);
                    }
                    k += 1;
                }
            })
        };
        for _ in 0..200_000 {
            let v = p.pids();
            assert!(v == [1, 2, 3] || v == [4, 5, 6, 7], "a mixed table: {v:?}");
        }
        stop.store(true, Ordering::Relaxed);
        writer.join().unwrap();
    }

    #[test]
    fn the_registries_of_a_run_folder_are_read_and_junk_is_skipped() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("pids")).unwrap();
        std::fs::create_dir_all(dir.path().join("adopted")).unwrap();
        std::fs::write(dir.path().join("pids/control.pid"), "1234\n").unwrap();
        std::fs::write(dir.path().join("pids/sim.pid"), "77").unwrap();
        std::fs::write(dir.path().join("pids/junk.pid"), "not a pid").unwrap();
        std::fs::write(dir.path().join("pids/zero.pid"), "0").unwrap();
        std::fs::write(dir.path().join("pids/notes.txt"), "999").unwrap();
        std::fs::write(dir.path().join("adopted/inference-1.pid"), "555\n").unwrap();
        assert_eq!(registered_pids(dir.path()), vec![77, 555, 1234]);
        assert!(registered_pids(&dir.path().join("missing")).is_empty());

        let watch = PeerWatch::start(dir.path()).unwrap();
        let peers = watch.peers();
        assert!(peers.contains(1234) && peers.contains(555));
        assert!(
            peers.contains(std::process::id()),
            "a process trusts itself"
        );
        assert!(!peers.contains(999));
        // A candidate registered later is in the table after the next refresh.
        std::fs::write(dir.path().join("adopted/inference-2.pid"), "999\n").unwrap();
        let t0 = std::time::Instant::now();
        while !peers.contains(999) {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "the new pid file was never read"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        // And one that left is dropped.
        std::fs::remove_file(dir.path().join("pids/control.pid")).unwrap();
        while peers.contains(1234) {
            assert!(t0.elapsed() < Duration::from_secs(10));
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}
