//! Deterministic, vectorisable kernels for the network's hot loops.
//!
//! `tanh` from libm costs ~16 ns here and blocks vectorisation; these are
//! plain arithmetic (exp by range reduction and a degree-13 Taylor
//! polynomial in Estrin's form), within 1e-15 of libm's, and give the same
//! bits on every machine: only IEEE basic operations and fused multiply-adds
//! (`mul_add`, correctly rounded by definition: one instruction on CPUs that
//! have it, libm's exact `fma` on those that do not), and no library call
//! whose code path depends on the CPU.

/// 4-accumulator dot product: independent partial sums let the CPU overlap
/// the additions (a single running sum is latency-bound). Fixed order, so
/// deterministic.
#[inline]
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f64; 4];
    let chunks = n / 4;
    for c in 0..chunks {
        let (x, y) = (&a[4 * c..4 * c + 4], &b[4 * c..4 * c + 4]);
        for k in 0..4 {
            acc[k] = x[k].mul_add(y[k], acc[k]);
        }
    }
    let mut tail = 0.0;
    for k in 4 * chunks..n {
        tail = a[k].mul_add(b[k], tail);
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// e^y, with y clamped to [-700, 700] (the softmax and tanh never need more;
/// e^-700 ~ 1e-304 stands in for anything smaller). Our own rather than
/// libm's so that no CPU-specific library path can change a bit.
#[inline]
pub fn exp(y: f64) -> f64 {
    let y = y.clamp(-700.0, 700.0);
    // ln 2 split into a head with trailing zero bits and a tail (fdlibm).
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
    const INV_LN2: f64 = std::f64::consts::LOG2_E;
    // Round-to-nearest through the 1.5 * 2^52 trick: plain adds and integer
    // bit operations, which vectorise (a float-to-int cast does not, on SSE2).
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    let t = y.mul_add(INV_LN2, MAGIC);
    let kf = t - MAGIC;
    let k = t.to_bits().wrapping_sub(MAGIC.to_bits());
    let r = kf.mul_add(-LN2_LO, kf.mul_add(-LN2_HI, y)); // |r| <= ln2/2
    // Taylor series to r^13/13!: truncation < 2e-16 relative on |r| <= 0.347.
    // Estrin's scheme: pairs of terms combined by r^2, r^4, r^8, a tree a few
    // operations deep instead of Horner's chain of thirteen (the kernel was
    // bound by that chain's latency). The leading 1 + r is added last, to
    // the small rest, so that the big terms are rounded once.
    let r2 = r * r;
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let c23 = r.mul_add(1.0 / 6.0, 0.5);
    let c45 = r.mul_add(1.0 / 120.0, 1.0 / 24.0);
    let c67 = r.mul_add(1.0 / 5_040.0, 1.0 / 720.0);
    let c89 = r.mul_add(1.0 / 362_880.0, 1.0 / 40_320.0);
    let c1011 = r.mul_add(1.0 / 39_916_800.0, 1.0 / 3_628_800.0);
    let c1213 = r.mul_add(1.0 / 6_227_020_800.0, 1.0 / 479_001_600.0);
    let near = r4.mul_add(r2.mul_add(c67, c45), r2 * c23);
    let far = r8 * r4.mul_add(c1213, r2.mul_add(c1011, c89));
    let p = 1.0 + (r + (near + far));
    p * f64::from_bits(k.wrapping_add(1023) << 52)
}

/// tanh(v) = sign(v) (1 - 2 / (e^{2|v|} + 1)); |v| >= 20 gives +-1 exactly
/// as in f64 arithmetic tanh rounds to +-1 there.
#[inline]
pub fn tanh(v: f64) -> f64 {
    // Not `min`, which would turn a NaN into 20: the comparison lets a NaN
    // through the arithmetic, so no branch is needed (a branch here became
    // a masked store, slow on some CPUs).
    let a = v.abs();
    let a = if a > 20.0 { 20.0 } else { a };
    let t = 1.0 - 2.0 / (exp(2.0 * a) + 1.0);
    t.copysign(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tanh_matches_libm() {
        let mut worst: f64 = 0.0;
        for i in -400_000..=400_000 {
            let v = i as f64 / 10_000.0;
            worst = worst.max((tanh(v) - v.tanh()).abs());
        }
        assert!(worst < 1e-15, "max abs error {worst:e}");
        assert_eq!(tanh(1e300), 1.0);
        assert_eq!(tanh(-1e300), -1.0);
        assert_eq!(tanh(0.0), 0.0);
        assert!(tanh(f64::NAN).is_nan());
    }

    #[test]
    fn exp_matches_libm() {
        for i in -70_000..=70_000 {
            let y = i as f64 / 100.0;
            let rel = (exp(y) - y.exp()).abs() / y.exp();
            assert!(rel < 4e-16, "exp({y}): relative error {rel:e}");
        }
    }

    #[test]
    fn dot_matches_naive() {
        let a: Vec<f64> = (0..23).map(|i| (i as f64).sin()).collect();
        let b: Vec<f64> = (0..23).map(|i| (i as f64).cos()).collect();
        let naive: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
        assert!((dot(&a, &b) - naive).abs() < 1e-13);
    }
}
