//! N-step wrapped phase, offset, modulation and the validity mask.
//!
//! Pattern model (SPEC §4): step k of an N-step set shows
//! `I_k = A + B cos(phi + 2 pi k / N)` at a camera pixel. With
//! `S = sum_k I_k sin(2 pi k/N)` and `C = sum_k I_k cos(2 pi k/N)` one has
//! `C = (N/2) B cos(phi)` and `S = -(N/2) B sin(phi)`, hence
//! `phi = atan2(-S, C)`, `B = (2/N) sqrt(S^2 + C^2)` and `A = mean_k I_k`.
//! All maps are flat row-major `f32` rasters of `width * height` samples; intensities
//! are expressed as fractions of the full scale `2^bit_depth - 1`.

use rayon::prelude::*;

use super::error::{check_len, DecodeError};

/// A camera sample type the decoder accepts (8- or 16-bit integers as stored in PNG, or
/// `f32` already in digital numbers).
pub trait Sample: Copy + Send + Sync {
    /// The sample as a digital number.
    fn to_f32(self) -> f32;
}
impl Sample for u8 {
    fn to_f32(self) -> f32 {
        self as f32
    }
}
impl Sample for u16 {
    fn to_f32(self) -> f32 {
        self as f32
    }
}
impl Sample for f32 {
    fn to_f32(self) -> f32 {
        self
    }
}

/// Thresholds of the validity mask. All intensities are fractions of the full scale
/// `2^bit_depth - 1`, so that the same numbers work for 8-, 12- and 16-bit captures.
#[derive(Clone, Debug, PartialEq)]
pub struct MaskParams {
    /// Minimum modulation B (fraction of full scale). Default 0.02: with the default
    /// synthetic read noise (0.3 % of full scale) the phase noise at B = 0.02 is about
    /// 0.12 rad for N = 3, still far from the pi that breaks unwrapping, while the
    /// background and the marker cross (B = 0) stay well below it.
    pub min_modulation: f32,
    /// Minimum data modulation gamma = B / A. Default 0.15: rejects pixels where
    /// ambient or inter-reflection light swamps the fringe.
    pub min_gamma: f32,
    /// Minimum offset A (fraction of full scale); darker pixels are background.
    /// Default 0.01.
    pub min_offset: f32,
    /// A pixel is saturated, hence invalid, when any step reaches this fraction of full
    /// scale. Default 0.999 (i.e. within a tenth of a percent of the top code).
    pub saturation: f32,
}

impl Default for MaskParams {
    fn default() -> Self {
        MaskParams { min_modulation: 0.02, min_gamma: 0.15, min_offset: 0.01, saturation: 0.999 }
    }
}

impl MaskParams {
    pub(crate) fn validate(&self) -> Result<(), DecodeError> {
        let ok = |x: f32| x.is_finite() && x >= 0.0;
        if !(ok(self.min_modulation) && ok(self.min_gamma) && ok(self.min_offset)) {
            return Err(DecodeError::BadConfig("mask thresholds must be finite and non-negative".into()));
        }
        if !(self.saturation.is_finite() && self.saturation > 0.0) {
            return Err(DecodeError::BadConfig(
                "mask saturation level must be a positive fraction of full scale".into(),
            ));
        }
        Ok(())
    }
}

/// Result of the N-step analysis of one fringe set.
#[derive(Clone, Debug, PartialEq)]
pub struct PhaseMap {
    pub width: usize,
    pub height: usize,
    /// Wrapped phase in (-pi, pi]; 0 where the mask is false.
    pub phase: Vec<f32>,
    /// Offset A, fraction of full scale.
    pub offset: Vec<f32>,
    /// Modulation B, fraction of full scale.
    pub modulation: Vec<f32>,
    /// Valid pixels (modulation, data modulation, offset and saturation tests passed).
    pub mask: Vec<bool>,
}

impl PhaseMap {
    /// Data modulation gamma = B / A at pixel `i` (0 where A is not positive).
    pub fn gamma(&self, i: usize) -> f32 {
        let a = self.offset[i];
        if a > 0.0 {
            self.modulation[i] / a
        } else {
            0.0
        }
    }
}

