//! 3-D curves and point clouds in an orthographic view (for embeddings and manifolds).

use super::draw::{marker, Mask};
use super::plot2d::{draw_legend, LegendEntry, LegendItem};
use super::{format_tick, nice_step, nice_ticks, padded_range, palette, Marker, PlotError, PlotParams, SeriesStyle};
use crate::output::kernel::raster::font::{draw_text, text_height, text_width};
use crate::output::kernel::raster::Rgb8Image;

/// Viewing direction, as in matplotlib: the viewer sits at azimuth `azimuth_deg`
/// (about the vertical z axis, from +x towards +y) and elevation `elevation_deg` above
/// the x-y plane. Defaults -60 and 30 (matplotlib's defaults, familiar to readers).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View3d {
    pub azimuth_deg: f64,
    pub elevation_deg: f64,
}

impl Default for View3d {
    fn default() -> Self {
        View3d { azimuth_deg: -60.0, elevation_deg: 30.0 }
    }
}

/// One 3-D series.
#[derive(Debug, Clone, PartialEq)]
pub struct Series3d {
    pub name: String,
    pub points: Vec<[f64; 3]>,
    pub style: SeriesStyle,
    /// Colour; default the palette colour of the series index.
    pub color: Option<[u8; 3]>,
    /// Line width in pixels; default 2.
    pub line_width: f64,
    pub marker: Marker,
    /// Marker diameter in pixels; default 6.
    pub marker_size: f64,
}

impl Series3d {
    /// A curve with default styling.
    pub fn line(name: &str, points: Vec<[f64; 3]>) -> Self {
        Series3d {
            name: name.into(),
            points,
            style: SeriesStyle::Line,
            color: None,
            line_width: 2.0,
            marker: Marker::None,
            marker_size: 6.0,
        }
    }

    /// Points with circle markers.
    pub fn scatter(name: &str, points: Vec<[f64; 3]>) -> Self {
        Series3d {
            name: name.into(),
            points,
            style: SeriesStyle::Scatter,
            color: None,
            line_width: 2.0,
            marker: Marker::Circle,
            marker_size: 6.0,
        }
    }
}

/// Parameters of [`plot3d`]: the common figure parameters (x/y labels and ranges are
/// used for the x and y axes) plus the z axis and the view.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Plot3dParams {
    pub plot: PlotParams,
    pub z_label: String,
    pub z_range: Option<(f64, f64)>,
    pub view: View3d,
}

/// The mapping of a 3-D plot: each axis range is scaled to [-0.5, 0.5] (a cube, as
/// matplotlib's default box aspect), rotated to the view and scaled to pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Axes3d {
    pub ranges: [(f64, f64); 3],
    pub view: View3d,
    /// Pixels per cube unit and the pixel position of the cube centre.
    pub scale: f64,
    pub center: [f64; 2],
}

impl Axes3d {
    fn basis(&self) -> ([f64; 3], [f64; 3], [f64; 3]) {
        let (a, e) = (self.view.azimuth_deg.to_radians(), self.view.elevation_deg.to_radians());
        let right = [-a.sin(), a.cos(), 0.0];
        let up = [-e.sin() * a.cos(), -e.sin() * a.sin(), e.cos()];
        let toward = [e.cos() * a.cos(), e.cos() * a.sin(), e.sin()];
        (right, up, toward)
    }

    /// Data point to normalised cube coordinates in [-0.5, 0.5]^3.
    pub fn to_cube(&self, p: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|k| (p[k] - self.ranges[k].0) / (self.ranges[k].1 - self.ranges[k].0) - 0.5)
    }

    fn cube_to_pixel(&self, c: [f64; 3]) -> [f64; 2] {
        let (r, u, _) = self.basis();
        let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
        [self.center[0] + self.scale * dot(c, r), self.center[1] - self.scale * dot(c, u)]
    }

    /// Data point to pixel coordinates.
    pub fn to_pixel(&self, p: [f64; 3]) -> [f64; 2] {
        self.cube_to_pixel(self.to_cube(p))
    }

    /// Depth towards the viewer (larger is nearer), in cube units.
    pub fn depth(&self, p: [f64; 3]) -> f64 {
        let c = self.to_cube(p);
        let (_, _, t) = self.basis();
        c[0] * t[0] + c[1] * t[1] + c[2] * t[2]
    }
}

/// A finished 3-D figure with its projection and legend layout.
#[derive(Debug, Clone, PartialEq)]
pub struct Plot3d {
    pub image: Rgb8Image,
    pub axes: Axes3d,
    pub legend: Vec<LegendEntry>,
}

