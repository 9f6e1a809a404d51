//! Who may publish into a process set's bus.
//!
//! iceoryx2 stamps every sample with the node of the process that sent it, and a node's id
//! carries that process's pid; a process cannot change it through the API. A set's processes
//! are listed in its run folder: `apf up` writes `{run_dir}/pids/<name>.pid` for each child it
//! starts, a hot-swap writes `{run_dir}/adopted/<name>.pid` for its candidate, and a systemd
//! unit written by `apf systemd` writes its own pid file after start. Each file names its
//! process by pid *and* start time ([`Registered`], `PID start=TICKS`), and goes when the
//! process exits (the supervisor on a child's exit, the swap tool for a candidate it stops or
//! an old process it replaced, a unit's `ExecStopPost=`). [`Peers`] holds the pids of the
//! entries whose process still runs with the recorded start time ([`registered_pids`]): a pid
//! reused by a later process is not the set's. A [`crate::Subscriber`] given them
//! ([`crate::Subscriber::trusting`]) drops and counts every sample sent by any other process,
//! whatever its header says about its publisher. Sensor inputs, actions, contracts, operator
//! commands and swap requests are all read that way; an operator's `apf enable`, `apf estop`
//! and the swap's request reach control through its operator socket, not the bus (see
//! `control::operator_socket`).
//!
//! This guards against a stray process of the bus's user (a probe, a second inference started
//! by hand, a test left running, a script publishing an enable): it is not a boundary against
//! a malicious one, which can write the shared memory directly, nor against other users (the
//! OS must keep them out). What a same-user process can still do, and what the OS enforces,
//! is written down in `services/control/README.md` ("Who may command the robot").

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

/// Field 22 of a `/proc/<pid>/stat` line: the process's start time, clock ticks after boot.
/// The second field (the command name) is in parentheses and may itself hold spaces and
/// parentheses, so the fields are counted from the text after the *last* `)`, which starts at
/// field 3 (the state). `None` for anything else.
pub fn stat_start_ticks(stat: &str) -> Option<u64> {
    let rest = &stat[stat.rfind(')')? + 1..];
    rest.split_whitespace().nth(22 - 3)?.parse().ok()
}

/// The start time of process `pid` now (see [`stat_start_ticks`]); `None` when there is no
/// such process or its stat cannot be read.
pub fn process_start_ticks(pid: u32) -> Option<u64> {
    if pid == 0 {
        return None;
    }
    stat_start_ticks(&std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?)
}

/// One entry of a set's registry: a process, named by its pid and its start time (a pid is
/// reused once its process is gone; the pair is not, until the machine reboots).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Registered {
    /// Its pid.
    pub pid: u32,
    /// Its start time ([`stat_start_ticks`]), as read when it was registered.
    pub start_ticks: u64,
}

impl Registered {
    /// The entry for the live process `pid` (`None` if there is none).
    pub fn of(pid: u32) -> Option<Registered> {
        Some(Registered {
            pid,
            start_ticks: process_start_ticks(pid)?,
        })
    }

    /// The pid file's text: `PID start=TICKS` and a newline. The start time is a `key=value`
    /// word, not a bare number, so a `kill $(cat x.pid)` by hand never signals it as a pid.
    pub fn to_text(self) -> String {
        format!("{} start={}\n", self.pid, self.start_ticks)
    }

    /// Reads [`Registered::to_text`]'s form back; `None` for anything else, a file with a
    /// bare pid included (it says nothing about which process held the pid).
    pub fn parse(text: &str) -> Option<Registered> {
        let mut words = text.split_whitespace();
        let pid = words.next()?.parse::<u32>().ok().filter(|p| *p > 0)?;
        let start_ticks = words.next()?.strip_prefix("start=")?.parse().ok()?;
        if words.next().is_some() {
            return None;
        }
        Some(Registered { pid, start_ticks })
    }

    /// Whether this process is still the one running under its pid (it lives and started
    /// when the entry says).
    pub fn is_live(self) -> bool {
        process_start_ticks(self.pid) == Some(self.start_ticks)
    }
}

/// The pid a pid file names, whether or not it records a start time (for tools that read a
/// pid to show or signal it; they check it themselves).
pub fn pid_in_file(text: &str) -> Option<u32> {
    text.split_whitespace()
        .next()?
        .parse()
        .ok()
        .filter(|p| *p > 0)
}

