//! Off the robot: a "robot" and a "laptop" network namespace joined by a veth pair (on this
//! machine only). The simulated set runs with the bridge in the robot namespace, on TLS with
//! user/password (a bridge off loopback without both is refused); from the laptop namespace
//! `apf status --remote --window` receives every allow-listed topic at its rate, `apf monitor
//! --remote --once --json` shows the stages and budgets the local monitor shows, a remote
//! e-stop is dropped while remote commands are off and changes nothing, killing the bridge and
//! cutting the link changes nothing for control. With remote commands on for one named
//! operator, another user's e-stop and enable are dropped and the operator's obeyed; the
//! operator's remote enable holds while its deadman runs and the robot damps within the
//! deadman's limit (plus a quarter) of it stopping; a bridge killed while holding one e-stops
//! the robot when it is restarted.
//!
//! Where network namespaces cannot be made (not root, no `ip`), the same test runs on
//! loopback without the link cut, and says so.
#![cfg(feature = "bridge")]

mod common;

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

#[path = "common/tls.rs"]
mod tls;

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip {}: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// Two namespaces and the veth pair between them; removed on drop.
struct Net {
    robot: String,
    laptop: String,
    robot_link: String,
    robot_ip: String,
}

impl Net {
    fn create() -> Result<Net, String> {
        let id = std::process::id();
        let net = Net {
            robot: format!("apf-robot-{id}"),
            laptop: format!("apf-laptop-{id}"),
            robot_link: format!("apfr{}", id % 100_000),
            robot_ip: format!("10.231.{}.1", id % 250),
        };
        let laptop_link = format!("apfl{}", id % 100_000);
        let laptop_ip = format!("10.231.{}.2", id % 250);
        let made = (|| {
            ip(&["netns", "add", &net.robot])?;
            ip(&["netns", "add", &net.laptop])?;
            ip(&[
                "link",
                "add",
                &net.robot_link,
                "netns",
                &net.robot,
                "type",
                "veth",
                "peer",
                "name",
                &laptop_link,
                "netns",
                &net.laptop,
            ])?;
            for (ns, link, addr) in [
                (&net.robot, &net.robot_link, &net.robot_ip),
                (&net.laptop, &laptop_link, &laptop_ip),
            ] {
                ip(&["-n", ns, "addr", "add", &format!("{addr}/30"), "dev", link])?;
                ip(&["-n", ns, "link", "set", link, "up"])?;
                ip(&["-n", ns, "link", "set", "lo", "up"])?;
            }
            Ok(())
        })();
        made.map(|()| net)
    }

    fn link(&self, up: bool) {
        ip(&[
            "-n",
            &self.robot,
            "link",
            "set",
            &self.robot_link,
            if up { "up" } else { "down" },
        ])
        .unwrap();
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        let _ = ip(&["netns", "del", &self.robot]);
        let _ = ip(&["netns", "del", &self.laptop]);
    }
}

/// Where the two sides run, and the TLS files: the robot's Zenoh config, and one laptop
/// config per user (`laptop`, who only watches; `alice`, the operator; `mallory`, a listed
/// user who is no operator).
struct Place {
    net: Option<Net>,
    robot_config: PathBuf,
    laptops: std::collections::BTreeMap<&'static str, PathBuf>,
}

