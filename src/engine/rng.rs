//! The engine's random generator: xoshiro256++ seeded through SplitMix64.
//!
//! Written here rather than taken from a crate so that its state is four plain
//! `u64`s (a checkpoint stores them verbatim) and so that no dependency upgrade
//! can ever change a result: same seed, same bits, forever.

use serde::{Deserialize, Serialize};

/// xoshiro256++ (Blackman & Vigna), 256 bits of state.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rng {
    s: [u64; 4],
}

fn splitmix64(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    /// A generator for `seed`; distinct `stream`s give independent sequences
    /// for the same seed (training and evaluation never share draws).
    pub fn new(seed: u64, stream: u64) -> Self {
        let mut x = seed ^ stream.wrapping_mul(0xD134_2543_DE82_EF95);
        let s = [splitmix64(&mut x), splitmix64(&mut x), splitmix64(&mut x), splitmix64(&mut x)];
        Rng { s }
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1) with 53 random bits.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    #[inline]
    pub fn uniform_in(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform integer in [0, n) without modulo bias (Lemire's method).
    #[inline]
    pub fn below(&mut self, n: u32) -> u32 {
        debug_assert!(n > 0);
        let n = u64::from(n);
        loop {
            let x = self.next_u64() >> 32;
            let product = x * n;
            let low = product & 0xFFFF_FFFF;
            if low >= (1u64 << 32) % n {
                return (product >> 32) as u32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The published xoshiro256++ test vector: state (1, 2, 3, 4).
    #[test]
    fn xoshiro256plusplus_matches_the_reference_outputs() {
        let mut rng = Rng { s: [1, 2, 3, 4] };
        let got: Vec<u64> = (0..10).map(|_| rng.next_u64()).collect();
        let want = [
            41_943_041,
            58_720_359,
            3_588_806_011_781_223,
            3_591_011_842_654_386,
            9_228_616_714_210_784_205,
            9_973_669_472_204_895_162,
            14_011_001_112_246_962_877,
            12_406_186_145_184_390_807,
            15_849_039_046_786_891_736,
            10_450_023_813_501_588_000,
        ];
        assert_eq!(got, want);
    }

    /// Seeding (SplitMix64 over seed and stream) and `uniform`, pinned to
    /// values computed by an independent Python transcription of the
    /// reference C: a change here changes every result sweep has stored.
    #[test]
    fn seeding_and_uniform_are_pinned() {
        let mut rng = Rng::new(42, 7);
        let got: Vec<u64> = (0..4).map(|_| rng.next_u64()).collect();
        assert_eq!(
            got,
            [
                7_024_748_085_346_472_085,
                4_950_122_265_533_570_263,
                11_211_323_173_667_512_938,
                5_488_812_289_596_774_806
            ]
        );
        let mut rng = Rng::new(42, 7);
        assert_eq!(rng.uniform(), f64::from_bits(0x3FD8_5F3A_CA8D_EBA4));
        assert_eq!(rng.uniform(), f64::from_bits(0x3FD1_2C97_7E4F_F856));
    }

    #[test]
    fn below_stays_in_range_and_covers_it() {
        let mut rng = Rng::new(7, 0);
        let mut seen = [0u32; 9];
        for _ in 0..9000 {
            let k = rng.below(9) as usize;
            seen[k] += 1;
        }
        assert!(seen.iter().all(|&c| c > 800 && c < 1200), "{seen:?}");
    }

    #[test]
    fn streams_differ_and_seeds_repeat() {
        let a: Vec<u64> = (0..4).map(|_| Rng::new(1, 0).next_u64()).collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        assert_ne!(Rng::new(1, 0).next_u64(), Rng::new(1, 1).next_u64());
        let u = Rng::new(3, 0).uniform();
        assert!((0.0..1.0).contains(&u));
    }
}