/// Registers the live process `pid` at `path` (`PID start=TICKS`, see [`Registered`]): the
/// file is written beside and renamed into place, so a reader never sees half of it.
pub fn write_pid_file(path: &Path, pid: u32) -> std::io::Result<Registered> {
    let entry = Registered::of(pid).ok_or_else(|| {
        std::io::Error::new(
            std::io::ErrorKind::NotFound,
            format!("no process {pid} to register"),
        )
    })?;
    let tmp = path.with_extension(format!("pid.{}.tmp", std::process::id()));
    std::fs::write(&tmp, entry.to_text())?;
    std::fs::rename(&tmp, path).inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })?;
    Ok(entry)
}

/// Removes the pid file at `path` if it still names `pid` (a process that exited: its entry
/// goes; one that someone else rewrote meanwhile, a restart or a swap, stays). Whether it was
/// removed.
pub fn remove_pid_file_of(path: &Path, pid: u32) -> bool {
    let names_it = std::fs::read_to_string(path)
        .ok()
        .and_then(|t| pid_in_file(&t))
        == Some(pid);
    names_it && std::fs::remove_file(path).is_ok()
}

/// The entries a run folder's registries list (`pids/*.pid`, `adopted/*.pid`), as written.
/// Files that do not hold an entry are skipped; missing folders list nothing.
pub fn registered(run_dir: &Path) -> Vec<Registered> {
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
            if let Some(r) = std::fs::read_to_string(&path)
                .ok()
                .and_then(|s| Registered::parse(&s))
            {
                out.push(r);
            }
        }
    }
    out
}

/// The pids of the run folder's registered processes that are still the processes they were
/// registered as ([`Registered::is_live`]: a pid now held by another process, one that
/// started later, is left out), sorted, without duplicates.
pub fn registered_pids(run_dir: &Path) -> Vec<u32> {
    let mut out: Vec<u32> = registered(run_dir)
        .into_iter()
        .filter(|r| r.is_live())
        .map(|r| r.pid)
        .collect();
    out.sort_unstable();
    out.dedup();
    out
}

