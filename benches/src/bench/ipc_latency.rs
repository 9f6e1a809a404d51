//! `cargo bench -p apf-benches --bench ipc_latency -- <flags>`: the same program as the
//! `ipc_latency` binary (see [`apf_benches::ipc_latency`]); cargo's `--bench` flag is ignored.

fn main() -> std::process::ExitCode {
    apf_benches::ipc_latency::main()
}
