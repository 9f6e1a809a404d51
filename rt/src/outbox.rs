//! Publishing from a real-time loop without paying for its subscribers' arrivals.
//!
//! iceoryx2 connects a publisher to a new subscriber inside the publisher's next send, on the
//! thread that owns the port: when `apf monitor` attaches or a swapped policy subscribes, that
//! is the real-time tick. Usually it costs 60–150 µs (`benches/connect_cost`); an hour's soak
//! caught one at 4.0 ms of CPU inside control's status publish, and the tick overran.
//!
//! An [`Outbox`] splits a publish in two: the real-time thread stamps the header (sequence
//! number, sample time) and pushes the message into a wait-free ring; an [`OutboxThread`]
//! with a bus node of its own, at normal priority and off the real-time CPU, owns the
//! iceoryx2 publishers, sends what arrives ([`shm_types::Publisher::forward`]) and pays for
//! every connection. The real-time side never allocates, locks or makes a system call other
//! than the one wake-up (`Thread::unpark`, a futex wake when the thread sleeps).
//!
//! Subscribers see the same stamps as from a direct publish, except that the publish time is
//! the send on the outbox thread: the hop (tens of µs on an idle CPU) counts as transfer time
//! where latency is measured from it. A full ring (the thread starved for its capacity's
//! worth of messages) drops the new message and counts it: the sequence numbers show the gap.
//!
//! ```no_run
//! use rt::outbox::OutboxBuilder;
//! use shm_types::{ControlStatus, PublisherId, monotonic_ns};
//!
//! let mut builder = OutboxBuilder::new();
//! let mut status = builder.topic::<ControlStatus>(PublisherId::CONTROL, 256, |bus, id| {
//!     bus.control_status()?.publisher(id)
//! });
//! let thread = builder.spawn("apf", "control-outbox", Some(1))?;
//! // On the real-time thread:
//! let header = status.publish(ControlStatus::default(), monotonic_ns());
//! assert_eq!(header.seq, 1);
//! drop(thread); // sends what is still queued, then joins
//! # Ok::<(), anyhow::Error>(())
//! ```

use shm_types::{Bus, BusError, Header, Message, PublishError, Publisher, PublisherId};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::{JoinHandle, Thread};
use std::time::{Duration, Instant};

/// What an outbox's topic went through, shared by both sides.
#[derive(Debug, Default)]
pub struct OutboxCounters {
    /// Messages sent on the bus.
    pub sent: AtomicU64,
    /// Messages dropped because the ring was full.
    pub dropped: AtomicU64,
    /// Messages whose send failed (no sample to loan, delivery failed).
    pub failed: AtomicU64,
}

/// A snapshot of [`OutboxCounters`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OutboxStats {
    /// Messages sent on the bus.
    pub sent: u64,
    /// Messages dropped because the ring was full.
    pub dropped: u64,
    /// Messages whose send failed.
    pub failed: u64,
}

impl OutboxCounters {
    fn snapshot(&self) -> OutboxStats {
        OutboxStats {
            sent: self.sent.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            failed: self.failed.load(Ordering::Relaxed),
        }
    }
}

/// The real-time side of one topic: stamps and queues (see the module docs).
pub struct Outbox<M: Message> {
    tx: rtrb::Producer<M>,
    seq: u64,
    id: PublisherId,
    waker: Arc<OnceLock<Thread>>,
    counters: Arc<OutboxCounters>,
}

impl<M: Message> core::fmt::Debug for Outbox<M> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Outbox")
            .field("topic", &M::TOPIC)
            .field("seq", &self.seq)
            .finish()
    }
}

impl<M: Message> Outbox<M> {
    /// Stamps `msg` with the next sequence number, `sample_time_ns`, the publisher id and the
    /// layout version, queues it for the outbox thread and wakes that thread. Returns the
    /// header as it will be sent (the publish time is stamped at the send). Wait-free: a full
    /// ring drops this message (counted in [`Outbox::stats`]) and the header still numbers it,
    /// so the next one shows the gap.
    pub fn publish(&mut self, msg: M, sample_time_ns: u64) -> Header {
        let header = self.queue(msg, sample_time_ns);
        self.wake();
        header
    }

