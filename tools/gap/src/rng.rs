//! A small deterministic random generator for the self-check: `rand_xoshiro`'s xoshiro256**
//! seeded through SplitMix64 (`SeedableRng::seed_from_u64`), so the same seed gives the same
//! cases on every machine and every version. The draws below are written out rather than taken
//! from `rand`'s distributions (`random_range`, `rand_distr::StandardNormal`): those would
//! change the cases, and so the self-check's scores, that a seed has always given.

use rand::{Rng as _, RngExt as _, SeedableRng as _};
use rand_xoshiro::Xoshiro256StarStar;

/// xoshiro256** generator.
#[derive(Debug, Clone)]
pub struct Rng(Xoshiro256StarStar);

impl Rng {
    /// Seed from one number.
    pub fn new(seed: u64) -> Self {
        Rng(Xoshiro256StarStar::seed_from_u64(seed))
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in [0, 1): the top 53 bits of one draw.
    pub fn unit(&mut self) -> f64 {
        self.0.random::<f64>()
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform integer in [0, n).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.unit() * n as f64) as usize).min(n.saturating_sub(1))
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.unit().max(1e-300);
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_and_roughly_uniform_and_normal() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        assert_eq!(a.next_u64(), b.next_u64());
        let n = 20_000;
        let mean = (0..n).map(|_| a.unit()).sum::<f64>() / n as f64;
        assert!((mean - 0.5).abs() < 0.01, "{mean}");
        let xs: Vec<f64> = (0..n).map(|_| a.normal()).collect();
        let m = xs.iter().sum::<f64>() / n as f64;
        let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n as f64;
        assert!(m.abs() < 0.03 && (v - 1.0).abs() < 0.05, "{m} {v}");
        assert!((0..100).all(|_| a.below(3) < 3));
    }

    /// The stream is the one the hand-written generator this replaced gave (xoshiro256**
    /// seeded by SplitMix64, unit = top 53 bits / 2^53), so a seed's self-check cases are
    /// unchanged.
    #[test]
    fn the_stream_is_the_one_seeds_always_gave() {
        struct Reference([u64; 4]);
        impl Reference {
            fn new(seed: u64) -> Self {
                let mut z = seed;
                let mut next = || {
                    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
                    let mut x = z;
                    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                    x ^ (x >> 31)
                };
                Reference([next(), next(), next(), next()])
            }
            fn next_u64(&mut self) -> u64 {
                let s = &mut self.0;
                let r = s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
                let t = s[1] << 17;
                s[2] ^= s[0];
                s[3] ^= s[1];
                s[1] ^= s[2];
                s[0] ^= s[3];
                s[2] ^= t;
                s[3] = s[3].rotate_left(45);
                r
            }
        }
        for seed in [0, 1, 7, 1_000_003, u64::MAX] {
            let (mut got, mut want) = (Rng::new(seed), Reference::new(seed));
            for _ in 0..1000 {
                assert_eq!(got.next_u64(), want.next_u64());
                let bits = want.next_u64();
                assert_eq!(got.unit(), (bits >> 11) as f64 / (1u64 << 53) as f64);
            }
        }
    }
}
