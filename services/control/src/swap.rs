//! The policy hot-swap request: which policy control follows.
//!
//! Protocol (driven by `apf swap-policy`):
//! 1. A candidate inference process runs beside the driving one with `--shadow --instance K`;
//!    its actions carry [`action_flags::SHADOW`](shm_types::action_flags::SHADOW) and its own
//!    `policy_id`. Control ignores them.
//! 2. The swap tool judges the candidate's shadow actions (valid for N in a row) and its latency
//!    snapshot (inference p99 within budget). Only then it publishes a [`SwapRequest`] naming
//!    the candidate's `policy_id`.
//! 3. Control reads requests at the start of a tick. From that tick on it follows only the
//!    requested `policy_id`, *whatever its SHADOW flag says*, and ignores every other policy,
//!    so two publishers never mix. The newest action of the requested policy already received
//!    counts at once; like every action it is applied only if it is fresh and younger than the
//!    action-delay budget, else the last targets are held (and the stale-action watchdog damps
//!    if nothing comes).
//! 4. `ControlStatus::active_policy_id` turns to the new id at the first applied action of the
//!    new policy (`policy_swaps` counts it); the tool then sends SIGTERM to the old process.
//!    The promoted process sees the new id in the status and drops its SHADOW flag (it need
//!    not, for control; it does so its actions read as active everywhere else). If the id
//!    never turns, the tool requests the old id back and stops the candidate.
//!
//! The topic keeps its last request (history 1), so a restarted control follows the promoted
//! policy too. Without any request, control follows non-shadow actions (the set's own
//! inference process). A request with `policy_id` 0 returns to that.
//!
//! The message is [`shm_types::SwapRequest`] (in `shm_types` like every message, so the logger
//! records it); control alone reads it. Only the set's processes are believed (the set's
//! registry, [`shm_types::Subscriber::trusting`]): a request any other process publishes is
//! dropped and counted (`control_status.rejected_commands`). The swap tool asks through
//! control's operator socket ([`crate::operator_socket`]), which publishes the request from
//! control's own process.
//!
//! Off the tick: the request subscriber lives on a [`Listener`] thread with normal scheduling,
//! which hands the newest request to the tick through a [`SwapMailbox`] (one atomic word).
//! iceoryx2 connects ports lazily, inside `receive`: the first receive after the swap tool
//! creates its publisher maps that publisher's data segment, and the first after it exits
//! unmaps it. Done on the control tick, that was IPC set-up on the real-time path at every
//! swap (about 0.1–0.2 ms each time, measured); on the listener it costs the tick nothing.

pub use shm_types::SwapRequest;
use shm_types::{Background, Peers, PolicyAction};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// The newest swap request, from the [`Listener`] thread to the control tick, wait-free: one
/// word holding a generation (requests posted so far, wrapping) in the high half and the
/// requested `policy_id` in the low half. One writer (the listener), one reader (the tick).
#[derive(Debug, Default)]
pub struct SwapMailbox {
    word: AtomicU64,
}

impl SwapMailbox {
    /// Posts a request (the single writer only).
    pub fn post(&self, policy_id: u32) {
        let generation = (self.word.load(Ordering::Relaxed) >> 32).wrapping_add(1) & 0xFFFF_FFFF;
        self.word
            .store((generation << 32) | u64::from(policy_id), Ordering::Release);
    }

    /// The policy of the newest request, if one was posted since the generation in `seen`
    /// (updated). Requests posted between two calls collapse into the newest: only the last
    /// selection matters.
    pub fn take(&self, seen: &mut u32) -> Option<u32> {
        let w = self.word.load(Ordering::Acquire);
        let generation = (w >> 32) as u32;
        if generation == *seen {
            return None;
        }
        *seen = generation;
        Some(w as u32)
    }
}

/// How often the listener looks for a request. A swap waits at most this long for it, on top
/// of the tick boundary.
pub const LISTENER_POLL: Duration = Duration::from_millis(1);

/// The thread that owns the swap request subscriber; stops when dropped.
#[derive(Debug)]
pub struct Listener {
    mailbox: Arc<SwapMailbox>,
    dropped: Arc<AtomicU64>,
    _thread: Background,
}

