//! Issue 19, access control: a bridge that listens on TLS only and admits only the users of
//! its password file (Zenoh's own `transport/link/tls` and `transport/auth/usrpwd`, as the
//! bridge README shows them). A laptop with the CA and a listed user and password reaches it;
//! a wrong password, no credentials, no CA, or plain TCP does not.
#![cfg(feature = "bridge")]

use std::path::{Path, PathBuf};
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

/// A CA, and a certificate for `localhost` it signed, with its key: (ca, cert, key) files.
fn certificates(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let mut ca_params = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    ca_params
        .distinguished_name
        .push(rcgen::DnType::CommonName, "apf test CA");
    ca_params.key_usages = vec![
        rcgen::KeyUsagePurpose::KeyCertSign,
        rcgen::KeyUsagePurpose::DigitalSignature,
    ];
    let ca_key = rcgen::KeyPair::generate().unwrap();
    let ca = ca_params.self_signed(&ca_key).unwrap();
    let issuer = rcgen::Issuer::new(ca_params, ca_key);
    let mut params = rcgen::CertificateParams::new(vec!["localhost".to_string()]).unwrap();
    params
        .distinguished_name
        .push(rcgen::DnType::CommonName, "robot");
    let key = rcgen::KeyPair::generate().unwrap();
    let cert = params.signed_by(&key, &issuer).unwrap();
    let paths = (
        dir.join("ca.pem"),
        dir.join("robot.pem"),
        dir.join("robot.key"),
    );
    std::fs::write(&paths.0, ca.pem()).unwrap();
    std::fs::write(&paths.1, cert.pem()).unwrap();
    std::fs::write(&paths.2, key.serialize_pem()).unwrap();
    paths
}

fn write(path: PathBuf, text: &str) -> PathBuf {
    std::fs::write(&path, text).unwrap();
    path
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
    let (ca, cert, key) = certificates(dir.path());
    let users = write(dir.path().join("users.txt"), "laptop:correct-horse\n");
    let robot = write(
        dir.path().join("robot.json5"),
        &format!(
            r#"{{
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{
    link: {{ tls: {{ listen_certificate: "{}", listen_private_key: "{}" }} }},
    auth: {{ usrpwd: {{ dictionary_file: "{}" }} }},
  }},
}}"#,
            cert.display(),
            key.display(),
            users.display()
        ),
    );
    let laptop = |user: Option<(&str, &str)>, with_ca: bool| {
        let auth = user.map_or(String::new(), |(u, p)| {
            format!(r#"auth: {{ usrpwd: {{ user: "{u}", password: "{p}" }} }},"#)
        });
        let tls = if with_ca {
            format!(
                r#"link: {{ tls: {{ root_ca_certificate: "{}" }} }},"#,
                ca.display()
            )
        } else {
            String::new()
        };
        format!("{{ transport: {{ {tls} {auth} }} }}")
    };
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