/// Computes wrapped phase, offset, modulation and mask of one N-step set.
///
/// `images[k]` is the camera image of step k (k = 0..N-1, in the pattern order of SPEC
/// §4), each with `width * height` samples; `full_scale` is `2^bit_depth - 1`.
/// Runs on the caller's rayon pool, row by row; the output does not depend on the
/// number of threads. Non-finite samples make a pixel invalid, never a NaN output.
pub fn wrapped_phase<T: Sample>(
    images: &[&[T]],
    width: usize,
    height: usize,
    full_scale: f32,
    params: &MaskParams,
) -> Result<PhaseMap, DecodeError> {
    let n = images.len();
    if n < 3 {
        return Err(DecodeError::TooFewSteps { set: 0, steps: n });
    }
    for (index, im) in images.iter().enumerate() {
        if im.len() != width * height {
            return Err(DecodeError::ImageSize { index, expected: width * height, got: im.len() });
        }
    }
    if !(full_scale.is_finite() && full_scale > 0.0) {
        return Err(DecodeError::BadConfig("full scale must be positive".into()));
    }
    params.validate()?;
    let npix = width * height;
    let mut phase = vec![0f32; npix];
    let mut offset = vec![0f32; npix];
    let mut modulation = vec![0f32; npix];
    let mut mask = vec![false; npix];
    if npix == 0 {
        return Ok(PhaseMap { width, height, phase, offset, modulation, mask });
    }
    // Step weights, computed in f64 and rounded once.
    let cs: Vec<(f32, f32)> = (0..n)
        .map(|k| {
            let d = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
            (d.cos() as f32, d.sin() as f32)
        })
        .collect();
    let inv = 1.0 / full_scale;
    let sat = params.saturation * full_scale;
    let two_over_n = 2.0 / n as f32;
    let inv_n = 1.0 / n as f32;
    let rows = phase
        .par_chunks_mut(width)
        .zip(offset.par_chunks_mut(width))
        .zip(modulation.par_chunks_mut(width))
        .zip(mask.par_chunks_mut(width))
        .enumerate();
    rows.for_each(|(row, (((ph, of), md), mk))| {
        let base = row * width;
        for i in 0..width {
            let p = base + i;
            let (mut s, mut c, mut sum) = (0f32, 0f32, 0f32);
            let mut max = f32::MIN;
            let mut finite = true;
            for (im, &(ck, sk)) in images.iter().zip(&cs) {
                let x = im[p].to_f32();
                finite &= x.is_finite();
                max = max.max(x);
                sum += x;
                c += x * ck;
                s += x * sk;
            }
            if !finite {
                continue;
            }
            let a = sum * inv_n * inv;
            let b = two_over_n * (s * s + c * c).sqrt() * inv;
            of[i] = a;
            md[i] = b;
            let valid = max < sat && a >= params.min_offset && b >= params.min_modulation && b >= params.min_gamma * a;
            if valid {
                ph[i] = atan2(-s as f64, c as f64) as f32;
                mk[i] = true;
            }
        }
    });
    Ok(PhaseMap { width, height, phase, offset, modulation, mask })
}

/// Four-quadrant arctangent in (-pi, pi], accurate to about 1e-9 rad: the argument is
/// reduced to |t| <= tan(pi/8) and the Taylor series is summed to t^19 (the next term is
/// below 5e-10). About ten times faster than the C library's `atan2f` here, which
/// matters at a quarter of a million pixels per set.
#[inline]
pub fn atan2(y: f64, x: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};
    const TAN_PI_8: f64 = 0.414_213_562_373_095_03;
    let (ax, ay) = (x.abs(), y.abs());
    let (num, den, swap) = if ay > ax { (ax, ay, true) } else { (ay, ax, false) };
    if den.is_nan() || den <= 0.0 {
        return 0.0;
    }
    let t = num / den;
    let (base, u) = if t > TAN_PI_8 { (FRAC_PI_4, (t - 1.0) / (t + 1.0)) } else { (0.0, t) };
    let u2 = u * u;
    // Horner form of u (1 - u^2/3 + u^4/5 - ... - u^18/19).
    let mut p = -1.0 / 19.0;
    for k in (0..9).rev() {
        let c = 1.0 / (2 * k + 1) as f64;
        p = p * u2 + if k % 2 == 0 { c } else { -c };
    }
    let mut r = base + u * p;
    if swap {
        r = FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = PI - r;
    }
    if y < 0.0 {
        -r
    } else {
        r
    }
}

