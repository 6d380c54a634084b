//! Anti-aliased drawing primitives through per-series coverage masks, so that the
//! joints of a polyline are not blended twice.

use crate::output::kernel::raster::Rgb8Image;

/// Coverage in [0, 1] per pixel, clipped to a rectangle. Pixel centres sit at integer
/// coordinates.
pub(crate) struct Mask {
    w: usize,
    h: usize,
    data: Vec<f32>,
    clip: [i64; 4],
}

impl Mask {
    /// A mask for a `w` x `h` image, drawing only inside [x0, x1] x [y0, y1].
    pub(crate) fn new(w: u32, h: u32, clip: [i64; 4]) -> Self {
        Mask { w: w as usize, h: h as usize, data: vec![0.0; w as usize * h as usize], clip }
    }

    fn bounds(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> Option<(i64, i64, i64, i64)> {
        if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
            return None;
        }
        let ax = (x0.floor() as i64).max(self.clip[0]).max(0);
        let bx = (x1.ceil() as i64).min(self.clip[2]).min(self.w as i64 - 1);
        let ay = (y0.floor() as i64).max(self.clip[1]).max(0);
        let by = (y1.ceil() as i64).min(self.clip[3]).min(self.h as i64 - 1);
        if ax > bx || ay > by {
            None
        } else {
            Some((ax, bx, ay, by))
        }
    }

    fn cover(&mut self, x: i64, y: i64, c: f64) {
        if c > 0.0 {
            let i = y as usize * self.w + x as usize;
            let c = c.min(1.0) as f32;
            if c > self.data[i] {
                self.data[i] = c;
            }
        }
    }

    /// A segment of the given width with round caps.
    pub(crate) fn segment(&mut self, a: [f64; 2], b: [f64; 2], width: f64) {
        let r = width.max(0.5) * 0.5;
        let Some((ax, bx, ay, by)) = self.bounds(
            a[0].min(b[0]) - r - 1.0,
            a[1].min(b[1]) - r - 1.0,
            a[0].max(b[0]) + r + 1.0,
            a[1].max(b[1]) + r + 1.0,
        ) else {
            return;
        };
        let d = [b[0] - a[0], b[1] - a[1]];
        let len2 = d[0] * d[0] + d[1] * d[1];
        for y in ay..=by {
            for x in ax..=bx {
                let p = [x as f64 - a[0], y as f64 - a[1]];
                let t = if len2 > 0.0 { ((p[0] * d[0] + p[1] * d[1]) / len2).clamp(0.0, 1.0) } else { 0.0 };
                let q = [p[0] - t * d[0], p[1] - t * d[1]];
                let dist = (q[0] * q[0] + q[1] * q[1]).sqrt();
                self.cover(x, y, r + 0.5 - dist);
            }
        }
    }

    /// A filled disc.
    pub(crate) fn disc(&mut self, c: [f64; 2], radius: f64) {
        let Some((ax, bx, ay, by)) =
            self.bounds(c[0] - radius - 1.0, c[1] - radius - 1.0, c[0] + radius + 1.0, c[1] + radius + 1.0)
        else {
            return;
        };
        for y in ay..=by {
            for x in ax..=bx {
                let d = ((x as f64 - c[0]).powi(2) + (y as f64 - c[1]).powi(2)).sqrt();
                self.cover(x, y, radius + 0.5 - d);
            }
        }
    }

    /// A filled convex polygon (either winding), anti-aliased by the distance to the
    /// nearest edge line.
    pub(crate) fn convex(&mut self, pts: &[[f64; 2]]) {
        if pts.len() < 3 {
            return;
        }
        let (mut x0, mut y0, mut x1, mut y1) = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
        for p in pts {
            x0 = x0.min(p[0]);
            y0 = y0.min(p[1]);
            x1 = x1.max(p[0]);
            y1 = y1.max(p[1]);
        }
        let Some((ax, bx, ay, by)) = self.bounds(x0 - 1.0, y0 - 1.0, x1 + 1.0, y1 + 1.0) else {
            return;
        };
        let n = pts.len();
        let mut area = 0.0;
        for i in 0..n {
            let (p, q) = (pts[i], pts[(i + 1) % n]);
            area += p[0] * q[1] - q[0] * p[1];
        }
        let sign = if area >= 0.0 { 1.0 } else { -1.0 };
        for y in ay..=by {
            for x in ax..=bx {
                let mut inside = f64::INFINITY;
                for i in 0..n {
                    let (p, q) = (pts[i], pts[(i + 1) % n]);
                    let e = [q[0] - p[0], q[1] - p[1]];
                    let l = (e[0] * e[0] + e[1] * e[1]).sqrt();
                    if l == 0.0 {
                        continue;
                    }
                    // Signed distance to the edge line, positive inside.
                    let s = sign * (e[0] * (y as f64 - p[1]) - e[1] * (x as f64 - p[0])) / l;
                    inside = inside.min(s);
                }
                self.cover(x, y, inside + 0.5);
            }
        }
    }

    /// Blends `color` into `img` with the mask as opacity.
    pub(crate) fn composite(&self, img: &mut Rgb8Image, color: [u8; 3]) {
        for y in 0..self.h {
            for x in 0..self.w {
                let c = self.data[y * self.w + x];
                if c > 0.0 {
                    img.blend(x as i64, y as i64, color, c);
                }
            }
        }
    }
}

/// Adds a marker of diameter `size` centred at `c`.
pub(crate) fn marker(m: &mut Mask, kind: super::Marker, c: [f64; 2], size: f64) {
    use super::Marker;
    let r = size.max(1.0) * 0.5;
    match kind {
        Marker::None => {}
        Marker::Circle => m.disc(c, r),
        Marker::Square => {
            m.convex(&[[c[0] - r, c[1] - r], [c[0] + r, c[1] - r], [c[0] + r, c[1] + r], [c[0] - r, c[1] + r]])
        }
        Marker::Diamond => {
            m.convex(&[[c[0], c[1] - r * 1.2], [c[0] + r, c[1]], [c[0], c[1] + r * 1.2], [c[0] - r, c[1]]])
        }
        Marker::Triangle => {
            m.convex(&[[c[0], c[1] - r * 1.15], [c[0] + r, c[1] + r * 0.85], [c[0] - r, c[1] + r * 0.85]])
        }
        Marker::Cross => {
            let w = (size / 4.0).max(1.5);
            m.segment([c[0] - r, c[1] - r], [c[0] + r, c[1] + r], w);
            m.segment([c[0] - r, c[1] + r], [c[0] + r, c[1] - r], w);
        }
        Marker::Plus => {
            let w = (size / 4.0).max(1.5);
            m.segment([c[0] - r, c[1]], [c[0] + r, c[1]], w);
            m.segment([c[0], c[1] - r], [c[0], c[1] + r], w);
        }
    }
}

/// A crisp one-pixel horizontal or vertical line (axes, ticks, grid).
pub(crate) fn hline(img: &mut Rgb8Image, x0: i64, x1: i64, y: i64, c: [u8; 3]) {
    for x in x0.min(x1)..=x0.max(x1) {
        img.put(x, y, c);
    }
}

pub(crate) fn vline(img: &mut Rgb8Image, x: i64, y0: i64, y1: i64, c: [u8; 3]) {
    for y in y0.min(y1)..=y0.max(y1) {
        img.put(x, y, c);
    }
}
