//! `apf systemd MANIFEST --out DIR` on the built-in sim manifest: every unit parses, has the
//! keys the robot needs (pinning, FIFO, memory locking, RemoveIPC=no, restart policy, bus,
//! the unprivileged user and the folders systemd makes for it), is ordered after the
//! previous process, and `systemd-analyze verify` (when installed) has nothing to say about
//! it. Then systemd itself starts the units (as PID 1 of namespaces of their own; skipped,
//! saying why, where that cannot be done), and the set comes up, survives a killed
//! inference, damped until enabled, and stops damped.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

const APF: &str = env!("CARGO_BIN_EXE_apf");

/// section -> key -> values (a key may repeat).
type Unit = BTreeMap<String, BTreeMap<String, Vec<String>>>;

fn parse_unit(path: &Path) -> Unit {
    let text = std::fs::read_to_string(path).unwrap();
    let mut unit = Unit::new();
    let mut section = None;
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') || line.starts_with(';') {
            continue;
        }
        if let Some(s) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
            section = Some(s.to_string());
            unit.entry(s.to_string()).or_default();
            continue;
        }
        let (k, v) = line
            .split_once('=')
            .unwrap_or_else(|| panic!("{}:{}: not key=value: {line}", path.display(), n + 1));
        let s = section
            .clone()
            .unwrap_or_else(|| panic!("{}:{}: key outside a section", path.display(), n + 1));
        unit.get_mut(&s)
            .unwrap()
            .entry(k.to_string())
            .or_default()
            .push(v.to_string());
    }
    unit
}

fn one<'u>(u: &'u Unit, section: &str, key: &str) -> &'u str {
    let v = u
        .get(section)
        .and_then(|s| s.get(key))
        .unwrap_or_else(|| panic!("no {section}.{key} in {u:#?}"));
    assert_eq!(v.len(), 1, "{section}.{key} given {} times", v.len());
    &v[0]
}

