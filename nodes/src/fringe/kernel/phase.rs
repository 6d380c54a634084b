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
    /// Maximum data modulation gamma = B / A. A pattern `A + B cos(..)` never goes
    /// negative, so B <= A, and with ambient light B / A < 1: a pixel above 1 has not
    /// seen one surface point under one pattern model through its steps. In practice it
    /// is a pixel the head moved across between steps (face in some, background or
    /// another surface in others), and its phase is not a surface's. Default 1.1 (noise
    /// margin over 1); a capture through a projector whose response is not linearised
    /// can exceed 1 legitimately and needs a higher value. `f32::INFINITY` disables.
    pub max_gamma: f32,
    /// Largest relative difference `|A_s - A_c| / ((A_s + A_c) / 2)` between the offset
    /// of a set and that of the coarsest set, where several sets decode one pixel
    /// (temporal unwrapping). Every set shows the same offset A (SPEC §4, and a
    /// projector's defocus, which lowers B of the fine sets, leaves the mean alone), so
    /// a pixel whose offset changes between sets saw the scene change under it (motion
    /// across an edge), and its coarse and fine phases are of different points.
    /// Default 0.5, a change by a factor of 1.67, far below what a silhouette gives
    /// (face against background: a factor of 10 or more). At 0.3 it also takes good
    /// points where a moving jaw changes the shading (tests/graphs/track.toml, frame 0:
    /// 6 chin-edge points, none more than 0.32 mm off). Anything >= 2 disables.
    pub max_offset_change: f32,
    /// Minimum offset A (fraction of full scale); darker pixels are background.
    /// Default 0.01.
    pub min_offset: f32,
    /// A pixel is saturated, hence invalid, when any step reaches this fraction of full
    /// scale. Default 0.999 (i.e. within a tenth of a percent of the top code).
    pub saturation: f32,
}

impl Default for MaskParams {
    fn default() -> Self {
        MaskParams {
            min_modulation: 0.02,
            min_gamma: 0.15,
            max_gamma: 1.1,
            max_offset_change: 0.5,
            min_offset: 0.01,
            saturation: 0.999,
        }
    }
}

