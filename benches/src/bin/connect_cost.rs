//! `connect_cost`: see [`apf_benches::connect_cost`]. Run with `--help`.

fn main() -> std::process::ExitCode {
    apf_benches::connect_cost::main()
}
