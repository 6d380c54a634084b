//! Hierarchical temporal (multi-frequency) phase unwrapping.
//!
//! Sets are processed from the longest period to the shortest. The absolute phase of a
//! coarser set, `Phi_c = phi_c + 2 pi k_c`, predicts the absolute phase of the next finer
//! set as `Phi_c * T_c / T_f` (both are `2 pi u / T` at the same projector column u),
//! and the finer order is the integer that brings `phi_f` closest to that prediction.
//! A pixel whose prediction misses the chosen order by more than `tolerance` radians
//! (of the finer set) is rejected rather than guessed.
//!
//! The coarsest set must already be absolute: either its period covers the whole
//! projector (then [`coarsest_order`] gives its order from the phase alone), or its order
//! comes from spatial unwrapping with the marker or the working-distance prior.

use rayon::prelude::*;
use std::f64::consts::TAU;

use super::error::DecodeError;
use super::phase::check_raster;

/// Parameters of the temporal unwrapper.
#[derive(Clone, Debug, PartialEq)]
pub struct TemporalParams {
    /// Largest accepted distance (radians of the finer set) between the coarse
    /// prediction and the chosen finer absolute phase. Default pi/2: the order decision
    /// is then at least pi/2 away from the ambiguous half-way point.
    pub tolerance: f64,
}

impl Default for TemporalParams {
    fn default() -> Self {
        TemporalParams { tolerance: std::f64::consts::FRAC_PI_2 }
    }
}

/// Fringe order of a set whose period covers the projector (`period >= columns - 1`,
/// with `columns` the projector width): its absolute phase lies in
/// `[0, 2 pi (columns-1)/period]`, so the wrapped phase is cut in the middle of the gap of
/// impossible values, which keeps noise at the edges from flipping the order.
/// Returns `None` when the period does not cover the projector.
pub fn coarsest_order(phase: &[f32], mask: &[bool], period: f64, columns: f64) -> Option<Vec<i32>> {
    let cut = coarsest_cut(period, columns)?;
    Some(phase.iter().zip(mask).map(|(&p, &m)| if m && (p as f64) < cut { 1 } else { 0 }).collect())
}

/// The wrapped phase below which [`coarsest_order`] gives order 1 (else 0), or `None`
/// when the period does not cover the projector.
pub fn coarsest_cut(period: f64, columns: f64) -> Option<f64> {
    if !(period.is_finite() && period > 0.0) || period < columns - 1.0 {
        return None;
    }
    let span = TAU * (columns - 1.0).max(0.0) / period;
    Some(-(TAU - span) / 2.0)
}

/// One pixel of [`refine_order`]: the finer order from the coarse absolute phase
/// (`coarse_phase + 2 pi coarse_order`) scaled by `ratio` (coarse period over fine
/// period), or `None` when the prediction misses it by more than `tolerance`.
#[inline(always)]
pub fn refine_pixel(coarse_phase: f32, coarse_order: i32, ratio: f64, fine_phase: f32, tolerance: f64) -> Option<i32> {
    let (k, ok) = refine_flag(coarse_phase, coarse_order, ratio, fine_phase, tolerance);
    ok.then_some(k)
}

/// [`refine_pixel`] without branches (for loops that vectorise): the order and whether
/// it is accepted (the order is meaningless when not).
#[inline(always)]
pub fn refine_flag(coarse_phase: f32, coarse_order: i32, ratio: f64, fine_phase: f32, tolerance: f64) -> (i32, bool) {
    let abs_c = coarse_phase as f64 + TAU * coarse_order as f64;
    let pred = abs_c * ratio;
    let phi = fine_phase as f64;
    let k = ((pred - phi) / TAU).round();
    let ok = k.is_finite() & (k.abs() <= 1e8) & ((phi + TAU * k - pred).abs() <= tolerance);
    (k as i32, ok)
}

