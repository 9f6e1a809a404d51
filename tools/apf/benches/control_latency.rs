//! Action delay and control jitter of the whole process set, in one run, under four
//! conditions: SCHED_FIFO as the built-in manifest asks vs normal scheduling for every process,
//! each with and without a CPU hog on the other core (the one the sim, sensing and inference
//! share: core 0; control has core 1) — and, to show what FIFO buys, a hog on control's own
//! core.
//!
//! `cargo bench -p apf --bench control_latency -- [--seconds S] [--json FILE]`
//!
//! Each case is a real `apf up` of the built-in manifest for S seconds (default 10); the numbers
//! come from its report. Goal on this machine (issue 5): action delay p99 ≤ 3 ms, control
//! jitter p99 ≤ 100 µs under load.

use serde_json::Value;
use std::path::Path;
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

const APF: &str = env!("CARGO_BIN_EXE_apf");

struct Case {
    name: &'static str,
    fifo: bool,
    hog_cpu: Option<usize>,
}

fn manifest(dir: &Path, fifo: bool) -> std::path::PathBuf {
    let text = include_str!("../manifests/sim.toml");
    let text: String = if fifo {
        text.to_string()
    } else {
        text.lines()
            .filter(|l| !l.trim_start().starts_with("priority"))
            .map(|l| format!("{l}\n"))
            .collect()
    };
    let path = dir.join(if fifo { "fifo.toml" } else { "normal.toml" });
    std::fs::write(&path, text).unwrap();
    path
}

/// Busy threads pinned to `cpu` until `stop`.
fn hog(cpu: usize, stop: Arc<AtomicBool>) -> Vec<std::thread::JoinHandle<()>> {
    (0..2)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let _ = rt::thread::RtSetup {
                    cpu: Some(cpu),
                    ..Default::default()
                }
                .apply();
                let mut x = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    for _ in 0..10_000 {
                        x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                    }
                    std::hint::black_box(x);
                }
            })
        })
        .collect()
}

fn stage(r: &Value, name: &str, key: &str) -> f64 {
    r["stages"][name][key].as_f64().unwrap_or(f64::NAN) / 1e3
}

fn main() {
    let mut seconds = 10.0;
    let mut json_out = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--seconds" => {
                seconds = args
                    .next()
                    .and_then(|v| v.parse().ok())
                    .expect("--seconds S")
            }
            "--json" => json_out = args.next(),
            "--bench" => {}
            other => panic!("unknown argument {other} (use --seconds S, --json FILE)"),
        }
    }
    let cases = [
        Case {
            name: "fifo",
            fifo: true,
            hog_cpu: None,
        },
        Case {
            name: "fifo + hog core 0",
            fifo: true,
            hog_cpu: Some(0),
        },
        Case {
            name: "normal",
            fifo: false,
            hog_cpu: None,
        },
        Case {
            name: "normal + hog core 0",
            fifo: false,
            hog_cpu: Some(0),
        },
        Case {
            name: "fifo + hog core 1",
            fifo: true,
            hog_cpu: Some(1),
        },
        Case {
            name: "normal + hog core 1",
            fifo: false,
            hog_cpu: Some(1),
        },
    ];
    let dir = tempfile::tempdir().unwrap();
    let mut results = Vec::new();
    println!(
        "control_latency: {} cases × {seconds} s of `apf up` (built-in sim manifest); hog = 2 busy threads pinned to the core",
        cases.len()
    );
    for (k, c) in cases.iter().enumerate() {
        let stop = Arc::new(AtomicBool::new(false));
        let hogs = c
            .hog_cpu
            .map(|cpu| hog(cpu, stop.clone()))
            .unwrap_or_default();
        let report = dir.path().join(format!("report-{k}.json"));
        let status = Command::new(APF)
            .arg("up")
            .arg(manifest(dir.path(), c.fifo))
            .args(["--duration", &seconds.to_string()])
            .arg("--report")
            .arg(&report)
            .arg("--run-dir")
            .arg(dir.path().join(format!("run-{k}")))
            .args([
                "--bus",
                &format!("apf-bench-ctl-{}-{k}", std::process::id()),
            ])
            .stdout(std::process::Stdio::null())
            .status()
            .expect("apf up runs");
        stop.store(true, Ordering::Relaxed);
        for h in hogs {
            let _ = h.join();
        }
        std::thread::sleep(Duration::from_millis(300));
        let text = match std::fs::read_to_string(&report) {
            Ok(t) => t,
            Err(e) => {
                println!("  {:<22} no report ({e}); apf up: {status}", c.name);
                continue;
            }
        };
        let r: Value = serde_json::from_str(&text).unwrap();
        results.push((c, r));
        eprintln!("  {} done", c.name);
    }
    println!(
        "\n{:<22} {:>9} {:>9} {:>9} {:>9} | {:>9} {:>9} {:>9} {:>9} | {:>6} {:>6}",
        "case",
        "delay p50",
        "p99",
        "p99.9",
        "max",
        "jitter p50",
        "p99",
        "p99.9",
        "max",
        "missed",
        "ticks"
    );
    println!(
        "{:<22} {:>39} | {:>40} |",
        "", "action delay, µs", "control jitter, µs"
    );
    for (c, r) in &results {
        println!(
            "{:<22} {:>9.0} {:>9.0} {:>9.0} {:>9.0} | {:>10.1} {:>9.1} {:>9.1} {:>9.1} | {:>6} {:>6}",
            c.name,
            stage(r, "action_delay", "p50_ns"),
            stage(r, "action_delay", "p99_ns"),
            stage(r, "action_delay", "p999_ns"),
            stage(r, "action_delay", "max_ns"),
            stage(r, "control_jitter", "p50_ns"),
            stage(r, "control_jitter", "p99_ns"),
            stage(r, "control_jitter", "p999_ns"),
            stage(r, "control_jitter", "max_ns"),
            r["counters"]["missed_ticks"],
            r["counters"]["control_ticks"],
        );
    }
    let get = |name: &str| results.iter().find(|(c, _)| c.name == name).map(|(_, r)| r);
    if let Some(r) = get("fifo + hog core 0") {
        let d = stage(r, "action_delay", "p99_ns");
        let j = stage(r, "control_jitter", "p99_ns");
        println!(
            "\ngoal (fifo, hog on the other core): action delay p99 <= 3000 µs: {d:.0} µs -> {}; control jitter p99 <= 100 µs: {j:.1} µs -> {}",
            if d <= 3000.0 { "met" } else { "NOT MET" },
            if j <= 100.0 { "met" } else { "NOT MET" }
        );
    }
    if let (Some(f), Some(n)) = (get("fifo + hog core 1"), get("normal + hog core 1")) {
        println!(
            "hog on control's core: jitter p99 fifo {:.1} µs vs normal {:.1} µs",
            stage(f, "control_jitter", "p99_ns"),
            stage(n, "control_jitter", "p99_ns")
        );
    }
    if let Some(path) = json_out {
        let all: Vec<Value> = results
            .iter()
            .map(|(c, r)| serde_json::json!({"case": c.name, "report": r}))
            .collect();
        std::fs::write(&path, serde_json::to_string_pretty(&all).unwrap()).unwrap();
        println!("reports written to {path}");
    }
}
