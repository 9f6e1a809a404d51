//! Benchmarks of the telemetry bridge, in one run: the built-in simulated set for S
//! seconds (default 10) four times:
//!
//! 1. **no bridge**: the baseline;
//! 2. **bridge, loopback**: `apf up --bridge` at the default rates, a "laptop" Zenoh subscriber
//!    in this process on `apf/<robot>/<bus>/**`;
//! 3. **bridge, netns**: the set in a "robot" network namespace, the subscriber (this bench
//!    re-run as `--laptop`) in a "laptop" namespace joined by a veth pair (skipped, with the
//!    reason, where namespaces cannot be made); off loopback the bridge listens only on TLS
//!    with logins, so this case runs over `tls/` with a test CA and a usrpwd user, as a
//!    laptop off the robot would;
//! 4. **ros2**: as 2, the bridge also publishing every topic to ROS 2 (`--bridge-ros2`: CDR
//!    on rmw_zenoh's keys beside the JSON; its CDR bytes a second in their own column).
//!
//! For each: control jitter p50/p99/p99.9/max and missed ticks from the `apf up` report, the
//! bridge's CPU (its `/proc/<pid>/stat` time over the run, percent of one core), its bytes a
//! second (its own counters), and the telemetry latency from publish on the robot's bus to
//! arrival at the subscriber (arrival `CLOCK_MONOTONIC` − the sample's `publish_time_ns`:
//! valid because both ends share this machine's clock; namespaces do not change it).
//!
//! `cargo bench -p apf --bench bridge -- [--seconds S] [--json FILE]`

use bridge::zenoh;
use hdrhistogram::Histogram;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};
use zenoh::Wait as _;

#[path = "../tests/common/tls.rs"]
mod tls;

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip: {e}"))?;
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

/// A robot and a laptop namespace on a veth pair; removed on drop.
struct Net {
    robot: String,
    laptop: String,
    robot_ip: String,
}

/// The Zenoh configs of the netns case: the robot's (TLS, logins) and the laptop's.
struct TlsConfigs {
    robot: PathBuf,
    laptop: PathBuf,
}

impl TlsConfigs {
    fn write(dir: &Path, robot_ip: &str) -> TlsConfigs {
        let files = tls::files(dir, &[robot_ip], &[("laptop", "bench-only")]);
        TlsConfigs {
            robot: tls::robot_config(dir, &files),
            laptop: tls::laptop_config(dir, &files, "laptop", "bench-only"),
        }
    }
}

impl Net {
    fn create() -> Result<Net, String> {
        let id = std::process::id();
        let net = Net {
            robot: format!("apf-bench-robot-{id}"),
            laptop: format!("apf-bench-laptop-{id}"),
            robot_ip: format!("10.232.{}.1", id % 250),
        };
        let (rl, ll) = (
            format!("apfbr{}", id % 10_000),
            format!("apfbl{}", id % 10_000),
        );
        let laptop_ip = format!("10.232.{}.2", id % 250);
        ip(&["netns", "add", &net.robot])?;
        ip(&["netns", "add", &net.laptop])?;
        ip(&[
            "link",
            "add",
            &rl,
            "netns",
            &net.robot,
            "type",
            "veth",
            "peer",
            "name",
            &ll,
            "netns",
            &net.laptop,
        ])?;
        for (ns, link, addr) in [
            (&net.robot, &rl, &net.robot_ip),
            (&net.laptop, &ll, &laptop_ip),
        ] {
            ip(&["-n", ns, "addr", "add", &format!("{addr}/30"), "dev", link])?;
            ip(&["-n", ns, "link", "set", link, "up"])?;
            ip(&["-n", ns, "link", "set", "lo", "up"])?;
        }
        Ok(net)
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        let _ = ip(&["netns", "del", &self.robot]);
        let _ = ip(&["netns", "del", &self.laptop]);
    }
}

/// What a laptop subscriber measured: per topic, latency (ns) and samples.
#[derive(Default)]
struct Received {
    latency: BTreeMap<String, Histogram<u64>>,
    /// The bridge's last counters (its `bridge` key), with when they arrived.
    bridge_info: Vec<Value>,
}

