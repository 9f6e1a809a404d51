//! Fault injection on the simulated device links: byte corruption and frame drops, added
//! latency, IMU dropout, a motor that stops answering. All per run, from the `[faults]` table
//! or the command line; deterministic for a given seed.

use rand::{Rng as _, RngExt as _, SeedableRng as _};
use serde::Deserialize;

/// Faults on one device → host link. Applied to every frame the simulated device sends.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkFaults {
    /// Probability that a byte has one random bit flipped, per byte sent.
    #[serde(default)]
    pub corrupt_rate: f64,
    /// Probability that a whole frame is never sent, per frame.
    #[serde(default)]
    pub drop_rate: f64,
    /// Added delay before a frame reaches the wire, ms.
    #[serde(default)]
    pub latency_ms: f64,
}

impl LinkFaults {
    fn validate(&self) -> Result<(), (&'static str, &'static str)> {
        for (key, v) in [
            ("corrupt_rate", self.corrupt_rate),
            ("drop_rate", self.drop_rate),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err((key, "must be a probability in [0, 1]"));
            }
        }
        if !(self.latency_ms.is_finite() && (0.0..=1000.0).contains(&self.latency_ms)) {
            return Err(("latency_ms", "must be in [0, 1000]"));
        }
        Ok(())
    }

    /// Whether any fault is switched on.
    pub fn any(&self) -> bool {
        self.corrupt_rate > 0.0 || self.drop_rate > 0.0 || self.latency_ms > 0.0
    }
}

/// The IMU stops sending from `from_s` until `until_s` (forever without it).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dropout {
    /// Start, s of simulated time.
    pub from_s: f64,
    /// End, s; absent: never resumes.
    #[serde(default)]
    pub until_s: Option<f64>,
}

impl Dropout {
    /// Whether the IMU is silent at `t_s`.
    pub fn active(&self, t_s: f64) -> bool {
        t_s >= self.from_s && self.until_s.is_none_or(|u| t_s < u)
    }
}

/// From `from_s` on, motor `joint` no longer answers on CAN: its feedback record goes stale
/// (the ANSWERED flag clear, the last values repeated) and it never hears a new command, so it
/// keeps executing the last one it received.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeadMotor {
    /// Joint index, 0..6 in the project's joint order.
    pub joint: usize,
    /// Start, s of simulated time.
    pub from_s: f64,
}

/// The `[faults]` table.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultParams {
    /// IMU → host.
    #[serde(default)]
    pub imu_link: LinkFaults,
    /// Lower board → host.
    #[serde(default)]
    pub board_link: LinkFaults,
    /// IMU silence.
    #[serde(default)]
    pub imu_dropout: Option<Dropout>,
    /// A motor that stops answering.
    #[serde(default)]
    pub dead_motor: Option<DeadMotor>,
    /// The lower board's USB link unplugged from `from_s` until `until_s`: its pty closes
    /// (the host's reads and writes fail), the `board` symlink goes, and on the replug a new
    /// pty appears under the same symlink. The board itself runs on (its command timeout
    /// damps the motors).
    #[serde(default)]
    pub board_unplug: Option<Dropout>,
    /// The joystick's USB receiver unplugged from `from_s` until `until_s`, like the board.
    #[serde(default)]
    pub joystick_unplug: Option<Dropout>,
    /// Seed of the fault generator.
    #[serde(default)]
    pub seed: u64,
}

impl FaultParams {
    /// Checks every value; `Err((key, why))` with the key relative to `[faults]`.
    pub fn validate(&self) -> Result<(), (String, &'static str)> {
        self.imu_link
            .validate()
            .map_err(|(k, w)| (format!("imu_link.{k}"), w))?;
        self.board_link
            .validate()
            .map_err(|(k, w)| (format!("board_link.{k}"), w))?;
        if let Some(d) = self.imu_dropout {
            if !(d.from_s.is_finite() && d.from_s >= 0.0) {
                return Err(("imu_dropout.from_s".into(), "must be finite and >= 0"));
            }
            if d.until_s.is_some_and(|u| !(u.is_finite() && u > d.from_s)) {
                return Err(("imu_dropout.until_s".into(), "must be finite and > from_s"));
            }
        }
        for (name, d) in [
            ("board_unplug", self.board_unplug),
            ("joystick_unplug", self.joystick_unplug),
        ] {
            if let Some(d) = d {
                if !(d.from_s.is_finite() && d.from_s >= 0.0) {
                    return Err((format!("{name}.from_s"), "must be finite and >= 0"));
                }
                if d.until_s.is_some_and(|u| !(u.is_finite() && u > d.from_s)) {
                    return Err((format!("{name}.until_s"), "must be finite and > from_s"));
                }
            }
        }
        if let Some(m) = self.dead_motor {
            if m.joint >= 6 {
                return Err(("dead_motor.joint".into(), "must be a joint index 0..=5"));
            }
            if !(m.from_s.is_finite() && m.from_s >= 0.0) {
                return Err(("dead_motor.from_s".into(), "must be finite and >= 0"));
            }
        }
        Ok(())
    }
}

