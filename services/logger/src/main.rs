//! `apf-logger`: records every bus topic into MCAP files. See the crate docs and the README.

fn main() -> std::process::ExitCode {
    rt::node::main("apf-logger", logger::main_from_args)
}
