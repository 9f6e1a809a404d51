//! `cargo bench -p apf-benches --bench connect_cost -- <flags>`: the same program as the
//! `connect_cost` binary (see [`apf_benches::connect_cost`]); cargo's `--bench` flag is ignored.

fn main() -> std::process::ExitCode {
    apf_benches::connect_cost::main()
}
