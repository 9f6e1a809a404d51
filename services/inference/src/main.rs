//! `apf-inference`: the policy inference process. See the crate docs and the README.

fn main() -> std::process::ExitCode {
    rt::node::main("apf-inference", inference::cli::main_from_args)
}
