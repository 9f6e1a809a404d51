//! Logger load at full rate: the real `apf-logger` process records full-rate traffic
//! (IMU, joint state, joint command, control status at 500 Hz; joystick 100 Hz; actions 50 Hz;
//! latency and heartbeats 10 Hz) published by this process over real shared memory for N
//! seconds. Prints the logger's CPU use (from /proc/<pid>/stat: the whole run, and per-second
//! p50/p99/max), bytes per minute on disk against the uncompressed JSON it wrote (the
//! baseline: what the same messages cost without zstd), the publisher's own CPU for scale, and
//! the drops the logger counted, and how contended the machine was over the publishing window
//! (steal, and CPU used outside this process and the logger, [`rt::host::Contention`]).
//!
//! `cargo bench -p logger --bench logger_load [-- --seconds N] [--zstd-level L]`

#[path = "../tests/common/traffic.rs"]
mod traffic;

use rt::host::{ContentionMeter, Machine};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn arg<T: std::str::FromStr>(name: &str, default: T) -> T {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// utime + stime of a process, seconds.
fn cpu_s(pid: &str) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    // Fields after the parenthesised command name (which may contain spaces).
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11).and_then(|v| v.parse().ok()).unwrap_or(0.0)
        + f.get(12).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // SAFETY: sysconf has no memory effects.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    ticks / hz
}

fn pct(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let seconds: u64 = arg("--seconds", 30);
    let level: u32 = arg("--zstd-level", 0);
    let root = format!("apf-bench-logger-{}", std::process::id());
    let dir = tempfile::tempdir().expect("temp dir");
    let file = dir.path().join("bench.mcap");
    let mut child = Command::new(env!("CARGO_BIN_EXE_apf-logger"))
        .args([
            "--out",
            file.to_str().unwrap(),
            "--zstd-level",
            &level.to_string(),
        ])
        .env("APF_BUS", &root)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting apf-logger");
    let pid = child.id().to_string();
    if let Err(e) = traffic::wait_for_logger(&root, Duration::from_secs(30)) {
        let _ = child.kill();
        panic!("{e}");
    }

    // Sample the logger's CPU once a second from a side thread while this thread publishes.
    let sampler = {
        let pid = pid.clone();
        std::thread::spawn(move || {
            let mut per_s = Vec::new();
            let mut last = cpu_s(&pid);
            let start = Instant::now();
            for k in 1..=seconds {
                let target = start + Duration::from_secs(k);
                std::thread::sleep(target.saturating_duration_since(Instant::now()));
                let now = cpu_s(&pid);
                per_s.push((now - last) * 100.0);
                last = now;
            }
            per_s
        })
    };
    // The measured window is the publishing; the logger is a live child then (not yet
    // reaped), so its CPU over the window is added to the measured work by hand.
    let no_figures = |e: std::io::Error| eprintln!("warning: no contention figures ({e})");
    let logger_ticks = || rt::host::process_cpu_ticks(Some(child.id()), false);
    let meter = ContentionMeter::start().map_err(no_figures).ok();
    let logger_ticks_before = logger_ticks().map_err(no_figures).ok();
    let self_before = cpu_s("self");
    let logger_before = cpu_s(&pid);
    let t0 = Instant::now();
    let published = traffic::publish_full_rate(&root, Duration::from_secs(seconds));
    let wall = t0.elapsed().as_secs_f64();
    let logger_cpu = cpu_s(&pid) - logger_before;
    let self_cpu = cpu_s("self") - self_before;
    let contention = match (meter, logger_ticks_before) {
        (Some(m), Some(before)) => logger_ticks()
            .and_then(|after| m.finish_with(after.saturating_sub(before)))
            .map_err(no_figures)
            .ok(),
        _ => None,
    };
    let mut per_s = sampler.join().expect("sampler");
    std::thread::sleep(Duration::from_millis(100));
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let out = child.wait_with_output().expect("waiting for apf-logger");
    assert!(
        out.status.success(),
        "apf-logger failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );

    let r = logger::check::check(&file).expect("reading the file back");
    let stats = r.last_stats.clone().unwrap_or_default();
    let json_bytes = stats["json_bytes"].as_u64().unwrap_or(0);
    let total_published: u64 = published.iter().sum();
    per_s.sort_by(f64::total_cmp);
    let per_min = |b: u64| b as f64 / wall * 60.0 / 1e6;
    println!(
        "logger_load: {seconds} s of full-rate traffic on {}, zstd level {}",
        Machine::describe(),
        if level == 0 {
            "default (3)".into()
        } else {
            level.to_string()
        }
    );
    println!(
        "  published {total_published} messages ({:.0}/s): imu {} joystick {} joint_state {} \
         joint_command {} policy_action {} control_status {} latency {} heartbeat {}",
        total_published as f64 / wall,
        published[0],
        published[1],
        published[2],
        published[3],
        published[4],
        published[5],
        published[6],
        published[7]
    );
    println!(
        "  logger CPU: {:.1}% of one core over the run; per second p50 {:.1}% p99 {:.1}% max {:.1}%",
        logger_cpu / wall * 100.0,
        pct(&per_s, 0.5),
        pct(&per_s, 0.99),
        per_s.last().copied().unwrap_or(0.0)
    );
    println!(
        "  publisher (this process, for scale): {:.1}% of one core",
        self_cpu / wall * 100.0
    );
    println!(
        "  on disk: {:.2} MB/min ({} bytes); baseline uncompressed JSON: {:.2} MB/min; ratio {:.1}x",
        per_min(r.bytes),
        r.bytes,
        per_min(json_bytes),
        json_bytes as f64 / r.bytes.max(1) as f64
    );
    println!(
        "  file: {} messages, complete: {}, drops: {}",
        r.messages,
        r.complete,
        r.drops.map_or("unknown".into(), |d| d.to_string())
    );
    println!("  {}", rt::host::contention_line(contention.as_ref()));
    if contention.is_some_and(|c| c.contended) {
        println!("{}", rt::host::CONTENDED_NOTE);
    }
}
