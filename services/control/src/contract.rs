//! Which policies control may follow: given a robot profile, only those whose published
//! contract (`shm_types::PolicyContract`, from each inference process) matches it.
//!
//! A listener thread (normal scheduling, off the control core) subscribes to the contracts of
//! the set's processes, checks each against the profile with [`robots::check`] (the
//! same check inference makes at load and `apf swap-policy` before a swap), logs the verdict
//! once per policy and contract, and posts it in a [`ContractBook`] the tick reads without
//! waiting. The tick then takes a policy's actions only when its verdict is
//! [`Verdict::Matches`]: a policy that published no contract yet, or one that was refused,
//! drives nothing (its actions are counted in `ControlStatus::unchecked_actions`), and a swap
//! request naming it is refused (`rejected_commands`). Allowed differences (listed in the
//! policy config) match, and are logged as warnings.
//!
//! A contract whose digest does not match its values is refused as corrupt.

use robots::{Contract, RobotProfile};
use shm_types::{Background, Peers, PolicyContract};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Duration;

/// What control knows of a policy's contract.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// No contract received from this policy.
    Unknown,
    /// It matches the robot profile (allowed differences included).
    Matches,
    /// It differs from the robot profile (or is corrupt): the policy is not followed.
    Refused,
}

/// Policies remembered at once (a driving policy and a few candidates).
pub const BOOK_SLOTS: usize = 16;

/// The verdicts, from the listener to the tick, wait-free: one word per policy holding the
/// policy id (high half) and the verdict (low half). One writer (the listener).
#[derive(Debug, Default)]
pub struct ContractBook {
    slots: [AtomicU64; BOOK_SLOTS],
    next: AtomicUsize,
}

impl ContractBook {
    /// Records the verdict on `policy_id` (the single writer only). When every slot is taken,
    /// the oldest entry gives way.
    pub fn post(&self, policy_id: u32, verdict: Verdict) {
        let code = match verdict {
            Verdict::Unknown => 0,
            Verdict::Matches => 1,
            Verdict::Refused => 2,
        };
        let word = (u64::from(policy_id) << 32) | code;
        let slot = self
            .slots
            .iter()
            .position(|s| (s.load(Ordering::Relaxed) >> 32) as u32 == policy_id)
            .unwrap_or_else(|| self.next.fetch_add(1, Ordering::Relaxed) % BOOK_SLOTS);
        self.slots[slot].store(word, Ordering::Release);
    }

    /// The verdict on `policy_id` (0, "no policy", is never followed by contract).
    pub fn verdict(&self, policy_id: u32) -> Verdict {
        if policy_id == 0 {
            return Verdict::Unknown;
        }
        for s in &self.slots {
            let w = s.load(Ordering::Acquire);
            if (w >> 32) as u32 == policy_id {
                return match w & 0xFFFF_FFFF {
                    1 => Verdict::Matches,
                    2 => Verdict::Refused,
                    _ => Verdict::Unknown,
                };
            }
        }
        Verdict::Unknown
    }
}

/// How often the listener looks for contracts.
pub const LISTENER_POLL: Duration = Duration::from_millis(5);

/// Judges one contract message against the profile: the verdict and, for the log, a line.
pub fn judge(msg: &PolicyContract, profile: &RobotProfile) -> (Verdict, String) {
    let contract = Contract::from_wire(msg);
    if contract.digest() != msg.digest {
        return (
            Verdict::Refused,
            format!(
                "policy {:#010x}: its contract's digest {:#018x} does not match its values \
                 ({:#018x}): refused as corrupt",
                msg.policy_id,
                msg.digest,
                contract.digest()
            ),
        );
    }
    let check = robots::check(&contract, profile);
    if check.passed() {
        let mut line = format!(
            "policy {:#010x}: contract {:#018x} matches robot profile '{}'",
            msg.policy_id, msg.digest, profile.name
        );
        for d in check.allowed() {
            line.push_str(&format!("; differs on purpose: {d}"));
        }
        (Verdict::Matches, line)
    } else {
        (
            Verdict::Refused,
            format!(
                "policy {:#010x} is not followed: {}",
                msg.policy_id,
                check.refusal()
            ),
        )
    }
}

/// The thread that owns the contract subscriber; stops when dropped.
#[derive(Debug)]
pub struct Listener {
    book: Arc<ContractBook>,
    _thread: Background,
}