/// One step of the hierarchy: from the absolute phase of a coarse set (`coarse_phase`
/// with `coarse_order`, period `coarse_period`) to the order of a finer set.
/// `mask` is updated in place: pixels that fail the tolerance become false.
#[allow(clippy::too_many_arguments)]
pub fn refine_order(
    coarse_phase: &[f32],
    coarse_order: &[i32],
    coarse_period: f64,
    fine_phase: &[f32],
    fine_period: f64,
    mask: &mut [bool],
    width: usize,
    height: usize,
    params: &TemporalParams,
) -> Result<Vec<i32>, DecodeError> {
    check_raster("coarse phase", coarse_phase.len(), width, height)?;
    check_raster("coarse order", coarse_order.len(), width, height)?;
    check_raster("fine phase", fine_phase.len(), width, height)?;
    check_raster("mask", mask.len(), width, height)?;
    if !(coarse_period > 0.0 && fine_period > 0.0 && coarse_period.is_finite()) {
        return Err(DecodeError::BadConfig("fringe periods must be positive".into()));
    }
    let ratio = coarse_period / fine_period;
    let mut order = vec![0i32; width * height];
    // Rows in parallel: every pixel is independent, so the result does not depend on
    // the thread count.
    let row = width.max(1);
    order.par_chunks_mut(row).zip(mask.par_chunks_mut(row)).enumerate().for_each(|(j, (order, mask))| {
        let base = j * row;
        for (i, (o, m)) in order.iter_mut().zip(mask.iter_mut()).enumerate() {
            if !*m {
                continue;
            }
            let p = base + i;
            match refine_pixel(coarse_phase[p], coarse_order[p], ratio, fine_phase[p], params.tolerance) {
                Some(k) => *o = k,
                None => *m = false,
            }
        }
    });
    Ok(order)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn wrap(x: f64) -> f64 {
        let y = (x + PI).rem_euclid(TAU) - PI;
        if y == -PI {
            PI
        } else {
            y
        }
    }

    #[test]
    fn three_level_hierarchy_is_exact() {
        // Projector columns 0..1024, periods 1100 (covers), 96, 24.
        let cols = 1024.0;
        let periods = [1100.0, 96.0, 24.0];
        let us: Vec<f64> = (0..2000).map(|i| i as f64 * 1023.0 / 1999.0).collect();
        let n = us.len();
        let ph: Vec<Vec<f32>> =
            periods.iter().map(|&t| us.iter().map(|&u| wrap(TAU * u / t) as f32).collect()).collect();
        let mut mask = vec![true; n];
        let mut order = coarsest_order(&ph[0], &mask, periods[0], cols).unwrap();
        for s in 1..periods.len() {
            order = refine_order(
                &ph[s - 1],
                &order,
                periods[s - 1],
                &ph[s],
                periods[s],
                &mut mask,
                n,
                1,
                &TemporalParams::default(),
            )
            .unwrap();
        }
        assert!(mask.iter().all(|&m| m));
        for i in 0..n {
            let abs = ph[2][i] as f64 + TAU * order[i] as f64;
            assert!((abs - TAU * us[i] / 24.0).abs() < 1e-3, "i={i}");
        }
    }

    #[test]
    fn coarse_set_must_cover_projector() {
        assert!(coarsest_order(&[0.0], &[true], 500.0, 1024.0).is_none());
        // Column 0 with a little negative noise stays order 0.
        let o = coarsest_order(&[-0.01, 3.0, -3.0], &[true; 3], 1100.0, 1024.0).unwrap();
        assert_eq!(o, vec![0, 0, 1]);
    }

    #[test]
    fn inconsistent_pixels_are_rejected() {
        let mut mask = vec![true; 2];
        // Prediction 1.0 * 4 = 4.0 rad; fine phases give residuals 0.1 and ~2.
        let fine = [wrap(4.1) as f32, wrap(4.0 + 2.0) as f32];
        let o =
            refine_order(&[1.0, 1.0], &[0, 0], 96.0, &fine, 24.0, &mut mask, 2, 1, &TemporalParams::default()).unwrap();
        assert_eq!(mask, vec![true, false]);
        assert_eq!(o[0], 1);
    }
}