    /// Like [`Outbox::publish`] without waking the thread: the next publish (or
    /// [`Outbox::wake`]) of any topic of the same thread sends it too. A loop that publishes
    /// several topics per tick queues all but the last and pays for one wake-up (a system call
    /// when the thread sleeps: 3–5 µs on the 2-core VM), after its command is written.
    pub fn queue(&mut self, mut msg: M, sample_time_ns: u64) -> Header {
        self.seq += 1;
        let header = msg.header_mut();
        header.seq = self.seq;
        header.sample_time_ns = sample_time_ns;
        header.publisher = self.id;
        header.layout_version = shm_types::LAYOUT_VERSION;
        header.publish_time_ns = 0;
        let header = *header;
        if self.tx.push(msg).is_err() {
            self.counters.dropped.fetch_add(1, Ordering::Relaxed);
        }
        header
    }

    /// Wakes the outbox thread to send what every topic of it has queued.
    pub fn wake(&self) {
        if let Some(t) = self.waker.get() {
            t.unpark();
        }
    }

    /// Sequence number of the last message stamped.
    pub fn last_seq(&self) -> u64 {
        self.seq
    }

    /// What this topic went through so far.
    pub fn stats(&self) -> OutboxStats {
        self.counters.snapshot()
    }
}

/// The outbox thread's side of one topic.
trait Drain {
    /// Sends everything queued; whether anything was.
    fn drain(&mut self) -> bool;
    /// Connects to the subscribers there are now.
    fn connect(&self) -> Result<(), PublishError>;
    fn topic(&self) -> &'static str;
    fn counters(&self) -> &OutboxCounters;
}

struct TopicDrain<M: Message> {
    rx: rtrb::Consumer<M>,
    publisher: Publisher<M>,
    counters: Arc<OutboxCounters>,
}

impl<M: Message> Drain for TopicDrain<M> {
    fn drain(&mut self) -> bool {
        let mut any = false;
        while let Ok(msg) = self.rx.pop() {
            any = true;
            match self.publisher.forward(msg) {
                Ok(_) => self.counters.sent.fetch_add(1, Ordering::Relaxed),
                Err(_) => self.counters.failed.fetch_add(1, Ordering::Relaxed),
            };
        }
        any
    }
    fn connect(&self) -> Result<(), PublishError> {
        self.publisher.connect()
    }
    fn topic(&self) -> &'static str {
        M::TOPIC
    }
    fn counters(&self) -> &OutboxCounters {
        &self.counters
    }
}

/// Opens one topic's publisher on the outbox thread's bus.
type OpenDrain = Box<dyn FnOnce(&Bus) -> Result<Box<dyn Drain>, BusError> + Send>;

/// Collects the topics of one outbox thread, then starts it ([`OutboxBuilder::spawn`]).
#[derive(Default)]
pub struct OutboxBuilder {
    topics: Vec<(&'static str, OpenDrain)>,
    waker: Arc<OnceLock<Thread>>,
}

impl core::fmt::Debug for OutboxBuilder {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let topics: Vec<_> = self.topics.iter().map(|(t, _)| *t).collect();
        f.debug_struct("OutboxBuilder")
            .field("topics", &topics)
            .finish()
    }
}

impl OutboxBuilder {
    /// No topics yet.
    pub fn new() -> OutboxBuilder {
        OutboxBuilder::default()
    }

    /// Adds topic `M` published as `id`, with a ring of `capacity` messages; `open` makes its
    /// publisher on the outbox thread's bus (`|bus, id| bus.control_status()?.publisher(id)`).
    /// Returns the real-time side.
    pub fn topic<M: Message + Send>(
        &mut self,
        id: PublisherId,
        capacity: usize,
        open: impl FnOnce(&Bus, PublisherId) -> Result<Publisher<M>, BusError> + Send + 'static,
    ) -> Outbox<M> {
        let (tx, rx) = rtrb::RingBuffer::new(capacity.max(1));
        let counters = Arc::new(OutboxCounters::default());
        let drain_counters = counters.clone();
        self.topics.push((
            M::TOPIC,
            Box::new(move |bus: &Bus| {
                let publisher = open(bus, id)?;
                Ok(Box::new(TopicDrain {
                    rx,
                    publisher,
                    counters: drain_counters,
                }) as Box<dyn Drain>)
            }),
        ));
        Outbox {
            tx,
            seq: 0,
            id,
            waker: self.waker.clone(),
            counters,
        }
    }

