//! 2-D line and scatter plots and grouped bar charts.

use super::draw::{hline, marker, vline, Mask};
use super::{
    format_tick, nice_step, nice_ticks, padded_range, palette, LegendPosition, Marker, PlotError, PlotParams, Series2d,
    SeriesStyle,
};
use crate::output::kernel::raster::font::{draw_text, draw_text_vertical, text_height, text_width};
use crate::output::kernel::raster::Rgb8Image;

const AXIS: [u8; 3] = [40, 40, 40];
const GRID: [u8; 3] = [226, 226, 226];
const TEXT: [u8; 3] = [0, 0, 0];
const PAD: i64 = 10;
const TICK: i64 = 5;

/// The mapping between data and pixel coordinates of a 2-D plot. Pixel centres are at
/// integer coordinates; y grows downwards in pixels and upwards in data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Axes2d {
    pub x_range: (f64, f64),
    pub y_range: (f64, f64),
    /// Plot area in pixels: left, top, right, bottom (inclusive).
    pub left: f64,
    pub top: f64,
    pub right: f64,
    pub bottom: f64,
}

impl Axes2d {
    /// Data to pixel coordinates.
    pub fn to_pixel(&self, p: [f64; 2]) -> [f64; 2] {
        let (x0, x1) = self.x_range;
        let (y0, y1) = self.y_range;
        [
            self.left + (p[0] - x0) / (x1 - x0) * (self.right - self.left),
            self.bottom - (p[1] - y0) / (y1 - y0) * (self.bottom - self.top),
        ]
    }

    /// Pixel to data coordinates (the inverse of [`Axes2d::to_pixel`]).
    pub fn to_data(&self, q: [f64; 2]) -> [f64; 2] {
        let (x0, x1) = self.x_range;
        let (y0, y1) = self.y_range;
        [
            x0 + (q[0] - self.left) / (self.right - self.left) * (x1 - x0),
            y0 + (self.bottom - q[1]) / (self.bottom - self.top) * (y1 - y0),
        ]
    }
}

/// One legend entry as drawn: its text, colour and the pixel rectangle of its sample
/// (left, top, right, bottom).
#[derive(Debug, Clone, PartialEq)]
pub struct LegendEntry {
    pub name: String,
    pub color: [u8; 3],
    pub sample: [i64; 4],
}

/// A finished figure with its data-to-pixel mapping and legend layout (for callers who
/// annotate further, and for tests).
#[derive(Debug, Clone, PartialEq)]
pub struct Plot {
    pub image: Rgb8Image,
    pub axes: Axes2d,
    pub legend: Vec<LegendEntry>,
}

type Ticks = Vec<(f64, String)>;

fn auto_ticks(r: (f64, f64), target: usize) -> Ticks {
    let step = nice_step(r.1 - r.0, target);
    nice_ticks(r.0, r.1, target).into_iter().map(|v| (v, format_tick(v, step))).collect()
}

struct Frame {
    axes: Axes2d,
    x_ticks: Ticks,
    y_ticks: Ticks,
}

fn layout(params: &PlotParams, xr: (f64, f64), yr: (f64, f64), x_ticks: Option<Ticks>) -> Frame {
    let fs = params.font_scale;
    let th = text_height(fs) as i64;
    let x_ticks = x_ticks.unwrap_or_else(|| auto_ticks(xr, params.target_ticks));
    let y_ticks = auto_ticks(yr, params.target_ticks);
    let yl_w = y_ticks.iter().map(|t| text_width(&t.1, fs) as i64).max().unwrap_or(0);
    let ylab = if params.y_label.is_empty() { 0 } else { th + 8 };
    let xlab = if params.x_label.is_empty() { 0 } else { th + 8 };
    let title = if params.title.is_some() { text_height(fs + 1) as i64 + 10 } else { 0 };
    let last_x = x_ticks.last().map(|t| text_width(&t.1, fs) as i64 / 2).unwrap_or(0);
    let left = PAD + ylab + yl_w + TICK + 4;
    let right = params.width as i64 - 1 - PAD - last_x.max(8);
    let top = PAD + title + th / 2;
    let bottom = params.height as i64 - 1 - PAD - xlab - th - TICK - 4;
    let axes = Axes2d {
        x_range: xr,
        y_range: yr,
        left: left as f64,
        top: top as f64,
        right: (right.max(left + 16)) as f64,
        bottom: (bottom.max(top + 16)) as f64,
    };
    Frame { axes, x_ticks, y_ticks }
}