/// Subscribes to `apf/**` at `endpoint` for `seconds` (after waiting for the bridge), and
/// records each sample's latency from its publish on the bus; `config`: a Zenoh config file
/// (the CA and a login, for `tls/`).
fn laptop(endpoint: &str, seconds: f64, config: Option<&Path>) -> Received {
    let mut config = match config {
        Some(p) => zenoh::Config::from_file(p).unwrap(),
        None => zenoh::Config::default(),
    };
    config.insert_json5("mode", "\"peer\"").unwrap();
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    config.insert_json5("listen/endpoints", "[]").unwrap();
    config
        .insert_json5("connect/endpoints", &format!("[\"{endpoint}\"]"))
        .unwrap();
    let session = zenoh::open(config).wait().unwrap();
    let sub = session.declare_subscriber("apf/**").wait().unwrap();
    let mut got = Received::default();
    // The window starts with the first sample.
    let mut end: Option<Instant> = None;
    let give_up = Instant::now() + Duration::from_secs(30);
    loop {
        let now = Instant::now();
        if end.is_some_and(|e| now >= e) || (end.is_none() && now >= give_up) {
            break;
        }
        let Ok(Some(sample)) = sub.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        let arrived = shm_types::monotonic_ns();
        end.get_or_insert(now + Duration::from_secs_f64(seconds));
        let key = sample.key_expr().as_str();
        let topic = key.rsplit('/').next().unwrap_or("").to_string();
        let Ok(v) = serde_json::from_slice::<Value>(&sample.payload().to_bytes()) else {
            continue;
        };
        if topic == "bridge" {
            got.bridge_info.push(v);
            continue;
        }
        let Some(published) = v["header"]["publish_time_ns"].as_u64() else {
            continue;
        };
        let h = got
            .latency
            .entry(topic)
            .or_insert_with(rt::latency::new_histogram);
        rt::latency::record_clamped(h, arrived.saturating_sub(published));
    }
    let _ = session.close().wait();
    got
}

fn stats(h: &Histogram<u64>) -> Value {
    json!({
        "count": h.len(),
        "p50_us": h.value_at_quantile(0.5) as f64 / 1e3,
        "p99_us": h.value_at_quantile(0.99) as f64 / 1e3,
        "p999_us": h.value_at_quantile(0.999) as f64 / 1e3,
        "max_us": h.max() as f64 / 1e3,
    })
}

fn received_json(r: &Received) -> Value {
    let mut all = rt::latency::new_histogram();
    let mut per = serde_json::Map::new();
    for (t, h) in &r.latency {
        all.add(h).unwrap();
        per.insert(t.clone(), stats(h));
    }
    json!({"all": stats(&all), "topics": per, "bridge_info": r.bridge_info.last()})
}

/// Ticks of CPU time (user + system) of `pid`.
fn cpu_ticks(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split(' ').collect();
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

/// The CPU `pid` used since `(pid, ticks, when)`, percent of one core (null when unreadable).
fn cpu_pct_since(before: Option<(u32, u64, Instant)>) -> Value {
    let Some((pid, t0, i0)) = before else {
        return Value::Null;
    };
    cpu_ticks(pid).map_or(Value::Null, |t1| {
        json!(
            100.0 * (t1 - t0) as f64
                / rt::host::clock_ticks_per_s() as f64
                / i0.elapsed().as_secs_f64()
        )
    })
}

fn bridge_pid(run_dir: &Path) -> Option<u32> {
    let procs: Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("processes.json")).ok()?)
            .ok()?;
    procs.as_array()?.iter().find(|p| p["name"] == "bridge")?["pid"]
        .as_u64()
        .map(|p| p as u32)
}

enum Place<'a> {
    None,
    Loopback,
    Netns(&'a Net, &'a TlsConfigs),
    /// Loopback, the bridge also publishing to ROS 2 (`--bridge-ros2`, rmw_zenoh's keys).
    LoopbackRos2,
}

