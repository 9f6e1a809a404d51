//! Inference latency per policy step (observation building + every model + action
//! post-processing) for the reference Agile-PF models and the vendor TRON1 policy, on ONNX
//! Runtime and tract, against TorchScript (the paper's LibTorch path through `torch.jit` in
//! Python, one thread, models only) in the same run.
//!
//! `cargo bench -p inference --features tract --bench inference_latency [-- --iterations N]`
//! (tract is a feature of the crate, off in a plain build)
//!
//! Goal for the encoder + actor pair, observation building included: p99 ≤ 50 µs and
//! at least 5× faster than TorchScript. The verdicts are printed, not asserted: speed is a
//! benchmark, not a test. The TorchScript column needs `tools/scripts/setup.sh --with-torch`;
//! without it the column says why it is missing.
//!
//! Every row also shows how contended the machine was while it was measured (steal, and CPU
//! used outside this process and its TorchScript child: `steal%`, `outside%`,
//! [`rt::host::Contention`]); a run with a contended row says so at the end.

use inference::backend::{BackendKind, KERNEL_ENV, Kernel, onnxruntime_library};
use inference::config::{LoadedConfig, PartRef, PolicyConfig};
use inference::observation::SensorFrame;
use inference::policy::Policy;
use rt::host::{Contention, Machine};
use rt::latency::new_histogram;
use serde_json::json;
use shm_types::monotonic_ns;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

const GOAL_P99_NS: u64 = 50_000;
const GOAL_SPEEDUP: f64 = 5.0;

#[derive(Debug, Clone, Copy, Default)]
struct Percentiles {
    p50: u64,
    p99: u64,
    p999: u64,
    max: u64,
    n: u64,
}

fn percentiles(samples: impl IntoIterator<Item = u64>) -> Percentiles {
    let mut h = new_histogram();
    for s in samples {
        rt::latency::record_clamped(&mut h, s);
    }
    Percentiles {
        p50: h.value_at_quantile(0.5),
        p99: h.value_at_quantile(0.99),
        p999: h.value_at_quantile(0.999),
        max: h.max(),
        n: h.len(),
    }
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1e3
}

/// A deterministic, slowly varying sensor sequence (a gentle sway), so every step sees new
/// inputs like on the robot.
fn frame(k: usize, default_q: &[f32]) -> SensorFrame {
    let t = k as f32 * 0.02;
    let s = (t * 2.0).sin();
    let (half, c) = (0.05 * s, (0.05 * s).cos());
    let mut f = SensorFrame {
        quat_wxyz: [c, half.sin(), 0.0, 0.0],
        gyro_rad_s: [0.3 * s, -0.1 * s, 0.05],
        command: [0.5, 0.0, 0.1 * s],
        ..Default::default()
    };
    for j in 0..6 {
        f.q_rad[j] = default_q[j] + 0.1 * (t * 3.0 + j as f32).sin();
        f.dq_rad_s[j] = 0.3 * (t * 3.0 + j as f32).cos();
    }
    f
}

/// The robot a shipped policy runs on, `rt/robots/<its file's name>.toml`: its clamp takes
/// the profile's torque limits.
fn robot_of(config: &Path) -> Result<robots::RobotProfile, String> {
    let name = config
        .file_stem()
        .and_then(|n| n.to_str())
        .unwrap_or_default();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../../rt/robots/{name}.toml"));
    robots::RobotProfile::load(&path).map_err(|e| e.to_string())
}

fn bench_rust(config: &Path, kind: BackendKind, iterations: usize) -> Result<Percentiles, String> {
    let robot = robot_of(config)?;
    let mut policy =
        Policy::load_for_robot(config, Some(&robot), kind).map_err(|e| e.to_string())?;
    let q0 = policy.config().config.robot.default_joint_pos_rad.clone();
    for k in 0..iterations / 10 {
        policy.step(&frame(k, &q0));
    }
    let mut samples = Vec::with_capacity(iterations);
    for k in 0..iterations {
        let f = frame(k, &q0);
        let t0 = monotonic_ns();
        let out = policy.step(&f);
        samples.push(monotonic_ns() - t0);
        std::hint::black_box(out);
    }
    Ok(percentiles(samples))
}

