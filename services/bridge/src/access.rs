//! Who may reach the bridge, checked before anything starts.
//!
//! - An endpoint off loopback (`--listen`, `--connect`) must be `tls/` with the Zenoh config's
//!   certificate and a client authentication: user/password (`transport/auth/usrpwd`) or
//!   mutual TLS (`transport/link/tls/enable_mtls` with a `root_ca_certificate`). Loopback
//!   (`127.0.0.0/8`, `::1`, `localhost`) is allowed as it is.
//! - The bridge writes the Zenoh `access_control` section itself, deny by default
//!   ([`access_control`]): every authenticated session may subscribe to the telemetry and ask
//!   the bridge's own queryables; only the named operators (`--remote-operators`: usernames
//!   of the usrpwd dictionary, or the common names of their mTLS certificates) may send the
//!   command keys. No session may declare a queryable through it, so one client cannot
//!   answer another's command, and none receives another's queries.
//! - Remote commands need named operators and an authentication that names them.
//! - The Foxglove WebSocket (no TLS in this build, no authentication) binds loopback only.

use anyhow::bail;
use serde_json::json;
use std::net::IpAddr;

/// Whether a host (an IP address, `[::1]`, or a name) is loopback. Only `localhost` counts
/// among names: any other name may resolve to a network address.
pub fn is_loopback_host(host: &str) -> bool {
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.eq_ignore_ascii_case("localhost") {
        return true;
    }
    host.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// A Zenoh endpoint's protocol and host: `tls/robot.local:7447#...` → (`tls`, `robot.local`).
pub fn endpoint_host(endpoint: &str) -> anyhow::Result<(&str, &str)> {
    let bad = || anyhow::anyhow!("endpoint `{endpoint}`: give PROTOCOL/HOST:PORT");
    let (proto, rest) = endpoint.split_once('/').ok_or_else(bad)?;
    let address = rest.split(['?', '#']).next().unwrap_or("");
    let (host, port) = address.rsplit_once(':').ok_or_else(bad)?;
    if proto.is_empty() || host.is_empty() || port.parse::<u16>().is_err() {
        return Err(bad());
    }
    Ok((proto, host))
}

/// What a Zenoh config holds for access, read from its keys.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Security {
    /// `transport/link/tls/listen_certificate` and `listen_private_key` are set.
    pub tls_listen: bool,
    /// `transport/link/tls/root_ca_certificate` is set (clients' certificates or a router's
    /// are checked against it).
    pub tls_root_ca: bool,
    /// `transport/link/tls/enable_mtls` is true (with a root CA: clients must show a
    /// certificate it signed, its common name names them).
    pub mtls: bool,
    /// `transport/auth/usrpwd/dictionary_file` is set (clients must log in as one of its users).
    pub usrpwd_dictionary: bool,
    /// `transport/auth/usrpwd/user` and `password` are set (the bridge logs in to a router).
    pub usrpwd_login: bool,
    /// `access_control/enabled` is true in the file.
    pub acl_in_file: bool,
}

impl Security {
    /// Reads the keys of `config`.
    pub fn of(config: &zenoh::Config) -> Security {
        let set = |key: &str| {
            config
                .get_json(key)
                .ok()
                .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
                .is_some_and(|v| !v.is_null() && v != json!(false) && v != json!(""))
        };
        Security {
            tls_listen: set("transport/link/tls/listen_certificate")
                && set("transport/link/tls/listen_private_key"),
            tls_root_ca: set("transport/link/tls/root_ca_certificate"),
            mtls: set("transport/link/tls/enable_mtls"),
            usrpwd_dictionary: set("transport/auth/usrpwd/dictionary_file"),
            usrpwd_login: set("transport/auth/usrpwd/user")
                && set("transport/auth/usrpwd/password"),
            acl_in_file: set("access_control/enabled"),
        }
    }

    /// Clients are authenticated: a usrpwd dictionary or mutual TLS with a CA.
    pub fn clients_authenticated(&self) -> bool {
        self.usrpwd_dictionary || (self.mtls && self.tls_root_ca)
    }
}

/// What to add to the Zenoh config, said once for every refusal.
const HOW: &str = "give --zenoh-config a file with transport/link/tls (listen_certificate, \
                   listen_private_key) and transport/auth/usrpwd/dictionary_file, or \
                   enable_mtls with a root_ca_certificate (services/bridge/README.md, Access); \
                   or keep it on loopback (tcp/127.0.0.1:7447) and reach it through an SSH \
                   tunnel";