/// The axes a [`plot3d`] call with these inputs would use, without drawing.
pub fn project3d(series: &[Series3d], params: &Plot3dParams) -> Result<Axes3d, PlotError> {
    params.plot.check()?;
    for (i, s) in series.iter().enumerate() {
        if s.points.iter().any(|p| !p.iter().all(|c| c.is_finite())) {
            return Err(PlotError::BadData(format!("series {i} ('{}') has a NaN or infinite point", s.name)));
        }
        if !(s.line_width.is_finite()
            && s.line_width > 0.0
            && s.line_width <= 50.0
            && s.marker_size.is_finite()
            && s.marker_size > 0.0
            && s.marker_size <= 100.0)
        {
            return Err(PlotError::BadParameter(format!(
                "series {i}: line width must be in (0, 50] and marker size in (0, 100]"
            )));
        }
    }
    if let Some((a, b)) = params.z_range {
        if !(a.is_finite() && b.is_finite() && b > a) {
            return Err(PlotError::BadParameter(format!("z_range ({a}, {b}) must be finite and increasing")));
        }
    }
    if !(params.view.azimuth_deg.is_finite() && params.view.elevation_deg.is_finite()) {
        return Err(PlotError::BadParameter("view angles must be finite".into()));
    }
    let given = [params.plot.x_range, params.plot.y_range, params.z_range];
    let mut ranges = [(0.0, 1.0); 3];
    for k in 0..3 {
        ranges[k] = match given[k] {
            Some(r) => r,
            None => padded_range(series.iter().flat_map(|s| s.points.iter().map(move |p| p[k])), 0.02)
                .ok_or_else(|| PlotError::BadData("no points to plot".into()))?,
        };
    }
    let p = &params.plot;
    let fs = p.font_scale;
    let th = text_height(fs) as f64;
    let title = if p.title.is_some() { text_height(fs + 1) as f64 + 10.0 } else { 0.0 };
    // Leave room for ticks, tick labels (about 6 characters) and axis titles.
    let room = 8.0 + 5.0 * 6.0 * fs as f64 + th + 8.0;
    let (w, h) = (p.width as f64, p.height as f64 - title);
    let mut ax = Axes3d { ranges, view: params.view, scale: 1.0, center: [0.0, 0.0] };
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for corner in corners() {
        let q = ax.cube_to_pixel(corner);
        x0 = x0.min(q[0]);
        x1 = x1.max(q[0]);
        y0 = y0.min(q[1]);
        y1 = y1.max(q[1]);
    }
    let sw = ((w - 2.0 * room) / (x1 - x0).max(1e-9)).max(1.0);
    let sh = ((h - 2.0 * room) / (y1 - y0).max(1e-9)).max(1.0);
    ax.scale = sw.min(sh);
    ax.center = [w / 2.0 - ax.scale * (x0 + x1) / 2.0, title + h / 2.0 - ax.scale * (y0 + y1) / 2.0];
    Ok(ax)
}

fn corners() -> Vec<[f64; 3]> {
    let mut v = Vec::with_capacity(8);
    for i in 0..8 {
        v.push([(i & 1) as f64 - 0.5, ((i >> 1) & 1) as f64 - 0.5, ((i >> 2) & 1) as f64 - 0.5]);
    }
    v
}

