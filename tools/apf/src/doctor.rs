//! `apf doctor [--manifest M]`: what this machine grants for real-time work (pinning,
//! SCHED_FIFO, memory locking), which inference engines it can run, and, given the set's
//! manifest, whether everything the set needs is in place: every file it names, each
//! `apf:control` config and `apf:inference` policy (loaded and run for one step on the stand
//! pose, by the service's own `--check`, with the manifest's arguments: its engine, its
//! models), every device node, and the lower board itself when it is plugged in (its
//! BoardInfo: protocol and firmware versions, `apf board info`). Exit status 3 when something the manifest needs is
//! missing or refused; an absent device is reported, not failed (a board may be unplugged
//! while the set is checked; on the robot each must be there).

use crate::inputs::{Input, InputKind, manifest_inputs};
use crate::manifest::{Manifest, substitute};
use std::path::PathBuf;

/// `apf doctor` arguments.
#[derive(Debug, clap::Args)]
pub struct DoctorArgs {
    /// Also check this manifest's files, configs, policies and devices.
    #[arg(long)]
    pub manifest: Option<PathBuf>,
    /// Also measure this machine's wake-up floor for SECONDS: one SCHED_FIFO thread per core
    /// sleeping to a 1 kHz grid, how late each wakes (p50 … max) and how often a core is held
    /// for a millisecond or more. Run it with the set stopped.
    #[arg(long, value_name = "SECONDS")]
    pub wakeup: Option<f64>,
}

/// `apf doctor`: `Ok(false)` when the manifest check found a problem.
pub fn run(args: &DoctorArgs) -> anyhow::Result<bool> {
    let wakeup = args.wakeup.map(wake_seconds).transpose()?;
    grants()?;
    if let Some(duration) = wakeup {
        wake_floor(duration);
    }
    match &args.manifest {
        Some(m) => check_manifest(m),
        None => Ok(true),
    }
}

/// The manifest's part: one line per thing checked, `ok`, `absent` or `FAILED: why`.
fn check_manifest(path: &std::path::Path) -> anyhow::Result<bool> {
    let (m, origin) = Manifest::load(Some(path))?;
    println!("manifest {}: {} processes", origin.name, m.processes.len());
    let inputs = match manifest_inputs(&m, &origin) {
        Ok(i) => i,
        Err(e) => {
            println!("manifest files: FAILED: {e:#}");
            return Ok(false);
        }
    };
    let mut ok = true;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    // `--check` loads nothing of the run folder; a placeholder keeps {run_dir} words whole.
    let run_dir = std::env::temp_dir().join("apf-doctor-run");
    for (i, p) in m.processes.iter().enumerate() {
        print_inputs(&p.name, inputs.iter().filter(|x| x.process == i));
        if let Some(cpu) = p.cpu {
            let state = if cpu < cores {
                "ok".to_string()
            } else {
                format!("not on this machine ({cores} cores; the robot must have it)")
            };
            println!("  {} cpu {cpu}: {state}", p.name);
        }
        let Some(service) = p.command.strip_prefix("apf:") else {
            continue;
        };
        let args: Vec<String> = p
            .args
            .iter()
            .map(|a| substitute(a, &run_dir, &origin))
            .collect();
        match service {
            "control" => ok &= check_control(&p.name, &args),
            "inference" => ok &= check_inference(&p.name, &args)?,
            _ => {}
        }
    }
    println!("manifest: {}", if ok { "ok" } else { "FAILED" });
    Ok(ok)
}

/// One line per file and device a process names: what it is and whether it is there.
fn print_inputs<'a>(process: &str, inputs: impl Iterator<Item = &'a Input>) {
    for input in inputs {
        let what = match input.kind {
            InputKind::Device => "device",
            InputKind::PolicyConfig { .. } => "policy",
            InputKind::Profile { .. } => "profile",
            InputKind::File => "file",
        };
        let state = match input.kind {
            InputKind::Device if input.path.exists() => "ok".to_string(),
            InputKind::Device => "absent (it must exist on the robot)".to_string(),
            _ => "ok".to_string(),
        };
        println!("  {process} {what} {}: {state}", input.path.display());
    }
}

/// An `apf:control` process: its config, as the service loads it, and its lower board.
fn check_control(process: &str, args: &[String]) -> bool {
    let mut ok = true;
    match crate::services::check_config("control", args) {
        Ok(()) => println!("  {process} config: ok"),
        Err(e) => {
            println!("  {process} config: FAILED: {e:#}");
            ok = false;
        }
    }
    ok & check_board(process, args)
}

/// An `apf:inference` process: the service's own `--check`, in a child: ONNX Runtime is one
/// per process, and a crash in it is the service's, not the doctor's.
fn check_inference(process: &str, args: &[String]) -> anyhow::Result<bool> {
    let out = std::process::Command::new(std::env::current_exe()?)
        .args(["service", "inference"])
        .args(args)
        .arg("--check")
        .output()?;
    let text = String::from_utf8_lossy(&out.stdout);
    let first = text.lines().next().unwrap_or("").to_string();
    if out.status.success() {
        println!("  {process} check: ok: {first}");
        return Ok(true);
    }
    let err = String::from_utf8_lossy(&out.stderr);
    println!(
        "  {process} check: FAILED ({}): {}",
        out.status,
        err.trim().lines().last().unwrap_or(first.as_str())
    );
    Ok(false)
}