impl Place {
    /// `apf` on the robot side.
    fn robot(&self) -> Command {
        self.side(self.net.as_ref().map(|n| n.robot.as_str()))
    }
    /// `apf ARGS --remote ENDPOINT --zenoh-config USER.json5` on the laptop side.
    fn remote(&self, user: &str, args: &[&str], endpoint: &str) -> Command {
        let mut c = self.side(self.net.as_ref().map(|n| n.laptop.as_str()));
        c.args(args)
            .args(["--remote", endpoint, "--zenoh-config"])
            .arg(&self.laptops[user]);
        c
    }
    fn side(&self, ns: Option<&str>) -> Command {
        let mut c = match ns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns, APF]);
                c
            }
            None => Command::new(APF),
        };
        c.current_dir(repo());
        c
    }
    /// The endpoint the bridge listens on and the laptop connects to.
    fn endpoint(&self, port: u16) -> String {
        match &self.net {
            Some(n) => format!("tls/{}:{port}", n.robot_ip),
            None => format!("tls/localhost:{port}"),
        }
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn text(out: &Output) -> String {
    format!(
        "status {}\nstdout: {}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn json(out: &Output) -> Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("not JSON ({e}): {}", text(out)))
}

/// Runs `make()` until it succeeds and `ok` holds for its output, for up to `within`.
fn until(
    within: Duration,
    what: &str,
    mut make: impl FnMut() -> Command,
    ok: impl Fn(&Output) -> bool,
) -> Output {
    let start = Instant::now();
    loop {
        let out = make().output().unwrap();
        if out.status.success() && ok(&out) {
            return out;
        }
        if start.elapsed() > within {
            panic!("{what}: not within {within:?}; last try: {}", text(&out));
        }
        std::thread::sleep(Duration::from_millis(300));
    }
}

/// Starts the simulated set with the bridge on the robot side; returns once a laptop sees it
/// in the policy state.
struct Set {
    child: std::process::Child,
    bus: String,
    endpoint: String,
    run_dir: PathBuf,
    report: PathBuf,
}

fn start_set(place: &Place, dir: &Path, name: &str, commands: Option<(&str, &str)>) -> Set {
    let port = free_port();
    let endpoint = place.endpoint(port);
    let bus = format!("apf-remote-{name}-{}", std::process::id());
    let run_dir = dir.join(format!("run-{name}"));
    let report = dir.join(format!("report-{name}.json"));
    let mut up = place.robot();
    up.args([
        "up",
        "--duration",
        "60",
        "--bus",
        &bus,
        "--bridge",
        &endpoint,
    ])
    .arg("--run-dir")
    .arg(&run_dir)
    .arg("--report")
    .arg(&report)
    .arg("--bridge-zenoh-config")
    .arg(&place.robot_config);
    if let Some((c, operators)) = commands {
        up.args(["--bridge-commands", c, "--bridge-operators", operators]);
    }
    let child = up.spawn().unwrap();
    let set = Set {
        child,
        bus,
        endpoint,
        run_dir,
        report,
    };
    until(
        Duration::from_secs(30),
        "the laptop sees the set in the policy state",
        || monitor_remote(place, &set),
        |o| json(o)["safety"]["state"] == "policy",
    );
    set
}

fn monitor_remote(place: &Place, set: &Set) -> Command {
    place.remote("laptop", &["monitor", "--once", "--json"], &set.endpoint)
}

fn monitor_local(place: &Place, set: &Set) -> Value {
    let mut c = place.robot();
    let out = c
        .args(["monitor", "--once", "--json", "--bus", &set.bus])
        .output()
        .unwrap();
    assert!(out.status.success(), "local monitor: {}", text(&out));
    json(&out)
}

/// Stops the set (`apf down`) and returns its report.
fn stop_set(place: &Place, mut set: Set) -> Value {
    let out = place
        .robot()
        .args(["down", "--bus", &set.bus])
        .output()
        .unwrap();
    assert!(out.status.success(), "apf down: {}", text(&out));
    let status = set.child.wait().unwrap();
    assert!(
        status.code().is_some(),
        "apf up ended by a signal: {status}\n{}",
        common::logs_of(&set.run_dir)
    );
    serde_json::from_str(&std::fs::read_to_string(&set.report).unwrap_or_else(|e| {
        panic!(
            "no report {}: {e}\n{}",
            set.report.display(),
            common::logs_of(&set.run_dir)
        )
    }))
    .unwrap()
}

fn bridge_pid(run_dir: &Path) -> Option<(u32, u32)> {
    let text = std::fs::read_to_string(run_dir.join("processes.json")).ok()?;
    let procs: Value = serde_json::from_str(&text).ok()?;
    let b = procs.as_array()?.iter().find(|p| p["name"] == "bridge")?;
    Some((b["pid"].as_u64()? as u32, b["restarts"].as_u64()? as u32))
}

/// The stage names and the budgets (name, percentile, limit) of a monitor snapshot.
fn stages_and_budgets(v: &Value) -> (Vec<String>, Vec<(String, String, u64)>) {
    let stages = v["stages"]
        .as_object()
        .map(|o| o.keys().cloned().collect())
        .unwrap_or_default();
    let budgets = v["budgets"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|b| {
                    (
                        b["name"].as_str().unwrap_or("").to_string(),
                        b["percentile"].to_string(),
                        b["limit_ns"].as_u64().unwrap_or(0),
                    )
                })
                .collect()
        })
        .unwrap_or_default();
    (stages, budgets)
}

