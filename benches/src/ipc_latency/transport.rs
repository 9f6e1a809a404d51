//! The four transports, each as a sending end (in the peer process) and a receiving end (in the
//! measuring process). Everything is set up before the measured loops; the loops themselves
//! do not allocate.

use super::message::{BenchMessage, Blob4k, as_bytes, as_bytes_mut};
use anyhow::{Context, Result, anyhow};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use shm_types::{Bus, JointState, PublisherId, monotonic_ns};
use std::net::{Ipv4Addr, SocketAddr, UdpSocket};
use std::os::linux::net::SocketAddrExt;
use std::os::unix::net::{SocketAddr as UnixAddr, UnixDatagram};
use std::time::Duration;

/// How the bytes travel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Transport {
    /// iceoryx2 publish-subscribe, the receiver spins on `receive()`.
    Iox2Poll,
    /// iceoryx2 publish-subscribe plus an event service: the sender notifies, the receiver
    /// sleeps in `Listener::timed_wait` and then drains the subscriber.
    Iox2Event,
    /// A Unix domain datagram socket (abstract address), blocking `recv`.
    Uds,
    /// UDP on 127.0.0.1, blocking `recv`.
    Udp,
}

impl Transport {
    /// Every transport, in table order.
    pub const ALL: [Transport; 4] = [
        Transport::Iox2Poll,
        Transport::Iox2Event,
        Transport::Uds,
        Transport::Udp,
    ];

    /// Name in tables and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Transport::Iox2Poll => "iox2-poll",
            Transport::Iox2Event => "iox2-event",
            Transport::Uds => "uds",
            Transport::Udp => "udp",
        }
    }

    /// Whether the receiver busy-polls (and therefore must not run SCHED_FIFO by default).
    pub fn spins(self) -> bool {
        self == Transport::Iox2Poll
    }
}

/// Which message is sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PayloadKind {
    /// `shm_types::JointState` over the real `shm_types::Bus` service.
    #[value(name = "joint_state")]
    JointState,
    /// A 4 KiB [`Blob4k`] over a raw iceoryx2 service of the bench.
    #[value(name = "blob_4k")]
    #[serde(rename = "blob_4k")]
    Blob4k,
}

impl PayloadKind {
    /// Every payload, in table order.
    pub const ALL: [PayloadKind; 2] = [PayloadKind::JointState, PayloadKind::Blob4k];

    /// Name in tables.
    pub fn name(self) -> &'static str {
        match self {
            PayloadKind::JointState => JointState::NAME,
            PayloadKind::Blob4k => Blob4k::NAME,
        }
    }

    /// Size in bytes.
    pub fn bytes(self) -> usize {
        match self {
            PayloadKind::JointState => core::mem::size_of::<JointState>(),
            PayloadKind::Blob4k => core::mem::size_of::<Blob4k>(),
        }
    }
}

/// Where a case's two processes meet: unique per case so cases never see each other's samples.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rendezvous {
    /// Bus root (iceoryx2 service-name prefix).
    pub root: String,
    /// Abstract Unix socket name, or the UDP port as text.
    pub addr: String,
}

// --- iceoryx2 services (one function per service, used by both ends) ------------------------

fn service_name(name: &str) -> Result<ServiceName> {
    ServiceName::new(name).map_err(|e| anyhow!("invalid iceoryx2 service name '{name}': {e:?}"))
}

fn blob_service(
    node: &Node<ipc::Service>,
    root: &str,
) -> Result<PubSubFactory<ipc::Service, Blob4k, ()>> {
    let name = format!("{root}/bench/blob_4k");
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<Blob4k>()
        .history_size(0)
        .subscriber_max_buffer_size(16)
        .max_publishers(1)
        .max_subscribers(1)
        .max_nodes(4)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| anyhow!("cannot open or create iceoryx2 service '{name}': {e:?}"))
}

fn wakeup_service(node: &Node<ipc::Service>, root: &str) -> Result<EventFactory<ipc::Service>> {
    let name = format!("{root}/bench/wakeup");
    node.service_builder(&service_name(&name)?)
        .event()
        .max_notifiers(1)
        .max_listeners(1)
        .max_nodes(4)
        .open_or_create()
        .map_err(|e| anyhow!("cannot open or create iceoryx2 event service '{name}': {e:?}"))
}