/// The spec `torchscript_latency.py` reads: the config's model graph with every non-model
/// part (observation, history, groups) as an external input of its size.
fn torch_spec(loaded: &LoadedConfig, iterations: usize) -> serde_json::Value {
    let cfg = &loaded.config;
    let models: Vec<_> = cfg
        .models
        .iter()
        .enumerate()
        .map(|(mi, m)| {
            let inputs: Vec<_> = m
                .inputs
                .iter()
                .map(|inp| {
                    let parts: Vec<_> = inp
                        .parts
                        .iter()
                        .map(
                            |p| match cfg.resolve_part_before(p, mi).expect("validated") {
                                PartRef::ModelOutput { model, output } => json!({
                                    "model": model,
                                    "output": cfg.models[model].outputs[output].name,
                                }),
                                r => json!({ "external": cfg.part_size(&r) }),
                            },
                        )
                        .collect();
                    json!({ "name": inp.name, "parts": parts })
                })
                .collect();
            json!({ "file": loaded.model_files[mi], "inputs": inputs })
        })
        .collect();
    let action = match cfg.resolve_part_before(&cfg.action.source, cfg.models.len()) {
        Ok(PartRef::ModelOutput { model, output }) => {
            json!({ "model": model, "output": cfg.models[model].outputs[output].name })
        }
        _ => unreachable!("validated"),
    };
    json!({
        "iterations": iterations,
        "warmup": iterations / 10,
        "models": models,
        "action": action,
    })
}