/// Draws 3-D series in an orthographic view: the bounding cube's edges, ticks at 1-2-5
/// values with labels on one visible edge per axis, axis titles, title and legend.
/// Curves are drawn in series order (no depth sorting: for a few curves that reads best).
pub fn plot3d(series: &[Series3d], params: &Plot3dParams) -> Result<Plot3d, PlotError> {
    let ax = project3d(series, params)?;
    let p = &params.plot;
    let (w, h) = (p.width, p.height);
    let fs = p.font_scale;
    let th = text_height(fs) as f64;
    let mut img = Rgb8Image::new(w, h, p.background);
    let full = [0, 0, w as i64 - 1, h as i64 - 1];
    // Cube edges.
    let mut edges = Mask::new(w, h, full);
    let cs = corners();
    for i in 0..8 {
        for b in 0..3 {
            let j = i ^ (1 << b);
            if j > i {
                edges.segment(ax.cube_to_pixel(cs[i]), ax.cube_to_pixel(cs[j]), 1.0);
            }
        }
    }
    edges.composite(&mut img, [190, 190, 190]);
    // Series.
    let mut items: Vec<LegendItem> = Vec::new();
    for (i, s) in series.iter().enumerate() {
        let color = s.color.unwrap_or_else(|| palette(i));
        let mut m = Mask::new(w, h, full);
        let px: Vec<[f64; 2]> = s.points.iter().map(|q| ax.to_pixel(*q)).collect();
        if s.style != SeriesStyle::Scatter {
            for wdw in px.windows(2) {
                m.segment(wdw[0], wdw[1], s.line_width);
            }
        }
        if s.style != SeriesStyle::Line {
            for q in &px {
                marker(&mut m, s.marker, *q, s.marker_size);
            }
        }
        m.composite(&mut img, color);
        items.push((s.name.clone(), color, s.style, s.marker, s.line_width, s.marker_size));
    }
    // Axes: pick one edge per axis, ticks pointing away from the cube centre on screen.
    let labels = [&p.x_label, &p.y_label, &params.z_label];
    let centre = ax.cube_to_pixel([0.0; 3]);
    let mut placed: Vec<[f64; 4]> = Vec::new();
    for k in 0..3 {
        let (o1, o2) = ((k + 1) % 3, (k + 2) % 3);
        let mut best: Option<([f64; 3], [f64; 3], f64)> = None;
        for (s1, s2) in [(-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5)] {
            let mut a = [0.0; 3];
            a[o1] = s1;
            a[o2] = s2;
            // Horizontal axes lie on the floor (z = -0.5); the vertical one anywhere.
            if k != 2 && a[2] != -0.5 {
                continue;
            }
            let mut b = a;
            a[k] = -0.5;
            b[k] = 0.5;
            let mid = ax.cube_to_pixel([(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0, (a[2] + b[2]) / 2.0]);
            // Lowest on screen for x/y, leftmost for z.
            let score = if k == 2 { -mid[0] } else { mid[1] };
            if best.is_none_or(|bb| score > bb.2 + 1e-9) {
                best = Some((a, b, score));
            }
        }
        let Some((a, b, _)) = best else { continue };
        let pa = ax.cube_to_pixel(a);
        let pb = ax.cube_to_pixel(b);
        let mid = [(pa[0] + pb[0]) / 2.0, (pa[1] + pb[1]) / 2.0];
        let mut dir = [mid[0] - centre[0], mid[1] - centre[1]];
        let dl = (dir[0] * dir[0] + dir[1] * dir[1]).sqrt();
        dir = if dl > 1e-9 { [dir[0] / dl, dir[1] / dl] } else { [0.0, 1.0] };
        let (lo, hi) = ax.ranges[k];
        // Fewer ticks until neighbouring labels no longer overlap on screen.
        let mut chosen = Vec::new();
        let mut max_ext: f64 = 0.0;
        for target in (1..=p.target_ticks.min(6)).rev() {
            let step = nice_step(hi - lo, target);
            let mut texts = Vec::new();
            let mut ext_max: f64 = 0.0;
            for v in nice_ticks(lo, hi, target) {
                let t = (v - lo) / (hi - lo);
                let q = [pa[0] + t * (pb[0] - pa[0]), pa[1] + t * (pb[1] - pa[1])];
                let e = [q[0] + 6.0 * dir[0], q[1] + 6.0 * dir[1]];
                let s = format_tick(v, step);
                let tw = text_width(&s, fs) as f64;
                // The label's centre sits beyond the tick, far enough that its box clears it.
                let ext = (tw / 2.0 * dir[0].abs() + th / 2.0 * dir[1].abs()) + 4.0;
                ext_max = ext_max.max(2.0 * ext);
                let c = [e[0] + ext * dir[0], e[1] + ext * dir[1]];
                texts.push((q, e, s, c, tw));
            }
            let overlaps = texts.windows(2).any(|w| {
                let (a, b) = (&w[0], &w[1]);
                (a.3[0] - b.3[0]).abs() < (a.4 + b.4) / 2.0 + 6.0 && (a.3[1] - b.3[1]).abs() < th + 4.0
            });
            if !overlaps || target == 1 {
                chosen = texts;
                max_ext = ext_max;
                break;
            }
        }
        let mut m = Mask::new(w, h, full);
        let mut texts = Vec::new();
        for (q, e, s, c, tw) in chosen {
            m.segment(q, e, 1.0);
            texts.push((s, c, tw));
        }
        m.composite(&mut img, [40, 40, 40]);
        for (s, c, tw) in texts {
            // Where two axes meet at a corner their end labels can collide: the later
            // axis then leaves that label out.
            let rect = [c[0] - tw / 2.0 - 3.0, c[1] - th / 2.0 - 2.0, c[0] + tw / 2.0 + 3.0, c[1] + th / 2.0 + 2.0];
            if placed.iter().any(|r: &[f64; 4]| rect[0] < r[2] && r[0] < rect[2] && rect[1] < r[3] && r[1] < rect[3]) {
                continue;
            }
            placed.push(rect);
            draw_text(&mut img, (c[0] - tw / 2.0).round() as i64, (c[1] - th / 2.0).round() as i64, &s, fs, [0, 0, 0]);
        }
        let lab = labels[k];
        if !lab.is_empty() {
            let tw = text_width(lab, fs) as f64;
            let off = 6.0 + max_ext + 6.0 + (tw / 2.0 * dir[0].abs() + th / 2.0 * dir[1].abs());
            let c = [mid[0] + off * dir[0], mid[1] + off * dir[1]];
            draw_text(&mut img, (c[0] - tw / 2.0).round() as i64, (c[1] - th / 2.0).round() as i64, lab, fs, [0, 0, 0]);
        }
    }
    if let Some(title) = &p.title {
        let tw = text_width(title, fs + 1) as i64;
        draw_text(&mut img, w as i64 / 2 - tw / 2, 10, title, fs + 1, [0, 0, 0]);
    }
    let legend = draw_legend(&mut img, &items, [0, 0, w as i64 - 1, h as i64 - 1], p.legend, fs);
    Ok(Plot3d { image: img, axes: ax, legend })
}