fn bus(root: &str, node: &str) -> Result<Bus> {
    Bus::new(root, node).with_context(|| format!("opening the bus '{root}' as node '{node}'"))
}

fn notifier(bus: &Bus, root: &str, wake: bool) -> Result<Option<Notifier<ipc::Service>>> {
    if !wake {
        return Ok(None);
    }
    let n = wakeup_service(bus.node(), root)?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow!("cannot create a notifier on '{root}/bench/wakeup': {e:?}"))?;
    Ok(Some(n))
}

// --- Sending end ----------------------------------------------------------------------------

/// Why one send failed (counted, never allocated).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SendFail {
    /// The message could not be sent.
    Send,
    /// The wake-up could not be sent.
    Notify,
}

/// The sending end of one case.
pub trait Sink {
    /// Sends message number `seq`, stamping the send time as late as possible before the send
    /// call (after the payload has been written).
    fn send(&mut self, seq: u64) -> Result<(), SendFail>;
}

struct BusJointSink {
    _bus: Bus,
    publisher: shm_types::Publisher<JointState>,
    notifier: Option<Notifier<ipc::Service>>,
    template: JointState,
}

impl Sink for BusJointSink {
    fn send(&mut self, _seq: u64) -> Result<(), SendFail> {
        // shm_types stamps seq (it counts from 1, like the caller) and the publish time.
        self.publisher
            .publish(self.template, monotonic_ns())
            .map_err(|_| SendFail::Send)?;
        if let Some(n) = &self.notifier {
            n.notify().map_err(|_| SendFail::Notify)?;
        }
        Ok(())
    }
}

struct RawBlobSink {
    _bus: Bus,
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, Blob4k, ()>,
    notifier: Option<Notifier<ipc::Service>>,
    template: Box<Blob4k>,
}

impl Sink for RawBlobSink {
    fn send(&mut self, seq: u64) -> Result<(), SendFail> {
        let sample = self.publisher.loan_uninit().map_err(|_| SendFail::Send)?;
        let mut sample = sample.write_payload(*self.template);
        let p = sample.payload_mut();
        p.seq = seq;
        p.send_time_ns = monotonic_ns();
        sample.send().map_err(|_| SendFail::Send)?;
        if let Some(n) = &self.notifier {
            n.notify().map_err(|_| SendFail::Notify)?;
        }
        Ok(())
    }
}

struct UdsSink<M: BenchMessage> {
    socket: UnixDatagram,
    msg: Box<M>,
}

impl<M: BenchMessage> Sink for UdsSink<M> {
    fn send(&mut self, seq: u64) -> Result<(), SendFail> {
        self.msg.stamp(seq, monotonic_ns());
        match self.socket.send(as_bytes(&*self.msg)) {
            Ok(n) if n == core::mem::size_of::<M>() => Ok(()),
            _ => Err(SendFail::Send),
        }
    }
}

struct UdpSink<M: BenchMessage> {
    socket: UdpSocket,
    msg: Box<M>,
}

impl<M: BenchMessage> Sink for UdpSink<M> {
    fn send(&mut self, seq: u64) -> Result<(), SendFail> {
        self.msg.stamp(seq, monotonic_ns());
        match self.socket.send(as_bytes(&*self.msg)) {
            Ok(n) if n == core::mem::size_of::<M>() => Ok(()),
            _ => Err(SendFail::Send),
        }
    }
}

fn uds_addr(name: &str) -> Result<UnixAddr> {
    UnixAddr::from_abstract_name(name.as_bytes())
        .with_context(|| format!("abstract Unix socket name '{name}'"))
}

fn udp_peer(port: &str) -> Result<SocketAddr> {
    let port: u16 = port
        .parse()
        .with_context(|| format!("UDP port '{port}' of the receiver"))?;
    Ok(SocketAddr::from((Ipv4Addr::LOCALHOST, port)))
}