/// Refuses an endpoint off loopback without TLS and authentication. `listen`: the bridge's
/// own endpoints (a certificate to show, clients to authenticate); else the endpoints it
/// connects to (a CA to check the router, credentials to log in).
pub fn check_endpoints(
    flag: &str,
    endpoints: &[String],
    listen: bool,
    s: &Security,
) -> anyhow::Result<()> {
    for e in endpoints {
        let (proto, host) = endpoint_host(e).map_err(|err| anyhow::anyhow!("{flag}: {err}"))?;
        if is_loopback_host(host) {
            continue;
        }
        if proto != "tls" {
            bail!(
                "{flag} {e}: `{proto}` off loopback is unencrypted and unauthenticated; listen \
                 on tls/{host}:PORT instead and {HOW}"
            );
        }
        let missing = if listen {
            if !s.tls_listen {
                Some(
                    "no TLS certificate (transport/link/tls/listen_certificate, listen_private_key)",
                )
            } else if !s.clients_authenticated() {
                Some(
                    "no client authentication (transport/auth/usrpwd/dictionary_file, or \
                     transport/link/tls/enable_mtls with root_ca_certificate)",
                )
            } else {
                None
            }
        } else if !s.tls_root_ca {
            Some("no CA to check the router with (transport/link/tls/root_ca_certificate)")
        } else if !(s.usrpwd_login || s.mtls) {
            Some(
                "no credentials to log in with (transport/auth/usrpwd user and password, or \
                 enable_mtls with connect_certificate)",
            )
        } else {
            None
        };
        if let Some(what) = missing {
            bail!("{flag} {e} is off loopback and the Zenoh config has {what}: {HOW}");
        }
    }
    Ok(())
}

/// Parses `--remote-operators` (letters, digits, `_`, `-`, `.`, `@`), checked against the
/// remote commands and the authentication that names them.
pub fn check_operators(
    operators: &[String],
    remote_commands: bool,
    s: &Security,
) -> anyhow::Result<Vec<String>> {
    let mut out: Vec<String> = Vec::new();
    for o in operators.iter().map(|o| o.trim()).filter(|o| !o.is_empty()) {
        if !o
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"_-.@".contains(&b))
        {
            bail!("--remote-operators: `{o}`: letters, digits, '_', '-', '.' or '@' only");
        }
        if !out.iter().any(|x| x == o) {
            out.push(o.to_string());
        }
    }
    if remote_commands && out.is_empty() {
        bail!(
            "--remote-commands needs --remote-operators NAME[,NAME]: the users (of the usrpwd \
             dictionary) or certificate common names (mTLS) allowed to send them; nobody else's \
             command is let through"
        );
    }
    if remote_commands && !s.clients_authenticated() {
        bail!(
            "--remote-commands: the Zenoh config authenticates nobody, so --remote-operators \
             cannot name anyone: {HOW}"
        );
    }
    if !remote_commands && !out.is_empty() {
        bail!("--remote-operators without --remote-commands: there is nothing to allow them");
    }
    if s.acl_in_file {
        bail!(
            "--zenoh-config enables access_control: the bridge writes that section itself \
             (deny by default, commands only from --remote-operators); remove it from the file"
        );
    }
    Ok(out)
}