    /// Starts thread `node_name` with a bus node of that name under `root`, kept off
    /// `rt_cpu` ([`crate::thread::keep_off_cpu`]), at the caller's scheduling (spawn it before
    /// the real-time set-up). Returns once every publisher exists and is connected to the
    /// subscribers there are now, so the first ticks pay for nothing; an error opening the bus
    /// or a topic is returned here.
    pub fn spawn(
        self,
        root: &str,
        node_name: &str,
        rt_cpu: Option<usize>,
    ) -> anyhow::Result<OutboxThread> {
        self.start(root, node_name, Placement::OffCpu(rt_cpu))
    }

    /// [`OutboxBuilder::spawn`] as a helper thread ([`crate::thread::spawn_helper`]): normal
    /// scheduling, off every core a real-time thread of this process was pinned to, with no
    /// CPU number given. Spawn it after the real-time thread pinned itself, so its core is
    /// known.
    pub fn spawn_helper(self, root: &str, node_name: &str) -> anyhow::Result<OutboxThread> {
        self.start(root, node_name, Placement::Helper)
    }

    fn start(
        self,
        root: &str,
        node_name: &str,
        placement: Placement,
    ) -> anyhow::Result<OutboxThread> {
        let OutboxBuilder { topics, waker } = self;
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
        let root = root.to_string();
        let name = node_name.to_string();
        let body = {
            let (stop, name) = (stop.clone(), name.clone());
            move || {
                let bus = match Bus::new(&root, &name) {
                    Ok(b) => b,
                    Err(e) => {
                        let _ = ready_tx.send(Err(format!("cannot open the bus: {e}")));
                        return;
                    }
                };
                let mut drains = Vec::with_capacity(topics.len());
                for (topic, open) in topics {
                    match open(&bus) {
                        Ok(d) => drains.push(d),
                        Err(e) => {
                            let _ = ready_tx.send(Err(format!("topic {topic}: {e}")));
                            return;
                        }
                    }
                }
                for d in &drains {
                    if let Err(e) = d.connect() {
                        tracing::warn!("{}: {e}; the first send will try again", d.topic());
                    }
                }
                let _ = ready_tx.send(Ok(()));
                run(&mut drains, &stop, &name);
            }
        };
        let handle = match placement {
            Placement::OffCpu(rt_cpu) => {
                std::thread::Builder::new()
                    .name(name.clone())
                    .spawn(move || {
                        crate::thread::keep_off_cpu(rt_cpu);
                        body()
                    })?
            }
            Placement::Helper => crate::thread::spawn_helper(&name, body)?,
        };
        let _ = waker.set(handle.thread().clone());
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(OutboxThread {
                stop,
                handle: Some(handle),
            }),
            Ok(Err(e)) => {
                let _ = handle.join();
                anyhow::bail!("outbox {node_name}: {e}")
            }
            Err(_) => {
                let _ = handle.join();
                anyhow::bail!("outbox {node_name}: its thread ended before it was ready")
            }
        }
    }
}

/// Where an outbox thread runs ([`OutboxBuilder::spawn`], [`OutboxBuilder::spawn_helper`]).
enum Placement {
    /// Off this core, at the caller's scheduling.
    OffCpu(Option<usize>),
    /// A helper: off every real-time core, at normal priority.
    Helper,
}

/// The loop of the outbox thread: send what arrives, warn (at most once a second per topic)
/// when messages were dropped or failed, send the rest at a stop.
fn run(drains: &mut [Box<dyn Drain>], stop: &AtomicBool, name: &str) {
    let mut reported: Vec<OutboxStats> = vec![OutboxStats::default(); drains.len()];
    let mut last_report = Instant::now();
    loop {
        // Read the flag before draining: what was queued before a stop is still sent.
        let stopping = stop.load(Ordering::Acquire);
        for d in drains.iter_mut() {
            d.drain();
        }
        if stopping {
            break;
        }
        if last_report.elapsed() >= Duration::from_secs(1) {
            last_report = Instant::now();
            warn_losses(drains, &mut reported, name);
        }
        // Woken by every publish (or wake) and by the stop.
        std::thread::park();
    }
    warn_losses(drains, &mut reported, name);
}

