//! Runs each implementation of the peer loop in turn and prints one table.
//!
//! `peers run --seconds 60 --load quiet|hog --out DIR --bin BINDIR [--impls bare,ours,dora,copper,copper-mp]`
//! launches each implementation, samples its whole process tree from `/proc` (CPU time, peak
//! RSS) and the host's steal time over its window, and writes `DIR/<load>/<impl>/row.json` beside
//! the stages' own result files. `peers table DIR` prints the markdown table of every row.
//! `peers hog` spins on every core until killed (the CPU hog of the loaded run).

mod launch;
mod table;

use anyhow::Context;
use std::path::PathBuf;

fn flag(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

fn run(args: &[String]) -> anyhow::Result<()> {
    let seconds: u64 = flag(args, "--seconds")
        .unwrap_or_else(|| "60".into())
        .parse()
        .context("--seconds takes a whole number")?;
    let load = flag(args, "--load").unwrap_or_else(|| "quiet".into());
    anyhow::ensure!(
        load == "quiet" || load == "hog",
        "--load is 'quiet' or 'hog', not '{load}'"
    );
    let out = PathBuf::from(flag(args, "--out").context("--out DIR is required")?);
    let bin = PathBuf::from(flag(args, "--bin").context("--bin DIR is required")?);
    let impls = flag(args, "--impls").unwrap_or_else(|| "bare,ours,dora,copper,copper-mp".into());
    let hog = if load == "hog" {
        Some(launch::Hog::start()?)
    } else {
        None
    };
    for name in impls.split(',') {
        let imp = launch::Impl::named(name, &bin)?;
        let dir = out.join(&load).join(name);
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        eprintln!("peers: {name} ({load}, {seconds} s) ...");
        let row = launch::run_one(&imp, &load, seconds, &dir);
        let text = serde_json::to_string_pretty(&row)?;
        std::fs::write(dir.join("row.json"), text)?;
        eprintln!("peers: {name}: {}", row.error.as_deref().unwrap_or("done"));
    }
    drop(hog);
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("run") => run(&args),
        Some("table") => {
            let dir = PathBuf::from(args.get(1).context("peers table DIR")?);
            print!("{}", table::render(&dir)?);
            Ok(())
        }
        Some("hog") => launch::spin_forever(),
        _ => anyhow::bail!(
            "usage: peers run --seconds N --load quiet|hog --out DIR --bin DIR | peers table DIR | peers hog"
        ),
    }
}
