//! Action delay and control jitter of the whole process set, in one run, under four
//! conditions: SCHED_FIFO as the built-in manifest asks vs normal scheduling for every process,
//! each with and without a CPU hog on the other core (the one the sim, sensing and inference
//! share: core 0; control has core 1) — and, to show what FIFO buys, a hog on control's own
//! core. The FIFO cases without a hog and with the hog on core 0 run three times: as the sim
//! set's `control.toml` says without `cpu_latency_us` and `wake_spin_us`, with
//! `cpu_latency_us = 0` (control holds idle states off through `/dev/cpu_dma_latency`; "+ qos"
//! in the table), and with `wake_spin_us = 50` (control wakes 50 µs early and busy-waits to
//! the deadline; "+ spin").
//!
//! The last cases are the schedules, side by side on a simulated IMU that keeps its own
//! clock (`[imu] rate_error_ppm` 0, +40 and −100, wander 3 ppm), all on the mlp engine:
//! `grid` (inference on a fixed grid half-way between control ticks, control's ticks free),
//! `fixed-phase` (`--schedule on-imu` with the IMU's first sample set by hand, `[imu]
//! phase_us` 1600, where it suits this machine at 0 ppm: the way the fast figure used to be
//! had; the drift walks it away), and `locked`, the default (inference started by the IMU
//! sample, control's ticks locked to the same samples, `control::lock`, and its tick's wait
//! for a late action, `control::wait`; the other two run without that wait, as they did).
//! All three run control as shipped (`wake_spin_us = 50`, `cpu_latency_us = 0`). A table
//! splits each one's action delay into its parts and gives the lock's state at the end.
//!
//! Before the cases, the machine's own wake-up floor (`rt::floor`: one SCHED_FIFO thread per
//! core that only sleeps to a 1 kHz grid, for S seconds, at most 10): every stage of the set
//! wakes at least once per step, so no case's tail can be read below it.
//!
//! `cargo bench -p apf --bench control_latency -- [--seconds S] [--json FILE] [--cases A,B]`
//!
//! Each case is a real `apf up` of the built-in manifest for S seconds (default 10); the numbers
//! come from its report. Goal on this machine: action delay p99 ≤ 3 ms, control
//! jitter p99 ≤ 100 µs under load.
//!
//! Each case also records how contended the machine was over it (steal, and CPU used outside
//! this process, its hog threads and its `apf up` with the whole set: `steal%`, `outside%`,
//! [`rt::host::Contention`]); the JSON carries it per case as `contention`, beside the `apf up`
//! report's own (`report.contention`: over the set's run only, and with the hog counted as
//! outside work, so a hog case reads as contended there).

use rt::host::{ContentionMeter, Machine};
use serde_json::Value;
use std::path::Path;
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

const APF: &str = env!("CARGO_BIN_EXE_apf");

/// The idle-exit latency control asks for in the "+ qos" cases, µs.
const QOS_US: u32 = 0;

/// The wake-up spin of the "+ spin" cases, µs (control's `wake_spin_us`).
const SPIN_US: u32 = 50;

struct Case {
    name: String,
    fifo: bool,
    hog_cpu: Option<usize>,
    /// Control's `cpu_latency_us` (`None`: the key is left out).
    cpu_latency_us: Option<u32>,
    /// Control's `wake_spin_us` (`None`: the key is left out).
    wake_spin_us: Option<u32>,
    /// How inference runs (`None`: as the manifest says: ort on the fixed grid).
    policy: Option<PolicyTiming>,
}

/// Inference's engine and schedule, control's lock and the simulated IMU's clock, for the
/// schedule cases.
#[derive(Clone, Copy)]
struct PolicyTiming {
    backend: &'static str,
    schedule: &'static str,
    /// Control's `lock_to_imu`.
    lock: bool,
    /// The sim's `[imu] phase_us` (`None`: a phase of its own).
    imu_phase_us: Option<u32>,
    /// The sim's `[imu] rate_error_ppm`.
    imu_ppm: i32,
}

