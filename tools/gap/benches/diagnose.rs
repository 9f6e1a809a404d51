//! Benchmark: one minute of six joints at 200 Hz, diagnosed end to end (the budget is
//! 10 s on this machine), and the cost of one simulated joint-minute.
//!
//! `cargo bench -p gap --bench diagnose [-- --runs N --threads T]`
//! Prints p50/p99/p99.9/max over the runs, the machine it ran on and, under each row, how
//! contended the machine was while that row was measured (steal, and CPU used outside this
//! process, [`rt::host::Contention`]).

use std::time::Instant;

use gap::diagnose::{DiagnoseOptions, diagnose};
use gap::effects::Effect;
use gap::plant::{DEFAULT_MAX_STEP_S, InitialState, Input, Setpoints, simulate};
use gap::selftest::{SelftestConfig, make_case};
use rt::host::{Contention, ContentionMeter, Machine};

fn percentiles(mut v: Vec<f64>) -> String {
    v.sort_by(f64::total_cmp);
    let at = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    format!(
        "p50 {:.3} s  p99 {:.3} s  p99.9 {:.3} s  max {:.3} s  (n={})",
        at(0.5),
        at(0.99),
        at(0.999),
        v[v.len() - 1],
        v.len()
    )
}

/// Runs `f` inside a contention window; the figures are `None`, after a warning, when `/proc`
/// cannot be read.
fn measured<T>(f: impl FnOnce() -> T) -> (T, Option<Contention>) {
    let warn = |e: std::io::Error| eprintln!("warning: no contention figures ({e})");
    let meter = ContentionMeter::start().map_err(warn).ok();
    let out = f();
    (out, meter.and_then(|m| m.finish().map_err(warn).ok()))
}

/// The line under a row; true when the row was measured on a contended machine.
fn print_contention(c: Option<Contention>) -> bool {
    match c {
        Some(c) => {
            println!("  contention: {c}");
            c.contended
        }
        None => {
            println!("  contention: unknown (/proc/stat unreadable)");
            false
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str, default: usize| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    };
    let runs = arg("--runs", 5);
    let threads = arg("--threads", 0);
    let machine = Machine::describe();
    println!(
        "machine: {machine}, loadavg {}",
        machine
            .loadavg_at_start
            .split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );
    let mut contended = false;
    let cfg = SelftestConfig::default();
    let case = make_case(Some(Effect::Delay), 3, &cfg);
    let j = &case.fit.joints[0];
    let m = case.truth[0];
    let mut out = vec![0.0; case.fit.t_s.len()];
    let init = InitialState {
        recorded_q_rad: j.q_rad[0],
        dq_rad_s: 0.0,
        direction: 0.0,
    };
    let (sims, sim_contention) = measured(|| {
        let mut sims = Vec::new();
        for _ in 0..30 {
            let t = Instant::now();
            simulate(
                &m,
                500.0,
                DEFAULT_MAX_STEP_S,
                &case.fit.t_s,
                Setpoints::of(j, Input::Position),
                0..out.len(),
                init,
                &mut out,
                None,
            );
            sims.push(t.elapsed().as_secs_f64());
        }
        sims
    });
    println!(
        "simulate one joint, {:.0} s of data, {} substeps/tick: {}",
        case.fit.duration_s(),
        m.substeps(500.0, DEFAULT_MAX_STEP_S),
        percentiles(sims)
    );
    contended |= print_contention(sim_contention);
    let opts = DiagnoseOptions {
        threads,
        ..DiagnoseOptions::default()
    };
    for (label, hidden, seed) in [
        ("hidden delay", Some(Effect::Delay), 3),
        ("hidden friction", Some(Effect::Friction), 3),
        // The slowest case of `apf gap selftest --cases 3`: a different friction on each
        // of the six joints, every joint searched and refitted.
        (
            "hidden friction on all six joints",
            Some(Effect::Friction),
            1,
        ),
        ("no effect", None, 3),
    ] {
        let case = make_case(hidden, seed, &cfg);
        let (times, c) = measured(|| {
            let mut times = Vec::new();
            for _ in 0..runs {
                let t = Instant::now();
                let d = diagnose(
                    &case.plant,
                    &case.fit,
                    case.heldout.as_ref(),
                    &opts,
                    &|_, _| {},
                )
                .expect("diagnosis runs");
                times.push(t.elapsed().as_secs_f64());
                std::hint::black_box(d);
            }
            times
        });
        println!(
            "diagnose {} joints x {:.0} s at 200 Hz ({label}, threads {}): {}",
            case.fit.joints.len(),
            case.fit.duration_s(),
            if threads == 0 {
                "auto".to_string()
            } else {
                threads.to_string()
            },
            percentiles(times)
        );
        contended |= print_contention(c);
    }
    if contended {
        println!("{}", rt::host::CONTENDED_NOTE);
    }
}
