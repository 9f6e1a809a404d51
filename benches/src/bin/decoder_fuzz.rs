//! Every wire decoder under 10^7 random, mutated and valid frames (the checks are in
//! `devices::fuzz`): `cargo run --release -p apf-benches --bin decoder_fuzz`.
//! Prints one row per decoder and exits 1 at the first broken invariant (a panic aborts it).

use clap::Parser;
use devices::fuzz::{Target, run};
use std::time::Instant;

#[derive(Parser)]
#[command(
    name = "decoder_fuzz",
    about = "Wire decoders under random and mutated frames"
)]
struct Args {
    /// Cases per decoder.
    #[arg(long, default_value_t = 10_000_000)]
    frames: u64,
    /// Seed of the generator (each decoder derives its own stream from it).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Only this decoder (hipnuc, lower_board, mit_can, joystick).
    #[arg(long)]
    only: Option<String>,
    /// Print the reports as JSON lines instead of a table.
    #[arg(long)]
    json: bool,
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let targets: Vec<Target> = Target::ALL
        .into_iter()
        .filter(|t| a.only.as_deref().is_none_or(|o| o == t.name()))
        .collect();
    anyhow::ensure!(!targets.is_empty(), "no decoder named {:?}", a.only);
    if !a.json {
        println!(
            "{:<12} {:>11} {:>10} {:>10} {:>9} {:>12} {:>10} {:>10} {:>8} {:>5} {:>7} {:>7}",
            "decoder",
            "frames",
            "valid",
            "mutated",
            "garbage",
            "bytes",
            "decoded",
            "rejected",
            "mut.acc",
            "lost",
            "resync",
            "time_s"
        );
    }
    for t in targets {
        let started = Instant::now();
        let r = run(t, a.frames, a.seed).map_err(|e| anyhow::anyhow!("{}: {e}", t.name()))?;
        let secs = started.elapsed().as_secs_f64();
        if a.json {
            let mut v = serde_json::to_value(r)?;
            v["decoder"] = t.name().into();
            v["seed"] = a.seed.into();
            v["time_s"] = secs.into();
            println!("{v}");
        } else {
            println!(
                "{:<12} {:>11} {:>10} {:>10} {:>9} {:>12} {:>10} {:>10} {:>8} {:>5} {:>7} {:>7.1}",
                t.name(),
                r.frames,
                r.valid,
                r.mutated,
                r.garbage,
                r.bytes,
                r.decoded,
                r.rejected,
                r.mutated_accepted,
                r.valid_lost,
                r.max_resync_bytes,
                secs
            );
        }
    }
    Ok(())
}