/// The namespaces (or loopback), the TLS files and the users' configs, in a temporary folder.
fn setup() -> (Place, tempfile::TempDir) {
    let net = match Net::create() {
        Ok(net) => Some(net),
        Err(why) => {
            eprintln!(
                "note: no network namespaces here ({why}): the robot and the laptop both run \
                 on loopback, and the link is not cut"
            );
            None
        }
    };
    let dir = tempfile::tempdir().unwrap();
    let mut names = vec!["localhost"];
    if let Some(n) = &net {
        names.push(n.robot_ip.as_str());
    }
    let users = [
        ("laptop", "watch-only"),
        ("alice", "operator-pw"),
        ("mallory", "listed-pw"),
    ];
    let files = tls::files(dir.path(), &names, &users);
    let place = Place {
        robot_config: tls::robot_config(dir.path(), &files),
        laptops: users
            .iter()
            .map(|(u, p)| (*u, tls::laptop_config(dir.path(), &files, u, p)))
            .collect(),
        net,
    };
    (place, dir)
}

#[test]
fn a_laptop_in_another_namespace_watches_the_set_and_its_e_stop_needs_the_manifest() {
    let _one = common::one_set_at_a_time();
    let (place, dir) = setup();

    // 1. Remote commands off (the default).
    let set = start_set(&place, dir.path(), "ro", None);
    let out = until(
        Duration::from_secs(20),
        "apf status --remote --window",
        || {
            place.remote(
                "laptop",
                &["status", "--window", "5", "--json"],
                &set.endpoint,
            )
        },
        |_| true,
    );
    let rows = json(&out);
    let row = &rows[0];
    assert_eq!(rows.as_array().map(Vec::len), Some(1), "{rows}");
    assert_eq!(row["bus"], set.bus.as_str(), "{row}");
    assert_eq!(
        row["info"]["remote_commands"],
        serde_json::json!([]),
        "{row}"
    );
    eprintln!(
        "arrived {} / published {}",
        row["rates_hz"], row["published_hz"]
    );
    for (topic, want) in [
        ("joint_state", Some(50.0)),
        ("joint_command", Some(50.0)),
        ("imu", Some(50.0)),
        ("policy_action", Some(50.0)),
        ("control_status", Some(500.0)),
        ("latency", None),
        ("heartbeat", None),
    ] {
        let arrived = row["rates_hz"][topic].as_f64().unwrap_or(0.0);
        let published = row["published_hz"][topic].as_f64().unwrap_or(0.0);
        assert!(arrived > 0.0, "{topic}: nothing arrived: {row}");
        // What arrived is what the bridge put out (every allow-listed topic, none lost).
        assert!(
            (arrived - published).abs() <= 0.05 * published,
            "{topic}: {arrived:.2} Hz arrived, {published:.2} Hz published"
        );
        if let Some(hz) = want {
            assert!(
                (arrived - hz).abs() <= 0.05 * hz,
                "{topic}: {arrived:.2} Hz arrived, want {hz} ±5 %"
            );
        }
    }

    // The remote monitor shows what the local one shows.
    let remote = json(&monitor_remote(&place, &set).output().unwrap());
    let local = monitor_local(&place, &set);
    let (rs, rb) = stages_and_budgets(&remote);
    let (ls, lb) = stages_and_budgets(&local);
    assert!(rs.len() >= 8, "remote stages: {rs:?}");
    assert_eq!(rs, ls, "stages: remote against local");
    assert!(!rb.is_empty(), "no budgets remotely: {remote}");
    assert_eq!(rb, lb, "budgets: remote against local");
    assert_eq!(
        remote["trained_delay"]["policy"],
        local["trained_delay"]["policy"]
    );
    assert_eq!(remote["safety"]["state"], "policy", "{remote}");

    // A remote e-stop while remote commands are off: refused, nothing changes.
    let before = remote["safety"].clone();
    let out = place
        .remote("laptop", &["estop"], &set.endpoint)
        .output()
        .unwrap();
    assert!(
        !out.status.success(),
        "the e-stop went through: {}",
        text(&out)
    );
    // Zenoh's access control drops it before the bridge: nobody is an operator here.
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("no reply from the bridge"),
        "{}",
        text(&out)
    );

    // Cut the link for 3 s under a laptop that is listening (the bridge's puts meet a dead
    // link), then kill the bridge (the supervisor restarts it).
    if let Some(net) = &place.net {
        let mut listening = place
            .remote(
                "laptop",
                &["status", "--window", "7", "--json"],
                &set.endpoint,
            )
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_secs(2));
        net.link(false);
        std::thread::sleep(Duration::from_secs(3));
        net.link(true);
        let _ = listening.wait();
    }
    let (pid, restarts) = bridge_pid(&set.run_dir).expect("the bridge in processes.json");
    // SAFETY: kill has no memory preconditions; the pid is the set's bridge.
    assert_eq!(unsafe { libc::kill(pid as i32, libc::SIGKILL) }, 0);
    let start = Instant::now();
    while bridge_pid(&set.run_dir).is_none_or(|(p, r)| p == pid || r == restarts) {
        assert!(
            start.elapsed() < Duration::from_secs(15),
            "the bridge was not restarted\n{}",
            common::logs_of(&set.run_dir)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let after = until(
        Duration::from_secs(20),
        "the laptop sees the set again",
        || monitor_remote(&place, &set),
        |o| json(o)["safety"].is_object(),
    );
    let after = json(&after)["safety"].clone();
    for key in ["state", "since_ns", "estop_latched", "operator_commands"] {
        assert_eq!(
            after[key], before[key],
            "{key} changed across the refused e-stop, the bridge's kill and the cut: before \
             {before}, after {after}"
        );
    }
    let r = stop_set(&place, set);
    common::assert_no_overruns(&r, "the set whose link was cut and whose bridge was killed");
    assert_eq!(
        r["counters"]["operator_commands"].as_u64(),
        Some(0),
        "control took an operator command: {}",
        r["counters"]
    );
}

#[test]
fn only_a_named_operator_commands_and_a_remote_enable_lasts_as_long_as_its_deadman() {
    let _one = common::one_set_at_a_time();
    let (place, dir) = setup();
    // Remote commands on, for the operator alice only (mallory is a listed user, no
    // operator).
    let set = start_set(
        &place,
        dir.path(),
        "cmd",
        Some(("estop,estop_release,enable", "alice")),
    );
    let safety = || monitor_local(&place, &set)["safety"].clone();
    let wait_state = |state: &str, within: Duration| {
        let start = Instant::now();
        loop {
            let s = safety();
            if s["state"] == state {
                return s;
            }
            assert!(
                start.elapsed() < within,
                "not {state} within {within:?}: {s}\n{}",
                common::logs_of(&set.run_dir)
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    let dropped = |args: &[&str]| {
        let out = place
            .remote("mallory", args, &set.endpoint)
            .output()
            .unwrap();
        assert!(
            !out.status.success(),
            "mallory's {args:?} went through: {}",
            text(&out)
        );
        assert!(
            String::from_utf8_lossy(&out.stderr).contains("no reply from the bridge"),
            "mallory's {args:?}: {}",
            text(&out)
        );
    };
    let obeyed = |args: &[&str], says: &str| {
        let out = place.remote("alice", args, &set.endpoint).output().unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "alice's {args:?}: {}\n{}",
            text(&out),
            common::logs_of(&set.run_dir)
        );
        assert!(
            stdout.contains(&format!("robot agile_pf bus {} answered", set.bus))
                && stdout.contains(says),
            "alice's {args:?}: {}",
            text(&out)
        );
    };
    let before = safety();
    assert_eq!(before["state"], "policy", "{before}");
    dropped(&["estop"]);
    dropped(&["enable"]);
    // (Not the state: on a loaded machine a stale action may damp and recover meanwhile.)
    let after = safety();
    for key in ["estop_latched", "operator_commands", "rejected_commands"] {
        assert_eq!(
            after[key], before[key],
            "{key}: mallory's commands reached control"
        );
    }
    // The operator's e-stop damps and latches; its release clears the latch.
    obeyed(&["estop"], "e-stop latched");
    let s = safety();
    assert_eq!(s["state"], "damping", "{s}");
    assert_eq!(s["estop_latched"], true, "{s}");
    obeyed(&["estop", "--release"], "damping");
    dropped(&["enable"]);
    assert_eq!(safety()["state"], "damping");

    // Until control is in policy, while `apf enable --remote` still runs (else what it said).
    let held_until_policy = |holding: &mut std::process::Child| -> Result<(), String> {
        let start = Instant::now();
        while safety()["state"] != "policy" {
            if holding.try_wait().unwrap().is_some() {
                let mut err = String::new();
                use std::io::Read as _;
                let _ = holding.stderr.take().unwrap().read_to_string(&mut err);
                let _ = holding.stdout.take().unwrap().read_to_string(&mut err);
                return Err(format!(
                    "apf enable --remote ended: {err}\nnow: {}",
                    safety()
                ));
            }
            assert!(
                start.elapsed() < Duration::from_secs(20),
                "not policy within 20 s: {}\n{}",
                safety(),
                common::logs_of(&set.run_dir)
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        Ok(())
    };
    // The operator's enable holds while its deadman runs.
    let hold = |place: &Place| {
        place
            .remote("alice", &["enable"], &set.endpoint)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    // A stand-up a busy host starves of a sensor input damps (stale) and ends the enable,
    // as it must; so does a deadman the host delays past its limit (the bridge logs it):
    // those are retried, twice at most; any other end fails.
    let deadman_losses = || {
        std::fs::read_to_string(set.run_dir.join("logs/bridge.log"))
            .unwrap_or_default()
            .matches("no deadman from the operator")
            .count()
    };
    // Each retry adds control commands of its own (its enable, maybe the deadman's e-stop,
    // the e-stop and release before the next try): counted for the total at the end.
    let retries = std::cell::Cell::new(0u64);
    let hold_to_policy = || {
        for attempt in 0.. {
            let losses = deadman_losses();
            let mut holding = hold(&place);
            match held_until_policy(&mut holding) {
                Ok(()) => return holding,
                Err(why) if attempt < 2 && (why.contains("stale") || deadman_losses() > losses) => {
                    eprintln!(
                        "a stand-up damped (stale input or late deadman), enabled again: {why}"
                    );
                    obeyed(&["estop"], "damping");
                    obeyed(&["estop", "--release"], "damping");
                    retries.set(retries.get() + 1);
                }
                Err(why) => panic!("{why}\n{}", common::logs_of(&set.run_dir)),
            }
        }
        unreachable!()
    };
    let mut holding = hold_to_policy();
    // Held past many deadman limits.
    std::thread::sleep(Duration::from_secs(1));
    assert_eq!(safety()["state"], "policy");
    assert!(
        holding.try_wait().unwrap().is_none(),
        "apf enable --remote ended while holding"
    );
    // Ctrl-C: the deadman stops; the bridge e-stops the robot within the deadman's limit.
    let t0 = shm_types::monotonic_ns();
    // SAFETY: kill has no memory preconditions; the pid is our child's.
    assert_eq!(unsafe { libc::kill(holding.id() as i32, libc::SIGINT) }, 0);
    let out = holding.wait_with_output().unwrap();
    assert!(out.status.success(), "apf enable --remote: {}", text(&out));
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("deadman released"),
        "{}",
        text(&out)
    );
    let s = wait_state("damping", Duration::from_secs(10));
    assert_eq!(s["reason"], "estop_command", "{s}");
    assert_eq!(s["estop_latched"], true, "{s}");
    let deadman_ms = bridge::DEADMAN_MS as f64;
    let damped_ms = (s["since_ns"].as_u64().unwrap() as f64 - t0 as f64) / 1e6;
    eprintln!(
        "deadman loss to damping: {damped_ms:.1} ms after Ctrl-C (deadman {deadman_ms} ms, \
         sent every 100 ms)"
    );
    // The last deadman left at most one period before Ctrl-C; the bridge waits the limit
    // after it, control takes the e-stop within a few ms: between the limit less a period
    // and the limit plus a quarter.
    assert!(
        damped_ms >= deadman_ms - 100.0 && damped_ms <= deadman_ms * 1.25,
        "damped {damped_ms:.1} ms after the deadman stopped; the limit is {deadman_ms} ms"
    );

    // A bridge killed while holding a remote enable: its restart e-stops the robot.
    obeyed(&["estop", "--release"], "damping");
    let mut holding = hold_to_policy();
    let (pid, _) = bridge_pid(&set.run_dir).expect("the bridge in processes.json");
    let t0 = shm_types::monotonic_ns();
    // SAFETY: kill has no memory preconditions; the pid is the set's bridge.
    assert_eq!(unsafe { libc::kill(pid as i32, libc::SIGKILL) }, 0);
    let s = wait_state("damping", Duration::from_secs(15));
    assert_eq!(s["reason"], "estop_command", "{s}");
    eprintln!(
        "bridge killed while holding to damping (by its restart): {:.1} ms",
        (s["since_ns"].as_u64().unwrap() as f64 - t0 as f64) / 1e6
    );
    assert!(bridge_pid(&set.run_dir).is_some_and(|(p, _)| p != pid));
    // SAFETY: as above; our child.
    unsafe { libc::kill(holding.id() as i32, libc::SIGINT) };
    let _ = holding.wait();

    let r = stop_set(&place, set);
    let states = r["states"].as_array().cloned().unwrap_or_default();
    assert!(
        states
            .iter()
            .any(|s| s["state"] == "damping" && s["reason"] == "estop_command"),
        "no damping for the e-stop command in {states:?}"
    );
    // alice's e-stop, release, enable, the deadman's e-stop, release, enable, the restarted
    // bridge's e-stop; none of mallory's (checked where she sent them); and what each retry
    // sent: its enable, the e-stop and release after it, and the deadman's e-stop if it was
    // a deadman that was lost.
    let commands = r["counters"]["operator_commands"].as_u64().unwrap_or(0);
    let extra = retries.get();
    assert!(
        (7 + 3 * extra..=7 + 4 * extra).contains(&commands),
        "{commands} operator commands after {extra} retries: {}",
        r["counters"]
    );
}
