//! A test helper: what another account (or any process) gets when it tries a running set, from
//! a binary that needs nothing from the checkout (no MuJoCo, no ONNX Runtime: only the bus
//! and control's operator socket client), so it runs as `nobody` from a scratch folder
//! wherever the checkout sits (`tools/apf/tests/trust.rs`).
//!
//! - `apf-peer-probe bus NAME`: opens bus NAME (in `$APF_RUNTIME_DIR` or the caller's own
//!   runtime folder) and waits up to a second for a control status. Exit 0 and `control
//!   status: STATE` when one came, 1 and the reason on stderr otherwise.
//! - `apf-peer-probe ask SOCKET LINE`: sends one request line to an operator socket and prints
//!   the reply. Exit 0 for an answer, 2 for a refusal, 1 when it could not ask (the OS error on
//!   stderr, e.g. `Permission denied`).

use std::process::ExitCode;
use std::time::{Duration, Instant};

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args
        .iter()
        .map(String::as_str)
        .collect::<Vec<_>>()
        .as_slice()
    {
        ["bus", name] => bus(name),
        ["ask", socket, line] => ask(socket, line),
        _ => {
            eprintln!("usage: apf-peer-probe bus NAME | ask SOCKET LINE");
            ExitCode::from(64)
        }
    }
}

fn bus(name: &str) -> ExitCode {
    let opened = shm_types::Bus::new(name, "peer-probe")
        .and_then(|bus| Ok((bus.control_status()?.subscriber(1)?, bus)));
    let (status, _bus) = match opened {
        Ok(s) => s,
        Err(e) => {
            eprintln!("cannot open bus '{name}': {e}");
            return ExitCode::from(1);
        }
    };
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(1) {
        if let Ok(Some(s)) = status.latest() {
            println!("control status: {}", s.state().name());
            return ExitCode::SUCCESS;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    eprintln!("no control status on bus '{name}'");
    ExitCode::from(1)
}

fn ask(socket: &str, line: &str) -> ExitCode {
    use control::{OperatorReply as Reply, OperatorRequest as Request};
    let req = match Request::parse(line) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("{e}");
            return ExitCode::from(64);
        }
    };
    match control::operator_request(socket.as_ref(), req, Duration::from_secs(5)) {
        Ok(r @ Reply::Refused(_)) => {
            println!("{}", r.to_line());
            ExitCode::from(2)
        }
        Ok(r) => {
            println!("{}", r.to_line());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("cannot ask {socket}: {e}");
            ExitCode::from(1)
        }
    }
}
