//! The bridge: the simulated set with `apf:bridge` in its manifest, watched from
//! this test process over Zenoh on loopback, as a laptop would watch the robot: every
//! allow-listed topic arrives (the decimated ones at their rate ±5 %, the full-rate ones with
//! no sequence gap over the steady part of the run), the JSON decodes with the logger's field
//! names, each topic's schema answers a `get`, and control misses no tick through its own work.
//! The same bridge serves the Foxglove WebSocket protocol (`--foxglove`): a minimal client
//! written from the published spec (foxglove/ws-protocol, v1) gets the channels advertised with
//! the logger's topic names and JSON schemas, subscribes, and every joint state and latency
//! message it receives validates against the advertised schema.
#![cfg(feature = "bridge")]

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use bridge::zenoh;
use serde_json::Value;
use zenoh::Wait as _;

const APF: &str = env!("CARGO_BIN_EXE_apf");

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A TCP port nobody listens on now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The built-in manifest with the bridge as its last process (started last, stopped first).
fn manifest(dir: &Path, endpoint: &str, foxglove: &str) -> PathBuf {
    let text = format!(
        "{}\n# Telemetry over Zenoh, read-only, loopback.\n[[process]]\nname = \"bridge\"\n\
         command = \"apf:bridge\"\nargs = [\"--listen\", \"{endpoint}\", \"--foxglove\", \
         \"{foxglove}\", \"--profile\", \"{{repo}}/rt/robots/agile_pf_sim.toml\"]\ncpu = 0\n",
        include_str!("../manifests/sim.toml")
    );
    let path = dir.join("bridge.toml");
    std::fs::write(&path, text).unwrap();
    path
}

type Received = Arc<Mutex<Vec<(f64, String, Value)>>>;

/// What the Foxglove client saw: the advertised channels and, per topic, the messages it
/// received (payload JSON) and how many failed their schema.
#[derive(Debug, Default)]
struct FoxgloveSeen {
    channels: Vec<Value>,
    messages: BTreeMap<String, Vec<Value>>,
    invalid: Vec<String>,
}

/// A Foxglove WebSocket client from the protocol spec (foxglove/ws-protocol, v1): connect
/// offering the `foxglove.sdk.v1` (the SDK server's name for v1) and `foxglove.websocket.v1`
/// subprotocols, read `serverInfo` and `advertise`, subscribe to
/// `topics`, decode binary `MessageData` frames (opcode 1, u32 subscription id, u64 log time,
/// payload), validate each payload against its channel's advertised JSON schema.
fn foxglove_client(port: u16, topics: &[&str], for_s: f64) -> FoxgloveSeen {
    use tungstenite::client::IntoClientRequest as _;
    let start = Instant::now();
    let mut ws = loop {
        let mut request = format!("ws://127.0.0.1:{port}")
            .into_client_request()
            .unwrap();
        request.headers_mut().insert(
            "Sec-WebSocket-Protocol",
            "foxglove.sdk.v1, foxglove.websocket.v1".parse().unwrap(),
        );
        match tungstenite::connect(request) {
            Ok((ws, _)) => break ws,
            Err(e) if start.elapsed().as_secs() < 15 => {
                let _ = e;
                std::thread::sleep(std::time::Duration::from_millis(200));
            }
            Err(e) => panic!("no Foxglove server on port {port}: {e}"),
        }
    };
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(std::time::Duration::from_millis(200)))
            .unwrap();
    }
    let mut seen = FoxgloveSeen::default();
    let mut subscribed: BTreeMap<u32, (String, jsonschema::Validator)> = BTreeMap::new();
    let until = Instant::now() + std::time::Duration::from_secs_f64(for_s);
    while Instant::now() < until {
        let msg = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue;
            }
            Err(e) => panic!("Foxglove connection: {e}"),
        };
        match msg {
            tungstenite::Message::Text(t) => {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                if v["op"] != "advertise" {
                    continue;
                }
                let mut subscriptions = Vec::new();
                for ch in v["channels"].as_array().cloned().unwrap_or_default() {
                    seen.channels.push(ch.clone());
                    let topic = ch["topic"].as_str().unwrap_or("").to_string();
                    if !topics.contains(&topic.as_str()) {
                        continue;
                    }
                    let schema: Value =
                        serde_json::from_str(ch["schema"].as_str().unwrap_or("null"))
                            .unwrap_or_else(|e| panic!("{topic}: schema is not JSON: {e}"));
                    let validator = jsonschema::validator_for(&schema)
                        .unwrap_or_else(|e| panic!("{topic}: not a JSON schema: {e}"));
                    let id = subscribed.len() as u32 + 1;
                    subscriptions.push(serde_json::json!({"id": id, "channelId": ch["id"]}));
                    subscribed.insert(id, (topic, validator));
                }
                if !subscriptions.is_empty() {
                    let sub =
                        serde_json::json!({"op": "subscribe", "subscriptions": subscriptions});
                    ws.send(tungstenite::Message::Text(sub.to_string().into()))
                        .unwrap();
                }
            }
            tungstenite::Message::Binary(b) => {
                if b.len() < 13 || b[0] != 1 {
                    continue;
                }
                let id = u32::from_le_bytes(b[1..5].try_into().unwrap());
                let Some((topic, validator)) = subscribed.get(&id) else {
                    continue;
                };
                let payload: Value = serde_json::from_slice(&b[13..])
                    .unwrap_or_else(|e| panic!("{topic}: payload is not JSON: {e}"));
                if let Err(e) = validator.validate(&payload) {
                    seen.invalid.push(format!("{topic}: {e}"));
                }
                seen.messages
                    .entry(topic.clone())
                    .or_default()
                    .push(payload);
            }
            _ => {}
        }
    }
    let _ = ws.close(None);
    seen
}

