//! `apf-sensing`: the sensing process (see the `sensing` crate).

fn main() -> std::process::ExitCode {
    rt::node::main("apf-sensing", sensing::main_from_args)
}