impl MaskParams {
    pub(crate) fn validate(&self) -> Result<(), DecodeError> {
        let ok = |x: f32| x.is_finite() && x >= 0.0;
        if !(ok(self.min_modulation) && ok(self.min_gamma) && ok(self.min_offset)) {
            return Err(DecodeError::BadConfig("mask thresholds must be finite and non-negative".into()));
        }
        if self.max_gamma.is_nan() || self.max_gamma <= self.min_gamma {
            return Err(DecodeError::BadConfig(format!(
                "max_gamma ({}) must be above min_gamma ({})",
                self.max_gamma, self.min_gamma
            )));
        }
        if self.max_offset_change.is_nan() || self.max_offset_change < 0.0 {
            return Err(DecodeError::BadConfig("max_offset_change must be non-negative".into()));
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
    Ok(PhaseKernel::new(n, full_scale, params).map(images, width, height))
}

/// The per-pixel arithmetic of [`wrapped_phase`] for one set, on any run of pixels:
/// step weights and thresholds prepared once, then [`span`](Self::span) per row (or
/// per block of rows, as the fused temporal decoder calls it). Pixels are processed in
/// chunks of [`CHUNK`]: the steps are accumulated image by image into small arrays and
/// the phase, offset, modulation and mask of the chunk are then computed without
/// branches, so that both loops vectorise (AVX-512 or AVX2 when the CPU has it, chosen
/// at run time; the same IEEE operations in the same order in every build, so the
/// output is bit-identical on every x86-64 CPU).
#[derive(Clone, Debug)]
pub struct PhaseKernel {
    /// `(cos, sin)` of step k's shift `2 pi k / N`, computed in f64 and rounded once.
    cs: Vec<(f32, f32)>,
    inv: f32,
    sat: f32,
    two_over_n: f32,
    inv_n: f32,
    min_offset: f32,
    min_modulation: f32,
    min_gamma: f32,
    max_gamma: f32,
}

simd_dispatch! {
    fn span_dispatch<T: Sample>(
        k: &PhaseKernel,
        images: &[&[T]],
        start: usize,
        ph: &mut [f32],
        of: &mut [f32],
        md: &mut [f32],
        mk: &mut [bool],
    ) => PhaseKernel::span_any
}

simd_dispatch! {
    /// One span of [`Decoder::phase_rate_between`](super::Decoder::phase_rate_between):
    /// `rate[i]` is the wrapped difference `after[i] - before[i]` times `inv_span`, or 0
    /// where that exceeds `max_rate` in absolute value or is NaN (an invalid pixel in
    /// either phase). All slices have the same length.
    pub fn rate_span(before: &[f32], after: &[f32], inv_span: f32, max_rate: f32, rate: &mut [f32]) => rate_span_any
}

#[inline(always)]
fn rate_span_any(before: &[f32], after: &[f32], inv_span: f32, max_rate: f32, rate: &mut [f32]) {
    let n = rate.len();
    let (before, after) = (&before[..n], &after[..n]);
    for i in 0..n {
        // NaN fails the bound test.
        let v = super::spatial::wrap(after[i] - before[i]) * inv_span;
        rate[i] = if v.abs() <= max_rate { v } else { 0.0 };
    }
}

/// Pixels per chunk of [`PhaseKernel::span`].
pub const CHUNK: usize = 64;

impl PhaseKernel {
    /// For an `n`-step set with samples of full scale `full_scale`; `params` must have
    /// been validated.
    pub fn new(n: usize, full_scale: f32, params: &MaskParams) -> PhaseKernel {
        let cs = (0..n)
            .map(|k| {
                let d = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
                (d.cos() as f32, d.sin() as f32)
            })
            .collect();
        PhaseKernel {
            cs,
            inv: 1.0 / full_scale,
            sat: params.saturation * full_scale,
            two_over_n: 2.0 / n as f32,
            inv_n: 1.0 / n as f32,
            min_offset: params.min_offset,
            min_modulation: params.min_modulation,
            min_gamma: params.min_gamma,
            max_gamma: params.max_gamma,
        }
    }

    /// The whole maps of `width x height` step images (of the right size: see
    /// [`wrapped_phase`] for the checked entry), rows in parallel.
    pub fn map<T: Sample>(&self, images: &[&[T]], width: usize, height: usize) -> PhaseMap {
        let npix = width * height;
        let mut phase = vec![0f32; npix];
        let mut offset = vec![0f32; npix];
        let mut modulation = vec![0f32; npix];
        let mut mask = vec![false; npix];
        if npix > 0 {
            let rows = phase
                .par_chunks_mut(width)
                .zip(offset.par_chunks_mut(width))
                .zip(modulation.par_chunks_mut(width))
                .zip(mask.par_chunks_mut(width))
                .enumerate();
            rows.for_each(|(row, (((ph, of), md), mk))| self.span(images, row * width, ph, of, md, mk));
        }
        PhaseMap { width, height, phase, offset, modulation, mask }
    }

    /// Pixels `start .. start + ph.len()` of the `N` step images: wrapped phase `ph`
    /// (0 where masked), offset `of` and modulation `md` (0 where a sample is not
    /// finite), mask `mk`. All four slices have the same length.
    pub fn span<T: Sample>(
        &self,
        images: &[&[T]],
        start: usize,
        ph: &mut [f32],
        of: &mut [f32],
        md: &mut [f32],
        mk: &mut [bool],
    ) {
        span_dispatch(self, images, start, ph, of, md, mk)
    }

    #[inline(always)]
    fn span_any<T: Sample>(
        &self,
        images: &[&[T]],
        start: usize,
        ph: &mut [f32],
        of: &mut [f32],
        md: &mut [f32],
        mk: &mut [bool],
    ) {
        let len = ph.len();
        assert!(of.len() == len && md.len() == len && mk.len() == len, "span buffers differ in length");
        let mut i0 = 0;
        while i0 < len {
            let n = CHUNK.min(len - i0);
            let (mut s, mut c, mut sum) = ([0f32; CHUNK], [0f32; CHUNK], [0f32; CHUNK]);
            let mut max = [f32::MIN; CHUNK];
            let mut finite = [true; CHUNK];
            for (im, &(ck, sk)) in images.iter().zip(&self.cs) {
                let src = &im[start + i0..start + i0 + n];
                for i in 0..n {
                    let x = src[i].to_f32();
                    finite[i] &= x.is_finite();
                    max[i] = max[i].max(x);
                    sum[i] += x;
                    c[i] += x * ck;
                    s[i] += x * sk;
                }
            }
            let (ph, of, md, mk) = (&mut ph[i0..i0 + n], &mut of[i0..i0 + n], &mut md[i0..i0 + n], &mut mk[i0..i0 + n]);
            for i in 0..n {
                let a = sum[i] * self.inv_n * self.inv;
                let b = self.two_over_n * (s[i] * s[i] + c[i] * c[i]).sqrt() * self.inv;
                let valid = finite[i]
                    && max[i] < self.sat
                    && a >= self.min_offset
                    && b >= self.min_modulation
                    && b >= self.min_gamma * a
                    && b <= self.max_gamma * a;
                of[i] = if finite[i] { a } else { 0.0 };
                md[i] = if finite[i] { b } else { 0.0 };
                let phi = atan2(-s[i], c[i]);
                ph[i] = if valid { phi } else { 0.0 };
                mk[i] = valid;
            }
            i0 += n;
        }
    }
}

/// Motion-compensated phase of one N-step set (docs/capture.md, "Motion within a
/// pattern block").
///
/// A surface that moves under a pixel while the N steps are taken shows it a phase that
/// drifts: step k, taken `offsets[k]` camera images after the instant the points are
/// stamped with, sees `I_k = A + B cos(phi + 2 pi k / N + offsets[k] w)`, where `w` is
/// the pixel's phase velocity in radians per camera image and `phi` the phase at that
/// instant. The plain N-step formula then errs by a ripple at twice the fringe
/// frequency, of RMS about `0.42 w` for N = 3. The model
/// `I_k = A + a cos(theta_k) - b sin(theta_k)` with the true shifts
/// `theta_k = 2 pi k / N + offsets[k] w` is linear in `(A, a, b)`; its least-squares
/// solution (exact for N = 3) is `(a, b) = G(w) I` for a 2 x N matrix `G(w)` that depends
/// on the rate alone, and `phi = atan2(b, a)`. The table holds `G` at `2 STEPS + 1`
/// rates evenly over `[-max_rate, max_rate]` and interpolates linearly between them
/// (the interpolation error is below 1e-8 rad at the default bound), so a pixel costs a
/// few multiply-adds and one arctangent. Built from polynomial sines and cosines and
/// plain arithmetic, so its bits do not depend on the CPU or its maths library.
#[derive(Clone, Debug, PartialEq)]
pub struct MotionTable {
    n: usize,
    max_rate: f32,
    /// Table entries per unit of rate.
    scale: f32,
    /// `G` at each tabulated rate: `2 n` values, the `a` row then the `b` row.
    g: Vec<f32>,
}

impl MotionTable {
    /// Half the number of tabulated rates.
    const STEPS: usize = 1024;

    /// The table of an N-step set whose step k is taken `offsets[k]` images after the
    /// instant, for rates up to `max_rate` (> 0) in absolute value. `None` when some
    /// tabulated rate makes the shifts coincide modulo 2 pi (no solution there).
    pub fn new(offsets: &[f64], max_rate: f32) -> Option<MotionTable> {
        let n = offsets.len();
        if n < 3 || !(max_rate.is_finite() && max_rate > 0.0) {
            return None;
        }
        let cs: Vec<(f64, f64)> = (0..n)
            .map(|k| {
                let d = std::f64::consts::TAU * k as f64 / n as f64;
                (d.cos(), d.sin())
            })
            .collect();
        let m = 2 * Self::STEPS + 1;
        let mut g = Vec::with_capacity(m * 2 * n);
        for j in 0..m {
            let w = max_rate as f64 * (j as f64 / Self::STEPS as f64 - 1.0);
            // Rows (1, cos theta_k, -sin theta_k), theta_k = base_k + offsets[k] w.
            let rows: Vec<[f64; 3]> = (0..n)
                .map(|k| {
                    let (c, s) = cos_sin(offsets[k] * w);
                    let (cb, sb) = cs[k];
                    [1.0, cb * c - sb * s, -(sb * c + cb * s)]
                })
                .collect();
            let mut normal = [[0f64; 3]; 3];
            for r in &rows {
                for a in 0..3 {
                    for b in 0..3 {
                        normal[a][b] += r[a] * r[b];
                    }
                }
            }
            let inv = invert3(&normal)?;
            for row in [1usize, 2] {
                for r in &rows {
                    g.push((0..3).map(|c| inv[row][c] * r[c]).sum::<f64>() as f32);
                }
            }
        }
        Some(MotionTable { n, max_rate, scale: Self::STEPS as f32 / max_rate, g })
    }

    /// Overwrites the phase `ph` of pixels `start .. start + ph.len()` of the N step
    /// `images` with the motion-compensated one, where `mask` is set and the rate is
    /// non-zero and within the table's bound (other pixels keep theirs).
    pub fn apply<T: Sample>(&self, images: &[&[T]], start: usize, rate: &[f32], mask: &[bool], ph: &mut [f32]) {
        let n = self.n;
        assert!(
            images.len() == n && rate.len() == ph.len() && mask.len() == ph.len(),
            "MotionTable::apply: slices differ"
        );
        let last = (self.g.len() / (2 * n) - 1) as f32;
        for i in 0..ph.len() {
            let w = rate[i];
            if !mask[i] || w == 0.0 || w.is_nan() || w.abs() > self.max_rate {
                continue;
            }
            let u = ((w + self.max_rate) * self.scale).clamp(0.0, last);
            let j = (u as usize).min(last as usize - 1);
            let f = u - j as f32;
            let (g0, g1) = (&self.g[2 * n * j..2 * n * (j + 1)], &self.g[2 * n * (j + 1)..2 * n * (j + 2)]);
            let (mut a, mut b) = (0f32, 0f32);
            for k in 0..n {
                let x = images[k][start + i].to_f32();
                a += (g0[k] + f * (g1[k] - g0[k])) * x;
                b += (g0[n + k] + f * (g1[n + k] - g0[n + k])) * x;
            }
            ph[i] = atan2(b, a);
        }
    }
}

/// `(cos x, sin x)` by argument reduction to [-pi, pi] and Taylor series to degree 26
/// (error below 1e-15 on that interval): plain arithmetic, the same bits on every CPU.
fn cos_sin(x: f64) -> (f64, f64) {
    use std::f64::consts::{PI, TAU};
    let r = x - TAU * ((x + PI) / TAU).floor();
    let r2 = r * r;
    let (mut c, mut s) = (1.0f64, 1.0f64);
    // Horner from the highest term: cos = sum (-1)^k r^2k / (2k)!, sin = r sum (-1)^k r^2k / (2k+1)!.
    for k in (1..=13).rev() {
        let kc = (2 * k - 1) as f64 * (2 * k) as f64;
        let ks = (2 * k) as f64 * (2 * k + 1) as f64;
        c = 1.0 - r2 / kc * c;
        s = 1.0 - r2 / ks * s;
    }
    (c, r * s)
}

/// Inverse of a symmetric positive definite 3 x 3 matrix by cofactors, or `None` when it
/// is (numerically) singular.
fn invert3(m: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let c = |r0: usize, r1: usize, c0: usize, c1: usize| m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0];
    let cof = [
        [c(1, 2, 1, 2), -c(1, 2, 0, 2), c(1, 2, 0, 1)],
        [-c(0, 2, 1, 2), c(0, 2, 0, 2), -c(0, 2, 0, 1)],
        [c(0, 1, 1, 2), -c(0, 1, 0, 2), c(0, 1, 0, 1)],
    ];
    let det = m[0][0] * cof[0][0] + m[0][1] * cof[0][1] + m[0][2] * cof[0][2];
    let scale = m.iter().flatten().fold(0f64, |a, &x| a.max(x.abs()));
    if det.is_nan() || det.abs() <= 1e-9 * scale * scale * scale {
        return None;
    }
    // The inverse is the transposed cofactor matrix over the determinant.
    let mut inv = [[0f64; 3]; 3];
    for (r, row) in inv.iter_mut().enumerate() {
        for (col, x) in row.iter_mut().enumerate() {
            *x = cof[col][r] / det;
        }
    }
    Some(inv)
}

/// Four-quadrant arctangent in (-pi, pi], in `f32`, accurate to about 3e-7 rad (a few
/// ulps of pi): with `m = min(|x|, |y|)` and `M = max(|x|, |y|)`, the argument is
/// reduced to `u = m / M` when `m <= tan(pi/8) M`, else to `u = (m - M) / (m + M)`
/// (`atan(m/M) = pi/4 + atan(u)`), so that `|u| <= tan(pi/8)` with one division either
/// way; the Taylor series of `atan(u)` is then summed to `u^15` (the next term is below
/// 2e-8). Branch-free (selects only), so that loops over pixels vectorise 8 wide with
/// AVX2; `atan2(0, 0)` and NaN inputs give 0. The phase noise of a camera pixel is of
/// the order of 1e-3 rad, and one ulp of `f32` at pi is 2.4e-7 rad.
#[inline(always)]
pub fn atan2(y: f32, x: f32) -> f32 {
    use std::f32::consts::{FRAC_PI_2, FRAC_PI_4, PI};
    const TAN_PI_8: f32 = 0.414_213_57;
    let (ax, ay) = (x.abs(), y.abs());
    let swap = ay > ax;
    let (mn, mx) = if swap { (ax, ay) } else { (ay, ax) };
    let big = mn > TAN_PI_8 * mx;
    let num = if big { mn - mx } else { mn };
    let den = if big { mn + mx } else { mx };
    let u = num / den;
    let base = if big { FRAC_PI_4 } else { 0.0 };
    let u2 = u * u;
    // Horner form of u (1 - u^2/3 + u^4/5 - ... - u^14/15).
    let mut p = -1.0 / 15.0;
    for k in (0..7).rev() {
        let c = 1.0 / (2 * k + 1) as f32;
        p = p * u2 + if k % 2 == 0 { c } else { -c };
    }
    let r = base + u * p;
    let r = if swap { FRAC_PI_2 - r } else { r };
    let r = if x < 0.0 { PI - r } else { r };
    let r = if y < 0.0 { -r } else { r };
    // Both zero (`u` is 0/0) or a NaN argument.
    if r.is_nan() || mx <= 0.0 {
        0.0
    } else {
        r
    }
}

/// Whether the offset `a` of a set agrees with the offset `coarse` of the coarsest set
/// of the same pixel within `max_change` ([`MaskParams::max_offset_change`]): their
/// difference at most `max_change` times their mean. Branch-free; false when either is
/// NaN.
#[inline(always)]
pub fn offsets_agree(coarse: f32, a: f32, max_change: f32) -> bool {
    (a - coarse).abs() <= max_change * 0.5 * (a + coarse)
}

/// Combines the validity of a further set into `valid` (the coarsest set's mask so
/// far), pixel by pixel: valid in that set too (`mask`), with its offset `offset`
/// agreeing with the coarsest set's `coarse_offset` ([`offsets_agree`]). Both temporal
/// paths use it; branch-free.
#[inline(always)]
pub fn and_valid(valid: &mut [bool], mask: &[bool], offset: &[f32], coarse_offset: &[f32], max_change: f32) {
    for (((v, &m), &a), &c) in valid.iter_mut().zip(mask).zip(offset).zip(coarse_offset) {
        *v &= m & offsets_agree(c, a, max_change);
    }
}

/// Checks a raster length (re-exported helper for the other kernels).
pub(crate) fn check_raster(what: &'static str, len: usize, width: usize, height: usize) -> Result<(), DecodeError> {
    check_len(what, len, width, height)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fringe::kernel::simd::{vector_levels, with_cap, Level};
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

    /// Step images of a surface whose phase drifts by `rate` rad per image, step k
    /// taken `offsets[k]` images after the instant of `phi`.
    fn moving(n: usize, phi: &[f64], rate: f64, offsets: &[f64]) -> Vec<Vec<f32>> {
        (0..n)
            .map(|k| {
                phi.iter()
                    .map(|&p| {
                        (4095.0 * (0.5 + 0.3 * (p + 2.0 * PI * k as f64 / n as f64 + offsets[k] * rate).cos())) as f32
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn motion_compensation_recovers_the_phase_at_the_instant_for_any_drift_and_step_count() {
        let phi: Vec<f64> = (0..200).map(|i| -PI + 2.0 * PI * (i as f64 + 0.5) / 200.0).collect();
        for n in [3usize, 4, 5] {
            // Block order (the middle step is the instant) and a rotated sliding window
            // (step 0 taken last).
            let c = (n - 1) as f64 / 2.0;
            let block: Vec<f64> = (0..n).map(|k| k as f64 - c).collect();
            let rotated: Vec<f64> = (0..n).map(|k| ((k + n - 1) % n) as f64 - c).collect();
            for offsets in [block, rotated] {
                for rate in [0.02, 0.1, -0.25] {
                    let ims = moving(n, &phi, rate, &offsets);
                    let refs: Vec<&[f32]> = ims.iter().map(|v| v.as_slice()).collect();
                    let m = wrapped_phase(&refs, phi.len(), 1, 4095.0, &MaskParams::default()).unwrap();
                    let plain = phi.iter().zip(&m.phase).map(|(&t, &p)| wrap(p as f64 - t).abs()).fold(0f64, f64::max);
                    let mut ph = m.phase.clone();
                    let rates = vec![rate as f32; phi.len()];
                    MotionTable::new(&offsets, 0.3).unwrap().apply(&refs, 0, &rates, &m.mask, &mut ph);
                    let fixed = phi.iter().zip(&ph).map(|(&t, &p)| wrap(p as f64 - t).abs()).fold(0f64, f64::max);
                    // The plain formula errs by about 0.6 rate at worst (N = 3); the
                    // model solve is exact up to f32 and quantisation.
                    assert!(plain > 0.2 * rate.abs(), "n={n} rate={rate}: plain error {plain} unexpectedly small");
                    assert!(fixed < 2e-4, "n={n} rate={rate} offsets={offsets:?}: compensated error {fixed}");
                }
            }
            // A zero rate or a masked pixel leaves the phase alone.
            let ims = moving(n, &phi, 0.1, &(0..n).map(|k| k as f64 - c).collect::<Vec<_>>());
            let refs: Vec<&[f32]> = ims.iter().map(|v| v.as_slice()).collect();
            let m = wrapped_phase(&refs, phi.len(), 1, 4095.0, &MaskParams::default()).unwrap();
            let mut ph = m.phase.clone();
            let mut mask = m.mask.clone();
            mask[3] = false;
            let mut rates = vec![0.1f32; phi.len()];
            rates[5] = 0.0;
            rates[7] = 0.5;
            let table = MotionTable::new(&(0..n).map(|k| k as f64 - c).collect::<Vec<_>>(), 0.3).unwrap();
            table.apply(&refs, 0, &rates, &mask, &mut ph);
            assert_eq!(ph[3], m.phase[3]);
            assert_eq!(ph[5], m.phase[5]);
            assert_eq!(ph[7], m.phase[7], "a rate beyond the table's bound is left alone");
            assert_ne!(ph[4], m.phase[4]);
        }
        // The polynomial sine and cosine against the library's.
        for i in -400..=400 {
            let x = i as f64 * 0.0371;
            let (c, s) = cos_sin(x);
            assert!((c - x.cos()).abs() < 1e-14 && (s - x.sin()).abs() < 1e-14, "x = {x}");
        }
    }

    #[test]
    fn fast_atan2_matches_std() {
        let mut worst: f64 = 0.0;
        for i in 0..200_000 {
            let a = -PI + 2.0 * PI * i as f64 / 199_999.0;
            for r in [1e-3, 1.0, 4095.0, 3.0e5] {
                let (y, x) = ((r * a.sin()) as f32, (r * a.cos()) as f32);
                // Against the f64 arctangent of the same f32 arguments.
                let e = (atan2(y, x) as f64 - (y as f64).atan2(x as f64)).abs();
                worst = worst.max(e.min(2.0 * PI - e));
            }
        }
        assert!(worst < 5e-7, "worst {worst}");
        // The axes, the diagonals and zero, exactly where f32 can be exact.
        assert_eq!(atan2(0.0, 0.0), 0.0);
        assert_eq!(atan2(f32::NAN, 1.0), 0.0);
        assert_eq!(atan2(0.0, 1.0), 0.0);
        assert_eq!(atan2(0.0, -1.0), std::f32::consts::PI);
        assert_eq!(atan2(1.0, 0.0), std::f32::consts::FRAC_PI_2);
        assert_eq!(atan2(-1.0, 0.0), -std::f32::consts::FRAC_PI_2);
        assert!((atan2(1.0, 1.0) - std::f32::consts::FRAC_PI_4).abs() <= 1e-7);
        assert!((atan2(-1.0, -1.0) + 3.0 * std::f32::consts::FRAC_PI_4).abs() <= 3e-7);
    }

    /// The kernel picks its AVX-512 or AVX2 build at run time: every build the CPU has
    /// ([`vector_levels`]) gives the portable code's bits, on integer and on float
    /// samples (NaN and infinity included), for any span length (a partial last chunk)
    /// and start.
    #[test]
    fn the_simd_and_portable_kernels_agree_bit_for_bit() {
        let (w, h) = (203, 3);
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 33) as u32
        };
        let ims: Vec<Vec<u16>> = (0..4).map(|_| (0..w * h).map(|_| (next() % 4096) as u16).collect()).collect();
        let mut fl: Vec<Vec<f32>> = ims.iter().map(|v| v.iter().map(|&x| x as f32).collect()).collect();
        fl[1][5] = f32::NAN;
        fl[2][77] = f32::INFINITY;
        let k = PhaseKernel::new(4, 4095.0, &MaskParams::default());
        type Span<'a> = &'a dyn Fn(&mut [f32], &mut [f32], &mut [f32], &mut [bool], bool);
        let run = |portable: bool, f: Span| {
            let (mut ph, mut of, mut md, mut mk) =
                (vec![1f32; 150], vec![1f32; 150], vec![1f32; 150], vec![false; 150]);
            f(&mut ph, &mut of, &mut md, &mut mk, portable);
            (ph.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), of, md, mk)
        };
        let u = |ph: &mut [f32], of: &mut [f32], md: &mut [f32], mk: &mut [bool], portable: bool| {
            let r: Vec<&[u16]> = ims.iter().map(|v| v.as_slice()).collect();
            if portable {
                k.span_any(&r, 40, ph, of, md, mk)
            } else {
                k.span(&r, 40, ph, of, md, mk)
            }
        };
        let f = |ph: &mut [f32], of: &mut [f32], md: &mut [f32], mk: &mut [bool], portable: bool| {
            let r: Vec<&[f32]> = fl.iter().map(|v| v.as_slice()).collect();
            if portable {
                k.span_any(&r, 0, ph, of, md, mk)
            } else {
                k.span(&r, 0, ph, of, md, mk)
            }
        };
        for level in vector_levels() {
            let (a, b) = (run(true, &u), with_cap(level, || run(false, &u)));
            assert!(a.3.iter().filter(|&&m| m).count() > 50, "most random pixels pass the mask");
            assert_eq!(a.0, b.0, "{level:?}");
            assert_eq!(a.3, b.3);
            assert!(a.1.iter().zip(&b.1).chain(a.2.iter().zip(&b.2)).all(|(x, y)| x.to_bits() == y.to_bits()));
            let (a, b) = (run(true, &f), with_cap(level, || run(false, &f)));
            assert!(!a.3[5] && !a.3[77] && a.1[5] == 0.0 && a.2[77] == 0.0);
            assert_eq!(a.0, b.0, "{level:?}");
            assert_eq!(a.3, b.3);
            assert!(a.1.iter().zip(&b.1).chain(a.2.iter().zip(&b.2)).all(|(x, y)| x.to_bits() == y.to_bits()));
        }
    }

    /// The phase rate of a span: the wrapped difference over the span, 0 past the bound
    /// and where either phase is NaN; every build the CPU has gives the same bits.
    #[test]
    fn the_rate_span_wraps_and_bounds_and_its_builds_agree_bit_for_bit() {
        let n = 203;
        let mut before: Vec<f32> = (0..n).map(|i| ((i * 37 % 101) as f32 / 101.0 - 0.5) * 2.0 * PI as f32).collect();
        let mut after: Vec<f32> = (0..n).map(|i| ((i * 53 % 97) as f32 / 97.0 - 0.5) * 2.0 * PI as f32).collect();
        after[9] = f32::NAN;
        before[12] = f32::NAN;
        let (inv_span, max_rate) = (1.0 / 3.0, 0.5);
        let mut portable = vec![7f32; n];
        rate_span_any(&before, &after, inv_span, max_rate, &mut portable);
        for i in 0..n {
            let d = (after[i] as f64 - before[i] as f64 + PI).rem_euclid(2.0 * PI) - PI;
            let v = d / 3.0;
            let want = if v.abs() <= max_rate as f64 { v } else { 0.0 };
            // At most an ulp or two of f32 rounding, except on the bound itself.
            assert!((portable[i] as f64 - want).abs() < 1e-5 || (v.abs() - 0.5).abs() < 1e-5, "pixel {i}");
        }
        assert_eq!((portable[9], portable[12]), (0.0, 0.0));
        assert!(portable.iter().filter(|&&r| r == 0.0).count() > 10 && portable.iter().any(|&r| r != 0.0));
        for level in std::iter::once(Level::Portable).chain(vector_levels()) {
            let mut r = vec![7f32; n];
            with_cap(level, || rate_span(&before, &after, inv_span, max_rate, &mut r));
            assert!(r.iter().zip(&portable).all(|(x, y)| x.to_bits() == y.to_bits()), "{level:?}");
        }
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
    fn a_pixel_dark_in_one_step_has_gamma_at_least_one_and_is_masked() {
        // Steps 0 and 1 see a surface at full contrast (B = A, no ambient: gamma exactly
        // 1, the most a static pixel can have), step 2 the background (0). With
        // I0, I1 >= 0 the 3-step fit gives gamma = 2 |I0 + I1 e^(i 2 pi/3)| / (I0 + I1)
        // = 2 sqrt(I0^2 + I1^2 - I0 I1) / (I0 + I1), in [1, 2], 1 only where I0 = I1.
        let n = 360;
        let fs = 4095.0f32;
        let (mut still, mut mixed) = (vec![vec![0f32; n]; 3], vec![vec![0f32; n]; 3]);
        for p in 0..n {
            let phi = 2.0 * PI * p as f64 / n as f64;
            for k in 0..3 {
                let v = 0.45 * (1.0 + (phi + 2.0 * PI * k as f64 / 3.0).cos());
                still[k][p] = (v * fs as f64) as f32;
                mixed[k][p] = if k == 2 { 0.0 } else { (v * fs as f64) as f32 };
            }
        }
        let params = MaskParams { min_modulation: 0.0, min_offset: 0.0, ..MaskParams::default() };
        let map = |ims: &[Vec<f32>]| {
            let refs: Vec<&[f32]> = ims.iter().map(|v| v.as_slice()).collect();
            wrapped_phase(&refs, n, 1, fs, &params).unwrap()
        };
        let (s, m) = (map(&still), map(&mixed));
        assert!(s.mask.iter().all(|&v| v), "a static pixel at gamma 1 is kept");
        let mut kept = 0;
        for (p, (&i0, &i1)) in mixed[0].iter().zip(&mixed[1]).enumerate() {
            let (i0, i1) = (i0 as f64, i1 as f64);
            if i0 + i1 <= 0.0 {
                continue;
            }
            let want = 2.0 * (i0 * i0 + i1 * i1 - i0 * i1).sqrt() / (i0 + i1);
            assert!((m.gamma(p) as f64 - want).abs() < 1e-4 && want >= 1.0 - 1e-9, "p {p}: {} vs {want}", m.gamma(p));
            assert_eq!(m.mask[p], m.gamma(p) <= 1.1, "p {p}");
            kept += m.mask[p] as usize;
        }
        // Kept only near I0 = I1: gamma <= 1.1 holds on about 20 % of the phase circle.
        assert!(kept * 4 < n, "{kept} of {n} mixed pixels kept");
    }

    #[test]
    fn max_gamma_must_lie_above_min_gamma() {
        let p = MaskParams { max_gamma: 0.1, ..MaskParams::default() };
        let e = wrapped_phase(&[&[0u16][..]; 3], 1, 1, 4095.0, &p).unwrap_err();
        assert!(e.to_string().contains("max_gamma"), "{e}");
        let p = MaskParams { max_offset_change: -1.0, ..MaskParams::default() };
        assert!(wrapped_phase(&[&[0u16][..]; 3], 1, 1, 4095.0, &p)
            .unwrap_err()
            .to_string()
            .contains("max_offset_change"));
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