/// The lower board of control's `--board`, when that device is plugged in: its BoardInfo
/// (protocol and firmware versions, receive counters). A board that does not answer, or
/// speaks another protocol, fails the check; an absent one was reported with the devices.
fn check_board(process: &str, args: &[String]) -> bool {
    let device = args.iter().enumerate().find_map(|(i, a)| {
        a.strip_prefix("--board=")
            .map(str::to_string)
            .or_else(|| (a == "--board").then(|| args.get(i + 1).cloned()).flatten())
    });
    let Some(device) = device.filter(|d| std::path::Path::new(d).exists()) else {
        return true;
    };
    match crate::board::info(&device) {
        Ok((info, _)) if info.protocol_version == devices::lower_board::PROTOCOL_VERSION => {
            println!(
                "  {process} board {device}: ok: {}",
                crate::board::describe(&info)
            );
            true
        }
        Ok((info, _)) => {
            println!(
                "  {process} board {device}: FAILED: {} (this host speaks protocol {})",
                crate::board::describe(&info),
                devices::lower_board::PROTOCOL_VERSION
            );
            false
        }
        Err(e) => {
            println!("  {process} board {device}: FAILED: {e:#}");
            false
        }
    }
}

/// `--wakeup SECONDS` checked: more than 0, at most an hour.
fn wake_seconds(seconds: f64) -> anyhow::Result<std::time::Duration> {
    if !(seconds.is_finite() && seconds > 0.0 && seconds <= 3600.0) {
        anyhow::bail!(
            "--wakeup {seconds}: give the seconds to measure, more than 0 and at most 3600"
        );
    }
    Ok(std::time::Duration::from_secs_f64(seconds))
}

/// The machine's wake-up floor on every core at once (`rt::floor`).
fn wake_floor(duration: std::time::Duration) {
    let seconds = duration.as_secs_f64();
    let opts = rt::floor::FloorOptions::all_cores(duration);
    let before = rt::host::CpuTimes::read().ok();
    println!(
        "wake-up floor: one SCHED_FIFO {} thread per core sleeping to a {} µs grid for {seconds} s",
        opts.fifo_priority.unwrap_or(0),
        opts.period_ns / 1_000
    );
    for core in rt::floor::measure(&opts) {
        println!("  {}", core.line(opts.duration));
    }
    if let (Some(b), Ok(a)) = (before, rt::host::CpuTimes::read()) {
        println!(
            "  steal {:.1} % of the CPU time meanwhile",
            a.since(&b).steal_pct()
        );
    }
}

/// What this machine grants for real-time work, and the engines inference can run.
fn grants() -> anyhow::Result<()> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!("cores: {cores}");
    let out = std::thread::spawn(|| {
        rt::thread::RtSetup {
            cpu: Some(0),
            fifo_priority: Some(10),
            lock_memory: false,
            prefault_stack_bytes: 0,
        }
        .apply()
    })
    .join()
    .map_err(|_| anyhow::anyhow!("probe thread panicked"))?;
    println!(
        "pin to CPU 0: {}",
        if out.pinned_cpu.is_some() {
            "granted"
        } else {
            "refused"
        }
    );
    println!(
        "SCHED_FIFO: {}",
        if out.fifo_priority.is_some() {
            "granted"
        } else {
            "refused"
        }
    );
    match rt::thread::lock_all_memory() {
        Ok(()) => println!("mlockall: granted"),
        Err(e) => println!("mlockall: refused ({e})"),
    }
    let rt_runtime =
        std::fs::read_to_string("/proc/sys/kernel/sched_rt_runtime_us").unwrap_or_default();
    println!("sched_rt_runtime_us: {}", rt_runtime.trim());
    for w in out.warnings {
        println!("warning: {w}");
    }
    // The inference engines this machine can run.
    match inference::find_onnxruntime() {
        Ok(p) => println!("inference ort: ONNX Runtime {}", p.display()),
        Err(e) => println!("inference ort: not available ({e})"),
    }
    match inference::BackendKind::Tract.check_built() {
        Ok(()) => println!("inference tract: built in"),
        Err(_) => println!(
            "inference tract: not in this build ({})",
            inference::TRACT_REBUILD
        ),
    }
    match inference::Kernel::chosen() {
        Ok(k) => println!(
            "inference mlp: built in, {} kernel{}",
            k.name(),
            match (k, inference::Kernel::detect()) {
                (inference::Kernel::Avx2Fma, _) => " (AVX2 + FMA)".to_string(),
                (inference::Kernel::Neon, _) => " (NEON)".to_string(),
                (_, inference::Kernel::Portable) => {
                    " (compiler-vectorised; no AVX2 + FMA on this CPU)".to_string()
                }
                (_, best) => format!(" (chosen by APF_MLP_KERNEL; this CPU runs {})", best.name()),
            }
        ),
        Err(e) => println!("inference mlp: {e}"),
    }
    Ok(())
}