fn check_points(series: &[Series2d]) -> Result<(), PlotError> {
    for (i, s) in series.iter().enumerate() {
        if s.points.iter().any(|p| !(p[0].is_finite() && p[1].is_finite())) {
            return Err(PlotError::BadData(format!("series {i} ('{}') has a NaN or infinite point", s.name)));
        }
        if !(s.line_width.is_finite() && s.line_width > 0.0 && s.line_width <= 50.0) {
            return Err(PlotError::BadParameter(format!("series {i} line width {} must be in (0, 50]", s.line_width)));
        }
        if !(s.marker_size.is_finite() && s.marker_size > 0.0 && s.marker_size <= 100.0) {
            return Err(PlotError::BadParameter(format!(
                "series {i} marker size {} must be in (0, 100]",
                s.marker_size
            )));
        }
    }
    Ok(())
}

type Range = (f64, f64);

fn ranges(series: &[Series2d], params: &PlotParams) -> Result<(Range, Range), PlotError> {
    let all = || series.iter().flat_map(|s| s.points.iter());
    let xr = match params.x_range {
        Some(r) => r,
        None => {
            padded_range(all().map(|p| p[0]), 0.05).ok_or_else(|| PlotError::BadData("no points to plot".into()))?
        }
    };
    let yr = match params.y_range {
        Some(r) => r,
        None => {
            padded_range(all().map(|p| p[1]), 0.05).ok_or_else(|| PlotError::BadData("no points to plot".into()))?
        }
    };
    Ok((xr, yr))
}

/// The axes a [`plot2d`] call with these inputs would use, without drawing.
pub fn layout2d(series: &[Series2d], params: &PlotParams) -> Result<Axes2d, PlotError> {
    params.check()?;
    check_points(series)?;
    let (xr, yr) = ranges(series, params)?;
    Ok(layout(params, xr, yr, None).axes)
}

fn draw_frame(img: &mut Rgb8Image, f: &Frame, params: &PlotParams, grid: bool) {
    let a = &f.axes;
    let (l, t, r, b) = (a.left as i64, a.top as i64, a.right as i64, a.bottom as i64);
    if grid {
        for (v, _) in &f.x_ticks {
            let x = a.to_pixel([*v, a.y_range.0])[0].round() as i64;
            vline(img, x, t, b, GRID);
        }
        for (v, _) in &f.y_ticks {
            let y = a.to_pixel([a.x_range.0, *v])[1].round() as i64;
            hline(img, l, r, y, GRID);
        }
    }
    let _ = params;
}

fn draw_axes(img: &mut Rgb8Image, f: &Frame, params: &PlotParams) {
    let a = &f.axes;
    let fs = params.font_scale;
    let th = text_height(fs) as i64;
    let (l, t, r, b) = (a.left as i64, a.top as i64, a.right as i64, a.bottom as i64);
    hline(img, l, r, b, AXIS);
    hline(img, l, r, t, AXIS);
    vline(img, l, t, b, AXIS);
    vline(img, r, t, b, AXIS);
    for (v, s) in &f.x_ticks {
        let x = a.to_pixel([*v, a.y_range.0])[0].round() as i64;
        if x < l || x > r {
            continue;
        }
        vline(img, x, b, b + TICK, AXIS);
        draw_text(img, x - text_width(s, fs) as i64 / 2, b + TICK + 4, s, fs, TEXT);
    }
    for (v, s) in &f.y_ticks {
        let y = a.to_pixel([a.x_range.0, *v])[1].round() as i64;
        if y < t || y > b {
            continue;
        }
        hline(img, l - TICK, l, y, AXIS);
        draw_text(img, l - TICK - 4 - text_width(s, fs) as i64, y - th / 2, s, fs, TEXT);
    }
    if !params.x_label.is_empty() {
        let w = text_width(&params.x_label, fs) as i64;
        draw_text(img, (l + r) / 2 - w / 2, b + TICK + 4 + th + 8, &params.x_label, fs, TEXT);
    }
    if !params.y_label.is_empty() {
        let w = text_width(&params.y_label, fs) as i64;
        draw_text_vertical(img, PAD, (t + b) / 2 - w / 2, &params.y_label, fs, TEXT);
    }
    if let Some(title) = &params.title {
        let w = text_width(title, fs + 1) as i64;
        draw_text(img, params.width as i64 / 2 - w / 2, PAD, title, fs + 1, TEXT);
    }
}

