//! `apf-e2e-service NAME ARGS...`: runs one service of the set (`sim`, `sensing`) through its
//! crate's `main_from_args`, exactly as its own binary does. The end-to-end tests start the
//! services through this binary because cargo builds a package's own binaries before its
//! integration tests, so `cargo test -p apf-tests` never runs a stale or missing `apf-sim` /
//! `apf-sensing` from another package.

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let mut args = std::env::args().skip(1);
    let name = args.next().unwrap_or_default();
    let rest: Vec<String> = args.collect();
    let argv = |program: &str| {
        std::iter::once(program.to_string())
            .chain(rest.clone())
            .collect()
    };
    match name.as_str() {
        "sim" => sim::main_from_args(argv("apf-sim")),
        "sensing" => sensing::main_from_args(argv("apf-sensing")),
        other => anyhow::bail!("unknown service `{other}`: expected sim or sensing"),
    }
}
