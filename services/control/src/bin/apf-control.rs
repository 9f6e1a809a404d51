//! `apf-control`: the control process (see `control::service`).

fn main() -> std::process::ExitCode {
    rt::node::main("apf-control", control::service::main_from_args)
}