impl Listener {
    /// Starts the listener with its own bus node on `root`, a helper thread off the tick's
    /// core (`crate::listener::spawn_helper`), believing only `peers` (the set's processes;
    /// `None`: everyone); returns once it subscribed and judged the contracts the topic kept.
    /// Spawn it after the tick's thread was pinned.
    pub fn spawn(
        root: &str,
        profile: RobotProfile,
        peers: Option<Arc<Peers>>,
    ) -> anyhow::Result<Listener> {
        let book = Arc::new(ContractBook::default());
        let posted = book.clone();
        // (policy id, digest) pairs already judged: each verdict is logged once.
        let mut judged: Vec<(u32, u64)> = Vec::new();
        let thread = crate::listener::spawn(
            crate::listener::Spec {
                thread: "contract-listener",
                node: "control-contract",
                what: "the policy contract listener",
                poll: LISTENER_POLL,
            },
            root,
            move |bus| Ok(bus.policy_contract()?.subscriber(16)?.trusting(peers)),
            move |sub| {
                while let Ok(Some(msg)) = sub.recv() {
                    if judged.contains(&(msg.policy_id, msg.digest)) {
                        continue;
                    }
                    let (verdict, line) = judge(&msg, &profile);
                    match verdict {
                        Verdict::Matches => tracing::info!("{line}"),
                        _ => tracing::error!("{line}"),
                    }
                    posted.post(msg.policy_id, verdict);
                    judged.retain(|(p, _)| *p != msg.policy_id);
                    judged.push((msg.policy_id, msg.digest));
                }
            },
        )?;
        Ok(Listener {
            book,
            _thread: thread,
        })
    }

    /// The verdicts the tick reads.
    pub fn book(&self) -> &ContractBook {
        &self.book
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn profile() -> RobotProfile {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../rt/robots/agile_pf_sim.toml");
        RobotProfile::load(&path).unwrap()
    }

    fn wire(c: &Contract) -> PolicyContract {
        let mut m = c.to_wire();
        m.policy_id = 0x1234;
        m.digest = c.digest();
        m
    }

    #[test]
    fn a_contract_from_the_bus_is_judged_against_the_profile_and_a_forged_one_is_refused() {
        let p = profile();
        let good = Contract::of_robot(&p, [0.0, 20.0]);
        let (v, line) = judge(&wire(&good), &p);
        assert_eq!(v, Verdict::Matches, "{line}");
        assert!(
            line.contains("0x00001234") && line.contains("agile_pf_sim"),
            "{line}"
        );
        // Values changed after the digest was taken: corrupt.
        let mut forged = wire(&good);
        forged.kp[0] = 90.0;
        let (v, line) = judge(&forged, &p);
        assert_eq!(v, Verdict::Refused);
        assert!(line.contains("corrupt"), "{line}");
        // Another gain, consistently digested: refused, naming the key and both values.
        let mut other = good.clone();
        other.kp = Some([42.0; 6]);
        let (v, line) = judge(&wire(&other), &p);
        assert_eq!(v, Verdict::Refused);
        assert!(
            line.contains("kp: policy [42") && line.contains("robot [30"),
            "{line}"
        );
        // Allowed on purpose: followed, and the log says so.
        other.allowed.push(robots::AllowedDifference {
            key: "kp".into(),
            reason: "x".into(),
        });
        let (v, line) = judge(&wire(&other), &p);
        assert_eq!(v, Verdict::Matches, "{line}");
        assert!(line.contains("differs on purpose: kp"), "{line}");
    }

    #[test]
    fn the_book_keeps_a_verdict_per_policy_and_the_newest_wins() {
        let b = ContractBook::default();
        assert_eq!(b.verdict(7), Verdict::Unknown);
        b.post(7, Verdict::Matches);
        b.post(9, Verdict::Refused);
        assert_eq!(b.verdict(7), Verdict::Matches);
        assert_eq!(b.verdict(9), Verdict::Refused);
        b.post(7, Verdict::Refused);
        assert_eq!(b.verdict(7), Verdict::Refused);
        assert_eq!(b.verdict(0), Verdict::Unknown, "0 is no policy");
        // More policies than slots: the oldest give way, the newest are all there.
        for id in 100..100 + BOOK_SLOTS as u32 {
            b.post(id, Verdict::Matches);
        }
        for id in 100..100 + BOOK_SLOTS as u32 {
            assert_eq!(b.verdict(id), Verdict::Matches, "{id}");
        }
    }
}