fn bench_torchscript(loaded: &LoadedConfig, iterations: usize) -> Result<Percentiles, String> {
    let root = inference::config::workspace_root();
    let python = root.join(".venv/bin/python");
    if !python.is_file() {
        return Err(format!(
            "no {} (run tools/scripts/setup.sh --with-torch)",
            python.display()
        ));
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/torchscript_latency.py");
    let mut child = Command::new(&python)
        .arg(&script)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| format!("cannot run {}: {e}", python.display()))?;
    let spec = torch_spec(loaded, iterations).to_string();
    child
        .stdin
        .take()
        .expect("piped")
        .write_all(spec.as_bytes())
        .map_err(|e| format!("writing the spec: {e}"))?;
    let out = child
        .wait_with_output()
        .map_err(|e| format!("waiting for {}: {e}", script.display()))?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().last().unwrap_or("");
    let v: serde_json::Value = serde_json::from_str(line).map_err(|e| {
        format!(
            "{} printed no result ({e}); stderr: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        )
    })?;
    if v["ok"] != true {
        return Err(v["reason"].as_str().unwrap_or("unknown").to_string());
    }
    let samples = v["samples_ns"]
        .as_array()
        .ok_or("no samples")?
        .iter()
        .filter_map(|s| s.as_u64());
    Ok(percentiles(samples))
}

fn vendor_config() -> Option<PathBuf> {
    let c = Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/tron1.toml");
    match PolicyConfig::load(&c) {
        Ok(_) => Some(c),
        Err(e) => {
            println!("vendor TRON1 policy: SKIPPED ({e})");
            None
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let iterations = args
        .iter()
        .position(|a| a == "--iterations")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(20_000usize);
    let machine = Machine::describe();
    println!("inference_latency: {iterations} steps per row on {machine}");
    println!(
        "rows: one policy step (observation + all models + action) on one thread; TorchScript: \
         the models only (torch.jit, 1 thread, from Python); steal%/outside%: CPU stolen by the \
         hypervisor / used outside this process (and TorchScript's), % of all {} cores over \
         the row",
        machine.logical_cpus
    );
    let agile = Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/agile_pf.toml");
    let mut cases = vec![("agile-pf (untrained) encoder+actor", agile, true)];
    if let Some(v) = vendor_config() {
        cases.push(("limx tron1a encoder+policy", v, false));
    }
    let mut verdicts: Vec<String> = Vec::new();
    let mut contended = false;
    for (name, config, judged) in &cases {
        let loaded = PolicyConfig::load(config).expect("shipped config loads");
        println!("\n{name} ({})", config.display());
        println!(
            "  {:<12} {:>10} {:>10} {:>10} {:>10}  {:>14}  {:>6} {:>8}  machine",
            "backend",
            "p50 µs",
            "p99 µs",
            "p99.9 µs",
            "max µs",
            "vs TorchScript",
            "steal%",
            "outside%"
        );
        let (torch, torch_contention) = rt::host::measured("inference_latency", || {
            bench_torchscript(&loaded, iterations)
        });
        let mut row = |label: &str, p: &Percentiles, vs: &str, c: Option<Contention>| {
            contended |= c.is_some_and(|c| c.contended);
            println!(
                "  {label:<12} {:>10.1} {:>10.1} {:>10.1} {:>10.1}  {vs:>14}  {}",
                us(p.p50),
                us(p.p99),
                us(p.p999),
                us(p.max),
                rt::host::contention_columns(c.as_ref())
            );
        };
        for kind in BackendKind::ALL {
            match rt::host::measured("inference_latency", || bench_rust(config, kind, iterations)) {
                (Ok(p), c) => {
                    let speedup = torch.as_ref().ok().map(|t| t.p50 as f64 / p.p50 as f64);
                    let vs = speedup.map_or("n/a".to_string(), |s| format!("{s:.1}x faster"));
                    row(kind.name(), &p, &vs, c);
                    if *judged {
                        let p99_ok = p.p99 <= GOAL_P99_NS;
                        let speed_ok = speedup.is_some_and(|s| s >= GOAL_SPEEDUP);
                        verdicts.push(format!(
                            "{}: p99 {} µs {}, {}",
                            kind.name(),
                            us(p.p99).round(),
                            if p99_ok { "MET" } else { "MISSED" },
                            speedup.map_or("no TorchScript baseline".to_string(), |s| format!(
                                "{s:.1}x TorchScript {}",
                                if speed_ok { "MET" } else { "MISSED" }
                            ))
                        ));
                        println!(
                            "  {:<12} goal p99 <= {} µs: {}; goal >= {GOAL_SPEEDUP}x TorchScript \
                             (p50): {}  (n={})",
                            "",
                            GOAL_P99_NS / 1000,
                            if p99_ok { "MET" } else { "MISSED" },
                            match speedup {
                                None => "not judged (no TorchScript column)",
                                Some(_) if speed_ok => "MET",
                                Some(_) => "MISSED",
                            },
                            p.n
                        );
                    }
                }
                (Err(e), _) => println!("  {:<12} cannot run: {e}", kind.name()),
            }
        }
        // The portable mlp kernel too, where the CPU check picks AVX2: what a CPU without
        // it (or the compiler's vectorisation on another architecture) gets.
        if Kernel::detect() == Kernel::Avx2Fma && std::env::var_os(KERNEL_ENV).is_none() {
            // SAFETY: this thread is the only one (TorchScript ran in a child process that
            // has exited); the variable is removed again before anything else runs.
            unsafe { std::env::set_var(KERNEL_ENV, Kernel::Portable.name()) };
            let (portable, c) = rt::host::measured("inference_latency", || {
                bench_rust(config, BackendKind::Mlp, iterations)
            });
            // SAFETY: as above.
            unsafe { std::env::remove_var(KERNEL_ENV) };
            match portable {
                Ok(p) => {
                    let vs = torch.as_ref().ok().map_or("n/a".to_string(), |t| {
                        format!("{:.1}x faster", t.p50 as f64 / p.p50 as f64)
                    });
                    row("mlp-portable", &p, &vs, c);
                }
                Err(e) => println!("  {:<12} cannot run: {e}", "mlp-portable"),
            }
        }
        match &torch {
            Ok(p) => row("torchscript", p, "baseline", torch_contention),
            Err(e) => println!("  {:<12} not measured: {e}", "torchscript"),
        }
    }
    if let Some(lib) = onnxruntime_library() {
        println!("\nONNX Runtime: {lib}");
    }
    println!(
        "\nencoder+actor goal (p99 <= {} µs, >= {GOAL_SPEEDUP}x TorchScript): {}",
        GOAL_P99_NS / 1000,
        verdicts.join("; ")
    );
    if contended {
        println!("{}", rt::host::CONTENDED_NOTE);
    }
}