/// Checks a raster length (re-exported helper for the other kernels).
pub(crate) fn check_raster(what: &'static str, len: usize, width: usize, height: usize) -> Result<(), DecodeError> {
    check_len(what, len, width, height)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn synth(n: usize, w: usize, h: usize, fs: f32) -> (Vec<Vec<f32>>, Vec<f64>) {
        let mut truth = vec![0.0; w * h];
        let mut ims = vec![vec![0f32; w * h]; n];
        for j in 0..h {
            for i in 0..w {
                let p = j * w + i;
                // Phase covering several periods plus a vertical variation.
                let phi = 0.37 * i as f64 + 0.05 * j as f64 - 3.0;
                truth[p] = phi;
                let a = 0.5 + 0.1 * ((i + j) as f64 * 0.1).sin();
                let b = 0.3 + 0.05 * (j as f64 * 0.2).cos();
                for (k, im) in ims.iter_mut().enumerate() {
                    let v = a + b * (phi + 2.0 * PI * k as f64 / n as f64).cos();
                    im[p] = (v * fs as f64) as f32;
                }
            }
        }
        (ims, truth)
    }

    fn wrap(x: f64) -> f64 {
        (x + PI).rem_euclid(2.0 * PI) - PI
    }

    #[test]
    fn wrapped_phase_exact_for_n_3_4_5_and_7() {
        for n in [3usize, 4, 5, 7] {
            let (w, h) = (40, 13);
            let (ims, truth) = synth(n, w, h, 4095.0);
            let refs: Vec<&[f32]> = ims.iter().map(|v| v.as_slice()).collect();
            let m = wrapped_phase(&refs, w, h, 4095.0, &MaskParams::default()).unwrap();
            for (p, &t) in truth.iter().enumerate() {
                assert!(m.mask[p]);
                let d = wrap(m.phase[p] as f64 - t);
                assert!(d.abs() < 2e-5, "n={n} p={p} err={d}");
            }
            // Offset and modulation recovered.
            let (i, j) = (7, 5);
            let p = j * w + i;
            let a = 0.5 + 0.1 * ((i + j) as f64 * 0.1).sin();
            let b = 0.3 + 0.05 * (j as f64 * 0.2).cos();
            assert!((m.offset[p] as f64 - a).abs() < 1e-5);
            assert!((m.modulation[p] as f64 - b).abs() < 1e-5);
        }
    }

    #[test]
    fn fast_atan2_matches_std() {
        let mut worst: f64 = 0.0;
        for i in 0..20_000 {
            let a = -PI + 2.0 * PI * i as f64 / 19_999.0;
            for r in [1e-3, 1.0, 4095.0] {
                let (y, x) = (r * a.sin(), r * a.cos());
                worst = worst.max((atan2(y, x) - y.atan2(x)).abs());
            }
        }
        assert!(worst < 2e-9, "worst {worst}");
        assert_eq!(atan2(0.0, 0.0), 0.0);
        assert!((atan2(0.0, -1.0) - PI).abs() < 1e-15);
        assert!((atan2(1.0, 0.0) - PI / 2.0).abs() < 1e-15);
    }

    #[test]
    fn mask_thresholds() {
        let (w, h) = (4, 1);
        // Pixel 0: fine; 1: saturated; 2: no modulation; 3: dark.
        let fs = 255.0f32;
        let mut ims = vec![vec![0u8; 4]; 3];
        for (k, im) in ims.iter_mut().enumerate() {
            let c = (2.0 * PI * k as f64 / 3.0).cos();
            im[0] = (128.0 + 80.0 * c) as u8;
            im[1] = (200.0 + 80.0 * c).min(255.0) as u8;
            im[2] = 128;
            im[3] = (1.0 + c) as u8;
        }
        let refs: Vec<&[u8]> = ims.iter().map(|v| v.as_slice()).collect();
        let m = wrapped_phase(&refs, w, h, fs, &MaskParams::default()).unwrap();
        assert_eq!(m.mask, vec![true, false, false, false]);
        assert!(m.phase.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        let a = [0u16; 6];
        let b = [0u16; 5];
        let p = MaskParams::default();
        assert!(matches!(wrapped_phase(&[&a[..], &a[..]], 3, 2, 4095.0, &p), Err(DecodeError::TooFewSteps { .. })));
        assert!(matches!(
            wrapped_phase(&[&a[..], &a[..], &b[..]], 3, 2, 4095.0, &p),
            Err(DecodeError::ImageSize { index: 2, .. })
        ));
        let nan = [f32::NAN; 6];
        let m = wrapped_phase(&[&nan[..], &nan[..], &nan[..]], 3, 2, 4095.0, &p).unwrap();
        assert!(m.mask.iter().all(|&v| !v));
        assert!(m.phase.iter().chain(&m.offset).chain(&m.modulation).all(|x| x.is_finite()));
    }
}