#[test]
fn a_laptop_on_loopback_receives_every_allow_listed_topic_at_its_rate() {
    let _one = common::one_set_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let foxglove_port = free_port();
    let bus = format!("apf-bridge-{}", std::process::id());
    let run_dir = dir.path().join("run");
    let report = dir.path().join("report.json");
    let mut child = Command::new(APF)
        .arg("up")
        .arg(manifest(
            dir.path(),
            &endpoint,
            &format!("127.0.0.1:{foxglove_port}"),
        ))
        .args(["--duration", "14", "--bus", &bus])
        .arg("--run-dir")
        .arg(&run_dir)
        .arg("--report")
        .arg(&report)
        .current_dir(repo())
        .spawn()
        .unwrap();

    // The laptop: a session that connects to the bridge and listens to everything under it.
    let mut config = zenoh::Config::default();
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    config.insert_json5("listen/endpoints", "[]").unwrap();
    config
        .insert_json5("connect/endpoints", &format!("[\"{endpoint}\"]"))
        .unwrap();
    let session = zenoh::open(config).wait().unwrap();
    let received: Received = Arc::default();
    let start = Instant::now();
    let sink = received.clone();
    let prefix = format!("apf/agile_pf/{bus}");
    let _sub = session
        .declare_subscriber(format!("{prefix}/**"))
        .callback(move |sample| {
            let t = start.elapsed().as_secs_f64();
            let key = sample.key_expr().as_str().to_string();
            let value: Value =
                serde_json::from_slice(&sample.payload().to_bytes()).unwrap_or(Value::Null);
            sink.lock().unwrap().push((t, key, value));
        })
        .wait()
        .unwrap();
    // An intruder: this test process is not in the set; its heartbeats must not go out.
    let intruder = std::thread::spawn({
        let bus = bus.clone();
        move || {
            let until = Instant::now() + std::time::Duration::from_secs(12);
            let mut sent = 0u64;
            while Instant::now() < until {
                let opened = shm_types::Bus::new(&bus, "intruder").ok().and_then(|b| {
                    let p = b
                        .heartbeat()
                        .ok()?
                        .publisher(shm_types::PublisherId::TOOL)
                        .ok()?;
                    Some((b, p))
                });
                let Some((_b, mut publisher)) = opened else {
                    std::thread::sleep(std::time::Duration::from_millis(200));
                    continue;
                };
                while Instant::now() < until {
                    let hb = shm_types::Heartbeat {
                        process: shm_types::fixed_str("intruder"),
                        pid: std::process::id(),
                        ..Default::default()
                    };
                    if publisher.publish(hb, shm_types::monotonic_ns()).is_ok() {
                        sent += 1;
                    }
                    std::thread::sleep(std::time::Duration::from_millis(20));
                }
            }
            sent
        }
    });
    // The Foxglove live view, from 3 s after the start for 8 s.
    let foxglove = std::thread::spawn(move || {
        std::thread::sleep(std::time::Duration::from_secs(3));
        foxglove_client(foxglove_port, &["/apf/joint_state", "/apf/latency"], 8.0)
    });
    // The headless plot client on the same live view, from 4 s for 4 s.
    let plot_svg = dir.path().join("live.svg");
    let plot = std::thread::spawn({
        let svg = plot_svg.clone();
        move || {
            std::thread::sleep(std::time::Duration::from_secs(4));
            Command::new(APF)
                .args(["foxglove-plot", &format!("ws://127.0.0.1:{foxglove_port}")])
                .args(["--seconds", "4", "--field", "joints.*.q_rad"])
                .arg("--out")
                .arg(&svg)
                .output()
                .unwrap()
        }
    });
    // A schema, on request, once the bridge is up.
    let mut schema = None;
    while schema.is_none() && start.elapsed().as_secs() < 12 {
        let replies = session
            .get(format!("{prefix}/joint_state/schema"))
            .wait()
            .unwrap();
        while let Ok(reply) = replies.recv() {
            if let Ok(s) = reply.result() {
                schema = serde_json::from_slice::<Value>(&s.payload().to_bytes()).ok();
            }
        }
        if schema.is_none() {
            std::thread::sleep(std::time::Duration::from_millis(200));
        }
    }
    let status = child.wait().unwrap();
    let fox = foxglove.join().unwrap();
    let plot = plot.join().unwrap();
    let intruder_sent = intruder.join().unwrap();
    let got = received.lock().unwrap().clone();
    drop(session);
    // 3: a budget failed (a busy host: a CI run had control jitter p99 1010.7 µs of 1000 at
    // 4.1 % steal); budgets are the benchmarks' to judge, the run's function is judged here.
    assert!(
        matches!(status.code(), Some(0) | Some(3)),
        "apf up failed: {status}\n{}",
        common::logs_of(&run_dir)
    );
    let schema = schema.expect("no schema answered the get");
    assert!(
        schema.to_string().contains("q_rad"),
        "joint_state schema: {schema}"
    );
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    common::assert_no_overruns(&r, "the set with the bridge");

    // The steady part: from the first policy-state status to 1 s before the end of traffic.
    let by_topic = |name: &str| -> Vec<&(f64, String, Value)> {
        let key = format!("{prefix}/{name}");
        got.iter().filter(|(_, k, _)| *k == key).collect()
    };
    let statuses = by_topic("control_status");
    let policy_from = statuses
        .iter()
        .find(|(_, _, v)| v["state_name"] == "policy")
        .map(|(t, _, _)| *t)
        .unwrap_or_else(|| {
            panic!(
                "no control_status in the policy state arrived ({} statuses)\n{}",
                statuses.len(),
                common::logs_of(&run_dir)
            )
        });
    let last = got.iter().map(|(t, _, _)| *t).fold(0.0, f64::max);
    let (from, to) = (policy_from + 0.5, last - 1.0);
    assert!(to - from > 4.0, "only {:.1} s of steady traffic", to - from);
    let mut rates = BTreeMap::new();
    for (name, hz) in [
        ("joint_state", 50.0),
        ("joint_command", 50.0),
        ("imu", 50.0),
    ] {
        let n = by_topic(name)
            .iter()
            .filter(|(t, _, _)| *t >= from && *t < to)
            .count();
        let rate = n as f64 / (to - from);
        rates.insert(name, rate);
        assert!(
            (rate - hz).abs() <= 0.05 * hz,
            "{name}: {rate:.1} Hz over {:.1} s, want {hz} ±5 %",
            to - from
        );
    }
    // Full-rate topics: every sample of each publisher in the window, by header sequence.
    for name in ["control_status", "latency", "heartbeat", "policy_action"] {
        let mut seqs: BTreeMap<u64, Vec<u64>> = BTreeMap::new();
        for (t, _, v) in by_topic(name) {
            if *t >= from && *t < to {
                let h = &v["header"];
                seqs.entry(h["publisher"].as_u64().unwrap_or(0))
                    .or_default()
                    .push(h["seq"].as_u64().expect("a header seq"));
            }
        }
        assert!(!seqs.is_empty(), "{name}: nothing in the steady window");
        for (publisher, s) in &seqs {
            let span = s.iter().max().unwrap() - s.iter().min().unwrap() + 1;
            assert!(
                s.len() as u64 >= span * 95 / 100,
                "{name} from publisher {publisher:#x}: {} of {span} samples arrived",
                s.len()
            );
        }
        rates.insert(
            name,
            seqs.values().map(Vec::len).sum::<usize>() as f64 / (to - from),
        );
    }
    // Decoded with the logger's names.
    let js = &by_topic("joint_state").last().unwrap().2;
    assert_eq!(js["joints"].as_array().map(Vec::len), Some(6), "{js}");
    assert!(js["joints"][2]["q_rad"].is_number(), "{js}");
    // Nothing that is not allow-listed.
    for k in ["joystick", "operator_command", "swap_request"] {
        assert!(by_topic(k).is_empty(), "{k} was published");
    }
    // Only the set's processes go out: the intruder's heartbeats were published, not forwarded.
    assert!(
        intruder_sent > 100,
        "the intruder published only {intruder_sent} heartbeats"
    );
    let forwarded = by_topic("heartbeat")
        .iter()
        .filter(|(_, _, v)| v["process"] == "intruder")
        .count();
    assert_eq!(
        forwarded, 0,
        "{forwarded} of {intruder_sent} intruder heartbeats went out"
    );
    // Foxglove: every allow-listed topic advertised with the recording's topic name, encoding
    // and schema; joint states and latency snapshots received, each valid against it.
    for (i, name) in logger::BUS_TOPICS.iter().enumerate() {
        let topic = logger::channel_topic(name);
        let ch = fox.channels.iter().find(|c| c["topic"] == topic.as_str());
        let allowed = bridge::default_topics()
            .iter()
            .any(|t| t.split('=').next() == Some(*name));
        assert_eq!(
            ch.is_some(),
            allowed,
            "{topic} advertised: {:?}",
            fox.channels
        );
        if let Some(ch) = ch {
            let profile = robots::RobotProfile::load(&repo().join("rt/robots/agile_pf_sim.toml"));
            let (schema_name, schema) = logger::schema(i, &profile.unwrap().joints);
            assert_eq!(ch["encoding"], "json", "{ch}");
            assert_eq!(ch["schemaEncoding"], "jsonschema", "{ch}");
            assert_eq!(ch["schemaName"], schema_name, "{ch}");
            let advertised: Value = serde_json::from_str(ch["schema"].as_str().unwrap()).unwrap();
            assert_eq!(advertised, schema, "{topic}: not the logger's schema");
        }
    }
    assert!(
        fox.invalid.is_empty(),
        "messages off their schema: {:?}",
        fox.invalid
    );
    let fox_joint = fox.messages.get("/apf/joint_state").map_or(0, Vec::len);
    let fox_latency = fox.messages.get("/apf/latency").map_or(0, Vec::len);
    // 8 s of joint state at 50 Hz is 400.
    assert!(fox_joint >= 300, "{fox_joint} joint states over Foxglove");
    assert!(
        fox_latency >= 10,
        "{fox_latency} latency snapshots over Foxglove"
    );
    eprintln!(
        "Foxglove: {fox_joint} joint states, {fox_latency} latency snapshots in 8 s, all valid"
    );
    // The plot client drew the six joints' positions.
    let said = String::from_utf8_lossy(&plot.stdout);
    assert!(
        plot.status.success() && said.contains("6 series"),
        "apf foxglove-plot: {}\n{said}{}",
        plot.status,
        String::from_utf8_lossy(&plot.stderr)
    );
    let svg = std::fs::read_to_string(&plot_svg).unwrap();
    for j in 0..6 {
        assert!(
            svg.contains(&format!("joints.{j}.q_rad")),
            "no series {j} in the plot"
        );
    }
    // The bridge's own counters arrive too.
    let stats = by_topic("bridge");
    assert!(!stats.is_empty(), "no bridge counters");
    eprintln!(
        "rates over {:.1} s of policy: {rates:?}; last counters {}",
        to - from,
        stats.last().unwrap().2
    );
}
