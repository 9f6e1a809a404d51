//! A running `apf up` the test watches on its own bus: start it, wait for control's states,
//! run `apf` against it, find and kill its processes, stop it in order and read its report.

use shm_types::{Bus, ControlStatus, Subscriber};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output};
use std::time::{Duration, Instant};

/// The `apf` under test.
pub const APF: &str = env!("CARGO_BIN_EXE_apf");

/// A set's watchdog: how long any wait on it lasts before the test fails with its logs.
pub const WATCHDOG: Duration = Duration::from_secs(60);

/// A running `apf up` with a watcher on its bus.
pub struct Set {
    child: Option<Child>,
    /// The set's bus root.
    pub bus: String,
    /// Its run folder (pids, logs, recordings).
    pub run_dir: PathBuf,
    report: PathBuf,
    /// Control's status, newest first.
    pub status: Subscriber<ControlStatus>,
    /// The test's own node on the set's bus (outside the set: a stranger to it).
    pub node: Bus,
    /// Holds the run folder (`None` once [`Set::finish_keeping_files`] handed it out).
    dir: Option<tempfile::TempDir>,
}

impl Set {
    /// `apf up` of the built-in simulator manifest on bus `apf-<tag>-<pid>`.
    pub fn start(tag: &str) -> Set {
        Set::start_with(tag, |_| None, 120)
    }

    /// `apf up MANIFEST` on bus `apf-<tag>-<pid>`, the manifest written by `manifest` into the
    /// test's folder (`None`: the built-in one); `duration_s` is only a backstop, the test
    /// ends the set with [`Set::finish`].
    pub fn start_with(
        tag: &str,
        manifest: impl FnOnce(&Path) -> Option<PathBuf>,
        duration_s: u32,
    ) -> Set {
        let dir = tempfile::tempdir().unwrap();
        let manifest = manifest(dir.path());
        let run_dir = dir.path().join("run");
        let report = dir.path().join("report.json");
        let bus = format!("apf-{tag}-{}", std::process::id());
        let node = Bus::new(&bus, &format!("{tag}-test")).unwrap();
        let status = node.control_status().unwrap().subscriber(1).unwrap();
        let mut up = Command::new(APF);
        up.arg("up");
        if let Some(m) = &manifest {
            up.arg(m);
        }
        let child = up
            .args(["--duration", &duration_s.to_string(), "--bus", &bus])
            .arg("--report")
            .arg(&report)
            .arg("--run-dir")
            .arg(&run_dir)
            .spawn()
            .expect("apf starts");
        Set {
            child: Some(child),
            bus,
            run_dir,
            report,
            status,
            node,
            dir: Some(dir),
        }
    }

    /// The tails of the set's logs, for a failure's message.
    pub fn logs(&self) -> String {
        super::logs_of(&self.run_dir)
    }

    /// Control's newest status, if any arrived.
    pub fn latest(&self) -> Option<ControlStatus> {
        self.status.latest().ok().flatten()
    }

    /// Waits (watchdog) for a status that satisfies `pred`.
    pub fn wait_for(&self, what: &str, pred: impl Fn(&ControlStatus) -> bool) -> ControlStatus {
        let started = Instant::now();
        let mut last = None;
        loop {
            if let Some(s) = self.latest() {
                if pred(&s) {
                    return s;
                }
                last = Some(s);
            }
            assert!(
                started.elapsed() < WATCHDOG,
                "watchdog: no {what} within {WATCHDOG:?}; last status {:?}\n{}",
                last.map(|s| (s.state(), s.reason(), s.estop_latched)),
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// `apf ARGS --bus BUS` against the set.
    pub fn apf(&self, args: &[&str]) -> Output {
        super::apf_on_bus(&self.bus, args)
    }

    /// The pid `apf up` registered for `name` (its first word: the file may say more).
    pub fn pid(&self, name: &str) -> i32 {
        self.registered(name)
            .unwrap_or_else(|why| panic!("{why}\n{}", self.logs()))
    }

    fn registered(&self, name: &str) -> Result<i32, String> {
        let f = self.run_dir.join(format!("pids/{name}.pid"));
        let text = std::fs::read_to_string(&f).map_err(|e| format!("{}: {e}", f.display()))?;
        text.split_whitespace()
            .next()
            .and_then(|w| w.parse().ok())
            .ok_or_else(|| format!("{}: no pid in {text:?}", f.display()))
    }

    /// `kill -9` the process `name`, then waits (watchdog) until the supervisor has started
    /// another.
    pub fn kill(&self, name: &str) {
        let pid = self.pid(name);
        // SAFETY: kill(2) on a pid our child registered for its own child.
        assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0, "kill {name}");
        let started = Instant::now();
        while self
            .registered(name)
            .ok()
            .is_none_or(|p| p == pid || !super::alive(p))
        {
            assert!(
                started.elapsed() < WATCHDOG,
                "{name} was not restarted\n{}",
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// The test's temporary folder (configs, the run folder, the report).
    pub fn dir(&self) -> &Path {
        self.dir.as_ref().expect("the set's folder").path()
    }

    /// Orderly stop (SIGINT), then the report.
    pub fn finish(self) -> serde_json::Value {
        self.finish_keeping_files().0
    }

    /// Like [`Set::finish`], and hands over the temporary folder so the run folder (logs, MCAP
    /// files, `adopted/`) can be read after the stop; it goes when the folder is dropped.
    pub fn finish_keeping_files(mut self) -> (serde_json::Value, tempfile::TempDir) {
        let mut child = self.child.take().unwrap();
        super::interrupt_set(&mut child, &self.run_dir, WATCHDOG);
        let text = std::fs::read_to_string(&self.report)
            .unwrap_or_else(|e| panic!("no report ({e})\n{}", self.logs()));
        let report = serde_json::from_str(&text).unwrap();
        (report, self.dir.take().expect("the set's folder"))
    }
}

impl Drop for Set {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}