#[test]
fn units_for_the_sim_manifest_parse_and_carry_the_robot_settings() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("units");
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("manifests/sim.toml");
    let o = Command::new(APF)
        .arg("systemd")
        .arg(&manifest)
        .arg("--out")
        .arg(&out)
        .args(["--run-dir", "/run/apf/run", "--bus", "robot"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let names = ["logger", "sim", "sensing", "inference", "control"];
    let apf = Path::new(APF).canonicalize().unwrap();
    assert!(
        !String::from_utf8_lossy(&o.stderr).contains("WARNING"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );

    for (i, name) in names.iter().enumerate() {
        let u = parse_unit(&out.join(format!("apf-{name}.service")));
        let exec = one(&u, "Service", "ExecStart");
        let words: Vec<&str> = exec.split_whitespace().collect();
        assert_eq!(Path::new(words[0]), apf, "absolute apf path: {exec}");
        assert_eq!(words[1..3], ["service", name], "{exec}");
        assert!(!exec.contains('{'), "unresolved substitution: {exec}");
        assert_eq!(one(&u, "Service", "LimitMEMLOCK"), "infinity");
        assert_eq!(one(&u, "Service", "LimitRTPRIO"), "99");
        assert_eq!(one(&u, "Service", "RemoveIPC"), "no");
        assert_eq!(one(&u, "Service", "Restart"), "on-failure");
        assert_eq!(one(&u, "Service", "RestartSec"), "200ms");
        let env = &u["Service"]["Environment"];
        assert!(env.contains(&"APF_BUS=robot".to_string()), "{env:?}");
        assert!(
            env.contains(&"APF_RUN_DIR=/run/apf/run".to_string()),
            "{env:?}"
        );
        // The bus's private folder, the one root's `apf` commands use too.
        assert!(
            env.contains(&"APF_RUNTIME_DIR=/run/apf".to_string()),
            "{env:?}"
        );
        assert_eq!(one(&u, "Install", "WantedBy"), "apf.target");
        // Unprivileged unless root is asked for by name; its output in the journal.
        assert_eq!(one(&u, "Service", "User"), "apf");
        assert_eq!(one(&u, "Service", "StandardError"), "journal");
        assert_eq!(
            one(&u, "Service", "SyslogIdentifier"),
            format!("apf-{name}")
        );
        // Each unit lists itself in the set's registry first, pid and start time, and takes
        // itself out when it stops (shm_types::trust; the script is run below).
        let post = &u["Service"]["ExecStartPost"];
        assert!(
            post[0].starts_with("/bin/sh -c \"mkdir -p '/run/apf/run/pids' && ")
                && post[0].ends_with(&format!("'/run/apf/run/pids/{name}.pid'\"")),
            "{post:?}"
        );
        assert_eq!(
            one(&u, "Service", "ExecStopPost"),
            format!("/bin/rm -f /run/apf/run/pids/{name}.pid")
        );
        registers_like_apf_up(&post[0], "/run/apf/run/pids", name);
        if i == 0 {
            assert!(!u["Unit"].contains_key("After"));
        } else {
            let prev = format!("apf-{}.service", names[i - 1]);
            assert_eq!(one(&u, "Unit", "After"), prev);
            assert_eq!(one(&u, "Unit", "Wants"), prev);
        }
        // --cpu in the manifest: CPUAffinity= and --cpu on the command line agree.
        let cpu = one(&u, "Service", "CPUAffinity");
        assert!(exec.contains(&format!("--cpu {cpu}")), "{exec}");
        match u["Service"].get("CPUSchedulingPriority") {
            Some(p) => {
                assert_eq!(one(&u, "Service", "CPUSchedulingPolicy"), "fifo");
                assert!(exec.contains(&format!("--priority {}", p[0])), "{exec}");
            }
            None => assert!(!exec.contains("--priority"), "{exec}"),
        }
    }
    let control = parse_unit(&out.join("apf-control.service"));
    assert_eq!(one(&control, "Service", "CPUAffinity"), "1");
    assert_eq!(one(&control, "Service", "CPUSchedulingPriority"), "80");
    assert!(
        one(&control, "Service", "ExecStart").contains("--board /run/apf/run/dev/board"),
        "the run folder substitution"
    );
    let sim = parse_unit(&out.join("apf-sim.service"));
    let post = &sim["Service"]["ExecStartPost"];
    assert!(
        post.len() == 2 && post[1].contains("/run/apf/run/dev/ready"),
        "the sim's ready file gates the next unit, after its pid is listed: {post:?}"
    );
    let inference = parse_unit(&out.join("apf-inference.service"));
    assert_eq!(one(&inference, "Service", "CPUSchedulingPriority"), "50");
    let logger = parse_unit(&out.join("apf-logger.service"));
    assert!(!logger["Service"].contains_key("CPUSchedulingPolicy"));

    let target = parse_unit(&out.join("apf.target"));
    let wants: Vec<&str> = one(&target, "Unit", "Wants").split_whitespace().collect();
    let expected: Vec<String> = names.iter().map(|n| format!("apf-{n}.service")).collect();
    assert_eq!(wants, expected);

    // systemd's own parser, when this machine has it: it prints a line naming the file for
    // every unknown key, bad value or missing executable (its exit code stays 0 for some).
    if let Some(complaints) = verify_complaints(&out) {
        assert!(
            complaints.is_empty(),
            "systemd-analyze verify complains: {complaints:?}"
        );
        eprintln!("systemd-analyze verify: no complaints");
    }
}

/// `systemd-analyze verify` on the units in `out`: every line it prints about them, or None
/// when this machine has no systemd-analyze.
/// Runs a unit's registering `ExecStartPost=` line (as systemd would hand it to the shell,
/// `$MAINPID` set) for a live process whose command name holds spaces and parentheses, with
/// its folder `pids` moved to a scratch one: the file it leaves must be the entry `apf up`
/// writes for that process (`shm_types::trust::Registered`), and nothing else beside it.
fn registers_like_apf_up(line: &str, pids: &str, name: &str) {
    let script = line
        .strip_prefix("/bin/sh -c \"")
        .and_then(|l| l.strip_suffix('"'))
        .unwrap_or_else(|| panic!("not one quoted sh -c word: {line}"));
    // systemd's unquoting of the word: \" and \\ inside it, $$ and %% for a $ and a %.
    let script = script
        .replace("\\\"", "\"")
        .replace("\\\\", "\\")
        .replace("$$", "$")
        .replace("%%", "%");
    let scratch = tempfile::tempdir().unwrap();
    let dir = scratch.path().join("pids");
    let script = script.replace(pids, &dir.display().to_string());
    assert!(!script.contains(pids), "{script}");
    // `sleep` under a name that looks like the stat fields after it.
    let odd = scratch.path().join("a) b (c");
    std::fs::copy("/bin/sleep", &odd).unwrap();
    let mut child = Command::new(&odd).arg("30").spawn().unwrap();
    let o = Command::new("/bin/sh")
        .args(["-c", &script])
        .env("MAINPID", child.id().to_string())
        .output()
        .unwrap();
    let text = std::fs::read_to_string(dir.join(format!("{name}.pid")));
    let want = shm_types::trust::Registered::of(child.id());
    let _ = child.kill();
    let _ = child.wait();
    assert!(o.status.success(), "{script}: {o:?}");
    let got = shm_types::trust::Registered::parse(&text.unwrap());
    assert!(want.is_some());
    assert_eq!(got, want, "{script}");
    assert_eq!(
        std::fs::read_dir(&dir).unwrap().count(),
        1,
        "a temporary file is left"
    );
}

fn verify_complaints(out: &Path) -> Option<Vec<String>> {
    let files: Vec<_> = std::fs::read_dir(out)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    let v = match Command::new("systemd-analyze")
        .arg("verify")
        .args(&files)
        .current_dir(out)
        .output()
    {
        Ok(v) => v,
        Err(e) => {
            eprintln!("SKIP systemd-analyze verify: not available here ({e})");
            return None;
        }
    };
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&v.stdout),
        String::from_utf8_lossy(&v.stderr)
    );
    Some(
        text.lines()
            .filter(|l| l.contains(&out.display().to_string()) || l.contains("apf-"))
            .map(str::to_string)
            .collect(),
    )
}

