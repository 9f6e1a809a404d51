//! `apf-logger`: records every bus topic into MCAP files. See the crate docs and the README.

fn main() {
    if let Err(e) = logger::main_from_args(std::env::args().collect()) {
        match e.downcast::<clap::Error>() {
            // --help, --version and usage errors print themselves with clap's exit codes.
            Ok(clap_error) => clap_error.exit(),
            Err(e) => {
                eprintln!("apf-logger: error: {e:#}");
                std::process::exit(1);
            }
        }
    }
}