/// The simulated IMU's hand-set phase in the fixed-phase cases: its first frame leaves the
/// sim this long after a multiple of 2 ms (control's free ticks), so one arrives a little
/// before the step must start (a lead before the tick: 50 µs of margin plus the recent
/// steps' p90, about 110 µs with mlp here). What a user with a synchronised IMU would set:
/// `phase = control period - lead - transfer`; an IMU on its own clock does not keep it.
const MLP_IMU_PHASE_US: u32 = 1_600;

/// The IMU rate errors the schedule cases run on, ppm.
const IMU_PPM: [i32; 3] = [0, 40, -100];

/// The shipped sim.toml with the IMU's rate error and, if given, its phase set.
fn sim_config(dir: &Path, k: usize, phase_us: Option<u32>, ppm: i32) -> std::path::PathBuf {
    let text = include_str!("../../../tools/sim/sim.toml");
    assert!(text.contains("\n[imu]\n"), "sim.toml has no [imu] table");
    assert!(
        text.contains("\nrate_error_ppm = "),
        "sim.toml has no rate_error_ppm"
    );
    let phase = phase_us.map_or(String::new(), |p| format!("phase_us = {p}.0\n"));
    let text: String = text
        .lines()
        .filter(|l| !l.starts_with("rate_error_ppm"))
        .map(|l| format!("{l}\n"))
        .collect();
    let text = text.replacen(
        "\n[imu]\n",
        &format!("\n[imu]\n{phase}rate_error_ppm = {ppm}.0\n"),
        1,
    );
    let path = dir.join(format!("sim-{k}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// The sim set's control config with `cpu_latency_us` and `wake_spin_us` set as the case
/// asks (whatever the file in the tree says).
fn control_config(dir: &Path, k: usize, c: &Case) -> std::path::PathBuf {
    let text = include_str!("../../../services/control/control.toml");
    let mut out = String::new();
    // At the top, so the keys can never land inside a table of the file.
    if let Some(us) = c.cpu_latency_us {
        out.push_str(&format!("cpu_latency_us = {us}\n"));
    }
    if let Some(us) = c.wake_spin_us {
        out.push_str(&format!("wake_spin_us = {us}\n"));
    }
    let lock = c.policy.is_none_or(|p| p.lock);
    out.push_str(&format!("lock_to_imu = {lock}\n"));
    // The old schedules ran without the tick's wait for a late action (control::wait).
    let wait = c.policy.is_some() && !lock;
    if wait {
        out.push_str("action_wait_us = 0\n");
    }
    let mut replaced = vec!["cpu_latency_us", "wake_spin_us", "lock_to_imu"];
    if wait {
        replaced.push("action_wait_us");
    }
    for l in text.lines().filter(|l| {
        let l = l.trim_start();
        !replaced.iter().any(|key| l.starts_with(key))
    }) {
        out.push_str(l);
        out.push('\n');
    }
    let path = dir.join(format!("control-{k}.toml"));
    std::fs::write(&path, out).unwrap();
    path
}

fn manifest(
    dir: &Path,
    k: usize,
    fifo: bool,
    control: &Path,
    policy: Option<PolicyTiming>,
) -> std::path::PathBuf {
    const CONTROL_TOML: &str = "{repo}/services/control/control.toml";
    const SIM_ARGS: &str = r#"args = ["--dev-dir", "{run_dir}/dev""#;
    const INFERENCE_ARGS: &str =
        r#"args = ["--config", "{repo}/services/inference/policies/agile_pf.toml""#;
    let text = include_str!("../manifests/sim.toml");
    for needle in [CONTROL_TOML, SIM_ARGS, INFERENCE_ARGS] {
        assert!(
            text.contains(needle),
            "the built-in manifest no longer has {needle}"
        );
    }
    let mut text = text.replace(CONTROL_TOML, &control.display().to_string());
    if let Some(p) = policy {
        const SCHEDULE: &str = r#""--schedule", "locked"]"#;
        assert!(
            text.contains(SCHEDULE),
            "the built-in manifest no longer has {SCHEDULE}"
        );
        text = text.replacen(
            INFERENCE_ARGS,
            &format!(r#"{INFERENCE_ARGS}, "--backend", "{}""#, p.backend),
            1,
        );
        text = text.replace(SCHEDULE, &format!(r#""--schedule", "{}"]"#, p.schedule));
        let sim = sim_config(dir, k, p.imu_phase_us, p.imu_ppm);
        text = text.replacen(
            SIM_ARGS,
            &format!(r#"{SIM_ARGS}, "--config", "{}""#, sim.display()),
            1,
        );
    }
    let text: String = if fifo {
        text.to_string()
    } else {
        text.lines()
            .filter(|l| !l.trim_start().starts_with("priority"))
            .map(|l| format!("{l}\n"))
            .collect()
    };
    let path = dir.join(format!("manifest-{k}.toml"));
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
    let mut seconds: f64 = 10.0;
    let mut json_out = None;
    let mut only: Option<Vec<String>> = None;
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
            "--cases" => {
                only = Some(
                    args.next()
                        .expect("--cases NAME[,NAME...]")
                        .split(',')
                        .map(str::to_string)
                        .collect::<Vec<_>>(),
                )
            }
            "--bench" => {}
            other => {
                panic!("unknown argument {other} (use --seconds S, --json FILE, --cases NAME,...)")
            }
        }
    }
    let case = |name: &str, fifo, hog_cpu, cpu_latency_us, wake_spin_us| Case {
        name: name.to_string(),
        fifo,
        hog_cpu,
        cpu_latency_us,
        wake_spin_us,
        policy: None,
    };
    let names: Vec<[String; 3]> = IMU_PPM
        .iter()
        .map(|ppm| ["grid", "fixed-phase", "locked"].map(|s| format!("{s} {ppm:+} ppm")))
        .collect();
    let timed = |name: &str, schedule, lock, imu_phase_us, imu_ppm| Case {
        policy: Some(PolicyTiming {
            backend: "mlp",
            schedule,
            lock,
            imu_phase_us,
            imu_ppm,
        }),
        // Control as shipped (control.toml: cpu_latency_us = 0, wake_spin_us = 50).
        ..case(name, true, None, Some(QOS_US), Some(SPIN_US))
    };

    // Each "+ qos" and "+ spin" case runs right after its baseline, so all see the same
    // machine.
    let cases = [
        case("fifo", true, None, None, None),
        case("fifo + qos", true, None, Some(QOS_US), None),
        case("fifo + spin", true, None, None, Some(SPIN_US)),
        case("fifo + hog core 0", true, Some(0), None, None),
        case("fifo + hog core 0 + qos", true, Some(0), Some(QOS_US), None),
        case(
            "fifo + hog core 0 + spin",
            true,
            Some(0),
            None,
            Some(SPIN_US),
        ),
        case("normal", false, None, None, None),
        case("normal + hog core 0", false, Some(0), None, None),
        case("fifo + hog core 1", true, Some(1), None, None),
        case("normal + hog core 1", false, Some(1), None, None),
    ];
    // The schedules, side by side per IMU rate error.
    let schedules = IMU_PPM.iter().zip(&names).flat_map(|(&ppm, n)| {
        [
            timed(&n[0], "grid", false, None, ppm),
            timed(&n[1], "on-imu", false, Some(MLP_IMU_PHASE_US), ppm),
            timed(&n[2], "locked", true, None, ppm),
        ]
    });
    let cases: Vec<Case> = cases
        .into_iter()
        .chain(schedules)
        .filter(|c| only.as_ref().is_none_or(|o| o.contains(&c.name)))
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let mut results = Vec::new();
    println!(
        "control_latency: {} cases × {seconds} s of `apf up` (built-in sim manifest); hog = 2 busy threads pinned to the core",
        cases.len()
    );
    println!(
        "+ qos: control.toml with cpu_latency_us = {QOS_US}; /dev/cpu_dma_latency {}",
        // Opening adds a request with no constraint; dropping removes it.
        match std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/cpu_dma_latency")
        {
            Ok(_) => "is writable (the request is granted)".to_string(),
            Err(e) => format!("cannot be opened ({e}): control warns and holds nothing"),
        }
    );
    let machine = Machine::describe();
    println!("machine: {machine}");
    println!("load average at start: {}", machine.loadavg_at_start);
    let floor_opts = rt::floor::FloorOptions::all_cores(Duration::from_secs_f64(seconds.min(10.0)));
    println!(
        "wake-up floor ({} s, SCHED_FIFO {} thread per core sleeping to a 1 kHz grid, nothing else of ours running):",
        floor_opts.duration.as_secs_f64(),
        floor_opts.fifo_priority.unwrap_or(0)
    );
    let floor: Vec<Value> = rt::floor::measure(&floor_opts)
        .iter()
        .map(|core| {
            println!("  {}", core.line(floor_opts.duration));
            let us = |q: f64| core.lateness.value_at_quantile(q) as f64 / 1e3;
            serde_json::json!({
                "cpu": core.cpu, "pinned": core.pinned, "fifo": core.fifo, "wakeups": core.ticks,
                "p50_us": us(0.5), "p99_us": us(0.99), "p999_us": us(0.999),
                "max_us": core.lateness.max() as f64 / 1e3, "stalls_ge_1ms": core.stalls,
            })
        })
        .collect();
    let no_figures = |e: std::io::Error| eprintln!("warning: no contention figures ({e})");
    for (k, c) in cases.iter().enumerate() {
        // The case's window: its hogs and its `apf up` (reaped by `status()`), whole.
        let meter = ContentionMeter::start().map_err(no_figures).ok();
        let stop = Arc::new(AtomicBool::new(false));
        let hogs = c
            .hog_cpu
            .map(|cpu| hog(cpu, stop.clone()))
            .unwrap_or_default();
        let report = dir.path().join(format!("report-{k}.json"));
        let status = Command::new(APF)
            .arg("up")
            .arg(manifest(
                dir.path(),
                k,
                c.fifo,
                &control_config(dir.path(), k, c),
                c.policy,
            ))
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
        let contention = meter.and_then(|m| m.finish().map_err(no_figures).ok());
        std::thread::sleep(Duration::from_millis(300));
        let text = match std::fs::read_to_string(&report) {
            Ok(t) => t,
            Err(e) => {
                println!("  {:<24} no report ({e}); apf up: {status}", c.name);
                continue;
            }
        };
        let r: Value = serde_json::from_str(&text).unwrap();
        results.push((c, r, contention));
        eprintln!("  {} done", c.name);
    }
    println!(
        "\n{:<24} {:>9} {:>9} {:>9} {:>9} | {:>9} {:>9} {:>9} {:>9} | {:>6} {:>6} | {:>6} {:>8}  machine",
        "case",
        "delay p50",
        "p99",
        "p99.9",
        "max",
        "jitter p50",
        "p99",
        "p99.9",
        "max",
        "own/late",
        "ticks",
        "steal%",
        "outside%"
    );
    println!(
        "{:<24} {:>39} | {:>40} | {:>13} | {:>15}",
        "", "action delay, µs", "control jitter, µs", "missed ticks", "contention, %"
    );
    for (c, r, contention) in &results {
        println!(
            "{:<24} {:>9.0} {:>9.0} {:>9.0} {:>9.0} | {:>10.1} {:>9.1} {:>9.1} {:>9.1} | {:>6} {:>6} | {}",
            c.name,
            stage(r, "action_delay", "p50_ns"),
            stage(r, "action_delay", "p99_ns"),
            stage(r, "action_delay", "p999_ns"),
            stage(r, "action_delay", "max_ns"),
            stage(r, "control_jitter", "p50_ns"),
            stage(r, "control_jitter", "p99_ns"),
            stage(r, "control_jitter", "p999_ns"),
            stage(r, "control_jitter", "max_ns"),
            format!(
                "{}/{}",
                r["counters"]["overrun_ticks"], r["counters"]["late_wakeup_ticks"]
            ),
            r["counters"]["control_ticks"],
            rt::host::contention_columns(contention.as_ref()),
        );
    }
    let get = |name: &str| {
        results
            .iter()
            .find(|(c, _, _)| c.name == name)
            .map(|(_, r, _)| r)
    };
    println!();
    for name in [
        "fifo + hog core 0",
        "fifo + hog core 0 + qos",
        "fifo + hog core 0 + spin",
    ] {
        if let Some(r) = get(name) {
            let d = stage(r, "action_delay", "p99_ns");
            let j = stage(r, "control_jitter", "p99_ns");
            println!(
                "goal ({name}): action delay p99 <= 3000 µs: {d:.0} µs -> {}; control jitter p99 <= 100 µs: {j:.1} µs -> {}",
                if d <= 3000.0 { "met" } else { "NOT MET" },
                if j <= 100.0 { "met" } else { "NOT MET" }
            );
        }
    }
    for (base, qos) in [
        ("fifo", "fifo + qos"),
        ("fifo + hog core 0", "fifo + hog core 0 + qos"),
    ] {
        if let (Some(b), Some(q)) = (get(base), get(qos)) {
            println!(
                "cpu_latency_us = {QOS_US} ({base}): jitter p99 {:.1} µs -> {:.1} µs",
                stage(b, "control_jitter", "p99_ns"),
                stage(q, "control_jitter", "p99_ns")
            );
        }
    }
    for (base, spin) in [
        ("fifo", "fifo + spin"),
        ("fifo + hog core 0", "fifo + hog core 0 + spin"),
    ] {
        if let (Some(b), Some(q)) = (get(base), get(spin)) {
            println!(
                "wake_spin_us = {SPIN_US} ({base}): jitter p99 {:.1} µs -> {:.1} µs",
                stage(b, "control_jitter", "p99_ns"),
                stage(q, "control_jitter", "p99_ns")
            );
        }
    }
    // Where the delay goes in the phase-alignment cases, and their goal.
    let timed: Vec<_> = results
        .iter()
        .filter(|(c, _, _)| c.policy.is_some())
        .collect();
    if !timed.is_empty() {
        println!(
            "\naction delay parts, mean µs (they add up to the delay's mean; control::ACTION_DELAY_PARTS):"
        );
        println!(
            "{:<22} {:>7} = {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} | {:>9}",
            "case",
            "delay",
            "sensor",
            "obs",
            "infer",
            "publish",
            "a->tick",
            "t->write",
            "lock err p99"
        );
        for (c, r, _) in &timed {
            let mean = |n: &str| stage(r, n, "mean_ns");
            println!(
                "{:<22} {:>7.0} = {:>7.0} {:>7.0} {:>7.0} {:>7.0} {:>7.0} {:>7.0} | {:>9.1}",
                c.name,
                mean("action_delay"),
                mean("delay_sensor_age"),
                mean("delay_observation"),
                mean("delay_inference"),
                mean("delay_publish"),
                mean("action_to_tick"),
                mean("tick_to_write"),
                stage(r, "tick_lock_error", "p99_ns"),
            );
        }
    }
    for n in &names {
        let (base, aligned) = (n[0].as_str(), n[2].as_str());
        if let (Some(b), Some(a)) = (get(base), get(aligned)) {
            let d = stage(a, "action_delay", "p99_ns");
            let (jb, ja) = (
                stage(b, "control_jitter", "p99_ns"),
                stage(a, "control_jitter", "p99_ns"),
            );
            println!(
                "{aligned} vs {base}: action delay p99 {:.0} -> {d:.0} µs (goal <= 300 µs: {}); control jitter p99 {jb:.1} -> {ja:.1} µs ({})",
                stage(b, "action_delay", "p99_ns"),
                if d <= 300.0 { "met" } else { "NOT MET" },
                if ja <= jb * 1.2 + 5.0 {
                    "not worse beyond noise"
                } else {
                    "WORSE"
                }
            );
        }
    }
    if let (Some(f), Some(n)) = (get("fifo + hog core 1"), get("normal + hog core 1")) {
        println!(
            "hog on control's core: jitter p99 fifo {:.1} µs vs normal {:.1} µs",
            stage(f, "control_jitter", "p99_ns"),
            stage(n, "control_jitter", "p99_ns")
        );
    }
    if results
        .iter()
        .any(|(_, _, c)| c.is_some_and(|c| c.contended))
    {
        println!("{}", rt::host::CONTENDED_NOTE);
    }
    if let Some(path) = json_out {
        let cases: Vec<Value> = results
            .iter()
            .map(|(c, r, contention)| {
                serde_json::json!({
                    "case": c.name,
                    "cpu_latency_us": c.cpu_latency_us,
                    "wake_spin_us": c.wake_spin_us,
                    "contention": contention,
                    "report": r
                })
            })
            .collect();
        let all = serde_json::json!({ "wake_floor": floor, "cases": cases });
        std::fs::write(&path, serde_json::to_string_pretty(&all).unwrap()).unwrap();
        println!("reports written to {path}");
    }
}
