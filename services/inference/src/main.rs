//! `apf-inference`: the policy inference process. See the crate docs and the README.

fn main() {
    match inference::cli::main_from_args(std::env::args().collect()) {
        Ok(()) => {}
        Err(e) if e.is::<inference::cli::BudgetFailed>() => {
            eprintln!("apf-inference: {e}");
            std::process::exit(2);
        }
        Err(e) => match e.downcast::<clap::Error>() {
            // --help, --version and usage errors print themselves with clap's exit codes.
            Ok(clap_error) => clap_error.exit(),
            Err(e) => {
                eprintln!("apf-inference: error: {e:#}");
                std::process::exit(1);
            }
        },
    }
}