/// Opens the sending end of a case (in the peer process).
pub fn open_sink(
    transport: Transport,
    payload: PayloadKind,
    at: &Rendezvous,
) -> Result<Box<dyn Sink>> {
    let wake = transport == Transport::Iox2Event;
    Ok(match (transport, payload) {
        (Transport::Iox2Poll | Transport::Iox2Event, PayloadKind::JointState) => {
            let bus = bus(&at.root, "ipc-latency-pub")?;
            let publisher = bus
                .joint_state()
                .context("opening the joint_state service")?
                .publisher(PublisherId::TOOL)
                .context("creating the joint_state publisher")?;
            let notifier = notifier(&bus, &at.root, wake)?;
            Box::new(BusJointSink {
                _bus: bus,
                publisher,
                notifier,
                template: JointState::template(),
            })
        }
        (Transport::Iox2Poll | Transport::Iox2Event, PayloadKind::Blob4k) => {
            let bus = bus(&at.root, "ipc-latency-pub")?;
            let publisher = blob_service(bus.node(), &at.root)?
                .publisher_builder()
                .create()
                .map_err(|e| anyhow!("cannot create the blob_4k publisher: {e:?}"))?;
            let notifier = notifier(&bus, &at.root, wake)?;
            Box::new(RawBlobSink {
                _bus: bus,
                publisher,
                notifier,
                template: Box::new(Blob4k::template()),
            })
        }
        (Transport::Uds, p) => {
            let socket = UnixDatagram::unbound().context("creating a Unix datagram socket")?;
            socket
                .connect_addr(&uds_addr(&at.addr)?)
                .with_context(|| format!("connecting to abstract Unix socket '{}'", at.addr))?;
            match p {
                PayloadKind::JointState => Box::new(UdsSink {
                    socket,
                    msg: Box::new(JointState::template()),
                }),
                PayloadKind::Blob4k => Box::new(UdsSink {
                    socket,
                    msg: Box::new(Blob4k::template()),
                }),
            }
        }
        (Transport::Udp, p) => {
            let socket =
                UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).context("binding UDP 127.0.0.1:0")?;
            let peer = udp_peer(&at.addr)?;
            socket
                .connect(peer)
                .with_context(|| format!("connecting UDP to {peer}"))?;
            match p {
                PayloadKind::JointState => Box::new(UdpSink {
                    socket,
                    msg: Box::new(JointState::template()),
                }),
                PayloadKind::Blob4k => Box::new(UdpSink {
                    socket,
                    msg: Box::new(Blob4k::template()),
                }),
            }
        }
    })
}

// --- Receiving end --------------------------------------------------------------------------

/// Receives samples and records their latency; does not allocate.
#[derive(Debug)]
pub struct Recorder {
    histogram: hdrhistogram::Histogram<u64>,
    warmup: u64,
    last_seq: u64,
    received: u64,
    highest_seq: u64,
    out_of_order: u64,
    errors: u64,
}

impl Recorder {
    /// A recorder that ignores sequence numbers `1..=warmup` and measures
    /// `warmup+1..=warmup+count`.
    pub fn new(warmup: u64, count: u64) -> Recorder {
        Recorder {
            histogram: rt::latency::new_histogram(),
            warmup,
            last_seq: warmup + count,
            received: 0,
            highest_seq: 0,
            out_of_order: 0,
            errors: 0,
        }
    }

    /// One sample with sequence number `seq`, sent at `sent_ns`, in the receiver's buffer at
    /// `received_ns`.
    #[inline]
    pub fn on_sample(&mut self, seq: u64, sent_ns: u64, received_ns: u64) {
        if seq <= self.highest_seq {
            self.out_of_order += 1;
        } else {
            self.highest_seq = seq;
        }
        if seq > self.warmup && seq <= self.last_seq {
            rt::latency::record_clamped(&mut self.histogram, received_ns.saturating_sub(sent_ns));
            self.received += 1;
        }
    }

    /// A receive that failed.
    #[inline]
    pub fn on_error(&mut self) {
        self.errors += 1;
    }

    /// The last measured sample has arrived.
    #[inline]
    pub fn done(&self) -> bool {
        self.highest_seq >= self.last_seq
    }