/// Legend items: (name, colour, style, marker, line width, marker size).
pub(crate) type LegendItem = (String, [u8; 3], SeriesStyle, Marker, f64, f64);

/// Draws a legend box in a corner of the plot area `[l, t, r, b]`.
pub(crate) fn draw_legend(
    img: &mut Rgb8Image,
    items: &[LegendItem],
    area: [i64; 4],
    pos: LegendPosition,
    fs: u32,
) -> Vec<LegendEntry> {
    let items: Vec<&LegendItem> = items.iter().filter(|i| !i.0.is_empty()).collect();
    if items.is_empty() || pos == LegendPosition::None {
        return Vec::new();
    }
    let th = text_height(fs) as i64;
    let sample_w = 28;
    let row_h = th + 6;
    let tw = items.iter().map(|i| text_width(&i.0, fs) as i64).max().unwrap_or(0);
    let (bw, bh) = (8 + sample_w + 8 + tw + 8, 6 + row_h * items.len() as i64);
    let [l, t, r, b] = area;
    let x0 = match pos {
        LegendPosition::TopLeft | LegendPosition::BottomLeft => l + 8,
        _ => r - 8 - bw,
    };
    let y0 = match pos {
        LegendPosition::BottomLeft | LegendPosition::BottomRight => b - 8 - bh,
        _ => t + 8,
    };
    img.fill_rect(x0, y0, bw, bh, [255, 255, 255]);
    hline(img, x0, x0 + bw - 1, y0, [160, 160, 160]);
    hline(img, x0, x0 + bw - 1, y0 + bh - 1, [160, 160, 160]);
    vline(img, x0, y0, y0 + bh - 1, [160, 160, 160]);
    vline(img, x0 + bw - 1, y0, y0 + bh - 1, [160, 160, 160]);
    let mut out = Vec::new();
    for (k, it) in items.iter().enumerate() {
        let (name, color, style, mk, lw, ms) = it;
        let cy = y0 + 6 + k as i64 * row_h + th / 2;
        let sx0 = x0 + 8;
        let mut m = Mask::new(img.width, img.height, [sx0 - 2, cy - row_h / 2, sx0 + sample_w + 2, cy + row_h / 2]);
        if *style != SeriesStyle::Scatter {
            m.segment([sx0 as f64, cy as f64], [(sx0 + sample_w) as f64, cy as f64], *lw);
        }
        if *style != SeriesStyle::Line {
            marker(&mut m, *mk, [(sx0 + sample_w / 2) as f64, cy as f64], ms.min(row_h as f64));
        }
        m.composite(img, *color);
        draw_text(img, sx0 + sample_w + 8, cy - th / 2, name, fs, TEXT);
        out.push(LegendEntry {
            name: name.clone(),
            color: *color,
            sample: [sx0, cy - row_h / 2, sx0 + sample_w, cy + row_h / 2],
        });
    }
    out
}

/// Draws line and scatter series on 2-D axes: grid, frame, 1-2-5 ticks with labels,
/// axis titles, title and legend. Series get palette colours in order unless they set
/// their own. Data outside the axis ranges are clipped to the plot area.
pub fn plot2d(series: &[Series2d], params: &PlotParams) -> Result<Plot, PlotError> {
    params.check()?;
    check_points(series)?;
    let (xr, yr) = ranges(series, params)?;
    let f = layout(params, xr, yr, None);
    let mut img = Rgb8Image::new(params.width, params.height, params.background);
    draw_frame(&mut img, &f, params, params.grid);
    let a = f.axes;
    let clip = [a.left as i64 + 1, a.top as i64 + 1, a.right as i64 - 1, a.bottom as i64 - 1];
    let mut items = Vec::new();
    for (i, s) in series.iter().enumerate() {
        let color = s.color.unwrap_or_else(|| palette(i));
        let mut m = Mask::new(params.width, params.height, clip);
        let px: Vec<[f64; 2]> = s.points.iter().map(|p| a.to_pixel(*p)).collect();
        if s.style != SeriesStyle::Scatter {
            for w in px.windows(2) {
                m.segment(w[0], w[1], s.line_width);
            }
        }
        if s.style != SeriesStyle::Line {
            for p in &px {
                marker(&mut m, s.marker, *p, s.marker_size);
            }
        }
        m.composite(&mut img, color);
        items.push((s.name.clone(), color, s.style, s.marker, s.line_width, s.marker_size));
    }
    draw_axes(&mut img, &f, params);
    let legend = draw_legend(
        &mut img,
        &items,
        [a.left as i64, a.top as i64, a.right as i64, a.bottom as i64],
        params.legend,
        params.font_scale,
    );
    Ok(Plot { image: img, axes: a, legend })
}