/// The Zenoh `access_control` section (deny by default): everyone who got in may subscribe
/// to `apf/*/*/<topic>` and ask `bridge`, `set` and the schemas; `operators` (matched by
/// username with a usrpwd dictionary, by certificate common name with mTLS, by both when the
/// config has both) may also ask `command/<name>` (the deadman, `command/hold`, included).
pub fn access_control(operators: &[String], s: &Security) -> serde_json::Value {
    let mut rules = vec![
        // A subscription may name any part of the tree (`apf/<robot>/<bus>/**`, as a laptop's
        // Zenoh tools do): what goes out is filtered per sample by the egress rule below, and
        // nothing under `command/` is ever put.
        json!({
            "id": "subscribe", "permission": "allow", "flows": ["ingress"],
            "messages": ["declare_subscriber"],
            "key_exprs": ["apf/**"],
        }),
        json!({
            "id": "watch", "permission": "allow", "flows": ["ingress"],
            "messages": ["query"],
            "key_exprs": ["apf/*/*/*", "apf/*/*/*/schema"],
        }),
        json!({
            "id": "telemetry", "permission": "allow", "flows": ["egress"],
            "messages": ["put", "reply", "declare_queryable"],
            "key_exprs": ["apf/*/*/*", "apf/*/*/*/schema"],
        }),
    ];
    let mut policies = vec![json!({
        "rules": ["subscribe", "watch", "telemetry"],
        "subjects": ["everyone"],
    })];
    let mut subjects = vec![json!({"id": "everyone"})];
    if !operators.is_empty() {
        rules.push(json!({
            "id": "command", "permission": "allow", "flows": ["ingress"],
            "messages": ["query"],
            "key_exprs": ["apf/*/*/command/*"],
        }));
        rules.push(json!({
            "id": "command_reply", "permission": "allow", "flows": ["egress"],
            "messages": ["reply", "declare_queryable"],
            "key_exprs": ["apf/*/*/command/*"],
        }));
        let mut subject = json!({"id": "operators"});
        if s.usrpwd_dictionary {
            subject["usernames"] = json!(operators);
        }
        if s.mtls && s.tls_root_ca {
            subject["cert_common_names"] = json!(operators);
        }
        subjects.push(subject);
        policies.push(json!({"rules": ["command", "command_reply"], "subjects": ["operators"]}));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

/// With `--ros2`: adds to [`access_control`] what a ROS 2 laptop on rmw_zenoh needs and no
/// more, for every session: subscribing to the domain's data keys and its liveliness graph
/// (`@ros2_lv/<domain>/**`: a subscription and the initial query), and the bridge's own puts
/// under `<domain>/**` and tokens there. A laptop's tokens and puts are not let in: the bridge
/// is publish-only for ROS 2 as for the rest.
pub fn allow_ros2(acl: &mut serde_json::Value, domain: u32) {
    let graph = format!("@ros2_lv/{domain}/**");
    let data = format!("{domain}/**");
    let rules = acl["rules"].as_array_mut().expect("rules");
    rules.push(json!({
        "id": "ros2_subscribe", "permission": "allow", "flows": ["ingress"],
        "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
        "key_exprs": [data.clone(), graph.clone()],
    }));
    rules.push(json!({
        "id": "ros2_publish", "permission": "allow", "flows": ["egress"],
        "messages": ["put", "liveliness_token", "reply"],
        "key_exprs": [data, graph],
    }));
    for p in acl["policies"].as_array_mut().expect("policies") {
        if p["subjects"] == json!(["everyone"]) {
            let r = p["rules"].as_array_mut().expect("policy rules");
            r.push(json!("ros2_subscribe"));
            r.push(json!("ros2_publish"));
        }
    }
}

/// `--foxglove HOST:PORT`: loopback only (the SDK's server runs here without TLS and has no
/// authentication).
pub fn check_foxglove_host(addr: &str, host: &str, port: u16) -> anyhow::Result<()> {
    if is_loopback_host(host) {
        return Ok(());
    }
    bail!(
        "--foxglove {addr}: the Foxglove WebSocket has neither TLS (not built in) nor \
         authentication, so it binds loopback only: use --foxglove 127.0.0.1:{port} and reach \
         it from the laptop through an SSH tunnel, `ssh -L {port}:127.0.0.1:{port} robot`, then \
         ws://127.0.0.1:{port}"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sec(tls: bool, usrpwd: bool, mtls: bool) -> Security {
        Security {
            tls_listen: tls,
            tls_root_ca: mtls,
            mtls,
            usrpwd_dictionary: usrpwd,
            ..Security::default()
        }
    }

    #[test]
    fn loopback_is_127_8_the_ipv6_one_and_localhost_only() {
        for h in [
            "127.0.0.1",
            "127.1.2.3",
            "::1",
            "[::1]",
            "localhost",
            "LOCALHOST",
        ] {
            assert!(is_loopback_host(h), "{h}");
        }
        for h in [
            "0.0.0.0",
            "::",
            "[::]",
            "10.0.0.1",
            "robot.local",
            "128.0.0.1",
            "",
        ] {
            assert!(!is_loopback_host(h), "{h}");
        }
        assert_eq!(
            endpoint_host("tls/[::1]:7447#iface=lo").unwrap(),
            ("tls", "[::1]")
        );
        assert_eq!(
            endpoint_host("tcp/0.0.0.0:7447").unwrap(),
            ("tcp", "0.0.0.0")
        );
        assert!(endpoint_host("0.0.0.0:7447").is_err());
        assert!(endpoint_host("tcp/0.0.0.0").is_err());
    }

    #[test]
    fn an_endpoint_off_loopback_needs_tls_and_client_authentication() {
        let l = |e: &str, s: &Security| check_endpoints("--listen", &[e.to_string()], true, s);
        // Loopback: as today, whatever the config.
        assert!(l("tcp/127.0.0.1:7447", &sec(false, false, false)).is_ok());
        assert!(l("tcp/[::1]:7447", &sec(false, false, false)).is_ok());
        assert!(l("tls/localhost:7447", &sec(true, true, false)).is_ok());
        // Off loopback: plain TCP refused even with TLS and auth in the config.
        let e = l("tcp/0.0.0.0:7447", &sec(true, true, false))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("tcp/0.0.0.0:7447") && e.contains("tls/0.0.0.0"),
            "{e}"
        );
        // TLS without client authentication, and authentication without a certificate.
        let e = l("tls/0.0.0.0:7447", &sec(true, false, false))
            .unwrap_err()
            .to_string();
        assert!(e.contains("no client authentication"), "{e}");
        let e = l("tls/0.0.0.0:7447", &sec(false, true, false))
            .unwrap_err()
            .to_string();
        assert!(e.contains("no TLS certificate"), "{e}");
        // TLS with either authentication.
        assert!(l("tls/0.0.0.0:7447", &sec(true, true, false)).is_ok());
        assert!(l("tls/0.0.0.0:7447", &sec(true, false, true)).is_ok());
        // Connecting off loopback: a CA and credentials.
        let c =
            |s: &Security| check_endpoints("--connect", &["tls/10.0.0.1:7447".into()], false, s);
        assert!(c(&sec(false, false, false)).is_err());
        let mut s = sec(false, false, false);
        s.tls_root_ca = true;
        assert!(c(&s).unwrap_err().to_string().contains("no credentials"));
        s.usrpwd_login = true;
        assert!(c(&s).is_ok());
    }

    #[test]
    fn remote_commands_need_named_operators_and_an_authentication_that_names_them() {
        let e = check_operators(&[], true, &sec(true, true, false))
            .unwrap_err()
            .to_string();
        assert!(e.contains("--remote-operators"), "{e}");
        let e = check_operators(&["alice".into()], true, &sec(false, false, false))
            .unwrap_err()
            .to_string();
        assert!(e.contains("authenticates nobody"), "{e}");
        assert!(check_operators(&["alice".into()], false, &sec(true, true, false)).is_err());
        assert!(check_operators(&["a/b".into()], true, &sec(true, true, false)).is_err());
        assert_eq!(
            check_operators(
                &["alice".into(), "bob".into(), "alice".into()],
                true,
                &sec(true, true, false)
            )
            .unwrap(),
            ["alice", "bob"]
        );
        let mut s = sec(true, true, false);
        s.acl_in_file = true;
        assert!(check_operators(&["alice".into()], true, &s).is_err());
        assert!(check_operators(&[], false, &sec(false, false, false)).is_ok());
    }

    #[test]
    fn the_generated_acl_denies_by_default_and_names_the_operators() {
        let acl = access_control(&["alice".into()], &sec(true, true, false));
        assert_eq!(acl["default_permission"], "deny");
        assert_eq!(acl["enabled"], true);
        let ops = &acl["subjects"][1];
        assert_eq!(ops["usernames"], json!(["alice"]));
        assert!(ops.get("cert_common_names").is_none());
        let acl = access_control(&["alice".into()], &sec(true, false, true));
        assert_eq!(acl["subjects"][1]["cert_common_names"], json!(["alice"]));
        // Read-only: no command rule at all.
        let ro = access_control(&[], &sec(false, false, false));
        assert_eq!(ro["subjects"].as_array().unwrap().len(), 1);
        assert!(!ro.to_string().contains("command"));
        // Zenoh takes it.
        let mut c = zenoh::Config::default();
        c.insert_json5("access_control", &acl.to_string()).unwrap();
    }

    #[test]
    fn foxglove_binds_loopback_only() {
        assert!(check_foxglove_host("127.0.0.1:8765", "127.0.0.1", 8765).is_ok());
        assert!(check_foxglove_host("[::1]:8765", "::1", 8765).is_ok());
        for host in ["0.0.0.0", "192.168.1.20", "robot.local"] {
            let e = check_foxglove_host("x", host, 8765)
                .unwrap_err()
                .to_string();
            assert!(e.contains("ssh -L 8765:127.0.0.1:8765 robot"), "{e}");
        }
    }
}
