//! Z-buffer rasterisation of triangles into a triangle-id image, parallel over bands
//! of rows. Vertices come as (u, v, 1/z); 1/z is interpolated linearly in image space,
//! which is exact for a pinhole and a close approximation under mild distortion (the
//! exact ray-triangle step that follows corrects the choice near edges).

use rayon::prelude::*;

/// Id of "no triangle".
pub(crate) const NONE: u32 = u32::MAX;

/// Rows per band. Any value gives the same ids (a triangle's rows are computed the
/// same in every band); 16 sets up fewer triangles twice than 8 on meshes of the
/// default rig's scale, with depth bands of 64 KB (camera) and 128 KB (projector).
const BAND: usize = 16;

/// Floor of a finite f64 without a libm call (the baseline x86-64 target has no
/// rounding instruction).
#[inline]
fn floor_i(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x {
        i - 1
    } else {
        i
    }
}

/// Ceiling of a finite f64 without a libm call.
#[inline]
fn ceil_i(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) < x {
        i + 1
    } else {
        i
    }
}

/// Reusable buffers of one rasterisation: the triangle-id image (the result), its depth
/// buffer and the per-band triangle bins. Kept between renders so that the megabytes of
/// a projector-sized raster are not freshly mapped (page faults) on every image. Only
/// the ids are cleared, band by band just before the band is rasterised (while it is in
/// cache); the depth of a pixel counts only once a triangle has been written there.
#[derive(Default)]
pub(crate) struct Raster {
    /// Triangle id of the nearest triangle covering each pixel centre, row-major
    /// (`NONE` where none), after [`Raster::rasterize`].
    pub(crate) ids: Vec<u32>,
    depth: Vec<f64>,
    bins: Vec<Vec<u32>>,
    /// First and last band of each triangle, `NO_RANGE` when it covers no pixel row.
    ranges: Vec<(u32, u32)>,
}

const NO_RANGE: (u32, u32) = (u32::MAX, 0);

impl Raster {
    /// Fills `self.ids` with the id of the nearest triangle covering each pixel centre.
    /// Ties in depth go to the lower triangle id, so the result is deterministic (and
    /// independent of what the buffers held before).
    pub(crate) fn rasterize(&mut self, width: u32, height: u32, pts: &[Option<[f64; 3]>], faces: &[[u32; 3]]) {
        let (w, h) = (width as usize, height as usize);
        let nbands = h.div_ceil(BAND);
        self.bins.resize_with(nbands, Vec::new);
        let bins = &mut self.bins[..nbands];
        for bin in bins.iter_mut() {
            bin.clear();
        }
        // Band range of every triangle (in parallel), then the bins in triangle order.
        self.ranges.clear();
        self.ranges.par_extend(faces.par_iter().map(|f| {
            let (Some(a), Some(b), Some(c)) = (pts[f[0] as usize], pts[f[1] as usize], pts[f[2] as usize]) else {
                return NO_RANGE;
            };
            let vmin = a[1].min(b[1]).min(c[1]);
            let vmax = a[1].max(b[1]).max(c[1]);
            let umin = a[0].min(b[0]).min(c[0]);
            let umax = a[0].max(b[0]).max(c[0]);
            if vmax < 0.0 || umax < 0.0 || vmin > (h - 1) as f64 || umin > (w - 1) as f64 {
                return NO_RANGE;
            }
            let j0 = ceil_i(vmin).max(0) as usize;
            let j1 = (floor_i(vmax) as usize).min(h - 1);
            if j0 > j1 {
                return NO_RANGE;
            }
            ((j0 / BAND) as u32, (j1 / BAND) as u32)
        }));
        for (fi, &(b0, b1)) in self.ranges.iter().enumerate() {
            if b0 == NO_RANGE.0 {
                continue;
            }
            for bin in &mut bins[b0 as usize..=b1 as usize] {
                bin.push(fi as u32);
            }
        }
        // Contents are overwritten band by band below; resize only reallocates when the
        // image grows.
        self.ids.resize(w * h, NONE);
        self.depth.resize(w * h, 0.0);
        let bins = &self.bins[..nbands];
        self.ids[..w * h]
            .par_chunks_mut(BAND * w)
            .zip(self.depth[..w * h].par_chunks_mut(BAND * w))
            .zip(bins.par_iter())
            .enumerate()
            .for_each(|(band, ((out, depth), bin))| {
                // The depth of a pixel without a triangle is never read (see
                // raster_triangle), so only the ids are cleared.
                out.fill(NONE);
                let rows = out.len() / w;
                let jb = band * BAND;
                for &fi in bin {
                    let f = faces[fi as usize];
                    let a = pts[f[0] as usize].unwrap_or_default();
                    let b = pts[f[1] as usize].unwrap_or_default();
                    let c = pts[f[2] as usize].unwrap_or_default();
                    raster_triangle(a, b, c, fi, jb, rows, w, depth, out);
                }
            });
    }
}