/// Keeps a [`Peers`] table up to date with a run folder, from a thread of its own (normal
/// priority: reading the folder and `/proc` can block), every [`REFRESH`]: the table holds
/// [`registered_pids`], so an entry's start time is checked here, off every real-time path,
/// and a reader only compares pids. The calling process is always in it. Stops with the
/// value.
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

    /// A child that lives until killed, and its registry entry.
    fn sleeper() -> (std::process::Child, Registered) {
        let child = std::process::Command::new("sleep")
            .arg("60")
            .spawn()
            .unwrap();
        let r = Registered::of(child.id()).expect("a live child has a start time");
        (child, r)
    }

    fn end(mut child: std::process::Child) {
        let _ = child.kill();
        let _ = child.wait();
    }

    #[test]
    fn the_start_time_is_field_22_whatever_the_command_name_holds() {
        let tail = "S 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18 424242 19 20 21";
        assert_eq!(
            stat_start_ticks(&format!("77 (sleep) {tail}")),
            Some(424242)
        );
        // A name with spaces and parentheses, even one that looks like the fields after it.
        assert_eq!(
            stat_start_ticks(&format!("77 (a) b (c d) S 1 2 3) {tail}\n")),
            Some(424242)
        );
        assert_eq!(stat_start_ticks(&format!("77 () {tail}")), Some(424242));
        assert_eq!(stat_start_ticks("77 (x) S 1 2"), None, "too short");
        assert_eq!(stat_start_ticks(&format!("77 x {tail}")), None, "no ')'");
        assert_eq!(stat_start_ticks(""), None);
        let junk = tail.replace("424242", "-5");
        assert_eq!(stat_start_ticks(&format!("77 (x) {junk}")), None);
        // The real thing: this process, and the same answer twice.
        let me = process_start_ticks(std::process::id()).expect("our own stat");
        assert_eq!(process_start_ticks(std::process::id()), Some(me));
        assert_eq!(process_start_ticks(0), None);
    }

    #[test]
    fn a_pid_file_records_the_start_time_and_only_that_form_is_an_entry() {
        let r = Registered {
            pid: 1234,
            start_ticks: 98765,
        };
        assert_eq!(r.to_text(), "1234 start=98765\n");
        assert_eq!(Registered::parse(&r.to_text()), Some(r));
        assert_eq!(Registered::parse("1234 start=98765"), Some(r));
        for junk in [
            "1234\n",
            "1234 98765",
            "0 start=5",
            "x start=5",
            "1234 start=",
            "1234 start=5 more",
            "",
        ] {
            assert_eq!(Registered::parse(junk), None, "{junk:?}");
        }
        assert_eq!(pid_in_file("1234 start=98765\n"), Some(1234));
        assert_eq!(pid_in_file("1234\n"), Some(1234));
        assert_eq!(pid_in_file("0"), None);
    }

    #[test]
    fn a_registered_pid_whose_start_time_differs_is_not_trusted() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("pids")).unwrap();
        let (child, r) = sleeper();
        let file = dir.path().join("pids/inference.pid");
        assert_eq!(write_pid_file(&file, child.id()).unwrap(), r);
        assert_eq!(registered_pids(dir.path()), vec![r.pid]);
        // The same pid, as if another process had held it when the file was written (or the
        // pid was reused since): not the set's.
        let other = Registered {
            start_ticks: r.start_ticks + 1,
            ..r
        };
        std::fs::write(&file, other.to_text()).unwrap();
        assert!(!other.is_live());
        assert_eq!(registered_pids(dir.path()), Vec::<u32>::new());
        // A bare pid says nothing about which process held it: not trusted either.
        std::fs::write(&file, format!("{}\n", r.pid)).unwrap();
        assert_eq!(registered_pids(dir.path()), Vec::<u32>::new());
        // Registered again: trusted again; and once it exits, no longer.
        write_pid_file(&file, child.id()).unwrap();
        assert_eq!(registered_pids(dir.path()), vec![r.pid]);
        end(child);
        assert!(!r.is_live());
        assert_eq!(registered_pids(dir.path()), Vec::<u32>::new());
        assert!(write_pid_file(&file, r.pid).is_err(), "no such process");
    }

    #[test]
    fn an_exited_process_entry_is_removed_and_a_rewritten_one_kept() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("control.pid");
        let (a, ra) = sleeper();
        let (b, rb) = sleeper();
        write_pid_file(&file, ra.pid).unwrap();
        // Someone else's pid is not this entry's: left alone.
        assert!(!remove_pid_file_of(&file, rb.pid));
        assert!(file.exists());
        // A restart rewrote it for b before a's exit was noticed: b's entry stays.
        write_pid_file(&file, rb.pid).unwrap();
        assert!(!remove_pid_file_of(&file, ra.pid));
        assert!(remove_pid_file_of(&file, rb.pid));
        assert!(!file.exists());
        assert!(!remove_pid_file_of(&file, rb.pid), "already gone");
        // No temporary file is left beside it.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        end(a);
        end(b);
    }

    #[test]
    fn the_registries_of_a_run_folder_are_read_and_junk_is_skipped() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("pids")).unwrap();
        std::fs::create_dir_all(dir.path().join("adopted")).unwrap();
        let (control, rc) = sleeper();
        let (sim, rs) = sleeper();
        let (cand, rn) = sleeper();
        let (later, rl) = sleeper();
        write_pid_file(&dir.path().join("pids/control.pid"), rc.pid).unwrap();
        std::fs::write(dir.path().join("pids/sim.pid"), rs.to_text()).unwrap();
        std::fs::write(dir.path().join("pids/junk.pid"), "not a pid").unwrap();
        std::fs::write(dir.path().join("pids/zero.pid"), "0 start=1").unwrap();
        std::fs::write(dir.path().join("pids/notes.txt"), rl.to_text()).unwrap();
        write_pid_file(&dir.path().join("adopted/inference-1.pid"), rn.pid).unwrap();
        let mut want = vec![rc.pid, rs.pid, rn.pid];
        want.sort_unstable();
        assert_eq!(registered_pids(dir.path()), want);
        assert!(registered_pids(&dir.path().join("missing")).is_empty());

        let watch = PeerWatch::start(dir.path()).unwrap();
        let peers = watch.peers();
        assert!(peers.contains(rc.pid) && peers.contains(rn.pid));
        assert!(
            peers.contains(std::process::id()),
            "a process trusts itself"
        );
        assert!(!peers.contains(rl.pid));
        // A candidate registered later is in the table after the next refresh.
        write_pid_file(&dir.path().join("adopted/inference-2.pid"), rl.pid).unwrap();
        let t0 = std::time::Instant::now();
        while !peers.contains(rl.pid) {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "the new pid file was never read"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        // One whose file went is dropped.
        std::fs::remove_file(dir.path().join("pids/control.pid")).unwrap();
        while peers.contains(rc.pid) {
            assert!(t0.elapsed() < Duration::from_secs(10));
            std::thread::sleep(Duration::from_millis(5));
        }
        // And one that exited while its file stayed is dropped too (its pid may be reused).
        end(sim);
        while peers.contains(rs.pid) {
            assert!(t0.elapsed() < Duration::from_secs(10));
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(peers.contains(rn.pid), "the others stay");
        for c in [control, cand, later] {
            end(c);
        }
    }
}