fn warn_losses(drains: &[Box<dyn Drain>], reported: &mut [OutboxStats], name: &str) {
    for (d, seen) in drains.iter().zip(reported.iter_mut()) {
        let now = d.counters().snapshot();
        if now.dropped > seen.dropped || now.failed > seen.failed {
            tracing::warn!(
                "{name}: {}: {} messages dropped (ring full: this thread was starved) and {} \
                 failed to send since the last report ({} sent in all)",
                d.topic(),
                now.dropped - seen.dropped,
                now.failed - seen.failed,
                now.sent
            );
        }
        *seen = now;
    }
}

/// A running outbox thread: dropping it sends what is queued, stops and joins it.
#[derive(Debug)]
pub struct OutboxThread {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl Drop for OutboxThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(h) = self.handle.take() {
            h.thread().unpark();
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::{ControlStatus, JointState};

    /// One outbox test at a time: side by side they load the machine, and the full-ring test
    /// raced its own outbox thread (see there); kept serial so their timings stay apart.
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

    fn serial() -> std::sync::MutexGuard<'static, ()> {
        ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A bus of this test's own. The name carries the start time besides the pid: pids
    /// recycle within hours here (pid_max 32768), and a bus an earlier process of the same pid
    /// left in /dev/shm (a killed run; the aarch64 tests under qemu leave the node-counter
    /// segments of theirs) must not be the one a test opens.
    fn bus(tag: &str) -> Bus {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        Bus::new(
            &format!("apf-test-outbox-{tag}-{}-{nanos}", std::process::id()),
            "outbox-test",
        )
        .unwrap()
    }