/// Scan-converts one triangle into rows jb..jb+rows: for each row the span of pixel
/// centres inside all three edges is solved for directly, then 1/z is stepped along it.
#[allow(clippy::too_many_arguments)]
#[inline]
fn raster_triangle(
    a: [f64; 3],
    b: [f64; 3],
    c: [f64; 3],
    fi: u32,
    jb: usize,
    rows: usize,
    w: usize,
    depth: &mut [f64],
    out: &mut [u32],
) {
    let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
    if area == 0.0 || !area.is_finite() {
        return;
    }
    let inv = 1.0 / area;
    // Barycentric l_k(u, v) = (du_k * u + dv_k * v + e_k); l0 from edge b->c, l1 from
    // edge c->a; l2 = 1 - l0 - l1.
    let l0u = -(c[1] - b[1]) * inv;
    let l0v = (c[0] - b[0]) * inv;
    let l0e = (-(c[0] - b[0]) * b[1] + (c[1] - b[1]) * b[0]) * inv;
    let l1u = -(a[1] - c[1]) * inv;
    let l1v = (a[0] - c[0]) * inv;
    let l1e = (-(a[0] - c[0]) * c[1] + (a[1] - c[1]) * c[0]) * inv;
    let l2u = -l0u - l1u;
    let l2v = -l0v - l1v;
    let l2e = 1.0 - l0e - l1e;
    // 1/z as a linear function of (u, v).
    let zu = l0u * a[2] + l1u * b[2] + l2u * c[2];
    let zv = l0v * a[2] + l1v * b[2] + l2v * c[2];
    let ze = l0e * a[2] + l1e * b[2] + l2e * c[2];
    let vmin = a[1].min(b[1]).min(c[1]);
    let vmax = a[1].max(b[1]).max(c[1]);
    let umin = a[0].min(b[0]).min(c[0]).max(0.0);
    let umax = a[0].max(b[0]).max(c[0]).min((w - 1) as f64);
    if umax < umin {
        return;
    }
    let j0 = ceil_i(vmin).max(jb as i64);
    let j1 = floor_i(vmax).min((jb + rows - 1) as i64);
    if j1 < j0 {
        return;
    }
    const EPS: f64 = 1e-9;
    // Per edge: the bound on u is (-EPS - (kv v + ke)) / ku, a lower bound where ku > 0
    // and an upper bound where ku < 0; reciprocals are taken once per triangle.
    let edges = [(l0u, l0v, l0e), (l1u, l1v, l1e), (l2u, l2v, l2e)];
    let recip = edges.map(|(ku, _, _)| if ku != 0.0 { 1.0 / ku } else { 0.0 });
    for j in j0 as usize..=j1 as usize {
        let v = j as f64;
        // Interval of u where every l_k(u) >= -EPS.
        let (mut lo, mut hi) = (umin, umax);
        for k in 0..3 {
            let (ku, kv, ke) = edges[k];
            let kc = kv * v + ke;
            if ku > 0.0 {
                lo = lo.max((-EPS - kc) * recip[k]);
            } else if ku < 0.0 {
                hi = hi.min((-EPS - kc) * recip[k]);
            } else if kc < -EPS {
                hi = -1.0;
            }
        }
        if hi < lo {
            continue;
        }
        let i0 = ceil_i(lo);
        let i1 = floor_i(hi);
        if i1 < i0 {
            continue;
        }
        let (i0, i1) = (i0 as usize, i1 as usize);
        let row = (j - jb) * w;
        let base = zv * v + ze;
        for i in i0..=i1 {
            let iz = zu * i as f64 + base;
            let k = row + i;
            // A pixel without a triangle has depth 0 (its stale depth is ignored).
            let d = if out[k] == NONE { 0.0 } else { depth[k] };
            if iz > d {
                depth[k] = iz;
                out[k] = fi;
            }
        }
    }
}