    /// Measured samples received.
    pub fn received(&self) -> u64 {
        self.received
    }

    /// Samples that arrived with a sequence number not above an earlier one.
    pub fn out_of_order(&self) -> u64 {
        self.out_of_order
    }

    /// Failed receives.
    pub fn errors(&self) -> u64 {
        self.errors
    }

    /// Latencies of the measured samples, in nanoseconds.
    pub fn histogram(&self) -> &hdrhistogram::Histogram<u64> {
        &self.histogram
    }
}

/// What one receive step found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// At least one sample was recorded.
    Got,
    /// Nothing arrived (poll empty, or the wait timed out).
    Empty,
}

/// The receiving end of one case.
pub trait Source {
    /// Receives whatever has arrived without blocking.
    fn poll(&mut self, rec: &mut Recorder) -> Step;
    /// Waits up to `timeout` for a sample (the transport's own blocking wait), then receives.
    fn wait(&mut self, rec: &mut Recorder, timeout: Duration) -> Step;
}

struct BusJointSource {
    _bus: Bus,
    subscriber: shm_types::Subscriber<JointState>,
    listener: Option<Listener<ipc::Service>>,
}

impl BusJointSource {
    fn drain(&mut self, rec: &mut Recorder) -> Step {
        let mut step = Step::Empty;
        loop {
            match self.subscriber.recv() {
                Ok(Some(m)) => {
                    // recv() has copied the sample out of shared memory: stamp now.
                    let now = monotonic_ns();
                    rec.on_sample(m.seq(), m.send_time_ns(), now);
                    step = Step::Got;
                }
                Ok(None) => return step,
                Err(_) => {
                    rec.on_error();
                    return step;
                }
            }
        }
    }
}

impl Source for BusJointSource {
    #[inline]
    fn poll(&mut self, rec: &mut Recorder) -> Step {
        match self.subscriber.recv() {
            Ok(Some(m)) => {
                let now = monotonic_ns();
                rec.on_sample(m.seq(), m.send_time_ns(), now);
                Step::Got
            }
            Ok(None) => Step::Empty,
            Err(_) => {
                rec.on_error();
                Step::Empty
            }
        }
    }

    fn wait(&mut self, rec: &mut Recorder, timeout: Duration) -> Step {
        if let Some(l) = &self.listener
            && l.timed_wait(|_| {}, timeout).is_err()
        {
            rec.on_error();
        }
        self.drain(rec)
    }
}

struct RawBlobSource {
    _bus: Bus,
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, Blob4k, ()>,
    listener: Option<Listener<ipc::Service>>,
    buffer: Box<Blob4k>,
}

impl RawBlobSource {
    #[inline]
    fn receive_one(&mut self, rec: &mut Recorder) -> Step {
        match self.subscriber.receive() {
            Ok(Some(sample)) => {
                // Copy out, as the socket receivers must: the latency ends when the payload
                // is in the receiver's own memory, for every transport alike.
                *self.buffer = *sample.payload();
                let now = monotonic_ns();
                drop(sample);
                rec.on_sample(self.buffer.seq, self.buffer.send_time_ns, now);
                Step::Got
            }
            Ok(None) => Step::Empty,
            Err(_) => {
                rec.on_error();
                Step::Empty
            }
        }
    }
}

impl Source for RawBlobSource {
    #[inline]
    fn poll(&mut self, rec: &mut Recorder) -> Step {
        self.receive_one(rec)
    }

    fn wait(&mut self, rec: &mut Recorder, timeout: Duration) -> Step {
        if let Some(l) = &self.listener
            && l.timed_wait(|_| {}, timeout).is_err()
        {
            rec.on_error();
        }
        let mut step = Step::Empty;
        while self.receive_one(rec) == Step::Got {
            step = Step::Got;
        }
        step
    }
}

/// A blocking datagram socket with a read timeout (Unix or UDP).
trait Datagram {
    fn recv(&self, buf: &mut [u8]) -> std::io::Result<usize>;
    fn set_nonblocking(&self, on: bool) -> std::io::Result<()>;
}