impl Listener {
    /// Starts the listener with its own bus node on `root`, a helper thread off the tick's
    /// core (`crate::listener::spawn_helper`), and returns once it subscribed and posted the
    /// request the topic kept (history 1), so the first tick already follows a policy
    /// promoted before control (re)started. Spawn it after the tick's thread was pinned, so
    /// its core is known. `peers`: the processes whose requests are believed (`None`: every
    /// publisher's).
    pub fn spawn(root: &str, peers: Option<Arc<Peers>>) -> anyhow::Result<Listener> {
        let mailbox = Arc::new(SwapMailbox::default());
        let posted = mailbox.clone();
        let dropped = Arc::new(AtomicU64::new(0));
        let counted = dropped.clone();
        let thread = crate::listener::spawn(
            crate::listener::Spec {
                thread: "swap-listener",
                node: "control-swap",
                what: "the swap request listener",
                poll: LISTENER_POLL,
            },
            root,
            |bus| Ok(bus.swap_request()?.subscriber(8)?.trusting(peers)),
            move |sub| {
                let mut newest = None;
                while let Ok(Some(r)) = sub.recv() {
                    newest = Some(r.policy_id);
                }
                let n = sub.rejected().total();
                if n != counted.swap(n, Ordering::Relaxed) {
                    tracing::warn!(
                        "swap requests dropped unread so far: {n} (from a process outside the \
                         set, in another layout, or replayed)"
                    );
                }
                if let Some(p) = newest {
                    posted.post(p);
                }
            },
        )?;
        Ok(Listener {
            mailbox,
            dropped,
            _thread: thread,
        })
    }

    /// Requests dropped unread so far (a sender outside the set, another layout, a replay).
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// The mailbox the tick reads.
    pub fn mailbox(&self) -> &SwapMailbox {
        &self.mailbox
    }
}

/// What [`ActionFilter::request`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Requested {
    /// The policy is followed from this tick; with the newest action already received from
    /// it, to be taken on this tick.
    Switched(Option<PolicyAction>),
    /// Nothing changed: the named policy is not being received.
    Refused,
}

/// Which actions control takes: the start-up rule, or the policy a swap request named.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ActionFilter {
    selected: Option<u32>,
    newest_other: Option<PolicyAction>,
}

impl ActionFilter {
    /// The policy a request selected, if any.
    pub fn selected(&self) -> Option<u32> {
        self.selected
    }

    /// Applies a request for `policy_id` (0: the start-up rule). A policy is selected only
    /// when control is receiving it: its newest action is here and at most `max_age_ns` old
    /// at `now_ns` (no more than 1 ms ahead), as a judged candidate's shadow actions are. A
    /// request naming a policy nobody publishes, or one that stopped, is refused and changes
    /// nothing: following it would drop the driving policy's actions and damp.
    pub fn request(&mut self, policy_id: u32, now_ns: u64, max_age_ns: u64) -> Requested {
        if policy_id == 0 {
            self.selected = None;
            let other = self.newest_other.take();
            return Requested::Switched(other.filter(|a| self.accepts(a)));
        }
        if self.selected == Some(policy_id) {
            return Requested::Switched(None);
        }
        match self.newest_other {
            Some(a)
                if a.policy_id == policy_id
                    && a.header.publish_time_ns <= now_ns.saturating_add(1_000_000)
                    && now_ns.saturating_sub(a.header.publish_time_ns) <= max_age_ns =>
            {
                self.selected = Some(policy_id);
                self.newest_other = None;
                Requested::Switched(Some(a))
            }
            _ => Requested::Refused,
        }
    }

    /// Whether control takes this action.
    pub fn accepts(&self, a: &PolicyAction) -> bool {
        match self.selected {
            Some(p) => a.policy_id == p,
            None => a.flags & shm_types::action_flags::SHADOW == 0,
        }
    }

