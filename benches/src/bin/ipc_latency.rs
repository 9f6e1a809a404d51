//! `ipc_latency`: see [`apf_benches::ipc_latency`]. Run with `--help`.

fn main() -> std::process::ExitCode {
    apf_benches::ipc_latency::main()
}