#[test]
fn units_for_an_unprivileged_user_drop_root_and_own_the_bus_folders() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("units");
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("manifests/sim.toml");
    let o = Command::new(APF)
        .arg("systemd")
        .arg(&manifest)
        .arg("--out")
        .arg(&out)
        .args(["--bus", "robot", "--user", "apfrobot"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(
        stderr.contains(
            "sudo -u apfrobot env APF_RUNTIME_DIR=/run/apf APF_RUN_DIR=/run/apf/run apf estop \
             --bus robot"
        ),
        "the operator is told how to reach the bus: {stderr}"
    );
    for name in ["logger", "sim", "sensing", "inference", "control"] {
        let u = parse_unit(&out.join(format!("apf-{name}.service")));
        assert_eq!(one(&u, "Service", "User"), "apfrobot");
        assert_eq!(one(&u, "Service", "SupplementaryGroups"), "dialout input");
        assert_eq!(one(&u, "Service", "NoNewPrivileges"), "yes");
        assert_eq!(one(&u, "Service", "RuntimeDirectory"), "apf apf/run");
        assert_eq!(one(&u, "Service", "RuntimeDirectoryMode"), "0700");
        assert_eq!(one(&u, "Service", "RuntimeDirectoryPreserve"), "yes");
        assert!(!u["Service"].contains_key("ExecStartPre"), "{u:#?}");
    }
    if let Some(complaints) = verify_complaints(&out) {
        assert!(
            complaints.is_empty(),
            "systemd-analyze verify: {complaints:?}"
        );
    }
    // A name that is not one, and folders systemd would not make, are refused before any
    // file is written.
    for bad in [
        &["--user", "Robot\nUser=root"][..],
        &["--run-dir", "/tmp/apf-run"],
        &["--runtime-dir", "/var/lib/apf"],
    ] {
        let out = dir.path().join("refused");
        let o = Command::new(APF)
            .arg("systemd")
            .arg(&manifest)
            .arg("--out")
            .arg(&out)
            .args(bad)
            .output()
            .unwrap();
        assert!(!o.status.success(), "{bad:?} accepted");
        assert!(
            String::from_utf8_lossy(&o.stderr).contains(bad[0]),
            "{}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(!out.exists(), "{bad:?}: units written anyway");
    }
    // Root only by name, with a warning; the folders are private all the same.
    let out = dir.path().join("root");
    let o = Command::new(APF)
        .arg("systemd")
        .arg(&manifest)
        .arg("--out")
        .arg(&out)
        .args(["--user", "root"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("WARNING: --user root"), "{stderr}");
    let u = parse_unit(&out.join("apf-control.service"));
    assert!(!u["Service"].contains_key("User"), "{u:#?}");
    assert!(!u["Service"].contains_key("SupplementaryGroups"), "{u:#?}");
    assert_eq!(one(&u, "Service", "RuntimeDirectoryMode"), "0700");
}

// ---------------------------------------------------------------------------------------
// The units under systemd itself.
//
// systemd 252 runs as PID 1 of its own pid, mount, cgroup, UTS, IPC and network namespaces
// (`unshare --pid --mount --cgroup --uts --ipc --net --fork --mount-proc`), in a cgroup2
// folder of its own, with a private /run, /dev/shm, /var/lib, /var/log, account files that
// hold the set's user, /proc/sys read-only and a unit path (`SYSTEMD_UNIT_PATH`) of only the
// generated units, stand-ins for sysinit/basic/shutdown.target and journald. The test then
// does what an operator does, with `systemctl` inside the namespaces: start apf.target,
// `apf enable` as the set's user, and it kills inference and stops the set.

/// Set by the boot test for [`watch_control_status`], which it runs inside the namespaces.
const WATCH_ENV: &str = "APF_SYSTEMD_TEST_WATCH";

/// Not a test of its own: a helper the boot test runs as the set's user inside the
/// namespaces (the bus is that user's, in its private folder). It prints control's safety
/// state and reason each time they change, until it is killed; without its variable it
/// does nothing.
#[test]
fn watch_control_status() {
    use std::io::Write;
    let Ok(bus) = std::env::var(WATCH_ENV) else {
        return;
    };
    let b = shm_types::Bus::new(&bus, "systemd-test-watch").expect("the set's bus opens");
    let sub = b.control_status().unwrap().subscriber(64).unwrap();
    let mut last: Option<(String, String)> = None;
    let started = std::time::Instant::now();
    // Watchdog: the boot test kills it long before.
    while started.elapsed() < std::time::Duration::from_secs(600) {
        while let Ok(Some(s)) = sub.recv() {
            let now = (s.state().name().to_string(), s.reason().name().to_string());
            if last.as_ref() != Some(&now) {
                let mut out = std::io::stdout().lock();
                let _ = writeln!(out, "state: {} {}", now.0, now.1);
                let _ = out.flush();
                last = Some(now);
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
}

/// Set by the boot test for [`list_registered_pids`]: the run folder.
const PIDS_ENV: &str = "APF_SYSTEMD_TEST_PIDS";

/// Not a test of its own: a helper the boot test runs inside the namespaces, where the pids
/// the units registered are pids. It prints the live registered pids of the run folder its
/// variable names (`shm_types::trust::registered_pids`), as the set's processes trust them;
/// without its variable it does nothing.
#[test]
fn list_registered_pids() {
    let Some(run_dir) = std::env::var_os(PIDS_ENV) else {
        return;
    };
    let pids = shm_types::trust::registered_pids(Path::new(&run_dir));
    let words: Vec<String> = pids.iter().map(u32::to_string).collect();
    println!("pids: {}", words.join(" "));
}

/// The namespaces with systemd as their PID 1; killed (and its cgroup removed) on drop.
struct Manager {
    dir: PathBuf,
    unshare: std::process::Child,
    pid1: i32,
    cgroup: PathBuf,
    watcher: Option<std::process::Child>,
}

impl Manager {
    /// A command run inside the namespaces, as root.
    fn inside(&self, program: &str) -> Command {
        let mut c = Command::new("nsenter");
        c.arg(format!("--target={}", self.pid1))
            .args([
                "--mount", "--pid", "--cgroup", "--uts", "--ipc", "--net", "--",
            ])
            .arg(program);
        c
    }

    /// `systemctl ARGS` inside; its output, and whether it succeeded.
    fn systemctl(&self, args: &[&str]) -> (bool, String) {
        let o = self
            .inside("timeout")
            .args(["120", "systemctl", "--no-pager"])
            .args(args)
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        (o.status.success(), text.trim().to_string())
    }

    fn show(&self, unit: &str, property: &str) -> String {
        self.systemctl(&["show", "--value", "-p", property, unit]).1
    }

    /// A path inside the namespaces' mount namespace, seen from here.
    fn path(&self, inside: &str) -> PathBuf {
        PathBuf::from(format!("/proc/{}/root{inside}", self.pid1))
    }

    /// What went wrong, for a failure message: the manager's own log, every unit's state and
    /// the journal's last lines.
    fn diagnosis(&self) -> String {
        let console = std::fs::read_to_string(self.dir.join("console")).unwrap_or_default();
        let tail: Vec<&str> = console.lines().rev().take(40).collect();
        let units = self.systemctl(&["list-units", "--all", "apf*"]).1;
        let journal = self
            .inside("journalctl")
            .args(["--no-pager", "-n", "80", "-o", "short-monotonic"])
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
            .unwrap_or_default();
        let states = std::fs::read_to_string(self.dir.join("states")).unwrap_or_default();
        let watch = std::fs::read_to_string(self.dir.join("watch.err")).unwrap_or_default();
        format!(
            "--- systemd's log (last lines)\n{}\n--- units\n{units}\n--- journal\n{journal}\n\
             --- control states\n{states}\n--- their watcher's errors\n{watch}",
            tail.into_iter().rev().collect::<Vec<_>>().join("\n")
        )
    }

    /// Waits (watchdog `secs`) until `pred` holds; panics with the diagnosis.
    fn wait_for(&self, what: &str, secs: u64, mut pred: impl FnMut() -> bool) {
        let started = std::time::Instant::now();
        while !pred() {
            if started.elapsed() > std::time::Duration::from_secs(secs) {
                panic!("never {what}\n{}", self.diagnosis());
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
    }

    /// The control states the watcher printed so far.
    fn states(&self) -> Vec<String> {
        std::fs::read_to_string(self.dir.join("states"))
            .unwrap_or_default()
            .lines()
            // The test harness's own line may come first on the same line.
            .filter_map(|l| l.split_once("state: "))
            .map(|(_, state)| state.trim_end().to_string())
            .collect()
    }

    /// The registered pids of the set's run folder, live ones only, as its processes (in
    /// the namespaces) see them; `test_inside` is this test binary's place there.
    fn registered_pids(&self, test_inside: &Path) -> Vec<u32> {
        let o = self
            .inside(&test_inside.display().to_string())
            .args(["--exact", "list_registered_pids", "--nocapture"])
            .args(["--test-threads=1", "-q"])
            .env(PIDS_ENV, "/run/apf/run")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&o.stdout);
        let line = text
            .lines()
            .find_map(|l| l.split_once("pids: ").map(|(_, p)| p));
        let mut pids: Vec<u32> = line
            .unwrap_or_default()
            .split_whitespace()
            .filter_map(|w| w.parse().ok())
            .collect();
        pids.sort_unstable();
        pids
    }
}

impl Drop for Manager {
    fn drop(&mut self) {
        if let Some(mut w) = self.watcher.take() {
            let _ = w.kill();
            let _ = w.wait();
        }
        // Killing a pid namespace's PID 1 kills everything in it; the private mounts go with
        // the last process.
        // SAFETY: kill has no memory preconditions; pid1 is the namespace's init we started.
        unsafe { libc::kill(self.pid1, libc::SIGKILL) };
        let _ = self.unshare.kill();
        let _ = self.unshare.wait();
        // The manager's cgroups, innermost first; the kernel frees them once empty.
        for _ in 0..50 {
            let mut dirs: Vec<PathBuf> = Vec::new();
            let mut stack = vec![self.cgroup.clone()];
            while let Some(d) = stack.pop() {
                if let Ok(rd) = std::fs::read_dir(&d) {
                    for e in rd.flatten() {
                        if e.file_type().is_ok_and(|t| t.is_dir()) {
                            stack.push(e.path());
                        }
                    }
                }
                dirs.push(d);
            }
            for d in dirs.iter().rev() {
                let _ = std::fs::remove_dir(d);
            }
            if !self.cgroup.exists() {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
    }
}

/// Where this machine has cgroup2 mounted, and this process's cgroup in it.
fn cgroup2_here() -> Option<PathBuf> {
    let mounts = std::fs::read_to_string("/proc/self/mounts").ok()?;
    let mount = mounts
        .lines()
        .map(|l| l.split_whitespace().collect::<Vec<_>>())
        .find(|f| f.len() > 2 && f[2] == "cgroup2")?[1]
        .to_string();
    let own = std::fs::read_to_string("/proc/self/cgroup").ok()?;
    let path = own.lines().find_map(|l| l.strip_prefix("0::"))?;
    Some(Path::new(&mount).join(path.trim_start_matches('/')))
}

/// The account lines of the set's user, its group and the device groups: this machine's if
/// it has them, else made up for the namespaces only. Returns (passwd, group, uid).
fn accounts(user: &str) -> (String, String, u32) {
    let mut passwd = std::fs::read_to_string("/etc/passwd").unwrap();
    let mut group = std::fs::read_to_string("/etc/group").unwrap();
    let used = |text: &str, id: u32| {
        text.lines()
            .any(|l| l.split(':').nth(2) == Some(id.to_string().as_str()))
    };
    let named = |text: &str, name: &str| text.lines().any(|l| l.starts_with(&format!("{name}:")));
    if !named(&passwd, user) {
        let id = (61_000..65_000)
            .find(|id| !used(&passwd, *id) && !used(&group, *id))
            .unwrap();
        passwd.push_str(&format!(
            "{user}:x:{id}:{id}::/nonexistent:/usr/sbin/nologin\n"
        ));
        if !named(&group, user) {
            group.push_str(&format!("{user}:x:{id}:\n"));
        }
    }
    for g in ["dialout", "input"] {
        if !named(&group, g) {
            let id = (65_000..65_500).find(|id| !used(&group, *id)).unwrap();
            group.push_str(&format!("{g}:x:{id}:\n"));
        }
    }
    let uid = passwd
        .lines()
        .find(|l| l.starts_with(&format!("{user}:")))
        .and_then(|l| l.split(':').nth(2)?.parse().ok())
        .unwrap();
    (passwd, group, uid)
}

/// Why the units cannot be started under systemd here, if so.
fn cannot_boot_systemd() -> Option<String> {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        return Some("not root (namespaces, a cgroup and systemd as their PID 1 need it)".into());
    }
    if !Path::new("/lib/systemd/systemd").is_file() {
        return Some("no /lib/systemd/systemd".into());
    }
    for tool in ["unshare", "nsenter", "setpriv", "timeout"] {
        if Command::new(tool).arg("--version").output().is_err() {
            return Some(format!("no `{tool}`"));
        }
    }
    if cgroup2_here().is_none() {
        return Some("no cgroup2 mount".into());
    }
    None
}

#[test]
fn systemd_starts_the_units_restarts_a_killed_inference_and_stops_them_damped() {
    if let Some(why) = cannot_boot_systemd() {
        eprintln!("SKIP the units under systemd: {why}");
        return;
    }
    let _one = common::one_set_at_a_time();
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_path_buf();
    use std::os::unix::fs::PermissionsExt;
    // The set's user reads its programs from here (this user's home may be closed to it).
    std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o755)).unwrap();
    std::fs::create_dir_all(d.join("bin")).unwrap();
    let apf_inside = d.join("bin/apf");
    let test_inside = d.join("bin/systemd-test");
    std::fs::write(&apf_inside, "").unwrap();
    std::fs::write(&test_inside, "").unwrap();

    // The simulator's set as an operator would run it: no auto-enable, no auto-recover.
    let text = std::fs::read_to_string(repo.join("tools/apf/manifests/sim.toml")).unwrap();
    let text = text
        .replace("\"--auto-enable\", ", "")
        .replace("\"--auto-recover\", ", "");
    assert!(!text.contains("\"--auto-"), "an auto flag is left: {text}");
    let manifest = d.join("sim-operated.toml");
    std::fs::write(&manifest, text).unwrap();
    let bus = format!("sdtest{}", std::process::id());
    let units = d.join("units");
    let mut make_units = Command::new(APF);
    make_units
        .arg("systemd")
        .arg(&manifest)
        .arg("--out")
        .arg(&units)
        .arg("--apf")
        .arg(&apf_inside)
        .arg("--repo")
        .arg(&repo)
        .args(["--bus", &bus]);
    let o = make_units.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // Stand-ins for the boot targets the services' default dependencies name, an idle boot
    // target, and this machine's journald (its /dev/log socket left out: it links into /dev).
    for (name, text) in [
        ("sysinit.target", "[Unit]\nDefaultDependencies=no\n"),
        ("basic.target", "[Unit]\nDefaultDependencies=no\n"),
        (
            "shutdown.target",
            "[Unit]\nDefaultDependencies=no\nRefuseManualStart=yes\n",
        ),
        (
            "apf-test-boot.target",
            "[Unit]\nDefaultDependencies=no\nWants=systemd-journald.socket\n",
        ),
    ] {
        std::fs::write(units.join(name), text).unwrap();
    }
    for name in ["systemd-journald.service", "systemd-journald.socket"] {
        std::fs::copy(
            Path::new("/lib/systemd/system").join(name),
            units.join(name),
        )
        .unwrap();
    }
    let (passwd, group, uid) = accounts("apf");
    std::fs::write(d.join("passwd"), passwd).unwrap();
    std::fs::write(d.join("group"), group).unwrap();
    std::fs::write(d.join("console"), "").unwrap();
    std::fs::write(d.join("states"), "").unwrap();

    let test_exe = std::env::current_exe().unwrap();
    let apf = Path::new(APF).canonicalize().unwrap();
    let q = |p: &Path| format!("'{}'", p.display());
    // A checkout in a folder the set's user cannot enter (a clone under a 0700 `mktemp -d`):
    // inside the namespaces, the topmost such folder is covered by an open tmpfs on which the
    // path down to the checkout is made again, with the checkout bound back in place, so the
    // units read the same paths (configs, models, the .venv's libraries) as the user `apf`.
    let closed = repo
        .ancestors()
        .skip(1)
        .filter(|a| std::fs::metadata(a).is_ok_and(|m| m.permissions().mode() & 0o001 == 0))
        .last()
        .map(Path::to_path_buf);
    let reopen = match &closed {
        Some(top) => {
            std::fs::create_dir_all(d.join("closed")).unwrap();
            format!(
                "mount --bind {top} {keep}\n\
                 mount -t tmpfs -o mode=0755 tmpfs {top}\n\
                 mkdir -p {repo}\n\
                 mount --bind {kept_repo} {repo}\n",
                top = q(top),
                keep = q(&d.join("closed")),
                repo = q(&repo),
                kept_repo = q(&d.join("closed").join(repo.strip_prefix(top).unwrap())),
            )
        }
        None => String::new(),
    };
    let script = format!(
        "set -e\n\
         mount -t tmpfs -o mode=0755 tmpfs /run\n\
         mount -t tmpfs -o mode=1777 tmpfs /dev/shm\n\
         mount -t tmpfs -o mode=0755 tmpfs /var/lib\n\
         mount -t tmpfs -o mode=0755 tmpfs /var/log\n\
         umount -R /sys/fs/cgroup 2>/dev/null || umount -l /sys/fs/cgroup\n\
         mount -t cgroup2 cgroup2 /sys/fs/cgroup\n\
         mount --bind {passwd} /etc/passwd\n\
         mount --bind {group} /etc/group\n\
         mount --bind {console} /dev/console\n\
         mount --bind {apf} {apf_inside}\n\
         mount --bind {test} {test_inside}\n\
         {reopen}\
         mount --bind /proc/sys /proc/sys\n\
         mount -o remount,bind,ro /proc/sys\n\
         exec env -i container=apf-test SYSTEMD_UNIT_PATH={units} \
         PATH=/usr/sbin:/usr/bin:/sbin:/bin /lib/systemd/systemd --system \
         --unit=apf-test-boot.target --log-target=journal --log-level=info --show-status=no\n",
        passwd = q(&d.join("passwd")),
        group = q(&d.join("group")),
        console = q(&d.join("console")),
        apf = q(&apf),
        apf_inside = q(&apf_inside),
        test = q(&test_exe),
        test_inside = q(&test_inside),
        units = q(&units),
    );
    std::fs::write(d.join("inner.sh"), script).unwrap();

    // A cgroup of its own for the manager, under this process's.
    let cgroup = cgroup2_here()
        .unwrap()
        .join(format!("apf-systemd-test-{}", std::process::id()));
    if let Err(e) = std::fs::create_dir(&cgroup) {
        eprintln!(
            "SKIP the units under systemd: cannot make a cgroup for it ({}: {e})",
            cgroup.display()
        );
        return;
    }
    let unshare = Command::new("sh")
        .arg("-c")
        .arg(format!(
            "echo $$ > {procs} && exec unshare --pid --mount --cgroup --uts --ipc --net \
             --fork --mount-proc --kill-child sh {script}",
            procs = q(&cgroup.join("cgroup.procs")),
            script = q(&d.join("inner.sh")),
        ))
        .stdout(std::fs::File::create(d.join("unshare.log")).unwrap())
        .stderr(std::fs::File::create(d.join("unshare.err")).unwrap())
        .spawn()
        .unwrap();
    // Its child, once forked, is the namespaces' PID 1 (the script execs systemd).
    let started = std::time::Instant::now();
    let pid1 = loop {
        let children =
            std::fs::read_to_string(format!("/proc/{0}/task/{0}/children", unshare.id()))
                .unwrap_or_default();
        if let Some(p) = children.split_whitespace().next() {
            break p.parse::<i32>().unwrap();
        }
        if started.elapsed() > std::time::Duration::from_secs(30) {
            let err = std::fs::read_to_string(d.join("unshare.err")).unwrap_or_default();
            let mut m = Manager {
                dir: d.clone(),
                unshare,
                pid1: 0,
                cgroup,
                watcher: None,
            };
            let _ = m.unshare.kill();
            drop(m);
            eprintln!("SKIP the units under systemd: unshare made no namespaces: {err}");
            return;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let mut m = Manager {
        dir: d.clone(),
        unshare,
        pid1,
        cgroup,
        watcher: None,
    };

    // systemd is up once its boot target is: if it never gets there, this kernel or machine
    // does not let it run this way, and the test says why and skips.
    let booted = {
        let started = std::time::Instant::now();
        loop {
            if m.systemctl(&["is-active", "apf-test-boot.target"]).1 == "active" {
                break true;
            }
            if started.elapsed() > std::time::Duration::from_secs(30)
                || m.unshare.try_wait().unwrap().is_some()
            {
                break false;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
    };
    if !booted {
        let err = std::fs::read_to_string(d.join("unshare.err")).unwrap_or_default();
        eprintln!(
            "SKIP the units under systemd: systemd did not come up as PID 1 of its namespaces.\n\
             unshare/setup: {err}\n{}",
            m.diagnosis()
        );
        return;
    }
    eprintln!("systemd is PID 1 of its namespaces (pid {pid1} here)");

    // The operator's start: every unit comes up, in order.
    let (ok, out) = m.systemctl(&["start", "apf.target"]);
    assert!(ok, "systemctl start apf.target: {out}\n{}", m.diagnosis());
    let names = ["logger", "sim", "sensing", "inference", "control"];
    for n in names {
        let unit = format!("apf-{n}.service");
        assert_eq!(
            m.show(&unit, "ActiveState"),
            "active",
            "{unit}\n{}",
            m.diagnosis()
        );
    }
    // systemd made the bus's folder and the run folder the set user's and private: the
    // bus takes them (it refuses a 0755 one).
    use std::os::unix::fs::MetadataExt;
    for f in ["/run/apf", "/run/apf/run"] {
        let meta = std::fs::metadata(m.path(f)).unwrap();
        assert_eq!(meta.mode() & 0o777, 0o700, "{f}");
        assert_eq!(meta.uid(), uid, "{f}");
    }
    // Each unit listed its main pid in the set's registry.
    let main_pids = |m: &Manager| -> Vec<u32> {
        let mut v: Vec<u32> = names
            .iter()
            .map(|n| {
                m.show(&format!("apf-{n}.service"), "MainPID")
                    .parse()
                    .unwrap()
            })
            .collect();
        v.sort_unstable();
        v
    };
    m.wait_for("every unit's pid registered", 30, || {
        m.registered_pids(&test_inside) == main_pids(&m)
    });
    // The processes run as the set's user, not root.
    let control_pid = m.show("apf-control.service", "MainPID");
    let status = std::fs::read_to_string(m.path(&format!("/proc/{control_pid}/status"))).unwrap();
    let uid_line = status.lines().find(|l| l.starts_with("Uid:")).unwrap();
    assert!(
        uid_line.split_whitespace().nth(1) == Some(uid.to_string().as_str()),
        "control runs as {uid_line}"
    );

    // The set user's view of control: its states as they change.
    let as_user = |m: &Manager, program: &Path| {
        let mut c = m.inside("setpriv");
        c.args(["--reuid", "apf", "--regid", "apf", "--init-groups", "--"])
            .args([
                "env",
                "APF_RUNTIME_DIR=/run/apf",
                "APF_RUN_DIR=/run/apf/run",
            ])
            .arg(format!("APF_BUS={bus}"))
            .arg(program);
        c
    };
    let watcher = as_user(&m, &test_inside)
        .args([
            "--exact",
            "watch_control_status",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(WATCH_ENV, &bus)
        .stdout(std::fs::File::create(d.join("states")).unwrap())
        .stderr(std::fs::File::create(d.join("watch.err")).unwrap())
        .spawn()
        .unwrap();
    m.watcher = Some(watcher);
    let last_state = |m: &Manager| m.states().last().cloned().unwrap_or_default();
    m.wait_for("a control state on the bus", 60, || !m.states().is_empty());
    let stood = |states: &[String]| {
        states
            .iter()
            .any(|s| s.starts_with("stand_up") || s.starts_with("policy"))
    };
    assert!(
        !stood(&m.states()),
        "without an operator's enable the robot stays down: {:?}",
        m.states()
    );

    // A unit stopped alone leaves the shared folders to the others (a runtime folder is
    // removed at its unit's stop unless preserved).
    let (ok, out) = m.systemctl(&["stop", "apf-logger.service"]);
    assert!(ok, "{out}");
    assert!(
        m.path("/run/apf/run/pids").is_dir(),
        "the logger's stop removed the set's folders\n{}",
        m.diagnosis()
    );
    assert_eq!(m.show("apf-control.service", "ActiveState"), "active");
    let (ok, out) = m.systemctl(&["start", "apf-logger.service"]);
    assert!(ok, "{out}");

    // The operator's enable, as the set's user on its folder: the policy drives. A stale
    // input on a loaded machine may damp the stand-up; an operator enables again then.
    let enable = |m: &Manager, what: &str| {
        for _ in 0..3 {
            let from = m.states().len();
            let o = as_user(m, &apf_inside)
                .args(["enable", "--bus", &bus])
                .output()
                .unwrap();
            assert!(
                o.status.success(),
                "apf enable: {}{}\n{}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr),
                m.diagnosis()
            );
            let mut outcome = None;
            m.wait_for(what, 60, || {
                let states = m.states();
                let after = states.get(from..).unwrap_or_default();
                if last_state(m).starts_with("policy") {
                    outcome = Some(true);
                } else if after.iter().any(|s| s.starts_with("stand_up"))
                    && last_state(m).starts_with("damping")
                {
                    outcome = Some(false);
                }
                outcome.is_some()
            });
            if outcome == Some(true) {
                return;
            }
            eprintln!(
                "damped during the stand-up ({:?}): enabling again",
                m.states()
            );
        }
        panic!("never {what}: {:?}\n{}", m.states(), m.diagnosis());
    };
    enable(&m, "policy after the enable");

    // inference killed: control damps, systemd restarts it, the robot stays damped.
    let old = m.show("apf-inference.service", "MainPID");
    let at_kill = m.states().len();
    let (ok, out) = m.systemctl(&["kill", "--signal=SIGKILL", "apf-inference.service"]);
    assert!(ok, "{out}");
    m.wait_for("inference restarted by systemd", 60, || {
        m.show("apf-inference.service", "NRestarts") == "1"
            && m.show("apf-inference.service", "ActiveState") == "active"
            && m.show("apf-inference.service", "MainPID") != old
    });
    m.wait_for("the restarted inference registered", 30, || {
        m.registered_pids(&test_inside) == main_pids(&m)
    });
    m.wait_for("damping after the kill", 60, || {
        last_state(&m).starts_with("damping")
    });
    // Time for a wrongly auto-recovering control to stand up again (not a limit: nothing
    // here may stand it up however long it runs).
    std::thread::sleep(std::time::Duration::from_secs(3));
    let states = m.states();
    let since_kill = &states[at_kill..];
    assert!(
        !since_kill.is_empty() && !stood(since_kill),
        "after the kill the robot stays damped until enabled: {states:?}"
    );
    let n_before = states.len();
    enable(&m, "policy after the second enable");

    // Its output is in the journal, under the unit.
    let o = m
        .inside("journalctl")
        .args(["--no-pager", "-o", "cat", "-u", "apf-control.service"])
        .output()
        .unwrap();
    let journal = String::from_utf8_lossy(&o.stdout);
    assert!(
        journal.contains("robot profile"),
        "control's log is not in the journal: {journal}"
    );

    // The operator's stop: control first, and it leaves the motors damped. systemctl returns
    // once the target is down; the units stop after it (it is ordered after them), in
    // reverse order, each after the one that started after it.
    let (ok, out) = m.systemctl(&["stop", "apf.target"]);
    assert!(ok, "systemctl stop apf.target: {out}\n{}", m.diagnosis());
    m.wait_for("every unit stopped", 60, || {
        names
            .iter()
            .all(|n| m.show(&format!("apf-{n}.service"), "ActiveState") == "inactive")
    });
    // The manager's own log says in which order they stopped, and that none failed but
    // the inference the test killed.
    let o = m
        .inside("journalctl")
        .args(["--no-pager", "-o", "cat", "_PID=1"])
        .output()
        .unwrap();
    let manager_log = String::from_utf8_lossy(&o.stdout).into_owned();
    let lines: Vec<&str> = manager_log.lines().collect();
    let mut stopped: Vec<(usize, &str)> = names
        .iter()
        .map(|n| {
            let at = lines
                .iter()
                .rposition(|l| l.starts_with(&format!("Stopped apf-{n}.service")))
                .unwrap_or_else(|| panic!("no stop of {n} in the manager's log:\n{manager_log}"));
            (at, *n)
        })
        .collect();
    stopped.sort();
    let order: Vec<&str> = stopped.iter().map(|(_, n)| *n).collect();
    assert_eq!(
        order,
        ["control", "inference", "sensing", "sim", "logger"],
        "stop order:\n{manager_log}"
    );
    let failed: Vec<&&str> = lines
        .iter()
        .filter(|l| l.contains("Failed with result"))
        .collect();
    assert!(
        failed.len() == 1 && failed[0].starts_with("apf-inference.service:"),
        "{failed:?}\n{manager_log}"
    );
    m.wait_for("the stop's damping", 30, || {
        last_state(&m) == "damping shutdown"
    });
    assert!(m.states().len() > n_before);
    // The folders (and the recordings in them) outlive the set's stop.
    assert!(m.path("/run/apf/run/log").is_dir(), "{}", m.diagnosis());
    eprintln!("control states under systemd: {:?}", m.states());
}
