//! Switch-over time of a policy hot-swap: `apf swap-policy` request → the control tick that
//! applied the new policy's first action, over repeated swaps in one running set, against the
//! same run's normal path (a policy action published → the control tick that consumed it,
//! control's `action_to_tick` stage) as the baseline.
//!
//! `cargo bench -p apf --bench swap_switch_over -- [--swaps N]` (default 10).
//!
//! The set is the built-in manifest; the swaps alternate between two copies of the shipped
//! policy config (same networks, another policy id). Also counts the ticks control missed
//! during each switch (the goal: none), and how contended the machine was over the run (steal,
//! and CPU used outside this process and its `apf up` / `apf swap-policy` children,
//! [`rt::host::Contention`]).

use rt::host::{ContentionMeter, Machine};
use shm_types::{Bus, PublisherId, SafetyState};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn copy_config(dir: &Path, tag: &str) -> PathBuf {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let text =
        std::fs::read_to_string(repo.join("services/inference/policies/agile_pf.toml")).unwrap();
    let fixtures = repo.join("services/inference/fixtures");
    let text = text.replace(
        "file = \"../fixtures/",
        &format!("file = \"{}/", fixtures.display()),
    );
    let path = dir.join(format!("agile_pf_{tag}.toml"));
    std::fs::write(&path, format!("{text}\n# copy {tag}\n")).unwrap();
    path
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    let i = ((p / 100.0) * (sorted.len() as f64 - 1.0)).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let swaps: usize = args
        .iter()
        .position(|a| a == "--swaps")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(10);
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let bus = format!("apf-bench-swap-{}", std::process::id());
    let node = Bus::new(&bus, "swap-bench").unwrap();
    let status = node.control_status().unwrap().subscriber(1).unwrap();
    let latency = node.latency().unwrap().subscriber(256).unwrap();
    let machine = Machine::describe();
    // The measured window: `apf up`'s whole life (it and every swap-policy are reaped inside).
    let no_figures = |e: std::io::Error| eprintln!("warning: no contention figures ({e})");
    let meter = ContentionMeter::start().map_err(no_figures).ok();
    let mut up = Command::new(APF)
        .args(["up", "--duration", "600", "--bus", &bus])
        .arg("--run-dir")
        .arg(&run_dir)
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let configs = [copy_config(dir.path(), "a"), copy_config(dir.path(), "b")];
    let mut switch_ms = Vec::new();
    let mut missed = 0u64;
    let mut refused = 0usize;
    let deadline = Instant::now() + Duration::from_secs(300);
    while switch_ms.len() < swaps && Instant::now() < deadline {
        // Drive first (a loaded machine may make control damp and recover on its own).
        match status.latest() {
            Ok(Some(s)) if s.state() == SafetyState::Policy => {}
            _ => {
                std::thread::sleep(Duration::from_millis(50));
                continue;
            }
        }
        let config = &configs[switch_ms.len() % 2];
        let out = Command::new(APF)
            .arg("swap-policy")
            .arg(config)
            .args(["--bus", &bus])
            .arg("--run-dir")
            .arg(&run_dir)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        let parse = |key: &str, end: &str| -> Option<f64> {
            let rest = &text[text.find(key)? + key.len()..];
            rest[..rest.find(end)?].trim().parse().ok()
        };
        match (
            out.status.success(),
            parse("switch-over", "ms"),
            parse("missed ticks during the switch:", "("),
        ) {
            (true, Some(ms), Some(m)) => {
                switch_ms.push(ms);
                missed += m as u64;
            }
            _ => {
                refused += 1;
                eprintln!(
                    "swap refused: {}",
                    String::from_utf8_lossy(&out.stderr).trim()
                );
            }
        }
        std::thread::sleep(Duration::from_millis(300));
    }
    // Baseline from the same run: control's action_to_tick stage.
    let mut baseline = None;
    while let Ok(Some(s)) = latency.recv() {
        if s.header.publisher == PublisherId::CONTROL.instance(1)
            && shm_types::str_from_fixed(&s.stage) == "action_to_tick"
        {
            baseline = Some(s);
        }
    }
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(up.id() as i32, libc::SIGINT) };
    let _ = up.wait();
    let contention = meter.and_then(|m| m.finish().map_err(no_figures).ok());

    assert!(
        !switch_ms.is_empty(),
        "no swap succeeded ({refused} refused)"
    );
    let mut sorted = switch_ms.clone();
    sorted.sort_by(f64::total_cmp);
    println!(
        "machine: {machine}, loadavg at start {}",
        machine.loadavg_at_start
    );
    println!(
        "swap switch-over (request -> first applied action of the new policy), {} swaps ({} refused):",
        switch_ms.len(),
        refused
    );
    println!(
        "  p50 {:.3} ms  p99 {:.3} ms  p99.9 {:.3} ms  max {:.3} ms;  missed ticks during switches: {missed}",
        pct(&sorted, 50.0),
        pct(&sorted, 99.0),
        pct(&sorted, 99.9),
        sorted[sorted.len() - 1]
    );
    match baseline {
        Some(b) => println!(
            "baseline, same run, action published -> control tick (action_to_tick, {} samples):\n  \
             p50 {:.3} ms  p99 {:.3} ms  p99.9 {:.3} ms  max {:.3} ms",
            b.count,
            b.p50_ns as f64 / 1e6,
            b.p99_ns as f64 / 1e6,
            b.p999_ns as f64 / 1e6,
            b.max_ns as f64 / 1e6
        ),
        None => println!("baseline: no action_to_tick snapshot received"),
    }
    println!("{}", rt::host::contention_line(contention.as_ref()));
    if contention.is_some_and(|c| c.contended) {
        println!("{}", rt::host::CONTENDED_NOTE);
    }
}