impl Datagram for UnixDatagram {
    fn recv(&self, buf: &mut [u8]) -> std::io::Result<usize> {
        UnixDatagram::recv(self, buf)
    }
    fn set_nonblocking(&self, on: bool) -> std::io::Result<()> {
        UnixDatagram::set_nonblocking(self, on)
    }
}

impl Datagram for UdpSocket {
    fn recv(&self, buf: &mut [u8]) -> std::io::Result<usize> {
        UdpSocket::recv(self, buf)
    }
    fn set_nonblocking(&self, on: bool) -> std::io::Result<()> {
        UdpSocket::set_nonblocking(self, on)
    }
}

struct SocketSource<S: Datagram, M: BenchMessage> {
    socket: S,
    buffer: Box<M>,
    nonblocking: bool,
}

impl<S: Datagram, M: BenchMessage> SocketSource<S, M> {
    #[inline]
    fn recv_one(&mut self, rec: &mut Recorder) -> Step {
        match self.socket.recv(as_bytes_mut(&mut *self.buffer)) {
            Ok(n) if n == core::mem::size_of::<M>() => {
                let now = monotonic_ns();
                rec.on_sample(self.buffer.seq(), self.buffer.send_time_ns(), now);
                Step::Got
            }
            Ok(_) => {
                rec.on_error();
                Step::Empty
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                ) =>
            {
                Step::Empty
            }
            Err(_) => {
                rec.on_error();
                Step::Empty
            }
        }
    }

    fn set_mode(&mut self, nonblocking: bool) {
        if self.nonblocking != nonblocking && self.socket.set_nonblocking(nonblocking).is_ok() {
            self.nonblocking = nonblocking;
        }
    }
}

impl<S: Datagram, M: BenchMessage> Source for SocketSource<S, M> {
    fn poll(&mut self, rec: &mut Recorder) -> Step {
        self.set_mode(true);
        self.recv_one(rec)
    }

    fn wait(&mut self, rec: &mut Recorder, _timeout: Duration) -> Step {
        // The read timeout was set once at creation (SO_RCVTIMEO), so this blocks in recv.
        self.set_mode(false);
        self.recv_one(rec)
    }
}

/// Read timeout of the blocking receivers: how often they look at the peer and the deadline.
pub const WAIT_SLICE: Duration = Duration::from_millis(50);