/// `rand_xoshiro`'s SplitMix64: small, fast, good enough for noise and fault dice; no
/// allocation. Seeded and drawn as the hand-written generator it replaced, so a seed gives the
/// same noise and fault schedule as before.
#[derive(Debug, Clone)]
pub struct Rng(rand_xoshiro::SplitMix64);

impl Rng {
    /// A generator from `seed`.
    pub fn new(seed: u64) -> Rng {
        Rng(rand_xoshiro::SplitMix64::seed_from_u64(
            seed ^ 0x9E37_79B9_7F4A_7C15,
        ))
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in `[0, 1)`: the top 53 bits of one draw.
    pub fn uniform(&mut self) -> f64 {
        self.0.random::<f64>()
    }

    /// Standard normal (Box–Muller; `rand_distr`'s ziggurat would change every seed's noise).
    pub fn gaussian(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// What a [`LinkInjector`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct InjectorStats {
    /// Frames offered.
    pub frames: u64,
    /// Frames dropped on purpose.
    pub dropped: u64,
    /// Frames with at least one corrupted byte.
    pub corrupted_frames: u64,
    /// Bytes corrupted.
    pub corrupted_bytes: u64,
}

/// Applies a link's corruption and drop faults to outgoing frames.
#[derive(Debug, Clone)]
pub struct LinkInjector {
    faults: LinkFaults,
    rng: Rng,
    stats: InjectorStats,
}

impl LinkInjector {
    /// An injector for `faults`, seeded.
    pub fn new(faults: LinkFaults, seed: u64) -> LinkInjector {
        LinkInjector {
            faults,
            rng: Rng::new(seed),
            stats: InjectorStats::default(),
        }
    }

    /// The faults.
    pub fn faults(&self) -> &LinkFaults {
        &self.faults
    }

    /// Counters.
    pub fn stats(&self) -> InjectorStats {
        self.stats
    }

    /// Decide the fate of `frame`, corrupting it in place; `false`: drop it.
    pub fn apply(&mut self, frame: &mut [u8]) -> bool {
        self.stats.frames += 1;
        if self.faults.drop_rate > 0.0 && self.rng.uniform() < self.faults.drop_rate {
            self.stats.dropped += 1;
            return false;
        }
        if self.faults.corrupt_rate > 0.0 {
            let mut hit = false;
            for b in frame.iter_mut() {
                if self.rng.uniform() < self.faults.corrupt_rate {
                    *b ^= 1 << (self.rng.next_u64() % 8);
                    self.stats.corrupted_bytes += 1;
                    hit = true;
                }
            }
            if hit {
                self.stats.corrupted_frames += 1;
            }
        }
        true
    }
}

/// Longest frame a [`DelayQueue`] holds (a lower-board frame is 156 bytes).
pub const MAX_DELAYED_FRAME: usize = 192;

#[derive(Debug, Clone, Copy)]
struct Slot {
    due_ns: u64,
    len: u8,
    bytes: [u8; MAX_DELAYED_FRAME],
}

/// Frames waiting out a link's added latency: a fixed ring, allocated once.
#[derive(Debug, Clone)]
pub struct DelayQueue {
    slots: Vec<Slot>,
    head: usize,
    len: usize,
    overflowed: u64,
}

impl DelayQueue {
    /// Room for `capacity` frames.
    pub fn new(capacity: usize) -> DelayQueue {
        DelayQueue {
            slots: vec![
                Slot {
                    due_ns: 0,
                    len: 0,
                    bytes: [0; MAX_DELAYED_FRAME],
                };
                capacity.max(1)
            ],
            head: 0,
            len: 0,
            overflowed: 0,
        }
    }

    /// Frames dropped because the queue was full or the frame too long.
    pub fn overflowed(&self) -> u64 {
        self.overflowed
    }

    /// Frames waiting.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing waits.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Hold `frame` until `due_ns`. Due times must not decrease (one latency per link).
    pub fn push(&mut self, due_ns: u64, frame: &[u8]) -> bool {
        if self.len == self.slots.len() || frame.len() > MAX_DELAYED_FRAME {
            self.overflowed += 1;
            return false;
        }
        let at = (self.head + self.len) % self.slots.len();
        let s = &mut self.slots[at];
        s.due_ns = due_ns;
        s.len = frame.len() as u8;
        s.bytes[..frame.len()].copy_from_slice(frame);
        self.len += 1;
        true
    }

    /// Hand every frame due by `now_ns` to `out`, oldest first.
    pub fn pop_due(&mut self, now_ns: u64, mut out: impl FnMut(&[u8])) {
        while self.len > 0 {
            let s = &self.slots[self.head];
            if s.due_ns > now_ns {
                break;
            }
            out(&s.bytes[..usize::from(s.len)]);
            self.head = (self.head + 1) % self.slots.len();
            self.len -= 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corruption_and_drops_happen_at_their_rates() {
        let mut inj = LinkInjector::new(
            LinkFaults {
                corrupt_rate: 0.01,
                drop_rate: 0.1,
                latency_ms: 0.0,
            },
            7,
        );
        let mut flipped = 0u64;
        for _ in 0..10_000 {
            let mut f = [0u8; 100];
            if inj.apply(&mut f) {
                flipped += f.iter().map(|b| u64::from(b.count_ones())).sum::<u64>();
            }
        }
        let s = inj.stats();
        assert!((900..1100).contains(&s.dropped), "{s:?}");
        // 9000 frames x 100 bytes x 1 %.
        assert!((8000..10000).contains(&s.corrupted_bytes), "{s:?}");
        assert_eq!(flipped, s.corrupted_bytes, "one bit per corrupted byte");
    }

    #[test]
    fn no_faults_leave_frames_alone() {
        let mut inj = LinkInjector::new(LinkFaults::default(), 1);
        let mut f = [0xA5u8; 64];
        for _ in 0..1000 {
            assert!(inj.apply(&mut f));
        }
        assert_eq!(f, [0xA5; 64]);
    }

    #[test]
    fn the_delay_queue_releases_in_order_when_due_and_counts_overflow() {
        let mut q = DelayQueue::new(3);
        assert!(q.push(10, &[1]));
        assert!(q.push(20, &[2, 2]));
        assert!(q.push(30, &[3]));
        assert!(!q.push(40, &[4]));
        assert_eq!(q.overflowed(), 1);
        let mut got = Vec::new();
        q.pop_due(20, |f| got.push(f.to_vec()));
        assert_eq!(got, vec![vec![1], vec![2, 2]]);
        assert!(q.push(40, &[4]));
        got.clear();
        q.pop_due(100, |f| got.push(f.to_vec()));
        assert_eq!(got, vec![vec![3], vec![4]]);
        assert!(q.is_empty());
    }

    #[test]
    fn a_dropout_covers_its_window() {
        let d = Dropout {
            from_s: 1.0,
            until_s: Some(2.0),
        };
        assert!(!d.active(0.99) && d.active(1.0) && d.active(1.99) && !d.active(2.0));
        let forever = Dropout {
            from_s: 1.0,
            until_s: None,
        };
        assert!(forever.active(1e9));
    }

    /// The stream is the hand-written SplitMix64's this replaced (state `seed ^ φ`, add φ,
    /// mix), so a seed's noise and fault schedule are unchanged.
    #[test]
    fn the_stream_is_the_one_seeds_always_gave() {
        for seed in [0, 3, 42, u64::MAX] {
            let (mut got, mut state) = (Rng::new(seed), seed ^ 0x9E37_79B9_7F4A_7C15);
            let mut want = || {
                state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
                let mut z = state;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                z ^ (z >> 31)
            };
            for _ in 0..1000 {
                assert_eq!(got.next_u64(), want());
                let bits = want();
                assert_eq!(
                    got.uniform(),
                    (bits >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
                );
            }
        }
    }

    #[test]
    fn gaussian_noise_has_unit_variance() {
        let mut r = Rng::new(3);
        let n = 20_000;
        let xs: Vec<f64> = (0..n).map(|_| r.gaussian()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
    }
}