/// One group of a bar chart: a name (legend) and one value per category.
#[derive(Debug, Clone, PartialEq)]
pub struct BarGroup {
    pub name: String,
    pub values: Vec<f64>,
    /// Colour; default the palette colour of the group index.
    pub color: Option<[u8; 3]>,
}

/// A grouped bar chart: categories along x (e.g. the style components b_1 .. b_J), one
/// bar per group in each category (e.g. one per subject), bars from zero. The y range
/// always includes zero; `params.x_range` is ignored.
pub fn bar_chart(categories: &[String], groups: &[BarGroup], params: &PlotParams) -> Result<Plot, PlotError> {
    params.check()?;
    if categories.is_empty() || groups.is_empty() {
        return Err(PlotError::BadData("a bar chart needs at least one category and one group".into()));
    }
    for (g, grp) in groups.iter().enumerate() {
        if grp.values.len() != categories.len() {
            return Err(PlotError::BadData(format!(
                "group {g} ('{}') has {} values for {} categories",
                grp.name,
                grp.values.len(),
                categories.len()
            )));
        }
        if grp.values.iter().any(|v| !v.is_finite()) {
            return Err(PlotError::BadData(format!("group {g} ('{}') has a NaN or infinite value", grp.name)));
        }
    }
    let nc = categories.len();
    let xr = (-0.6, nc as f64 - 0.4);
    let yr = match params.y_range {
        Some(r) => r,
        None => {
            let vals = groups.iter().flat_map(|g| g.values.iter().copied()).chain(std::iter::once(0.0));
            padded_range(vals, 0.05).ok_or_else(|| PlotError::BadData("no values".into()))?
        }
    };
    let ticks: Ticks = categories.iter().enumerate().map(|(i, c)| (i as f64, c.clone())).collect();
    let f = layout(params, xr, yr, Some(ticks));
    let mut img = Rgb8Image::new(params.width, params.height, params.background);
    // Horizontal grid only: vertical lines would cut through the bars.
    let a = f.axes;
    if params.grid {
        for (v, _) in &f.y_ticks {
            let y = a.to_pixel([0.0, *v])[1].round() as i64;
            hline(&mut img, a.left as i64, a.right as i64, y, GRID);
        }
    }
    let ng = groups.len() as f64;
    let slot = 0.8 / ng;
    let clip = [a.left as i64 + 1, a.top as i64 + 1, a.right as i64 - 1, a.bottom as i64 - 1];
    let mut items = Vec::new();
    for (g, grp) in groups.iter().enumerate() {
        let color = grp.color.unwrap_or_else(|| palette(g));
        let mut m = Mask::new(params.width, params.height, clip);
        for (i, v) in grp.values.iter().enumerate() {
            let xc = i as f64 - 0.4 + (g as f64 + 0.5) * slot;
            let p0 = a.to_pixel([xc - slot * 0.45, 0.0]);
            let p1 = a.to_pixel([xc + slot * 0.45, *v]);
            m.convex(&[[p0[0], p0[1]], [p1[0], p0[1]], [p1[0], p1[1]], [p0[0], p1[1]]]);
        }
        m.composite(&mut img, color);
        items.push((grp.name.clone(), color, SeriesStyle::Scatter, Marker::Square, 2.0, 10.0));
    }
    if yr.0 < 0.0 && yr.1 > 0.0 {
        let y0 = a.to_pixel([0.0, 0.0])[1].round() as i64;
        hline(&mut img, a.left as i64, a.right as i64, y0, AXIS);
    }
    draw_axes(&mut img, &f, params);
    let legend = draw_legend(
        &mut img,
        &items,
        [a.left as i64, a.top as i64, a.right as i64, a.bottom as i64],
        params.legend,
        params.font_scale,
    );
    Ok(Plot { image: img, axes: a, legend })
}