    /// Filters one received action: `Some` if control takes it.
    pub fn offer(&mut self, a: PolicyAction) -> Option<PolicyAction> {
        if self.accepts(&a) {
            Some(a)
        } else {
            self.newest_other = Some(a);
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::action_flags;

    fn act(policy_id: u32, seq: u64, shadow: bool) -> PolicyAction {
        let mut a = PolicyAction {
            policy_id,
            flags: action_flags::VALID,
            ..Default::default()
        };
        a.header.seq = seq;
        if shadow {
            a.flags |= action_flags::SHADOW;
        }
        a
    }

    #[test]
    fn shadow_actions_are_ignored_until_their_policy_is_requested_then_only_it_counts() {
        let mut f = ActionFilter::default();
        assert!(f.offer(act(1, 1, false)).is_some());
        assert!(f.offer(act(2, 1, true)).is_none());
        // The candidate's newest action counts at once.
        assert_eq!(
            f.request(2, 0, MS),
            Requested::Switched(Some(act(2, 1, true)))
        );
        assert!(
            f.offer(act(1, 2, false)).is_none(),
            "the old policy is ignored"
        );
        assert!(f.offer(act(2, 2, true)).is_some(), "SHADOW flag or not");
        assert!(f.offer(act(3, 1, false)).is_none());
        // Back to the start-up rule: the newest non-shadow action seen counts at once.
        assert_eq!(
            f.request(0, 0, MS),
            Requested::Switched(Some(act(3, 1, false)))
        );
        assert!(f.offer(act(1, 3, false)).is_some());
        assert!(f.offer(act(2, 3, true)).is_none());
    }

    const MS: u64 = 1_000_000;

    #[test]
    fn a_request_for_a_policy_control_is_not_receiving_changes_nothing() {
        let mut f = ActionFilter::default();
        assert!(f.offer(act(1, 1, false)).is_some());
        // Nobody publishes policy 7: refused, and the driving policy still counts.
        assert_eq!(f.request(7, 10 * MS, 40 * MS), Requested::Refused);
        assert_eq!(f.selected(), None);
        assert!(f.offer(act(1, 2, false)).is_some());
        // A candidate that stopped 50 ms ago is not followed either.
        let mut old = act(2, 1, true);
        old.header.publish_time_ns = 10 * MS;
        assert!(f.offer(old).is_none());
        assert_eq!(f.request(2, 60 * MS, 40 * MS), Requested::Refused);
        assert!(f.offer(act(1, 3, false)).is_some());
        // Nor one whose stamp is from the future.
        let mut ahead = act(2, 2, true);
        ahead.header.publish_time_ns = 100 * MS;
        assert!(f.offer(ahead).is_none());
        assert_eq!(f.request(2, 60 * MS, 40 * MS), Requested::Refused);
        // A live candidate is; asking again for the followed policy is a no-op.
        let mut live = act(2, 3, true);
        live.header.publish_time_ns = 70 * MS;
        assert!(f.offer(live).is_none());
        assert_eq!(
            f.request(2, 75 * MS, 40 * MS),
            Requested::Switched(Some(live))
        );
        assert_eq!(f.request(2, 80 * MS, 40 * MS), Requested::Switched(None));
        assert_eq!(f.selected(), Some(2));
    }

    #[test]
    fn the_mailbox_hands_over_the_newest_request_once() {
        let m = SwapMailbox::default();
        let mut seen = 0;
        assert_eq!(m.take(&mut seen), None, "nothing posted");
        m.post(7);
        assert_eq!(m.take(&mut seen), Some(7));
        assert_eq!(m.take(&mut seen), None, "taken once");
        // Two requests between ticks: the newest counts.
        m.post(8);
        m.post(9);
        assert_eq!(m.take(&mut seen), Some(9));
        // The same policy requested again is a new request (a restarted swap).
        m.post(9);
        assert_eq!(m.take(&mut seen), Some(9));
        m.post(0);
        assert_eq!(m.take(&mut seen), Some(0), "back to the start-up rule");
    }

    #[test]
    fn the_mailbox_generation_wraps_without_losing_a_request() {
        let m = SwapMailbox {
            word: AtomicU64::new(0xFFFF_FFFF << 32),
        };
        let mut seen = u32::MAX;
        m.post(5);
        assert_eq!(m.take(&mut seen), Some(5));
        assert_eq!(seen, 0);
    }
}
