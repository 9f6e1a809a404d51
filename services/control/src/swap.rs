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
//!    requested `policy_id`, *whatever its SHADOW flag says* (the candidate never needs to be
//!    told it was promoted), and ignores every other policy, so two publishers never mix. The
//!    newest action of the requested policy already received counts at once; like every
//!    action it is applied only if it is fresh and younger than the action-delay budget, else
//!    the last targets are held (and the stale-action watchdog damps if nothing comes).
//! 4. `ControlStatus::active_policy_id` turns to the new id at the first applied action of the
//!    new policy (`policy_swaps` counts it); the tool then sends SIGTERM to the old process.
//!    If it never turns, the tool requests the old id back and stops the candidate.
//!
//! The topic keeps its last request (history 1), so a restarted control follows the promoted
//! policy too. Without any request, control follows non-shadow actions (the set's own
//! inference process). A request with `policy_id` 0 returns to that.
//!
//! It lives here and not in `shm_types` because control alone reads it and the swap tool
//! alone writes it; the header carries the layout version like every message.

use iceoryx2::prelude::ZeroCopySend;
use shm_types::{Header, Message, Qos};

/// "Follow this policy from the next tick on."
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("apf::SwapRequest")]
pub struct SwapRequest {
    /// `sample_time_ns` is when the request was made.
    pub header: Header,
    /// The policy to follow (0: follow non-shadow actions, the start-up rule).
    pub policy_id: u32,
    /// The policy the requester saw driving when it asked (0 if none): for logs.
    pub from_policy_id: u32,
}

impl Message for SwapRequest {
    const TOPIC: &'static str = "swap_request";
    const QOS: Qos = Qos {
        history_size: 1,
        subscriber_max_buffer_size: 8,
        max_publishers: 2,
        max_subscribers: 8,
    };
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
}

const _: () = assert!(core::mem::size_of::<SwapRequest>() == 32 + 8);

/// Which actions control takes: the start-up rule, or the policy a swap request named.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ActionFilter {
    selected: Option<u32>,
    newest_other: Option<shm_types::PolicyAction>,
}

impl ActionFilter {
    /// The policy a request selected, if any.
    pub fn selected(&self) -> Option<u32> {
        self.selected
    }

    /// Applies a request. Returns the newest action already received from the newly
    /// selected policy, to be taken on this tick.
    pub fn request(&mut self, r: &SwapRequest) -> Option<shm_types::PolicyAction> {
        self.selected = (r.policy_id != 0).then_some(r.policy_id);
        let other = self.newest_other.take()?;
        if self.accepts(&other) {
            Some(other)
        } else {
            None
        }
    }

    /// Whether control takes this action.
    pub fn accepts(&self, a: &shm_types::PolicyAction) -> bool {
        match self.selected {
            Some(p) => a.policy_id == p,
            None => a.flags & shm_types::action_flags::SHADOW == 0,
        }
    }

    /// Filters one received action: `Some` if control takes it.
    pub fn offer(&mut self, a: shm_types::PolicyAction) -> Option<shm_types::PolicyAction> {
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
    use shm_types::{PolicyAction, action_flags};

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
        let req = SwapRequest {
            policy_id: 2,
            from_policy_id: 1,
            ..Default::default()
        };
        // The candidate's newest action counts at once.
        assert_eq!(f.request(&req).map(|a| a.policy_id), Some(2));
        assert!(
            f.offer(act(1, 2, false)).is_none(),
            "the old policy is ignored"
        );
        assert!(f.offer(act(2, 2, true)).is_some(), "SHADOW flag or not");
        assert!(f.offer(act(3, 1, false)).is_none());
        // Back to the start-up rule: the newest non-shadow action seen counts at once.
        assert_eq!(
            f.request(&SwapRequest::default()).map(|a| a.policy_id),
            Some(3)
        );
        assert!(f.offer(act(1, 3, false)).is_some());
        assert!(f.offer(act(2, 3, true)).is_none());
    }
}
