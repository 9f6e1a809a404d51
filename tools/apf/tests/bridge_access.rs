//! The bridge's access control: a bridge that listens on TLS only and admits only the users of
//! its password file (Zenoh's own `transport/link/tls` and `transport/auth/usrpwd`, as the
//! bridge README shows them). A laptop with the CA and a listed user and password reaches it;
//! a wrong password, no credentials, no CA, or plain TCP does not. And `apf up` refuses, before
//! anything starts, a bridge reachable from the network without TLS and authentication,
//! remote commands without named operators, and a Foxglove view off loopback.
#![cfg(feature = "bridge")]

#[path = "common/tls.rs"]
mod tls;

use std::path::Path;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `apf status --remote ENDPOINT [--zenoh-config FILE] --json`.
fn status(endpoint: &str, config: Option<&Path>) -> Output {
    let mut c = Command::new(APF);
    c.args(["status", "--remote", endpoint, "--json"]);
    if let Some(f) = config {
        c.arg("--zenoh-config").arg(f);
    }
    c.output().unwrap()
}

fn text(out: &Output) -> String {
    format!(
        "status {}\nstdout: {}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

#[test]
fn only_a_listed_user_with_the_ca_reaches_a_tls_bridge() {
    let dir = tempfile::tempdir().unwrap();
    let f = tls::files(dir.path(), &["localhost"], &[("laptop", "correct-horse")]);
    let robot = tls::robot_config(dir.path(), &f);
    let ca = f.ca.clone();
    let laptop = |user: Option<(&str, &str)>, with_ca: bool| {
        tls::laptop_text(with_ca.then_some(ca.as_path()), user)
    };
    let write = tls::write;
    let good = write(
        dir.path().join("laptop.json5"),
        &laptop(Some(("laptop", "correct-horse")), true),
    );
    let port = free_port();
    let endpoint = format!("tls/localhost:{port}");
    let bus = format!("apf-access-{}", std::process::id());
    let mut bridge = Command::new(APF)
        .args([
            "service",
            "bridge",
            "--robot",
            "tls_robot",
            "--duration",
            "40",
        ])
        .args(["--listen", &endpoint])
        .arg("--zenoh-config")
        .arg(&robot)
        .env("APF_BUS", &bus)
        .env_remove("APF_RUN_DIR")
        .stderr(std::fs::File::create(dir.path().join("bridge.log")).unwrap())
        .spawn()
        .unwrap();
    let log = || std::fs::read_to_string(dir.path().join("bridge.log")).unwrap_or_default();

    // The listed user with the CA: in (once the bridge listens).
    let start = Instant::now();
    let out = loop {
        let out = status(&endpoint, Some(&good));
        if out.status.success() {
            break out;
        }
        if start.elapsed() > Duration::from_secs(20) || bridge.try_wait().unwrap().is_some() {
            let _ = bridge.kill();
            panic!(
                "the listed user did not get in: {}\nbridge log:\n{}",
                text(&out),
                log()
            );
        }
        std::thread::sleep(Duration::from_millis(300));
    };
    let rows: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(rows[0]["robot"], "tls_robot", "{rows}");
    assert_eq!(rows[0]["bus"], bus.as_str(), "{rows}");

    // Everyone else: out, each with the reason the connection failed.
    let cases = [
        (
            "a wrong password",
            Some(laptop(Some(("laptop", "wrong")), true)),
            endpoint.clone(),
        ),
        (
            "an unlisted user",
            Some(laptop(Some(("visitor", "correct-horse")), true)),
            endpoint.clone(),
        ),
        ("no credentials", Some(laptop(None, true)), endpoint.clone()),
        (
            "no CA (the robot's certificate is not trusted)",
            Some(laptop(Some(("laptop", "correct-horse")), false)),
            endpoint.clone(),
        ),
        (
            "plain TCP to the TLS port",
            Some(laptop(Some(("laptop", "correct-horse")), true)),
            format!("tcp/127.0.0.1:{port}"),
        ),
    ];
    for (i, (what, config, endpoint)) in cases.into_iter().enumerate() {
        let config = config.map(|c| write(dir.path().join(format!("case{i}.json5")), &c));
        let out = status(&endpoint, config.as_deref());
        assert!(
            !out.status.success(),
            "{what}: got in: {}\nbridge log:\n{}",
            text(&out),
            log()
        );
        assert!(
            String::from_utf8_lossy(&out.stderr).contains("cannot reach a bridge"),
            "{what}: failed for another reason: {}",
            text(&out)
        );
    }
    // The listed user still gets in.
    assert!(status(&endpoint, Some(&good)).status.success());
    stop(&mut bridge);
}

/// Stops the bridge as a supervisor does, SIGTERM then a wait, so it drops its bus node and
/// leaves nothing in /dev/shm (a SIGKILL left the bus's 13 segments behind); SIGKILL only
/// after 10 s.
fn stop(bridge: &mut std::process::Child) {
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(bridge.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    );
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(10) {
        if let Ok(Some(_)) = bridge.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = bridge.kill();
    let _ = bridge.wait();
}

/// `apf up ARGS` for a second: (exit code, stderr).
fn up(args: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(APF)
        .args(["up", "--duration", "1"])
        .args(args)
        .env("APF_BUS", format!("apf-access-up-{}", std::process::id()))
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn apf_up_refuses_a_bridge_open_to_the_network_before_anything_starts() {
    let dir = tempfile::tempdir().unwrap();
    // Plain TCP on every address: exit 2, saying what to add.
    let (code, err) = up(&["--bridge", "tcp/0.0.0.0:7447"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("tcp/0.0.0.0:7447")
            && err.contains("tls/0.0.0.0")
            && err.contains("listen_certificate")
            && err.contains("usrpwd"),
        "{err}"
    );
    // The same with remote commands on, as the manifest opted in before.
    let (code, err) = up(&[
        "--bridge",
        "tcp/0.0.0.0:7447",
        "--bridge-commands",
        "estop,enable",
    ]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("tls/0.0.0.0"), "{err}");
    // TLS with a certificate but nobody authenticated.
    let f = tls::files(dir.path(), &["localhost"], &[("alice", "pw")]);
    let tls_only = tls::write(
        dir.path().join("tls-only.json5"),
        &format!(
            r#"{{ transport: {{ link: {{ tls: {{ listen_certificate: "{}", listen_private_key: "{}" }} }} }} }}"#,
            f.cert.display(),
            f.key.display()
        ),
    );
    let tls_only = tls_only.to_str().unwrap();
    let (code, err) = up(&[
        "--bridge",
        "tls/0.0.0.0:7447",
        "--bridge-zenoh-config",
        tls_only,
    ]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("no client authentication"), "{err}");
    // Remote commands on loopback, but no operator named; or named with nobody authenticated.
    let (code, err) = up(&["--bridge", "--bridge-commands", "estop"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("--remote-operators"), "{err}");
    let (code, err) = up(&[
        "--bridge",
        "--bridge-commands",
        "estop",
        "--bridge-operators",
        "alice",
    ]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("authenticates nobody"), "{err}");
    // The Foxglove view off loopback: the SSH tunnel instead.
    let (code, err) = up(&["--bridge", "--bridge-foxglove", "0.0.0.0:8765"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("ssh -L 8765:127.0.0.1:8765 robot"), "{err}");
}
