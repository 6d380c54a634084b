//! Where the fine fit may slide the surface along itself.
//!
//! The FFD fit of `track.fine` sees distances to the scan, which constrain the
//! surface along its normals only. Where the fit moves the surface elsewhere
//! (the mouth during a smile), the smooth lattice carries part of that motion
//! along the skin of neighbouring areas that fit the scan already, and at rest it
//! slides the whole surface a little from frame to frame. A penalty on sliding
//! (`FitParams::tangential_weight`) holds the surface but also holds back the
//! apex of an expression, where the coarse start is wrong along the skin.
//!
//! The gate here decides per vertex. A vertex whose neighbourhood fits the
//! frame's scan the way the base mesh fitted the first frame's (the same signed
//! distance, to within `sigma`) is where the coarse start already explains the
//! scan: it is held. Where the distances changed, the start is wrong and the
//! surface is free to move.

/// Per vertex, the factor on the sliding penalty: `exp(-R^2 / sigma^2)` with
/// `R` the root mean square of `change` over the vertices within `radius`
/// (mm) of it (itself included). `change[i]` is how much vertex `i`'s signed
/// distance to the scan changed since the reference frame (mm), `None` where it
/// is not known (over a hole in either frame); a vertex with no known change
/// within `radius` gets 1 (nothing says the start is wrong there).
///
/// The Gaussian falls off fast: a neighbourhood that changed by a few `sigma`
/// is entirely free. (A Cauchy-shaped `sigma^2 / (sigma^2 + R^2)` kept a tenth
/// of the penalty at 3 `sigma`, which held the apex of a smile back.)
///
/// `sigma` and `radius` must be positive and finite (the caller validates).
pub fn slide_gates(positions: &[[f64; 3]], change: &[Option<f64>], radius: f64, sigma: f64) -> Vec<f64> {
    assert_eq!(positions.len(), change.len(), "one change per vertex");
    assert!(radius > 0.0 && radius.is_finite() && sigma > 0.0 && sigma.is_finite());
    // Uniform grid of cell `radius`: the neighbours of a vertex are in the 27
    // cells around its own.
    let cell = |p: &[f64; 3]| -> [i64; 3] { std::array::from_fn(|a| (p[a] / radius).floor() as i64) };
    let mut grid: std::collections::HashMap<[i64; 3], Vec<u32>> = std::collections::HashMap::new();
    for (i, (p, c)) in positions.iter().zip(change).enumerate() {
        if c.is_some() && p.iter().all(|x| x.is_finite()) {
            grid.entry(cell(p)).or_default().push(i as u32);
        }
    }
    let r2 = radius * radius;
    let s2 = sigma * sigma;
    positions
        .iter()
        .map(|p| {
            if !p.iter().all(|x| x.is_finite()) {
                return 1.0;
            }
            let c = cell(p);
            let (mut sum, mut n) = (0.0, 0usize);
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        let Some(ids) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) else { continue };
                        for &j in ids {
                            let q = &positions[j as usize];
                            let d2 = (0..3).map(|a| (q[a] - p[a]).powi(2)).sum::<f64>();
                            if d2 <= r2 {
                                let ch = change[j as usize].unwrap_or(0.0);
                                sum += ch * ch;
                                n += 1;
                            }
                        }
                    }
                }
            }
            if n == 0 {
                1.0
            } else {
                (-(sum / n as f64) / s2).exp()
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(n: usize, step: f64) -> Vec<[f64; 3]> {
        (0..n).map(|i| [i as f64 * step, 0.0, 500.0]).collect()
    }

    #[test]
    fn unchanged_distances_hold_and_changed_ones_free_their_neighbourhood() {
        let p = line(41, 1.0);
        // Vertices 30..41 moved 1 mm off the reference fit; the rest did not change.
        let change: Vec<Option<f64>> = (0..41).map(|i| Some(if i >= 30 { 1.0 } else { 0.0 })).collect();
        let g = slide_gates(&p, &change, 5.0, 0.1);
        // Far from the change: held fully.
        assert!((g[0] - 1.0).abs() < 1e-12 && (g[20] - 1.0).abs() < 1e-12, "{:?}", &g[..25]);
        // Inside it: R = 1 mm = 10 sigma, free.
        assert!((g[40] - (-100.0f64).exp()).abs() < 1e-12, "{}", g[40]);
        // At the border (vertex 27: 3 of its 11 neighbours within 5 mm changed):
        let r2 = 3.0 / 11.0;
        assert!((g[27] - (-r2 / 0.01f64).exp()).abs() < 1e-12, "{}", g[27]);
        // The gate decreases monotonically toward the change.
        assert!(g.windows(2).take(35).all(|w| w[1] <= w[0] + 1e-15));
    }

    #[test]
    fn unknown_changes_count_as_none_and_no_neighbour_at_all_holds() {
        let p = line(10, 1.0);
        let mut change = vec![None; 10];
        change[0] = Some(0.2);
        let g = slide_gates(&p, &change, 2.0, 0.2);
        // Vertex 1 sees only vertex 0 (known, 0.2 mm): R = sigma, gate 1/e.
        assert!((g[1] - (-1.0f64).exp()).abs() < 1e-12, "{}", g[1]);
        // Vertex 9 has no known change within 2 mm: held.
        assert_eq!(g[9], 1.0);
        // A non-finite position is held, and does not count for its neighbours.
        let mut q = p.clone();
        q[0] = [f64::NAN, 0.0, 500.0];
        let g = slide_gates(&q, &change, 2.0, 0.2);
        assert_eq!(g[0], 1.0);
        assert_eq!(g[1], 1.0);
    }
}