/// Opens the receiving end of a case (in the measuring process) and returns it with the
/// rendezvous the peer needs. Must exist before the peer starts sending.
pub fn open_source(
    transport: Transport,
    payload: PayloadKind,
    root: &str,
    uds_name: &str,
) -> Result<(Box<dyn Source>, Rendezvous)> {
    let wake = transport == Transport::Iox2Event;
    let mut at = Rendezvous {
        root: root.to_string(),
        addr: String::new(),
    };
    let listener = |bus: &Bus| -> Result<Option<Listener<ipc::Service>>> {
        if !wake {
            return Ok(None);
        }
        let l = wakeup_service(bus.node(), root)?
            .listener_builder()
            .create()
            .map_err(|e| anyhow!("cannot create a listener on '{root}/bench/wakeup': {e:?}"))?;
        Ok(Some(l))
    };
    let source: Box<dyn Source> = match (transport, payload) {
        (Transport::Iox2Poll | Transport::Iox2Event, PayloadKind::JointState) => {
            let bus = bus(root, "ipc-latency-sub")?;
            let subscriber = bus
                .joint_state()
                .context("opening the joint_state service")?
                .subscriber(16)
                .context("creating the joint_state subscriber")?;
            let listener = listener(&bus)?;
            Box::new(BusJointSource {
                _bus: bus,
                subscriber,
                listener,
            })
        }
        (Transport::Iox2Poll | Transport::Iox2Event, PayloadKind::Blob4k) => {
            let bus = bus(root, "ipc-latency-sub")?;
            let subscriber = blob_service(bus.node(), root)?
                .subscriber_builder()
                .buffer_size(16)
                .create()
                .map_err(|e| anyhow!("cannot create the blob_4k subscriber: {e:?}"))?;
            let listener = listener(&bus)?;
            Box::new(RawBlobSource {
                _bus: bus,
                subscriber,
                listener,
                buffer: Box::new(Blob4k::template()),
            })
        }
        (Transport::Uds, p) => {
            let socket = UnixDatagram::bind_addr(&uds_addr(uds_name)?)
                .with_context(|| format!("binding abstract Unix socket '{uds_name}'"))?;
            socket
                .set_read_timeout(Some(WAIT_SLICE))
                .context("setting the Unix socket read timeout")?;
            at.addr = uds_name.to_string();
            match p {
                PayloadKind::JointState => Box::new(SocketSource {
                    socket,
                    buffer: Box::new(JointState::template()),
                    nonblocking: false,
                }),
                PayloadKind::Blob4k => Box::new(SocketSource {
                    socket,
                    buffer: Box::new(Blob4k::template()),
                    nonblocking: false,
                }),
            }
        }
        (Transport::Udp, p) => {
            let socket =
                UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).context("binding UDP 127.0.0.1:0")?;
            socket
                .set_read_timeout(Some(WAIT_SLICE))
                .context("setting the UDP read timeout")?;
            at.addr = socket
                .local_addr()
                .context("UDP local address")?
                .port()
                .to_string();
            match p {
                PayloadKind::JointState => Box::new(SocketSource {
                    socket,
                    buffer: Box::new(JointState::template()),
                    nonblocking: false,
                }),
                PayloadKind::Blob4k => Box::new(SocketSource {
                    socket,
                    buffer: Box::new(Blob4k::template()),
                    nonblocking: false,
                }),
            }
        }
    };
    Ok((source, at))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_recorder_skips_warmup_counts_measured_samples_and_sees_the_end() {
        let mut r = Recorder::new(2, 3);
        r.on_sample(1, 0, 10_000);
        r.on_sample(2, 0, 10_000);
        assert_eq!(r.received(), 0);
        r.on_sample(3, 100, 1_100);
        r.on_sample(4, 100, 2_100);
        assert!(!r.done());
        r.on_sample(5, 100, 3_100);
        assert!(r.done());
        assert_eq!(r.received(), 3);
        assert_eq!(r.out_of_order(), 0);
        let h = r.histogram();
        assert_eq!(h.len(), 3);
        assert!(h.equivalent(h.max(), 3_000));
        assert!(h.equivalent(h.min(), 1_000));
    }

    #[test]
    fn the_recorder_counts_repeats_and_ignores_samples_past_the_end() {
        let mut r = Recorder::new(0, 2);
        r.on_sample(1, 0, 1);
        r.on_sample(1, 0, 1);
        r.on_sample(3, 0, 1);
        assert_eq!(r.out_of_order(), 1);
        assert_eq!(
            r.received(),
            2,
            "seq 1 twice counts twice; seq 3 is past the end"
        );
        assert!(r.done());
    }

    fn loop_back(transport: Transport, payload: PayloadKind) {
        // Both ends in one process: checks that what is sent is what is measured.
        let root = format!("apf-bench-test-{}-{}", std::process::id(), transport.name());
        let uds = format!("apf-bench-test-{}-{:?}", std::process::id(), payload);
        let (mut source, at) = open_source(transport, payload, &root, &uds).unwrap();
        let mut sink = open_sink(transport, payload, &at).unwrap();
        let mut rec = Recorder::new(1, 4);
        for seq in 1..=5 {
            sink.send(seq).unwrap();
            let mut tries = 0;
            while source.wait(&mut rec, Duration::from_millis(20)) == Step::Empty {
                tries += 1;
                assert!(tries < 50, "sample {seq} over {transport:?} never arrived");
            }
        }
        assert!(rec.done());
        assert_eq!(rec.received(), 4);
        assert_eq!(rec.errors(), 0);
        assert_eq!(source.poll(&mut rec), Step::Empty);
    }

    #[test]
    fn every_transport_delivers_both_payloads_in_process() {
        for t in Transport::ALL {
            for p in PayloadKind::ALL {
                loop_back(t, p);
            }
        }
    }
}
