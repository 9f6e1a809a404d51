//! `apf-sim`: the simulated robot behind device ptys (see `sim::service`).

fn main() -> std::process::ExitCode {
    rt::node::main("apf-sim", sim::main_from_args)
}