fn run_case(place: Place<'_>, seconds: f64, dir: &Path, name: &str) -> Value {
    let loadavg = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let bus = format!("apf-bench-bridge-{name}-{}", std::process::id());
    let run_dir = dir.join(format!("run-{name}"));
    let report = dir.join(format!("report-{name}.json"));
    let port = free_port();
    let endpoint = match &place {
        Place::Netns(n, _) => format!("tls/{}:{port}", n.robot_ip),
        _ => format!("tcp/127.0.0.1:{port}"),
    };
    // Start-up (about 3 s to the policy) plus the measured window plus a margin.
    let duration = seconds + 6.0;
    let mut up = match &place {
        Place::Netns(n, _) => {
            let mut c = Command::new("ip");
            c.args(["netns", "exec", &n.robot, APF]);
            c
        }
        _ => Command::new(APF),
    };
    up.current_dir(repo())
        .args(["up", "--duration", &duration.to_string(), "--bus", &bus])
        .arg("--run-dir")
        .arg(&run_dir)
        .arg("--report")
        .arg(&report)
        .stdout(std::process::Stdio::null());
    if !matches!(place, Place::None) {
        up.args(["--bridge", &endpoint]);
    }
    if matches!(place, Place::LoopbackRos2) {
        up.arg("--bridge-ros2");
    }
    if let Place::Netns(_, configs) = &place {
        up.arg("--bridge-zenoh-config").arg(&configs.robot);
    }
    let mut child = up.spawn().unwrap();
    // The bridge's CPU over the subscriber's window.
    let pid_and_ticks = |wait: bool| {
        let start = Instant::now();
        loop {
            if let Some(p) = bridge_pid(&run_dir)
                && let Some(t) = cpu_ticks(p)
            {
                return Some((p, t, Instant::now()));
            }
            if !wait || start.elapsed() > Duration::from_secs(15) {
                return None;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    let mut received = Value::Null;
    let mut bridge_cpu_pct = Value::Null;
    match &place {
        Place::None => {}
        Place::Loopback | Place::LoopbackRos2 => {
            std::thread::sleep(Duration::from_secs(3));
            let before = pid_and_ticks(true);
            let r = laptop(&endpoint, seconds, None);
            bridge_cpu_pct = cpu_pct_since(before);
            received = received_json(&r);
        }
        Place::Netns(n, configs) => {
            std::thread::sleep(Duration::from_secs(3));
            let before = pid_and_ticks(true);
            let out_file = dir.join(format!("laptop-{name}.json"));
            let exe = std::env::current_exe().unwrap();
            let status = Command::new("ip")
                .args(["netns", "exec", &n.laptop])
                .arg(&exe)
                .args(["--laptop", &endpoint, "--seconds", &seconds.to_string()])
                .arg("--zenoh-config")
                .arg(&configs.laptop)
                .arg("--json")
                .arg(&out_file)
                .status()
                .unwrap();
            assert!(status.success(), "the laptop subscriber failed: {status}");
            bridge_cpu_pct = cpu_pct_since(before);
            received = serde_json::from_str(&std::fs::read_to_string(&out_file).unwrap()).unwrap();
        }
    }
    let status = child.wait().unwrap();
    assert!(
        status.code().is_some(),
        "apf up ended by a signal: {status}"
    );
    let r: Value = serde_json::from_str(
        &std::fs::read_to_string(&report)
            .unwrap_or_else(|e| panic!("{name}: no report {}: {e}", report.display())),
    )
    .unwrap();
    let jitter = r["stages"]["control_jitter"].clone();
    let info = &received["bridge_info"];
    let bytes_per_s = match (info["bytes"].as_f64(), info["uptime_s"].as_f64()) {
        (Some(b), Some(u)) if u > 0.0 => json!(b / u),
        _ => Value::Null,
    };
    let ros2_bytes_per_s = match (info["ros2_bytes"].as_f64(), info["uptime_s"].as_f64()) {
        (Some(b), Some(u)) if u > 0.0 => json!(b / u),
        _ => Value::Null,
    };
    json!({
        "case": name,
        "bridge_ros2_bytes_per_s": ros2_bytes_per_s,
        "control_jitter": jitter,
        "missed_ticks": r["counters"]["missed_ticks"],
        "late_wakeup_ticks": r["counters"]["late_wakeup_ticks"],
        "contention": r["contention"],
        "loadavg_at_start": loadavg.split_whitespace().take(3).collect::<Vec<_>>().join(" "),
        "bridge_cpu_pct": bridge_cpu_pct,
        "bridge_bytes_per_s": bytes_per_s,
        "telemetry_latency": received,
    })
}

fn us(v: &Value, key: &str) -> String {
    v[key].as_f64().map_or("-".into(), |x| format!("{x:.1}"))
}

fn ns_us(v: &Value, key: &str) -> String {
    v[key]
        .as_f64()
        .map_or("-".into(), |x| format!("{:.1}", x / 1e3))
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let flag = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let seconds: f64 = flag("--seconds").map_or(10.0, |s| s.parse().expect("--seconds S"));
    // Re-run inside the laptop namespace: subscribe, write what was measured, exit.
    if let Some(endpoint) = flag("--laptop") {
        let config = flag("--zenoh-config").map(PathBuf::from);
        let r = laptop(&endpoint, seconds, config.as_deref());
        let out = flag("--json").expect("--laptop needs --json FILE");
        std::fs::write(out, serde_json::to_string(&received_json(&r)).unwrap()).unwrap();
        return;
    }
    if args.iter().any(|a| a == "--list") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut cases = vec![
        run_case(Place::None, seconds, dir.path(), "no-bridge"),
        run_case(Place::Loopback, seconds, dir.path(), "loopback"),
        run_case(Place::LoopbackRos2, seconds, dir.path(), "ros2"),
    ];
    match Net::create() {
        Ok(net) => {
            let configs = TlsConfigs::write(dir.path(), &net.robot_ip);
            let place = Place::Netns(&net, &configs);
            cases.push(run_case(place, seconds, dir.path(), "netns"));
        }
        Err(why) => println!("bridge, netns: skipped: cannot make network namespaces here ({why})"),
    }
    println!();
    println!(
        "{:<11} {:>10} {:>10} {:>10} {:>10} {:>7} {:>9} {:>10} {:>10} {:>6} {:>8}  {:<9} load at start",
        "case",
        "jitter p50",
        "p99",
        "p99.9",
        "max µs",
        "missed",
        "bridge %",
        "JSON kB/s",
        "CDR kB/s",
        rt::host::CELL_HEADERS[0],
        rt::host::CELL_HEADERS[1],
        rt::host::CELL_HEADERS[2],
    );
    for c in &cases {
        let j = &c["control_jitter"];
        let contention: Option<rt::host::Contention> =
            serde_json::from_value(c["contention"].clone()).ok();
        let [steal, outside, machine] = rt::host::contention_cells(contention.as_ref());
        println!(
            "{:<11} {:>10} {:>10} {:>10} {:>10} {:>7} {:>9} {:>10} {:>10} {steal:>6} {outside:>8}  {machine:<9} {}",
            c["case"].as_str().unwrap_or(""),
            ns_us(j, "p50_ns"),
            ns_us(j, "p99_ns"),
            ns_us(j, "p999_ns"),
            ns_us(j, "max_ns"),
            c["missed_ticks"],
            c["bridge_cpu_pct"]
                .as_f64()
                .map_or("-".into(), |x| format!("{x:.1}")),
            c["bridge_bytes_per_s"]
                .as_f64()
                .map_or("-".into(), |x| format!("{:.1}", x / 1e3)),
            c["bridge_ros2_bytes_per_s"]
                .as_f64()
                .filter(|x| *x > 0.0)
                .map_or("-".into(), |x| format!("{:.1}", x / 1e3)),
            c["loadavg_at_start"].as_str().unwrap_or("-"),
        );
    }
    println!(
        "steal%/outside%: CPU stolen by the hypervisor / used outside the set over each case's \
         `apf up` run (its report), percent of the machine"
    );
    if cases.iter().any(|c| c["contention"]["contended"] == true) {
        println!("{}", rt::host::CONTENDED_NOTE);
    }
    println!();
    println!(
        "telemetry latency, bus publish to subscriber arrival (µs):\n{:<11} {:<16} {:>8} {:>9} {:>9} {:>9} {:>9}",
        "case", "topic", "count", "p50", "p99", "p99.9", "max"
    );
    for c in &cases {
        let t = &c["telemetry_latency"];
        if t.is_null() {
            continue;
        }
        let mut rows: Vec<(String, &Value)> = vec![("all".into(), &t["all"])];
        if let Some(o) = t["topics"].as_object() {
            rows.extend(o.iter().map(|(k, v)| (k.clone(), v)));
        }
        for (topic, s) in rows {
            println!(
                "{:<11} {:<16} {:>8} {:>9} {:>9} {:>9} {:>9}",
                c["case"].as_str().unwrap_or(""),
                topic,
                s["count"],
                us(s, "p50_us"),
                us(s, "p99_us"),
                us(s, "p999_us"),
                us(s, "max_us")
            );
        }
    }
    if let Some(path) = flag("--json") {
        std::fs::write(&path, serde_json::to_string_pretty(&cases).unwrap()).unwrap();
        println!("\nwritten to {path}");
    }
}