    fn wait_for<T>(mut f: impl FnMut() -> Option<T>) -> T {
        let until = Instant::now() + Duration::from_secs(10);
        loop {
            if let Some(v) = f() {
                return v;
            }
            assert!(Instant::now() < until, "nothing arrived within 10 s");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    #[test]
    fn messages_arrive_in_order_with_the_stamps_of_the_real_time_side() {
        let _serial = serial();
        let bus = bus("order");
        let states = bus.joint_state().unwrap().subscriber(64).unwrap();
        let status = bus.control_status().unwrap().subscriber(64).unwrap();
        let mut builder = OutboxBuilder::new();
        let mut js_out = builder.topic::<JointState>(PublisherId::CONTROL, 64, |b, id| {
            b.joint_state()?.publisher(id)
        });
        let mut st_out = builder.topic::<ControlStatus>(PublisherId::CONTROL, 64, |b, id| {
            b.control_status()?.publisher(id)
        });
        let thread = builder
            .spawn(bus.root(), "outbox-test-order", None)
            .unwrap();
        let mut headers = Vec::new();
        for t in 1..=20u64 {
            let js = JointState {
                board_time_us: t,
                ..Default::default()
            };
            headers.push(js_out.publish(js, 1_000 + t));
            st_out.publish(
                ControlStatus {
                    ticks: t,
                    ..Default::default()
                },
                2_000 + t,
            );
        }
        let mut got = Vec::new();
        while got.len() < 20 {
            got.push(wait_for(|| states.recv().unwrap()));
        }
        for (t, (m, h)) in (1..=20u64).zip(got.iter().zip(&headers)) {
            assert_eq!(m.header.seq, t);
            assert_eq!(m.header.seq, h.seq, "the tick's header is the one sent");
            assert_eq!(m.header.sample_time_ns, 1_000 + t);
            assert_eq!(m.header.publisher, PublisherId::CONTROL);
            assert!(m.header.publish_time_ns > 0, "stamped at the send");
            assert_eq!(m.board_time_us, t);
        }
        let mut ticks = Vec::new();
        while ticks.len() < 20 {
            ticks.push(wait_for(|| status.recv().unwrap()).ticks);
        }
        assert_eq!(ticks, (1..=20).collect::<Vec<_>>());
        drop(thread);
        assert_eq!(
            js_out.stats(),
            OutboxStats {
                sent: 20,
                dropped: 0,
                failed: 0
            }
        );
    }

    #[test]
    fn a_queued_message_goes_out_with_the_next_publish_of_any_topic() {
        let _serial = serial();
        let bus = bus("queue");
        let states = bus.joint_state().unwrap().subscriber(64).unwrap();
        let mut builder = OutboxBuilder::new();
        let mut js_out = builder.topic::<JointState>(PublisherId::CONTROL, 64, |b, id| {
            b.joint_state()?.publisher(id)
        });
        let mut st_out = builder.topic::<ControlStatus>(PublisherId::CONTROL, 64, |b, id| {
            b.control_status()?.publisher(id)
        });
        let _thread = builder
            .spawn(bus.root(), "outbox-test-queue", None)
            .unwrap();
        // Let the thread reach its sleep (it sleeps until woken).
        std::thread::sleep(Duration::from_millis(20));
        js_out.queue(JointState::default(), 1);
        std::thread::sleep(Duration::from_millis(20));
        assert!(
            states.recv().unwrap().is_none(),
            "queued, nobody woke the thread"
        );
        st_out.publish(ControlStatus::default(), 2);
        assert_eq!(wait_for(|| states.recv().unwrap()).header.seq, 1);
    }

    #[test]
    fn what_is_queued_at_a_stop_is_still_sent() {
        let _serial = serial();
        let bus = bus("stop");
        let mut builder = OutboxBuilder::new();
        let mut out = builder.topic::<ControlStatus>(PublisherId::CONTROL, 64, |b, id| {
            b.control_status()?.publisher(id)
        });
        let thread = builder
            .spawn_helper(bus.root(), "outbox-test-stop")
            .unwrap();
        for t in 1..=30u64 {
            out.publish(
                ControlStatus {
                    ticks: t,
                    ..Default::default()
                },
                t,
            );
        }
        // The last status of a run (damping at the shutdown) must not be lost to the exit:
        // the stop sends everything queued before the thread ends (`sent` counts sends
        // iceoryx2 accepted; what a sent message looks like on arrival is the test above).
        drop(thread);
        assert_eq!(
            out.stats(),
            OutboxStats {
                sent: 30,
                dropped: 0,
                failed: 0
            }
        );
    }

    #[test]
    fn a_full_ring_drops_the_new_message_counts_it_and_the_numbers_show_the_gap() {
        let _serial = serial();
        let bus = bus("full");
        let status = bus.control_status().unwrap().subscriber(64).unwrap();
        let mut builder = OutboxBuilder::new();
        let mut out = builder.topic::<ControlStatus>(PublisherId::CONTROL, 4, |b, id| {
            b.control_status()?.publisher(id)
        });
        // Not started yet: nothing drains, as if the thread were starved.
        for t in 1..=6u64 {
            assert_eq!(out.publish(ControlStatus::default(), t).seq, t);
        }
        assert_eq!(out.stats().dropped, 2);
        let _thread = builder.spawn(bus.root(), "outbox-test-full", None).unwrap();
        // `spawn` returns once the thread is ready, before its first drain: the four queued
        // messages must be out before 7 can find room (three CI runs saw 7 published into
        // the still-full ring and dropped, `sent: 4, dropped: 3`: the test, not the outbox).
        let until = Instant::now() + Duration::from_secs(10);
        let mut seqs = Vec::new();
        let receive = |seqs: &mut Vec<u64>, n: usize, out: &Outbox<ControlStatus>| {
            while seqs.len() < n {
                match status.recv().unwrap() {
                    Some(m) => seqs.push(m.header.seq),
                    None => std::thread::sleep(Duration::from_millis(1)),
                }
                assert!(
                    Instant::now() < until,
                    "after 10 s only {seqs:?} arrived; outbox {:?}, subscriber rejected {:?}",
                    out.stats(),
                    status.rejected()
                );
            }
        };
        receive(&mut seqs, 4, &out);
        out.publish(ControlStatus::default(), 7);
        receive(&mut seqs, 5, &out);
        assert_eq!(
            seqs,
            [1, 2, 3, 4, 7],
            "5 and 6 were dropped; 7 shows the gap"
        );
        assert_eq!(
            out.stats(),
            OutboxStats {
                sent: 5,
                dropped: 2,
                failed: 0
            }
        );
    }

    #[test]
    fn a_topic_that_cannot_open_fails_the_spawn_with_its_name() {
        let _serial = serial();
        let bus = bus("bad");
        let mut builder = OutboxBuilder::new();
        let _out = builder.topic::<ControlStatus>(PublisherId::CONTROL, 4, |_, _| {
            Err(BusError::InvalidName("no such".into()))
        });
        let e = builder
            .spawn(bus.root(), "outbox-test-bad", None)
            .unwrap_err();
        let text = format!("{e:#}");
        assert!(text.contains("control_status"), "{text}");
    }
}
