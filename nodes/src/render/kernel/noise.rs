//! Counter-based random numbers: the noise of a pixel is a pure function of
//! (seed, image key, pixel index), so images do not depend on the thread count.

/// SplitMix64's finaliser: a bijective 64-bit mixing function.
#[inline]
pub(crate) fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

// Coefficients of P. J. Acklam's approximation (see `inv_norm_cdf`).
const A: [f64; 6] = [
    -3.969_683_028_665_376e1,
    2.209_460_984_245_205e2,
    -2.759_285_104_469_687e2,
    1.383_577_518_672_69e2,
    -3.066_479_806_614_716e1,
    2.506_628_277_459_239,
];
const B: [f64; 5] = [
    -5.447_609_879_822_406e1,
    1.615_858_368_580_409e2,
    -1.556_989_798_598_866e2,
    6.680_131_188_771_972e1,
    -1.328_068_155_288_572e1,
];
const C: [f64; 6] = [
    -7.784_894_002_430_293e-3,
    -3.223_964_580_411_365e-1,
    -2.400_758_277_161_838,
    -2.549_671_010_360_32,
    4.374_664_141_464_968,
    2.938_163_982_698_783,
];
const D: [f64; 4] = [7.784_695_709_041_462e-3, 3.224_671_290_700_398e-1, 2.445_134_137_142_996, 3.754_408_661_907_416];
const LOW: f64 = 0.02425;

/// Tail branch of [`inv_norm_cdf`], of q = sqrt(-2 ln p) (p the smaller tail mass).
#[inline]
fn tail(q: f64) -> f64 {
    (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
        / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
}

/// Central branch of [`inv_norm_cdf`] (p in [LOW, 1 - LOW]).
#[inline]
fn central(p: f64) -> f64 {
    let q = p - 0.5;
    let r = q * q;
    (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
        / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
}

/// Inverse of the standard normal CDF by P. J. Acklam's rational approximation
/// (absolute error below 1.3e-5 over the whole range, checked against scipy; ample
/// for sensor noise); no logarithm in the central 95 % of the range,
/// which makes it several times cheaper than Box–Muller.
#[inline]
pub(crate) fn inv_norm_cdf(p: f64) -> f64 {
    if p < LOW {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - LOW {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        central(p)
    }
}

/// One standard normal deviate for counter `i` under `key`, from the upper 32 bits of
/// one hash (quantiles at (k + 1/2) / 2^32: tails reach 6.2 sigma).
/// The definition the renderer's batched [`gauss_into`] is tested against.
#[cfg(test)]
#[inline]
pub(crate) fn gauss(key: u64, i: u64) -> f64 {
    inv_norm_cdf(uniform(key, i))
}

/// The quantile `gauss` takes for counter `i`.
#[inline]
fn uniform(key: u64, i: u64) -> f64 {
    let h = mix(key ^ mix(i));
    ((h >> 32) as f64 + 0.5) / 4_294_967_296.0
}

/// `out[k] = gauss(key, i0 + k)`, bit for bit, for a batch: the central branch is
/// evaluated for the whole batch without branches (a loop the compiler vectorises;
/// IEEE arithmetic is the same per lane), then the few tail values (4.85 %) are
/// replaced by the tail branch. Breaks the per-pixel latency chain of the rational
/// function.
pub(crate) fn gauss_into(key: u64, i0: u64, out: &mut [f64]) {
    const N: usize = 64;
    let mut p = [0.0f64; N];
    for (c, oc) in out.chunks_mut(N).enumerate() {
        let base = i0.wrapping_add((c * N) as u64);
        let p = &mut p[..oc.len()];
        for (k, pk) in p.iter_mut().enumerate() {
            *pk = uniform(key, base.wrapping_add(k as u64));
        }
        for (o, &pk) in oc.iter_mut().zip(p.iter()) {
            *o = central(pk);
        }
        for (o, &pk) in oc.iter_mut().zip(p.iter()) {
            if !(LOW..=1.0 - LOW).contains(&pk) {
                *o = inv_norm_cdf(pk);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_moments_and_tails() {
        let n = 400_000u64;
        let (mut s1, mut s2, mut s4, mut out2, mut lag) = (0.0, 0.0, 0.0, 0u64, 0.0);
        let mut prev = 0.0;
        for i in 0..n {
            let a = gauss(42, i);
            s1 += a;
            s2 += a * a;
            s4 += a.powi(4);
            out2 += (a.abs() > 2.0) as u64;
            lag += a * prev;
            prev = a;
        }
        let nf = n as f64;
        // Standard error of the mean is 1/sqrt(n) = 0.0016; allow about 5 of them.
        assert!((s1 / nf).abs() < 0.008);
        assert!((s2 / nf - 1.0).abs() < 0.015);
        // Kurtosis 3 (a uniform sum would not give it), P(|x| > 2) = 0.0455.
        assert!((s4 / nf - 3.0).abs() < 0.08);
        assert!((out2 as f64 / nf - 0.0455).abs() < 0.002);
        // Neighbouring pixels uncorrelated.
        assert!((lag / nf).abs() < 0.008);
    }

    #[test]
    fn batched_gauss_is_bit_identical_to_gauss() {
        let mut out = vec![0.0; 1000];
        for (key, i0) in [(0u64, 0u64), (42, 7), (u64::MAX, 123_456_789)] {
            for len in [0usize, 1, 63, 64, 1000] {
                gauss_into(key, i0, &mut out[..len]);
                for (k, &g) in out[..len].iter().enumerate() {
                    assert_eq!(g.to_bits(), gauss(key, i0 + k as u64).to_bits(), "key {key} i {}", i0 + k as u64);
                }
            }
        }
    }

    #[test]
    fn inverse_cdf_is_odd_and_matches_known_quantiles() {
        for &(p, x) in
            &[(0.5, 0.0), (0.975, 1.959_963_984_540_054), (0.841_344_746_068_543, 1.0), (0.001, -3.090_232_306_167_813)]
        {
            assert!((inv_norm_cdf(p) - x).abs() < 2e-5, "{p}");
            assert!((inv_norm_cdf(1.0 - p) + x).abs() < 2e-5, "{p}");
        }
    }
}
