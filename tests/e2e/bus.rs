//! Real processes exchange every message type over iceoryx2 shared memory; header stamps are
//! checked; a process with another layout version is refused with a clear error.

use apf_tests::*;
use shm_types::*;
use std::io::{BufRead, BufReader};
use std::process::Command;
use std::time::Duration;

const PROBE: &str = env!("CARGO_BIN_EXE_apf-bus-probe");
const COUNT: u64 = 50;

struct Rx<M: ProbeMessage> {
    sub: Subscriber<M>,
    got: Vec<M>,
}

impl<M: ProbeMessage> Rx<M> {
    fn new(ps: PubSub<M>) -> Self {
        Rx {
            sub: ps.subscriber(512).unwrap(),
            got: Vec::new(),
        }
    }
    fn poll(&mut self) -> bool {
        while let Some(m) = self.sub.recv().unwrap() {
            self.got.push(m);
        }
        self.got.len() as u64 >= COUNT
    }
    fn check(&self, from: PublisherId, start: u64, end: u64) {
        assert_eq!(self.got.len() as u64, COUNT, "{}", M::TOPIC);
        let mut last_pub = 0;
        for (k, m) in self.got.iter().enumerate() {
            let i = check_received(m, from, start, end).unwrap();
            assert_eq!(i, k as u64, "{}: samples out of order", M::TOPIC);
            assert!(m.header().publish_time_ns >= last_pub, "{}", M::TOPIC);
            last_pub = m.header().publish_time_ns;
        }
    }
}

#[test]
fn another_process_publishes_every_message_type_with_correct_stamps() {
    let root = unique_root("pub");
    let bus = Bus::new(&root, "test-sub").unwrap();
    let mut imu = Rx::new(bus.imu().unwrap());
    let mut joy = Rx::new(bus.joystick().unwrap());
    let mut js = Rx::new(bus.joint_state().unwrap());
    let mut jc = Rx::new(bus.joint_command().unwrap());
    let mut pa = Rx::new(bus.policy_action().unwrap());
    let mut cs = Rx::new(bus.control_status().unwrap());
    let mut lat = Rx::new(bus.latency().unwrap());
    let mut hb = Rx::new(bus.heartbeat().unwrap());
    let mut sr = Rx::new(bus.swap_request().unwrap());

    let start = monotonic_ns();
    let child = ChildGuard::spawn(Command::new(PROBE).env("APF_BUS", &root).args([
        "publish",
        "--count",
        &COUNT.to_string(),
    ]))
    .unwrap();
    let all = wait_for(Duration::from_secs(20), || {
        let done = [
            imu.poll(),
            joy.poll(),
            js.poll(),
            jc.poll(),
            pa.poll(),
            cs.poll(),
            lat.poll(),
            hb.poll(),
            sr.poll(),
        ];
        done.iter().all(|d| *d).then_some(())
    });
    let out = child.wait_output(Duration::from_secs(20)).unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let counts = [
        (ImuSample::TOPIC, imu.got.len()),
        (JoystickState::TOPIC, joy.got.len()),
        (JointState::TOPIC, js.got.len()),
        (JointCommand::TOPIC, jc.got.len()),
        (PolicyAction::TOPIC, pa.got.len()),
        (ControlStatus::TOPIC, cs.got.len()),
        (LatencySnapshot::TOPIC, lat.got.len()),
        (Heartbeat::TOPIC, hb.got.len()),
        (SwapRequest::TOPIC, sr.got.len()),
    ];
    assert!(
        all.is_some(),
        "not every message type arrived ({COUNT} each expected): {counts:?}"
    );
    let end = monotonic_ns();
    let from = PublisherId::TOOL.instance(1);
    imu.check(from, start, end);
    joy.check(from, start, end);
    js.check(from, start, end);
    jc.check(from, start, end);
    pa.check(from, start, end);
    cs.check(from, start, end);
    lat.check(from, start, end);
    hb.check(from, start, end);
    sr.check(from, start, end);
}

