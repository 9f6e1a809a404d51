//! A test CA, a certificate it signed for the robot's names, and the Zenoh configs of both
//! sides: the robot's (TLS, a usrpwd dictionary) and a laptop's (the CA, a user). Included
//! with `#[path = "common/tls.rs"] mod tls;` by the tests that need it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// The files: the CA's certificate, the robot's certificate and key, the users' dictionary.
pub struct Files {
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
    pub users: PathBuf,
}

/// A CA, and a certificate for `names` (host names or IP addresses) it signed, with its key;
/// `users` (`name:password` each) in a dictionary file.
pub fn files(dir: &Path, names: &[&str], users: &[(&str, &str)]) -> Files {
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
    let mut params =
        rcgen::CertificateParams::new(names.iter().map(|n| n.to_string()).collect::<Vec<_>>())
            .unwrap();
    params
        .distinguished_name
        .push(rcgen::DnType::CommonName, "robot");
    let key = rcgen::KeyPair::generate().unwrap();
    let cert = params.signed_by(&key, &issuer).unwrap();
    let f = Files {
        ca: dir.join("ca.pem"),
        cert: dir.join("robot.pem"),
        key: dir.join("robot.key"),
        users: dir.join("users.txt"),
    };
    std::fs::write(&f.ca, ca.pem()).unwrap();
    std::fs::write(&f.cert, cert.pem()).unwrap();
    std::fs::write(&f.key, key.serialize_pem()).unwrap();
    let dict: String = users.iter().map(|(u, p)| format!("{u}:{p}\n")).collect();
    std::fs::write(&f.users, dict).unwrap();
    f
}

/// Writes `text` to `path`; returns the path.
pub fn write(path: PathBuf, text: &str) -> PathBuf {
    std::fs::write(&path, text).unwrap();
    path
}

/// The robot's Zenoh config: TLS with its certificate, clients must log in (the dictionary).
pub fn robot_config(dir: &Path, f: &Files) -> PathBuf {
    write(
        dir.join("robot.json5"),
        &format!(
            r#"{{
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{
    link: {{ tls: {{ listen_certificate: "{}", listen_private_key: "{}" }} }},
    auth: {{ usrpwd: {{ dictionary_file: "{}" }} }},
  }},
}}"#,
            f.cert.display(),
            f.key.display(),
            f.users.display()
        ),
    )
}

/// A laptop's Zenoh config text: the CA (or none), a user and password (or none).
pub fn laptop_text(ca: Option<&Path>, user: Option<(&str, &str)>) -> String {
    let auth = user.map_or(String::new(), |(u, p)| {
        format!(r#"auth: {{ usrpwd: {{ user: "{u}", password: "{p}" }} }},"#)
    });
    let tls = ca.map_or(String::new(), |ca| {
        format!(
            r#"link: {{ tls: {{ root_ca_certificate: "{}" }} }},"#,
            ca.display()
        )
    });
    format!("{{ transport: {{ {tls} {auth} }} }}")
}

/// A laptop's Zenoh config file for `user` with the CA, named after the user.
pub fn laptop_config(dir: &Path, f: &Files, user: &str, password: &str) -> PathBuf {
    write(
        dir.join(format!("laptop-{user}.json5")),
        &laptop_text(Some(&f.ca), Some((user, password))),
    )
}
