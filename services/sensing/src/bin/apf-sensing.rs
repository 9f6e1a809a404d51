//! `apf-sensing`: the sensing process (see the `sensing` crate).

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match sensing::main_from_args(std::env::args().collect()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // clap's own errors (--help, bad flags) print themselves with their exit code.
            if let Some(c) = e.downcast_ref::<clap::Error>() {
                c.exit();
            }
            eprintln!("apf-sensing: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