#[test]
fn another_process_receives_every_message_type_we_publish() {
    let root = unique_root("sub");
    let mut child = ChildGuard::spawn(Command::new(PROBE).env("APF_BUS", &root).args([
        "receive",
        "--count",
        &COUNT.to_string(),
        "--from",
        &PublisherId::TOOL.instance(9).0.to_string(),
    ]))
    .unwrap();
    // Wait for the child's "ready" (its subscribers exist) before publishing.
    let stdout = child.0.as_mut().unwrap().stdout.take().unwrap();
    let mut reader = BufReader::new(stdout);
    let mut line = String::new();
    reader.read_line(&mut line).unwrap();
    assert_eq!(line.trim(), "ready");

    let bus = Bus::new(&root, "test-pub").unwrap();
    let id = PublisherId::TOOL.instance(9);
    let mut imu = bus.imu().unwrap().publisher(id).unwrap();
    let mut joy = bus.joystick().unwrap().publisher(id).unwrap();
    let mut js = bus.joint_state().unwrap().publisher(id).unwrap();
    let mut jc = bus.joint_command().unwrap().publisher(id).unwrap();
    let mut pa = bus.policy_action().unwrap().publisher(id).unwrap();
    let mut cs = bus.control_status().unwrap().publisher(id).unwrap();
    let mut lat = bus.latency().unwrap().publisher(id).unwrap();
    let mut hb = bus.heartbeat().unwrap().publisher(id).unwrap();
    let mut sr = bus.swap_request().unwrap().publisher(id).unwrap();
    for i in 0..COUNT {
        let t = monotonic_ns();
        let h = imu.publish(ImuSample::probe(i), t).unwrap();
        assert_eq!((h.seq, h.sample_time_ns, h.publisher), (i + 1, t, id));
        assert!(h.publish_time_ns >= t);
        joy.publish(JoystickState::probe(i), t).unwrap();
        js.publish(JointState::probe(i), t).unwrap();
        jc.publish(JointCommand::probe(i), t).unwrap();
        pa.publish(PolicyAction::probe(i), t).unwrap();
        cs.publish(ControlStatus::probe(i), t).unwrap();
        lat.publish(LatencySnapshot::probe(i), t).unwrap();
        hb.publish(Heartbeat::probe(i), t).unwrap();
        sr.publish(SwapRequest::probe(i), t).unwrap();
        std::thread::sleep(Duration::from_millis(1));
    }
    let out = child.wait_output(Duration::from_secs(30)).unwrap();
    assert!(
        out.status.success(),
        "receiver failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut reader, &mut rest).unwrap();
    assert!(rest.contains("received 50 of each of 9 types"), "{rest}");
}

#[test]
fn a_process_with_another_layout_version_is_refused_clearly() {
    let root = unique_root("layout");
    // This process creates every service with the current layout version ...
    let bus = Bus::new(&root, "test-owner").unwrap();
    let _services = (
        bus.imu().unwrap(),
        bus.joystick().unwrap(),
        bus.joint_state().unwrap(),
        bus.joint_command().unwrap(),
        bus.policy_action().unwrap(),
        bus.control_status().unwrap(),
        bus.latency().unwrap(),
        bus.heartbeat().unwrap(),
    );
    // ... a process of the same version connects ...
    let same = ChildGuard::spawn(Command::new(PROBE).env("APF_BUS", &root).args([
        "open",
        "--layout-version",
        &LAYOUT_VERSION.to_string(),
    ]))
    .unwrap()
    .wait_output(Duration::from_secs(20))
    .unwrap();
    assert!(
        same.status.success(),
        "{}",
        String::from_utf8_lossy(&same.stderr)
    );
    // ... and one built with another version is refused, saying which versions disagree.
    let other = LAYOUT_VERSION + 1;
    let out = ChildGuard::spawn(Command::new(PROBE).env("APF_BUS", &root).args([
        "open",
        "--layout-version",
        &other.to_string(),
    ]))
    .unwrap()
    .wait_output(Duration::from_secs(20))
    .unwrap();
    assert_eq!(out.status.code(), Some(3));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&format!("{root}/imu")), "{err}");
    assert!(
        err.contains(&format!(
            "created with message layout version {LAYOUT_VERSION}, this process uses version {other}"
        )),
        "{err}"
    );
}

/// Shared-memory mappings of this process (iceoryx2 keeps its segments in /dev/shm).
fn shm_mappings() -> usize {
    std::fs::read_to_string("/proc/self/maps")
        .unwrap()
        .lines()
        .filter(|l| l.contains("/dev/shm/"))
        .count()
}

#[test]
fn connect_maps_the_peers_before_the_first_receive_or_publish() {
    // Control connects its ports before its first tick, so that no tick pays for mapping a
    // peer's memory (or waits for a peer still setting it up). What connect does is visible:
    // the peer's segments are mapped by it, and the receive and publish after it map nothing.
    let root = unique_root("connect");
    let bus = Bus::new(&root, "test-connect").unwrap();
    let imu = bus.imu().unwrap();
    let sub = imu.subscriber(1).unwrap();
    let mut publisher = imu.publisher(PublisherId::SENSING).unwrap();

    let before = shm_mappings();
    sub.connect().unwrap();
    let after_sub = shm_mappings();
    assert!(
        after_sub > before,
        "the subscriber's connect mapped nothing ({before} shm mappings before and after)"
    );
    publisher.connect().unwrap();
    let after_pub = shm_mappings();
    publisher.publish(ImuSample::default(), 7).unwrap();
    let got = sub
        .recv()
        .unwrap()
        .expect("the sample published after connect");
    assert_eq!(got.header.sample_time_ns, 7);
    assert_eq!(
        shm_mappings(),
        after_pub,
        "the publish or receive after connect mapped more memory"
    );
    // With nobody on the other side, connect is a no-op that succeeds.
    let lonely = bus.joystick().unwrap().subscriber(1).unwrap();
    lonely.connect().unwrap();
}
