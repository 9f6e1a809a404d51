//! Arrival signals: a topic's writer raises one after each publish, so a reader that must act
//! on the next sample sleeps until it comes instead of polling the topic.
//!
//! Why not poll: a reader at SCHED_FIFO that wakes every few tens of µs to look preempts, each
//! time, whatever normal-priority work shares its core, and the kernel's workers that carry
//! the serial ports' bytes are such work. Traced on the simulated set (`sched_switch` in
//! tracefs), control's wait for an action polling every 10 µs left the pseudo-terminal worker on
//! its core a few µs in every 30 while it carried the very IMU frame the action needed, and
//! held that frame about a millisecond.
//!
//! The signal is an iceoryx2 event service beside the topic (`<root>/<topic>/arrived`). It
//! carries nothing: what arrived is read from the topic and checked as always, so a stray or
//! forged signal costs a look at the topic, never a sample. A reader still looks at the topic
//! when its wait times out, so a writer that never raises it makes the reader later, not
//! blind.

use crate::bus::Bus;
use crate::error::BusError;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use std::time::Duration;

/// The event service of `topic`'s arrival signal.
fn service(
    bus: &Bus,
    topic: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, BusError> {
    let full = format!("{}/arrived", bus.service_name(topic));
    let name =
        ServiceName::new(&full).map_err(|e| BusError::InvalidName(format!("{full}: {e:?}")))?;
    bus.node()
        .service_builder(&name)
        .event()
        .open_or_create()
        .map_err(|e| BusError::Service {
            service: full,
            detail: format!("{e:?}"),
        })
}

/// The writer's end: [`ArrivalNotifier::notify`] after each publish.
pub struct ArrivalNotifier {
    notifier: Notifier<ipc::Service>,
    failures: u64,
}

impl std::fmt::Debug for ArrivalNotifier {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ArrivalNotifier")
            .field("failures", &self.failures)
            .finish()
    }
}

impl ArrivalNotifier {
    /// Wakes every reader waiting on the topic. A failure is counted, not returned: the
    /// readers' timeouts cover it.
    pub fn notify(&mut self) {
        if self.notifier.notify().is_err() {
            self.failures += 1;
        }
    }

    /// Signals that could not be sent.
    pub fn failures(&self) -> u64 {
        self.failures
    }
}

/// The reader's end: [`ArrivalListener::wait`] sleeps until a signal or a timeout.
pub struct ArrivalListener {
    listener: Listener<ipc::Service>,
}

impl std::fmt::Debug for ArrivalListener {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ArrivalListener").finish_non_exhaustive()
    }
}

impl ArrivalListener {
    /// Sleeps until a writer signals or `timeout` passes (a zero timeout only collects what
    /// is pending); whether a signal came. Every pending signal is consumed: one look at the
    /// topic serves them all. An error of the wait (none is expected) counts as a timeout.
    ///
    /// The sleep is a `ppoll` on the listener's socket, not iceoryx2's own timed wait: that
    /// one sets `SO_RCVTIMEO`, which the kernel counts in scheduler ticks (4 ms at 250 Hz), so a
    /// 200 µs wait without a signal lasted 4 ms; `ppoll`'s timeout is a high-resolution timer.
    pub fn wait(&self, timeout: Duration) -> bool {
        if self.pending() {
            return true;
        }
        if timeout.is_zero() {
            return false;
        }
        // SAFETY: the descriptor is the listener's, alive as long as `self`, and only polled.
        let fd = unsafe { self.listener.file_descriptor().native_handle() };
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        let ts = libc::timespec {
            tv_sec: timeout.as_secs() as libc::time_t,
            tv_nsec: timeout.subsec_nanos() as libc::c_long,
        };
        // SAFETY: one valid pollfd, a valid timespec, no signal mask.
        let _ = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
        self.pending()
    }

    /// Consumes the signals pending now; whether there were any.
    fn pending(&self) -> bool {
        self.listener.try_wait(|_| {}).is_ok_and(|n| n > 0)
    }

    /// Drops the signals pending now (samples the reader has already looked at).
    pub fn clear(&self) {
        let _ = self.listener.try_wait(|_| {});
    }
}

impl Bus {
    /// The writer's end of `topic`'s arrival signal.
    pub fn arrival_notifier(&self, topic: &str) -> Result<ArrivalNotifier, BusError> {
        let notifier = service(self, topic)?
            .notifier_builder()
            .create()
            .map_err(|e| BusError::Port {
                port: "notifier",
                service: format!("{}/arrived", self.service_name(topic)),
                detail: format!("{e:?}"),
            })?;
        Ok(ArrivalNotifier {
            notifier,
            failures: 0,
        })
    }

    /// The reader's end of `topic`'s arrival signal.
    pub fn arrival_listener(&self, topic: &str) -> Result<ArrivalListener, BusError> {
        let listener = service(self, topic)?
            .listener_builder()
            .create()
            .map_err(|e| BusError::Port {
                port: "listener",
                service: format!("{}/arrived", self.service_name(topic)),
                detail: format!("{e:?}"),
            })?;
        Ok(ArrivalListener { listener })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_signal_wakes_the_waiting_reader_and_none_lets_it_time_out() {
        let root = format!("apf-arrival-{}", std::process::id());
        let bus = Bus::new(&root, "arrival-test").unwrap();
        let listener = bus.arrival_listener("policy_action").unwrap();
        let mut notifier = bus.arrival_notifier("policy_action").unwrap();
        // Nothing pending: a zero wait finds nothing, a timed one times out.
        assert!(!listener.wait(Duration::ZERO));
        assert!(!listener.wait(Duration::from_millis(5)));
        // Two signals before the wait: one wait consumes both.
        notifier.notify();
        notifier.notify();
        assert!(listener.wait(Duration::from_secs(5)));
        assert!(!listener.wait(Duration::ZERO), "a second signal was left");
        // From another process's node, while the reader sleeps: the reader wakes on it.
        let root2 = root.clone();
        let waker = std::thread::spawn(move || {
            let bus = Bus::new(&root2, "arrival-waker").unwrap();
            let mut notifier = bus.arrival_notifier("policy_action").unwrap();
            std::thread::sleep(Duration::from_millis(20));
            notifier.notify();
            notifier.failures()
        });
        assert!(listener.wait(Duration::from_secs(30)));
        assert_eq!(waker.join().unwrap(), 0);
        notifier.notify();
        listener.clear();
        assert!(!listener.wait(Duration::ZERO));
    }
}
